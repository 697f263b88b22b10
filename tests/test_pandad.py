"""pandad and can-replay across real processes on a real python-can bus (udp_multicast inside a
network namespace the test creates; SocketCAN where the kernel has vcan0)."""
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from opendbc.can.packer import CANPacker

from car.bus import socketcan_supported
from car.interface import CarInterface
from common.can import CanFrame
from msgs.can_logs import read_can_log
from msgs.messaging import PubMaster, drain_sock, new_message, sub_sock
from tests.conftest import REPO, in_netns

GROUP = "udp_multicast:239.74.163.2"



def pandad(ns, car="TOYOTA_RAV4", can=GROUP):
  return subprocess.Popen(in_netns(ns, sys.executable, "-m", "runtime.pandad", "--can", can, "--car", car), cwd=REPO,
                          stderr=subprocess.PIPE, text=True)


def listener(ns, seconds, path):
  """tools.lib.can_listen on the bus, returned once it says it has joined."""
  ready = Path(f"{path}.ready")
  lis = subprocess.Popen(in_netns(ns, sys.executable, "-m", "tools.lib.can_listen", str(seconds), str(path), "--ready",
                                  str(ready)), cwd=REPO)
  deadline = time.monotonic() + 30
  while not ready.exists():
    assert lis.poll() is None and time.monotonic() < deadline, "the bus listener never joined the bus"
    time.sleep(0.02)
  return lis


def settled(path, quiet: float = 0.3, timeout: float = 10.0) -> None:
  """A drain: wait until the listener's file has stopped growing for `quiet` s."""
  deadline, size, since = time.monotonic() + timeout, -1, time.monotonic()
  while time.monotonic() < deadline:
    now_size = Path(path).stat().st_size if Path(path).exists() else 0
    if now_size != size:
      size, since = now_size, time.monotonic()
    elif time.monotonic() - since >= quiet:
      return
    time.sleep(0.02)


def test_can_replay_of_real_can_through_pandad_in_order_and_on_time(netns, example_segment):
  can_sock, times_sock = sub_sock("can"), sub_sock("canRecvTimes")
  p = pandad(netns)
  try:
    assert wait_state(PandaSocks(), lambda s: True, 30) is not None  # pandad in its loop: on its bus
    r = subprocess.run(in_netns(netns, sys.executable, "-m", "tools.cli", "can-replay", str(example_segment), "--can", GROUP,
                                "--start", "10", "--seconds", "4", "--quiet"), cwd=REPO, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    events, times = [], {}
    quiet_since, deadline = time.monotonic(), time.monotonic() + 10
    while time.monotonic() - quiet_since < 0.3 and time.monotonic() < deadline:  # a drain: until no frame for 0.3 s
      batches = [e for e in drain_sock(can_sock, "can")[0] if len(e.can)]  # pandad's idle batches still come
      times |= {e.logMonoTime: list(e.canRecvTimes.recvMonoTime) for e in drain_sock(times_sock, "canRecvTimes")[0]}
      events += batches
      quiet_since = time.monotonic() if batches else quiet_since
      can_sock.poll(20)
    times |= {e.logMonoTime: list(e.canRecvTimes.recvMonoTime) for e in drain_sock(times_sock, "canRecvTimes")[0]}
  finally:
    p.terminate()
    p.wait(10)
  assert all(len(times[ev.logMonoTime]) == len(ev.can) for ev in events)  # every can event timed, frame by frame
  got = [(f.address, bytes(f.dat), f.src, t) for ev in events for f, t in zip(ev.can, times[ev.logMonoTime], strict=True)]
  from car.interface import CarInterface
  car = CarInterface("TOYOTA_RAV4")
  logged = [x for x in read_can_log(example_segment, pad=car.pad) if x.bus < 128]
  t0 = logged[0].t_ns / 1e9
  window = [x for x in logged if 10 <= x.t_ns / 1e9 - t0 < 14]
  assert len(window) > 5000
  assert [(a, d, b) for a, d, b, _ in got] == [(x.address, x.dat, x.bus) for x in window]  # every frame, in order
  # spaced as logged: each frame's arrival against its log time, after the constant offset. 95% within
  # 5 ms; all within 50 ms, since this VM's CPU steal can stall a sender for 10-20 ms now and then
  # (a replay at the wrong speed or batched by 100 ms fails both by far)
  offset = (np.array([t for *_, t in got]) - np.array([x.t_ns for x in window])) / 1e9
  dev = np.abs(offset - np.median(offset))
  assert np.percentile(dev, 95) <= 0.005 and dev.max() <= 0.050, (np.percentile(dev, 95), dev.max())


def sendcan_msg(frames, age_s=0.0):
  m = new_message("sendcan", len(frames))
  m.logMonoTime -= int(age_s * 1e9)
  for f, (a, d, b) in zip(m.sendcan, frames, strict=True):
    f.address, f.dat, f.src = a, d, b
  return m


PACKER = CANPacker(CarInterface("TOYOTA_RAV4").dbc_names[0])


def lka(torque: int, req: bool = True, counter: int = 0) -> bytes:
  """STEERING_LKA as openpilot packs it (opendbc's DBC, real checksum)."""
  return PACKER.make_can_msg("STEERING_LKA", 0, {"STEER_TORQUE_CMD": torque, "STEER_REQUEST": int(req),
                                                 "COUNTER": counter % 64, "SET_ME_1": 1})[1]


class PandaSocks:
  """pandad's 10 Hz pandaStates[0] (cereal's fields) and pandaDebug (its own), read as one state."""
  def __init__(self):
    self.socks = sub_sock("pandaStates"), sub_sock("pandaDebug")
    self.state: Any = None
    self.debug: Any = None

  def latest(self) -> "PandaSocks | None":
    states, debugs = drain_sock(self.socks[0], "pandaStates")[0], drain_sock(self.socks[1], "pandaDebug")[0]
    self.state = states[-1].pandaStates[0] if states else self.state
    self.debug = debugs[-1].pandaDebug if debugs else self.debug
    return self if states and self.debug is not None else None

  def close(self) -> None:
    for sock in self.socks:
      sock.close()

  def __getattr__(self, name: str) -> Any:
    return getattr(self.state, name) if hasattr(self.state, name) else getattr(self.debug, name)


def latest_state(socks: PandaSocks) -> PandaSocks | None:
  return socks.latest()


def wait_state(sock, pred, timeout: float):
  """The first pandaStates that satisfies pred within timeout, else the last seen."""
  deadline, last = time.monotonic() + timeout, None
  while time.monotonic() < deadline:
    st = latest_state(sock)
    last = st or last
    if st is not None and pred(st):
      return st
    time.sleep(0.05)
  return last


def test_pandad_runs_the_firmwares_safety_on_the_real_drive(netns, tmp_path):
  """The bundled drive's real CAN through pandad: every RX check passes and the driver's cruise
  engages controls (9.02 s in); commands go out while engaged, never a disallowed address; when
  the car's CAN stops, PCM_CRUISE times out and controls drop; without a heartbeat for 5 s the
  panda goes SILENT. What its safety refused comes back on `can` as 192 + bus, as a panda returns it."""
  from tools.synth_drive import DEFAULT_DRIVE
  out = tmp_path / "bus.jsonl"
  lis = listener(netns, 20, out)
  p = pandad(netns)
  returned = sub_sock("can")
  pm = PubMaster(["sendcan", "carControl"])
  states = PandaSocks()
  heartbeat = threading.Event()
  heartbeat.set()

  def host() -> None:  # openpilot engaged: heartbeats, and a torque ramp once the panda allows controls
    k = 0
    while heartbeat.is_set():
      cc = new_message("carControl")
      cc.carControl.enabled = True
      pm.send("carControl", cc)
      pm.send("sendcan", sendcan_msg([(0x2E4, lka(min(k, 300) if k > 0 else 0, k > 0, k), 0), (0x123, b"\0" * 8, 0)]))
      k = k + 1 if engaged.is_set() else 0
      time.sleep(0.01)

  engaged = threading.Event()
  thread = threading.Thread(target=host, daemon=True)
  try:
    assert pm.wait_for_subscriber("sendcan", 30) and pm.wait_for_subscriber("carControl", 30)
    thread.start()
    replay = subprocess.Popen(in_netns(netns, sys.executable, "-m", "tools.cli", "can-replay", str(DEFAULT_DRIVE),
                                       "--can", GROUP, "--start", "8", "--seconds", "5", "--quiet"), cwd=REPO)
    st = wait_state(states, lambda s: s.controlsAllowed, 15)
    assert st.controlsAllowed and str(st.safetyModel) == "toyota" and st.safetyParam == 841
    engaged.set()
    assert replay.wait(30) == 0
    during = latest_state(states) or st
    assert during.safetyRxInvalid == 0 and not during.safetyRxChecksInvalid and not during.relayMalfunction
    t_can_end = time.monotonic_ns()
    st = wait_state(states, lambda s: not s.controlsAllowed and s.safetyRxChecksInvalid, 4)
    assert not st.controlsAllowed and st.safetyRxChecksInvalid  # PCM_CRUISE lagging: controls dropped
    heartbeat.clear()
    t_hb_end = time.monotonic()
    st = wait_state(states, lambda s: str(s.safetyModel) == "silent", 8)
    assert str(st.safetyModel) == "silent" and st.heartbeatLost and 4.0 < time.monotonic() - t_hb_end < 7.5
  finally:
    heartbeat.clear()
    p.terminate()
    p.wait(10)
    lis.kill()
  # what pandad sent (the drive's own frames share the bus: they carry other payloads and buses)
  frames = [f for f in map(json.loads, out.read_text().splitlines()) if f[2] == 0]
  assert not any(f[0] == 0x123 and f[1] == "00" * 8 for f in frames)  # never an address the Toyota mode does not list
  frames = [f for f in frames if f[0] == 0x2E4]
  torques = [int.from_bytes(bytes.fromhex(f[1])[1:3], "big", signed=True) for f in frames]
  assert max(torques) > 100 and all(abs(t) <= 1500 for t in torques)  # commands went out while engaged
  assert all(t == 0 for f, t in zip(frames, torques, strict=True) if f[3] > t_can_end + 2e9)  # none once dropped
  ours = [(f.address, bytes(f.dat), f.src) for ev in drain_sock(returned, "can")[0] for f in ev.can if f.src >= 128]
  assert (0x123, b"\0" * 8, 192) in ours and (0x123, b"\0" * 8, 128) not in ours
  assert any(a == 0x2E4 and src == 128 for a, _, src in ours)


def test_damaged_pcm_cruise_through_pandad_never_engages(netns, tmp_path):
  """The same drive with its PCM_CRUISE frames given a bad checksum (or cut to one byte): pandad
  counts them invalid and controls never come."""
  from msgs.can_logs import read_can_log
  from tools.synth_drive import DEFAULT_DRIVE
  car = CarInterface("TOYOTA_RAV4")
  for damage in ("checksum", "length"):
    log = tmp_path / f"{damage}.log"
    lines = []
    t0 = None
    for r in read_can_log(DEFAULT_DRIVE, pad=car.pad):
      t = r.t_ns / 1e9
      t0 = t if t0 is None else t0
      if r.bus >= 128 or not 8.0 <= t - t0 < 12.0:
        continue
      d = r.dat
      if r.address == 0x1D2:
        d = d[:-1] + bytes([d[-1] ^ 0x5A]) if damage == "checksum" else d[:1]
      lines.append(f"({t:.6f}) can{r.bus} {r.address:03X}#{d.hex().upper()}")
    log.write_text("\n".join(lines) + "\n")
    p = pandad(netns)
    states = PandaSocks()
    pm = PubMaster(["carControl"])
    try:
      assert wait_state(states, lambda s: True, 30) is not None
      replay = subprocess.Popen(in_netns(netns, sys.executable, "-m", "tools.cli", "can-replay", str(log), "--can", GROUP,
                                         "--quiet"), cwd=REPO)
      seen = []
      while replay.poll() is None:
        cc = new_message("carControl")
        cc.carControl.enabled = True
        pm.send("carControl", cc)
        if (st := latest_state(states)) is not None:
          seen.append(st.controlsAllowed)
        time.sleep(0.05)
      assert replay.returncode == 0
      last = wait_state(states, lambda s: True, 2)
    finally:
      p.terminate()
      p.wait(10)
      pm.close()
      states.close()
    assert seen and not any(seen), damage  # the cruise went on 9.02 s in: a whole PCM_CRUISE would have engaged
    if damage == "checksum":
      assert last.safetyRxInvalid > 30  # counted (33 Hz)


def bus_rig(netns, tmp_path, seconds: float):
  """A bus listener, pandad, the host's sockets and a frame injector onto the bus (a car)."""
  out = tmp_path / "bus.jsonl"
  lis = listener(netns, seconds, out)
  p = pandad(netns)
  pm = PubMaster(["sendcan", "carControl"])
  states = PandaSocks()
  inject = subprocess.Popen(in_netns(netns, sys.executable, "-c", INJECTOR), cwd=REPO, stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
  return out, lis, p, pm, states, inject


def test_a_steer_request_cut_and_a_relay_malfunction_through_pandad(netns, tmp_path):
  """On the real drive, once the cruise engaged: a steer-request cut two frames into steering is
  held back (the firmware needs 18 valid frames first); then the stock camera's LKA frame seen on
  bus 0 is a relay malfunction, and nothing goes out after it."""
  from tools.synth_drive import DEFAULT_DRIVE
  out, lis, p, pm, states, inject = bus_rig(netns, tmp_path, 25)
  beating = threading.Event()
  beating.set()

  def beat() -> None:
    while beating.is_set():
      cc = new_message("carControl")
      cc.carControl.enabled = True
      pm.send("carControl", cc)
      time.sleep(0.05)

  def steer(frames) -> None:
    for torque, req, counter in frames:
      pm.send("sendcan", sendcan_msg([(0x2E4, lka(torque, req, counter), 0)]))
      time.sleep(0.01)

  threading.Thread(target=beat, daemon=True).start()
  try:
    assert pm.wait_for_subscriber("sendcan", 30) and pm.wait_for_subscriber("carControl", 30)
    replay = subprocess.Popen(in_netns(netns, sys.executable, "-m", "tools.cli", "can-replay", str(DEFAULT_DRIVE),
                                       "--can", GROUP, "--start", "8", "--seconds", "8", "--quiet"), cwd=REPO)
    assert wait_state(states, lambda s: s.controlsAllowed, 15).controlsAllowed
    steer([(5, True, 0), (5, True, 1), (5, False, 2)])  # the cut, two frames in
    time.sleep(0.3)
    steer([(5, True, k) for k in range(3, 33)] + [(5, False, 33)])  # 30 valid frames, then one cut: tolerated
    time.sleep(0.3)
    assert not wait_state(states, lambda s: True, 2).relayMalfunction
    t_relay = time.monotonic_ns()
    inject.stdin.write(f"{0x2E4} {lka(0, False).hex()}\nsync\n")  # the stock LKA on the car's bus
    inject.stdin.flush()
    assert inject.stdout.readline().strip() == "ok"
    assert wait_state(states, lambda s: s.relayMalfunction, 3).relayMalfunction
    steer([(0, False, k) for k in range(40, 60)])  # even zero-torque frames stay in
    settled(out)
    replay.wait(30)
  finally:
    beating.clear()
    inject.stdin.close()
    inject.wait(10)
    p.terminate()
    p.wait(10)
    lis.kill()
  sent = [(int(d[2:6], 16), d) for a, d, b, t in map(json.loads, out.read_text().splitlines()) if a == 0x2E4 and b == 0]
  cmds = [(bytes.fromhex(d)[0] & 1, bytes.fromhex(d)[1:3]) for _, d in sent]
  assert cmds[:2] == [(1, b"\x00\x05")] * 2  # the first two requests went out
  assert (0, b"\x00\x05") in cmds[2:] and cmds.index((0, b"\x00\x05")) == 2 + 30  # only the tolerated cut did
  after = [f for f in map(json.loads, out.read_text().splitlines()) if f[0] == 0x2E4 and f[2] == 0 and f[3] > t_relay]
  assert len(after) == 1  # the injected stock frame itself; nothing from pandad after it


@pytest.mark.parametrize("car, message, zero, torque", [
  ("HONDA_CIVIC", "STEERING_CONTROL", {"STEER_TORQUE": 0, "STEER_TORQUE_REQUEST": 0},
   {"STEER_TORQUE": 1000, "STEER_TORQUE_REQUEST": 1}),
  ("HYUNDAI_SONATA", "LKAS11", {"CR_Lkas_StrToqReq": 0, "CF_Lkas_ActToi": 0}, {"CR_Lkas_StrToqReq": 200, "CF_Lkas_ActToi": 1}),
])
def test_pandad_runs_other_brands_in_their_own_modes(netns, tmp_path, car, message, zero, torque):
  ci = CarInterface(car)
  packer = CANPacker(ci.dbc_names[0])
  a0, d0, _ = packer.make_can_msg(message, 0, zero)
  a1, d1, _ = packer.make_can_msg(message, 0, torque)
  out = tmp_path / "bus.jsonl"
  lis = listener(netns, 8, out)
  p = pandad(netns, car=car)
  pm = PubMaster(["sendcan", "carControl"])
  states = PandaSocks()
  try:
    assert pm.wait_for_subscriber("sendcan", 30)
    st = wait_state(states, lambda s: True, 30)
    assert str(st.safetyModel) == str(ci.CP.safetyConfigs[0].safetyModel) and not st.controlsAllowed
    assert pm.wait_for_subscriber("carControl", 30)
    for _ in range(20):
      pm.send("carControl", new_message("carControl"))
      pm.send("sendcan", sendcan_msg([(a0, d0, 0), (a1, d1, 0), (0x123, b"\0" * 8, 0)]))
      time.sleep(0.01)
    lis.wait(20)
  finally:
    p.terminate()
    p.wait(10)
    lis.kill()
  got = [(f[0], f[1]) for f in map(json.loads, out.read_text().splitlines())]
  assert got == [(a0, d0.hex())] * 20  # the zero command, every time; the torque and the unknown address never


INJECTOR = """
import sys, can
bus = can.Bus(interface="udp_multicast", channel="239.74.163.2")
for line in sys.stdin:
  words = line.split()
  if words[0] == "sync":
    print("ok", flush=True)
    continue
  bus.send(can.Message(arbitration_id=int(words[0]), data=bytes.fromhex(words[1]), is_extended_id=False, channel=0))
bus.shutdown()
"""
TX_DOMAIN = [0x2E4, 0x343, 0x191, 0x412, 0x1D2, 0x123, 0x750]
RX_DOMAIN = [0xAA, 0x260, 0x224, 0x2C1, 0x3BC, 0x1D3, 0x7FF]  # none the mode sends: no relay check in play


def test_fuzzed_rx_and_tx_through_pandad_match_the_firmware_called_directly(netns, tmp_path):
  """Random RX batches (onto the bus) and TX batches (sendcan) through pandad, and the same frames
  in the same order through an independent copy of the firmware library in this process: pandad
  puts exactly the frames the library allows on the bus, frame for frame, and counts the same RX
  frames invalid."""
  from car.panda_safety import PandaSafety
  from car.safety_library import private_copy
  ref = PandaSafety(2, 841, lib=private_copy(tmp_path))  # TOYOTA_RAV4's mode and parameter
  out, lis, p, pm, states, inject = bus_rig(netns, tmp_path, 120)
  expected: list[tuple[int, str]] = []
  sent_rx = 0

  @settings(max_examples=12, deadline=None, derandomize=True, database=None)
  @given(st.lists(st.tuples(st.sampled_from(RX_DOMAIN), st.binary(min_size=8, max_size=8)), max_size=12),
         st.lists(st.tuples(st.sampled_from(TX_DOMAIN), st.integers(-2000, 2000), st.booleans(),
                            st.binary(min_size=8, max_size=8)), min_size=1, max_size=12))
  def batch(rx, tx):
    nonlocal sent_rx
    cc = new_message("carControl")  # the heartbeat (not engaged)
    pm.send("carControl", cc)
    for a, d in rx:
      inject.stdin.write(f"{a} {d.hex()}\n")
      ref.rx(a, d, 0)
    inject.stdin.write("sync\n")
    inject.stdin.flush()
    assert inject.stdout.readline().strip() == "ok"
    sent_rx += len(rx)
    assert wait_state(states, lambda s: s.rxCount >= sent_rx, 5).rxCount == sent_rx  # pandad saw them all
    frames = [(a, lka(torque, req) if a == 0x2E4 else d[: 7 if a == 0x750 else 8], 0) for a, torque, req, d in tx]
    for a, d, b in frames:
      if ref.tx(a, d, b):
        expected.append((a, d.hex()))
    pm.send("sendcan", sendcan_msg(frames))

  try:
    assert pm.wait_for_subscriber("sendcan", 30) and pm.wait_for_subscriber("carControl", 30)
    assert wait_state(states, lambda s: True, 30) is not None
    batch()
    settled(out)
    last = wait_state(states, lambda s: True, 2)
  finally:
    inject.stdin.close()
    inject.wait(10)
    p.terminate()
    p.wait(10)
    lis.kill()
  got = [(f[0], f[1]) for f in map(json.loads, out.read_text().splitlines()) if f[0] in TX_DOMAIN]
  assert got == expected and len(expected) > 10
  assert last.safetyRxInvalid == ref.rx_invalid


def test_missing_socketcan_is_one_clear_line(netns):
  if socketcan_supported():
    pytest.skip("this kernel has SocketCAN")
  r = subprocess.run(in_netns(netns, sys.executable, "-m", "runtime.pandad", "--can", "socketcan:vcan0"), cwd=REPO,
                     capture_output=True, text=True, timeout=60)
  assert r.returncode == 78  # a configuration error: not restarted
  lines = r.stderr.strip().splitlines()
  assert len(lines) == 1 and "no SocketCAN" in lines[0] and "ip link add dev vcan0 type vcan" in lines[0]
  assert "--can udp_multicast" in lines[0]


def test_shared_bus_drops_a_senders_own_frames_only(netns, tmp_path):
  """python-can's udp_multicast delivers a sender's frames back to it; CanBus must not (a CAN
  controller never receives what it sent), while another sender's identical frame still arrives."""
  code = """
import time
from car.bus import open_bus
from common.can import CanFrame
a, b = open_bus("udp_multicast:239.74.163.2"), open_bus("udp_multicast:239.74.163.2")
time.sleep(0.2)
a.send(CanFrame(0x412, b"\\x01" * 8, 0))
a.send(CanFrame(0x412, b"\\x01" * 8, 0))
b.send(CanFrame(0x412, b"\\x01" * 8, 0))
got = []
t_end = time.monotonic() + 1.0
while time.monotonic() < t_end:
  f = a.recv(0.05)
  if f is not None:
    got.append(f[:3])
print(got)
a.close(); b.close()
"""
  r = subprocess.run(in_netns(netns, sys.executable, "-c", code), cwd=REPO, capture_output=True, text=True, timeout=60)
  assert r.returncode == 0, r.stderr
  assert r.stdout.strip() == repr([(0x412, b"\x01" * 8, 0)])  # b's frame, not a's own two


def test_a_frame_encoded_ahead_reaches_python_can_as_its_own_send(netns):
  """The CAN replay encodes its frames before the drive: on udp_multicast, python-can's record
  packed once. A python-can listener must receive that datagram as it receives python-can's own
  send of the same frame."""
  code = """
import time, can
from car.bus import open_bus
from common.can import CanFrame
listener = can.Bus(interface="udp_multicast", channel="239.74.163.2")
ours = open_bus("udp_multicast:239.74.163.2", reads=False)
plain = can.Bus(interface="udp_multicast", channel="239.74.163.2")
time.sleep(0.2)
ours.send_encoded(ours.encode(CanFrame(0x2E4, bytes(range(8)), 1)))
plain.send(can.Message(arbitration_id=0x2E4, data=bytes(range(8)), is_extended_id=False, channel=1))
got = []
t_end = time.monotonic() + 2.0
while len(got) < 2 and time.monotonic() < t_end:
  m = listener.recv(0.1)
  if m is not None:
    got.append((m.arbitration_id, bytes(m.data), m.channel, m.is_extended_id, m.dlc))
print(got)
for b in (listener, plain):
  b.shutdown()
ours.close()
"""
  r = subprocess.run(in_netns(netns, sys.executable, "-c", code), cwd=REPO, capture_output=True, text=True, timeout=60)
  assert r.returncode == 0, r.stderr
  frame = (0x2E4, bytes(range(8)), 1, False, 8)
  assert r.stdout.strip() == repr([frame, frame])


def test_a_drained_frame_keeps_the_time_it_arrived(netns):
  """pandad reads the bus every 10 ms, as boardd: each frame must still carry its own arrival (the
  kernel's receive time), not the time of the read that took it, or canRecvTimes would put every
  frame of a tick at one instant."""
  code = """
import time
from car.bus import open_bus
from common.can import CanFrame
a, b = open_bus("udp_multicast:239.74.163.2"), open_bus("udp_multicast:239.74.163.2")
# the kernel turns receive timestamps on a moment after a socket asks for them (deferred work;
# until then a frame is stamped when read): a handshake until a probe read 50 ms late keeps its time
deadline = time.monotonic() + 10
while time.monotonic() < deadline:
  b.send(CanFrame(0x7FF, b"", 0))
  time.sleep(0.05)
  probes = a.drain(1024)
  if probes and time.monotonic_ns() - probes[-1].t_ns > 40e6:
    break
sent = []
for i in range(2):
  sent.append(time.monotonic_ns())
  b.send(CanFrame(0x100 + i, bytes([i]), 0))
  time.sleep(0.06)  # the gap under test
got, deadline = [], time.monotonic() + 2
while len(got) < 2 and time.monotonic() < deadline:
  got += a.drain(1024)
print([(f.address, (f.t_ns - t) / 1e9) for f, t in zip(got, sent)])
a.close(); b.close()
"""
  r = subprocess.run(in_netns(netns, sys.executable, "-c", code), cwd=REPO, capture_output=True, text=True, timeout=60)
  assert r.returncode == 0, r.stderr
  got = eval(r.stdout)
  assert [a for a, _ in got] == [0x100, 0x101]
  # loopback delivers within the send; read in one batch 60 and 120 ms later, a read-time stamp is late by those.
  # The kernel stamps on the wall clock, which NTP may slew against the monotonic one between the
  # frame and the read: the stamp moved to the monotonic clock may be off by a little either way
  assert all(-0.005 <= late < 0.03 for _, late in got), got


def test_a_drain_takes_at_most_its_limit_and_leaves_the_rest_for_the_next():
  """A flood must not keep pandad's loop reading: each tick takes at most RX_PER_TICK frames off a
  channel; the rest wait in the bus's buffer, in order (python-can's virtual bus, in-process)."""
  import can

  from car.bus import CanBus
  bus = CanBus("virtual:drain", [can.Bus(interface="virtual", channel="drain")], shared=True)
  sender = can.Bus(interface="virtual", channel="drain")
  try:
    for i in range(1500):
      sender.send(can.Message(arbitration_id=0x100 + i % 0x600, data=i.to_bytes(2, "big"), is_extended_id=False))
    first, rest, after = bus.drain(1024), bus.drain(1024), bus.drain(1024)
  finally:
    sender.shutdown()
    bus.close()
  assert (len(first), len(rest), after) == (1024, 476, [])
  assert [int.from_bytes(f.dat, "big") for f in first + rest] == list(range(1500))


def test_a_bulk_drain_of_udp_multicast_reads_what_python_can_reads(netns):
  """pandad drains python-can's udp_multicast socket itself (car/bus_sockets.py). The same frames
  must come out as python-can's own recv gives them: each address, payload and panda bus, in
  order, error frames dropped, at most `limit` per call and the rest left for the next."""
  code = """
import time
import can
from car.bus import open_bus
from common.can import CanFrame
a, b, ref = (open_bus("udp_multicast:239.74.163.2") for _ in range(3))
time.sleep(0.2)
sent = [(0x100 + i, bytes([i % 256]) * (i % 9), i % 3) for i in range(150)] + [(0x18DAF110, b"\\x02\\x10", 1)]
for address, dat, bus in sent:
  b.send(CanFrame(address, dat, bus))
b.buses[0].send(can.Message(arbitration_id=0x123, is_error_frame=True, channel=0))
time.sleep(0.2)
first, rest, after = a.drain(100), a.drain(100), a.drain(100)
by_recv = []
while (f := ref.recv(0.05)) is not None:
  by_recv.append(f[:3])
print(repr((len(first), len(rest), after, [f[:3] for f in first + rest] == sent == by_recv)))
for bus in (a, b, ref):
  bus.close()
"""
  r = subprocess.run(in_netns(netns, sys.executable, "-c", code), cwd=REPO, capture_output=True, text=True, timeout=60)
  assert r.returncode == 0, r.stderr
  # 101 datagrams in the first call: 100 taken, of which none is the error frame (it was sent last)
  assert eval(r.stdout) == (100, 51, [], True)


def test_socketcan_frames_parse_as_python_can_builds_them():
  """The bulk reader parses SocketCAN's struct can_frame with python-can's own code. Here the
  frames are built by python-can too: this kernel has no SocketCAN, and the VM suite reads a real
  vcan0 through pandad (tests/test_vm.py)."""
  import can
  from can.interfaces.socketcan.socketcan import build_can_frame

  from car.bus_sockets import _socketcan_frame
  standard = can.Message(arbitration_id=0x2E4, data=b"\x01\x02\x03", is_extended_id=False)
  extended = can.Message(arbitration_id=0x18DAF110, data=b"\xff" * 8, is_extended_id=True)
  fd = can.Message(arbitration_id=0x7FF, data=bytes(range(24)), is_extended_id=False, is_fd=True)
  error = can.Message(arbitration_id=0x4, is_error_frame=True, is_extended_id=False)
  assert _socketcan_frame(build_can_frame(standard), 7) == (0x2E4, b"\x01\x02\x03", None, 7)
  assert _socketcan_frame(build_can_frame(extended), 0) == (0x18DAF110, b"\xff" * 8, None, 0)
  assert _socketcan_frame(build_can_frame(fd), 0) == (0x7FF, bytes(range(24)), None, 0)
  assert _socketcan_frame(build_can_frame(error), 0) is None


def test_a_sender_that_never_reads_keeps_no_echo_longer_than_an_echo_takes(monkeypatch):
  """On a shared bus each send is remembered until its echo comes back, and only a read forgot it:
  the CAN replay, which only sends, piled up a frame sent again and again (the leak a 30-minute
  soak found). A bus still forgets echoes older than an echo takes, and the CAN replay now opens
  its bus as a sender that expects none. A real python-can virtual bus."""
  import car.bus
  monkeypatch.setattr(car.bus, "OWN_ECHO_S", 0.05)
  bus = car.bus.open_bus(f"virtual:echo{os.getpid()}")
  try:
    t_end = time.monotonic() + 0.4
    while time.monotonic() < t_end:
      bus.send(CanFrame(0x2E4, b"\x00" * 8, 0))
      time.sleep(0.005)
    kept = bus.own[CanFrame(0x2E4, b"\x00" * 8, 0)]
    assert 0 < len(kept) <= 0.05 / 0.005 + 2  # the last 50 ms of sends, not all 80
  finally:
    bus.close()
  sender = car.bus.open_bus(f"virtual:echo{os.getpid()}", reads=False)  # as the CAN replay opens it
  try:
    for _ in range(10):
      sender.send(CanFrame(0x2E4, b"\x00" * 8, 0))
    assert sender.own == {}  # nothing to forget: it expects no echo at all
  finally:
    sender.close()
