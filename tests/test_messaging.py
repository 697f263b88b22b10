"""The bus: real ZeroMQ sockets between real processes, real Cap'n Proto messages."""
import struct
import time
from typing import Any

import capnp
import pytest

from msgs.messaging import (
  LIST_SERVICES,
  MalformedMessage,
  PubMaster,
  SubMaster,
  decode_event,
  endpoint,
  fnv1a64,
  new_message,
  sub_sock,
  tcp_port,
)
from msgs.services import SERVICES
from tests.schema_fill import fill

PUBLISH_FILLED = """
import sys, time
from msgs.messaging import PubMaster, new_message, LIST_SERVICES
from msgs.services import SERVICES
from tests.schema_fill import fill
pm = PubMaster(SERVICES)
for s in SERVICES:
  assert pm.wait_for_subscriber(s, 10)
for s in SERVICES:
  m = new_message(s, 2 if s in LIST_SERVICES else None)
  payload = getattr(m, s)
  if s in LIST_SERVICES:
    for item in payload: fill(item)
  else:
    fill(payload)
  m.logMonoTime = 12345
  pm.send(s, m)
  sys.stdout.write(m.to_bytes().hex() + "\\n")
sys.stdout.flush()
time.sleep(1)
"""

PUBLISH_AT = """
import sys, time
from msgs.messaging import PubMaster, new_message
service, rate, seconds, valid = {service!r}, {rate}, {seconds}, {valid}
pm = PubMaster([service])
t0 = time.monotonic(); n = 0
while time.monotonic() - t0 < seconds:
  pm.send(service, new_message(service, valid=valid))
  n += 1
  time.sleep(max(0.0, t0 + n / rate - time.monotonic()))
"""


def publish_at(service, rate, seconds, valid):
  return PUBLISH_AT.format(service=service, rate=rate, seconds=seconds, valid=valid)


def test_fnv1a64_matches_openpilot_bridge_mapping():
  # reference values of the 64-bit FNV-1a hash
  assert fnv1a64("") == 0xcbf29ce484222325
  assert fnv1a64("a") == 0xaf63dc4c8601ec8c
  assert all(8023 <= tcp_port(s) < 2**16 for s in SERVICES)


def test_every_service_has_a_payload_of_its_name():
  for s in SERVICES:
    m = new_message(s, 1 if s in LIST_SERVICES else None)
    assert m.which() == s


def test_round_trip_of_every_payload_between_processes(spawn):
  import subprocess
  sm = SubMaster(SERVICES)
  p = spawn(PUBLISH_FILLED, stdout=subprocess.PIPE, text=True)
  sent = {}
  deadline = time.monotonic() + 20
  while len([s for s in SERVICES if sm.seen[s]]) < len(SERVICES) and time.monotonic() < deadline:
    sm.update(100)
  out, _ = p.communicate(timeout=20)
  for line in out.split():
    msg = decode_event(bytes.fromhex(line))
    sent[msg.which()] = msg
  assert set(sent) == set(SERVICES)
  for s in SERVICES:
    assert sm.seen[s], f"{s} never arrived"
    assert sm.logMonoTime[s] == 12345
    got = sm[s]
    want = getattr(sent[s], s)
    if s in LIST_SERVICES:
      assert [_values(x.to_dict()) for x in got] == [_values(x.to_dict()) for x in want]
      assert len(got) == 2
    else:
      assert _values(got.to_dict()) == _values(want.to_dict())
      assert _values(got.to_dict())  # filled, not defaults


def _values(d: Any) -> Any:
  """A payload's values without cereal's unused AnyPointer slots (readers of nothing, never equal)."""
  if isinstance(d, dict):
    return {k: _values(v) for k, v in d.items() if not isinstance(v, capnp.lib.capnp._DynamicObjectReader)}
  return [_values(v) for v in d] if isinstance(d, list) else d


def _run_checks(sm, seconds):
  """Update for `seconds`, returning the last alive/freq_ok/valid of the service."""
  t_end = time.monotonic() + seconds
  while time.monotonic() < t_end:
    sm.update(20)
  s = sm.services[0]
  return sm.alive[s], sm.freq_ok[s], sm.valid[s]


def test_submaster_checks_right_rate_wrong_rate_invalid_and_dead(spawn):
  s = "modelV2"  # 20 Hz in the services table
  sm = SubMaster([s])
  assert not sm.alive[s] and not sm.all_checks()

  pub = spawn(publish_at(s, 20.0, 3.0, True))
  assert _run_checks(sm, 2.0) == (True, True, True)
  assert sm.all_checks()
  pub.wait(10)
  # dead publisher: not alive once 10 periods (0.5 s) have passed without a message
  t_dead = time.monotonic()
  while sm.alive[s] and time.monotonic() - t_dead < 3:
    sm.update(20)
  assert not sm.alive[s] and not sm.all_checks()
  assert time.monotonic() - t_dead < 1.5

  # half the rate: alive, but freq_ok fails
  sm2 = SubMaster([s])
  slow = spawn(publish_at(s, 10.0, 3.0, True))
  alive, freq_ok, valid = _run_checks(sm2, 2.0)
  assert alive and not freq_ok and valid and not sm2.all_checks()
  slow.wait(10)

  # right rate, but the publisher says its output is not valid
  sm3 = SubMaster([s])
  spawn(publish_at(s, 20.0, 3.0, False))
  assert _run_checks(sm3, 2.0) == (True, True, False)
  assert not sm3.all_checks() and sm3.all_alive() and sm3.all_freq_ok()


def test_two_namespaces_do_not_see_each_other(spawn):
  s = "carState"
  code = """
import os, time
from msgs.messaging import PubMaster, new_message
pm = PubMaster(["carState"])
v = float(os.environ["DUALPILOT_NAMESPACE"][-1])
t0 = time.monotonic()
while time.monotonic() - t0 < 3:
  m = new_message("carState"); m.carState.vEgo = v; pm.send("carState", m); time.sleep(0.01)
"""
  import os
  import shutil
  import uuid

  from msgs.messaging import ipc_dir
  stacks = [f"stack{uuid.uuid4().hex[:6]}{k}" for k in (1, 2)]  # the last digit is what each one sends
  seen = {}
  for ns in stacks:
    spawn(code, env={"DUALPILOT_NAMESPACE": ns})
  subs = {}
  for ns in stacks:
    os.environ["DUALPILOT_NAMESPACE"] = ns
    subs[ns] = SubMaster([s])
    assert endpoint(s).endswith(f"dualpilot-{ns}/{s}")
  t_end = time.monotonic() + 1.5
  while time.monotonic() < t_end:
    for ns, sm in subs.items():
      sm.update(10)
      if sm.updated[s]:
        seen.setdefault(ns, set()).add(sm[s].vEgo)
  for ns in stacks:
    shutil.rmtree(ipc_dir(ns), ignore_errors=True)
  assert seen == {stacks[0]: {1.0}, stacks[1]: {2.0}}


def test_garbage_on_a_service_is_dropped_and_counted(spawn):
  s = "carState"
  code = """
import time, zmq
from msgs.messaging import PubMaster, new_message
pm = PubMaster(["carState"])
pm.wait_for_subscriber("carState", 10)
good = new_message("carState"); good.carState.vEgo = 7.0
wrong = new_message("can", 1)
for payload in [b"garbage", good.to_bytes()[:24], b"", wrong.to_bytes(), b"\\x00" * 64]:
  pm.send("carState", payload)
pm.send("carState", good)
time.sleep(1)
"""
  sm = SubMaster([s])
  spawn(code)
  t_end = time.monotonic() + 10
  while not sm.seen[s] and time.monotonic() < t_end:
    sm.update(50)
  assert sm.seen[s] and sm[s].vEgo == 7.0
  assert sm.malformed[s] == 5
  assert sm.received[s] == 1


def test_a_pointer_of_no_known_kind_is_refused():
  """cereal's deprecated AnyPointer fields are read as opaque: capnp's getter takes any pointer
  there, but its printer (and `has`) fail on one of no known kind. The validator asks `has` of
  every pointer, so such a message is refused instead of reaching a reader that prints it."""
  m = new_message("carState")
  m.carState.eventsDEPRECATED.set_as_text("abcdefg")  # 8 bytes with the NUL
  good = m.to_bytes()
  str(decode_event(good, "carState"))
  text = [i for i in range(8, len(good), 8) if struct.unpack_from("<Q", good, i)[0] & 0xFFFFFFFF_00000003 == 0x42_00000001]
  assert len(text) == 1  # the one list pointer of 8 bytes: the text
  bad = bytearray(good)
  struct.pack_into("<Q", bad, text[0], 0x7)  # kind 3 with an offset: no pointer kind capnp knows
  with pytest.raises(MalformedMessage):
    decode_event(bytes(bad), "carState")


def test_conflate_keeps_only_the_newest(spawn):
  sock = sub_sock("carState", conflate=True)
  code = """
import time
from msgs.messaging import PubMaster, new_message
pm = PubMaster(["carState"]); pm.wait_for_subscriber("carState", 10)
for i in range(50):
  m = new_message("carState"); m.carState.vEgo = i; pm.send("carState", m)
time.sleep(2)
"""
  p = spawn(code)
  time.sleep(1.5)
  msgs = []
  while True:
    try:
      import zmq
      msgs.append(decode_event(sock.recv(zmq.NOBLOCK)))
    except zmq.Again:
      break
  p.kill()
  assert [m.carState.vEgo for m in msgs] == [49.0]


def test_tcp_mode_uses_bridge_ports(spawn, monkeypatch):
  monkeypatch.setenv("DUALPILOT_ZMQ_TCP", "1")
  assert endpoint("modelV2") == f"tcp://127.0.0.1:{tcp_port('modelV2')}"
  sm = SubMaster(["modelV2"])
  spawn(publish_at('modelV2', 20.0, 2.0, True))
  t_end = time.monotonic() + 5
  while not sm.seen["modelV2"] and time.monotonic() < t_end:
    sm.update(50)
  assert sm.seen["modelV2"]


def test_fill_helper_really_fills():
  m = new_message("carState")
  fill(m.carState)
  assert m.carState.vEgo != 0 and m.carState.cruiseState.speed != 0


def test_logcat_prints_live_decoded_messages(spawn):
  import subprocess
  logcat = spawn("import sys; from tools.cli import main; sys.exit(main(['logcat', 'carState', '-n', '3', '--seconds', '20']))",
                 stdout=subprocess.PIPE, text=True)
  pm = PubMaster(["carState"])
  assert pm.wait_for_subscriber("carState", 20)
  for i in range(5):
    m = new_message("carState")
    m.carState.vEgo = 5.0 + i
    pm.send("carState", m)
    time.sleep(0.05)
  out, _ = logcat.communicate(timeout=30)
  assert logcat.returncode == 0
  assert "vEgo = 5" in out and "vEgo = 7" in out and "vEgo = 8" not in out  # decoded, and stopped after 3
