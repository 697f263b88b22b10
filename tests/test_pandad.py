"""pandad and can-replay across real processes on a real python-can bus (udp_multicast inside a
network namespace the test creates; SocketCAN where the kernel has vcan0)."""
import json
import subprocess
import sys
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from car.bus import socketcan_supported, vcan0_exists
from car.safety import COMMON_TX, MAX_TORQUE, ToyotaSafety
from msgs.messaging import PubMaster, drain_sock, new_message, sub_sock
from tests.conftest import REPO, in_netns
from tools.lib.can_logs import read_can_log

GROUP = "udp_multicast:239.74.163.2"



def pandad(ns, car="TOYOTA_RAV4", can=GROUP):
  return subprocess.Popen(in_netns(ns, sys.executable, "-m", "runtime.pandad", "--can", can, "--car", car), cwd=REPO,
                          stderr=subprocess.PIPE, text=True)


def listener(ns, seconds, path):
  return subprocess.Popen(in_netns(ns, sys.executable, "-m", "tools.lib.can_listen", str(seconds), str(path)), cwd=REPO)


def test_can_replay_of_real_can_through_pandad_in_order_and_on_time(netns, example_segment):
  can_sock = sub_sock("can")
  p = pandad(netns)
  try:
    time.sleep(2.0)  # pandad up and subscribed to its bus
    r = subprocess.run(in_netns(netns, sys.executable, "-m", "tools.cli", "can-replay", str(example_segment), "--can", GROUP,
                                "--start", "10", "--seconds", "4", "--quiet"), cwd=REPO, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    time.sleep(0.5)
    events = drain_sock(can_sock, "can")[0]
  finally:
    p.terminate()
    p.wait(10)
  got = [(f.address, bytes(f.dat), f.src, f.recvMonoTime) for ev in events for f in ev.can]
  from car.interface import CarInterface
  car = CarInterface("TOYOTA_RAV4")
  logged = [x for x in read_can_log(example_segment, pad=car.pad) if x.bus < 128]
  t0 = logged[0].t
  window = [x for x in logged if 10 <= x.t - t0 < 14]
  assert len(window) > 5000
  assert [(a, d, b) for a, d, b, _ in got] == [(x.address, x.data, x.bus) for x in window]  # every frame, in order
  # spaced as logged: each frame's arrival against its log time, after the constant offset. 95% within
  # 5 ms; all within 50 ms, since this VM's CPU steal can stall a sender for 10-20 ms now and then
  # (a replay at the wrong speed or batched by 100 ms fails both by far)
  offset = (np.array([t for *_, t in got]) / 1e9) - np.array([x.t for x in window])
  dev = np.abs(offset - np.median(offset))
  assert np.percentile(dev, 95) <= 0.005 and dev.max() <= 0.050, (np.percentile(dev, 95), dev.max())


def sendcan_msg(frames, age_s=0.0):
  m = new_message("sendcan", len(frames))
  m.logMonoTime -= int(age_s * 1e9)
  for f, (a, d, b) in zip(m.sendcan, frames, strict=True):
    f.address, f.dat, f.src = a, d, b
  return m


def pcm_cruise(engaged: bool) -> bytes:
  dat = bytearray(8)
  dat[0] = (0x20 if engaged else 0) | 0x10  # CRUISE_ACTIVE bit 5, GAS_RELEASED bit 4
  return bytes(dat)


def lka(torque: int, req: bool = True) -> bytes:
  t = torque & 0xFFFF
  return bytes([0x01 if req else 0, t >> 8, t & 0xFF, 0, 0])


def test_sendcan_reaches_an_independent_listener_and_heartbeat_loss_stops_tx(netns, tmp_path):
  out = tmp_path / "bus.jsonl"
  lis = listener(netns, 8, out)
  p = pandad(netns)
  pm = PubMaster(["sendcan", "carControl"])
  try:
    assert pm.wait_for_subscriber("sendcan", 30) and pm.wait_for_subscriber("carControl", 30)
    time.sleep(1.0)
    # the car's cruise engages (seen on the bus, as the panda sees it)
    cruise = subprocess.run(in_netns(netns, sys.executable, "-c", f"""
import can
b = can.Bus(interface="udp_multicast", channel="239.74.163.2")
b.send(can.Message(arbitration_id=0x1D2, data=bytes.fromhex("{pcm_cruise(True).hex()}"), is_extended_id=False, channel=0))
b.shutdown()
"""), cwd=REPO, timeout=30)
    assert cruise.returncode == 0
    time.sleep(0.3)
    t_sent = []
    for k in range(100):  # 1 s of controls: heartbeat + a torque ramp + a disallowed address
      pm.send("carControl", new_message("carControl"))
      pm.send("sendcan", sendcan_msg([(0x2E4, lka(min(10 * k, 300)), 0), (0x123, b"\x00" * 8, 0)]))
      t_sent.append(time.monotonic_ns())
      time.sleep(0.01)
    pm.send("sendcan", sendcan_msg([(0x2E4, lka(300), 0)], age_s=1.5))  # stale: dropped
    hb_lost = time.monotonic_ns()
    for _ in range(50):  # sendcan keeps coming but the heartbeat stopped
      pm.send("sendcan", sendcan_msg([(0x2E4, lka(0, req=False), 0)]))
      time.sleep(0.01)
    lis.wait(20)
  finally:
    p.terminate()
    p.wait(10)
    lis.kill()
  frames = [json.loads(line) for line in out.read_text().splitlines()]
  lka_frames = [f for f in frames if f[0] == 0x2E4]
  assert not any(f[0] == 0x123 for f in frames)  # never a disallowed address
  assert len(lka_frames) >= 95
  torques = [int.from_bytes(bytes.fromhex(f[1])[1:3], "big", signed=True) for f in lka_frames]
  assert max(torques) == 300
  assert all(f[3] - hb_lost < 0.1e9 for f in lka_frames)  # TX stopped within 0.1 s of the last heartbeat
  assert sum(1 for f in lka_frames if f[3] > hb_lost) <= 10


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(sorted({a for a, _, _ in COMMON_TX} | {0x123, 0x2E5, 0x750})),
                          st.integers(-3000, 3000), st.booleans(), st.booleans()), min_size=1, max_size=60),
       st.integers(-1500, 1500))
def test_fuzzed_sendcan_never_puts_a_disallowed_or_over_limit_frame_out(cmds, eps_torque):
  s = ToyotaSafety(param=0x200 | 100)  # stock longitudinal, EPS factor 100 %, as TOYOTA_RAV4
  s.rx(0x1D2, pcm_cruise(True), 0)
  eps = bytearray(8)
  eps[5:7] = (eps_torque & 0xFFFF).to_bytes(2, "big")
  s.rx(0x260, bytes(eps), 0)
  allowed = {(a, b, n) for a, b, n in COMMON_TX}
  last_out = 0
  t = 0.0
  for address, torque, req, engaged in cmds:
    t += 0.01
    s.heartbeat(t)
    if not engaged:
      s.rx(0x1D2, pcm_cruise(False), 0)
    dat = lka(torque, req) if address == 0x2E4 else bytes([abs(torque) % 256]) * (8 if address != 0x2E5 else 5)
    if s.tx(address, dat, 0, t):
      assert (address, 0, len(dat)) in allowed
      if address == 0x2E4:
        assert abs(torque) <= MAX_TORQUE
        assert s.controls_allowed or torque == 0
        assert torque - max(last_out, 0) <= 15 or torque <= max(eps_torque, 0) + 351  # ramp-up limit
        assert torque <= max(eps_torque, 0) + 351 and torque >= min(eps_torque, 0) - 351
        last_out = torque
    elif address == 0x2E4:
      last_out = 0  # the firmware forgets the last torque after a violation


def test_fuzzed_sendcan_through_pandad_to_the_bus(netns, tmp_path):
  """The same property across processes: random sendcan in, only allowed frames out."""
  rng = np.random.default_rng(7)
  out = tmp_path / "bus.jsonl"
  lis = listener(netns, 6, out)
  p = pandad(netns)
  pm = PubMaster(["sendcan", "carControl"])
  try:
    assert pm.wait_for_subscriber("sendcan", 30)
    time.sleep(1.0)
    for _ in range(200):
      frames = [(int(rng.choice([0x2E4, 0x343, 0x191, 0x123, 0x7FF, 0x412])), bytes(rng.integers(0, 256, 8, dtype=np.uint8)), 0)
                for _ in range(3)]
      frames = [(a, d[:5] if a == 0x2E4 else d, b) for a, d, b in frames]
      pm.send("carControl", new_message("carControl"))
      pm.send("sendcan", sendcan_msg(frames))
      time.sleep(0.005)
    lis.wait(20)
  finally:
    p.terminate()
    p.wait(10)
    lis.kill()
  sent = [json.loads(line) for line in out.read_text().splitlines()]
  allowed = {a for a, _, _ in COMMON_TX}
  assert all(f[0] in allowed for f in sent)
  # controls are not allowed (no cruise seen): no torque, no steering request, ever
  for f in sent:
    if f[0] == 0x2E4:
      assert bytes.fromhex(f[1])[1:3] == b"\x00\x00"


def test_missing_socketcan_is_one_clear_line(netns):
  if socketcan_supported():
    pytest.skip("this kernel has SocketCAN")
  r = subprocess.run(in_netns(netns, sys.executable, "-m", "runtime.pandad", "--can", "socketcan:vcan0"), cwd=REPO,
                     capture_output=True, text=True, timeout=60)
  assert r.returncode == 78  # a configuration error: not restarted
  lines = r.stderr.strip().splitlines()
  assert len(lines) == 1 and "no SocketCAN" in lines[0] and "ip link add dev vcan0 type vcan" in lines[0]
  assert "--can udp_multicast" in lines[0]


@pytest.mark.skipif(not vcan0_exists(), reason="no SocketCAN vcan0 in this kernel (no vcan module, no AF_CAN): "
                                                 "the same tests run over udp_multicast above")
def test_pandad_on_vcan0_passes_real_can(example_segment):
  can_sock = sub_sock("can")
  p = subprocess.Popen([sys.executable, "-m", "runtime.pandad", "--can", "socketcan:vcan0", "--car", "TOYOTA_RAV4"], cwd=REPO)
  try:
    time.sleep(2.0)
    r = subprocess.run([sys.executable, "-m", "tools.cli", "can-replay", str(example_segment), "--can", "socketcan:vcan0",
                        "--seconds", "2", "--quiet"], cwd=REPO, timeout=60)
    assert r.returncode == 0
    time.sleep(0.5)
    assert sum(len(ev.can) for ev in drain_sock(can_sock, "can")[0]) > 2000
  finally:
    p.terminate()
    p.wait(10)


def test_shared_bus_drops_a_senders_own_frames_only(netns, tmp_path):
  """python-can's udp_multicast delivers a sender's frames back to it; CanBus must not (a CAN
  controller never receives what it sent), while another sender's identical frame still arrives."""
  code = """
import time
from car.bus import open_bus
a, b = open_bus("udp_multicast:239.74.163.2"), open_bus("udp_multicast:239.74.163.2")
time.sleep(0.2)
a.send(0x412, b"\\x01" * 8, 0)
a.send(0x412, b"\\x01" * 8, 0)
b.send(0x412, b"\\x01" * 8, 0)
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
