"""The car interface on opendbc with the example's real RAV4 CAN, and controlsd as a real process
fed real CAN frames and plans over real sockets; its sendcan decoded with opendbc's DBC."""
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from opendbc.can.parser import CANParser

from car.interface import CarInterface
from common.can import batches, seconds_ns
from common.comma2k19 import Segment
from common.constants import T_IDXS
from msgs.messaging import PubMaster, drain_sock, new_message, sub_sock
from runtime.lib.frame_out import can_event
from runtime.lib.merge import plan_from_points
from runtime.lib.parse_supercombo import fill_plan
from tests.conftest import REPO


def can_batches(seg, car, start_s=5.0):
  """The drive's CAN in 10 ms batches from start_s on, as pandad publishes it (common.can)."""
  frames = seg.can_frames(car.pad)
  return (batch for _, batch in batches(frames, start_ns=frames[0].t_ns + seconds_ns(start_s)))


def test_real_can_gives_speed_and_steering_angle(example_segment):
  seg = Segment(example_segment)
  car = CarInterface("TOYOTA_RAV4")
  ts, v, angle, valid = [], [], [], []
  t0 = seg.raw_can().t[0]
  for k, frames in enumerate(can_batches(seg, car, start_s=0.0)):
    cs = car.update(int((t0 + 0.01 * (k + 1)) * 1e9), frames)
    ts.append(t0 + 0.01 * (k + 1))
    v.append(cs.vEgo)
    angle.append(cs.steeringAngleDeg)
    valid.append(cs.canValid)
  t_speed, speed = seg.decoded_can("speed")
  t_angle, logged_angle = seg.decoded_can("steering_angle")
  assert np.sqrt(np.mean((np.interp(t_speed, ts, v) - speed) ** 2)) < 0.3
  assert np.sqrt(np.mean((np.interp(t_angle, ts, angle) - logged_angle) ** 2)) < 1.0
  assert all(valid[200:])  # valid once the first second showed which messages this car sends


def model_msg(frame_id, points, lead=None):
  m = new_message("modelV2")
  md = m.modelV2
  md.frameId = frame_id
  fill_plan(md, plan_from_points(points))
  leads = md.init("leadsV3", 3)
  for ld in leads:
    ld.prob, ld.x, ld.v = (0.9, [lead[0]] * 6, [lead[1]] * 6) if lead else (0.0, [0.0] * 6, [0.0] * 6)
  md.meta.init("desireState", 8)
  return m


def straight(v=20.0):
  return np.stack([v * T_IDXS, 0 * T_IDXS, 0 * T_IDXS], 1)


def left_curve(v=20.0, radius=150.0):
  w = v / radius
  return np.stack([radius * np.sin(w * T_IDXS), -radius * (1 - np.cos(w * T_IDXS)), 0 * T_IDXS], 1)


def stopping(v=20.0):
  t_stop = v / 3.0
  tt = np.minimum(T_IDXS, t_stop)
  return np.stack([v * tt - 1.5 * tt**2, 0 * T_IDXS, 0 * T_IDXS], 1)


class Feeder:
  """Publish the drive's CAN at 100 Hz and a plan at 20 Hz (until plan_fn returns None)."""

  def __init__(self, seg, plan_fn):
    self.pm = PubMaster(["can", "modelV2"])
    self.car = CarInterface("TOYOTA_RAV4")  # only for DBC lengths
    self.batches = can_batches(seg, self.car)
    self.plan_fn = plan_fn
    self.stop = threading.Event()
    self.last_plan_sent = 0.0
    self.thread = threading.Thread(target=self.run, daemon=True)

  def run(self):
    t0, k = time.monotonic(), 0
    while not self.stop.is_set():
      frames = next(self.batches, [])
      self.pm.send("can", can_event(frames))
      if k % 5 == 0 and (pts := self.plan_fn(time.monotonic() - t0)) is not None:
        msg = model_msg(k // 5, pts)
        msg.logMonoTime = time.monotonic_ns()  # when it goes out: building the plan is not controlsd's wait
        self.pm.send("modelV2", msg)
        self.last_plan_sent = time.monotonic()
      k += 1
      time.sleep(max(0.0, t0 + k * 0.01 - time.monotonic()))


def run_controlsd(seg, plan_fn, seconds, extra=()):
  sendcan, controls, car_control = sub_sock("sendcan"), sub_sock("selfdriveState"), sub_sock("carControl")
  p = subprocess.Popen([sys.executable, "-m", "runtime.controlsd", "--car", "TOYOTA_RAV4", "--engage", *extra], cwd=REPO)
  feeder = Feeder(seg, plan_fn)
  try:
    assert feeder.pm.wait_for_subscriber("can", 30) and feeder.pm.wait_for_subscriber("modelV2", 30)
    feeder.thread.start()
    time.sleep(seconds)
  finally:
    feeder.stop.set()
    feeder.thread.join()
    p.terminate()
    p.wait(10)
  return (drain_sock(sendcan, "sendcan")[0], drain_sock(controls, "selfdriveState")[0],
          drain_sock(car_control, "carControl")[0], feeder)


def steering_commands(sendcan_events):
  """Every STEERING_LKA frame decoded with opendbc's DBC: checksum and counter must hold."""
  parser = CANParser("toyota_new_mc_pt_generated", [("STEERING_LKA", 0)], 0)
  cmds = []
  for ev in sendcan_events:
    frames = [(f.address, bytes(f.dat), f.src) for f in ev.sendcan]
    assert all(f[2] == 0 for f in frames)
    updated = parser.update([(ev.logMonoTime, frames)])
    if any(a == 0x2E4 for a, _, _ in frames):
      assert 0x2E4 in updated, "STEERING_LKA failed its checksum"
      cmds.append((parser.vl["STEERING_LKA"]["STEER_TORQUE_CMD"], parser.vl["STEERING_LKA"]["STEER_REQUEST"]))
  assert parser.message_states[0x2E4].counter_fail == 0
  return cmds


@pytest.mark.parametrize("shape, sign", [(straight, 0), (left_curve, 1)])
def test_plan_turns_into_steering_on_real_can(example_segment, shape, sign):
  sendcan, controls, _, _ = run_controlsd(Segment(example_segment), lambda t: shape(), 3.0)
  cmds = steering_commands(sendcan)
  assert len(cmds) > 150  # STEERING_LKA goes out at 100 Hz
  late = [c for c, req in cmds[-50:] if req]
  assert len(late) == 50 and all(s.selfdriveState.enabled for s in controls[-50:])
  mean = float(np.mean(late))
  if sign == 0:
    assert abs(mean) < 0.15 * 1500  # near zero (the real car's angle sensor is not exactly 0)
  else:
    # left; Toyota's controller keeps the command within 350 of the EPS torque the replayed
    # car measures (it does not steer back), so ~370 is as far as it can go here
    assert mean > 300


def test_stopping_plan_gives_negative_acceleration(example_segment):
  _, _, car_control, _ = run_controlsd(Segment(example_segment), lambda t: stopping(), 2.0)
  accels = [m.carControl.actuators.accel for m in car_control[-50:]]
  assert len(accels) == 50 and max(accels) < -1.0


def test_stale_plan_disengages_within_200ms(example_segment):
  _, controls, _, feeder = run_controlsd(Segment(example_segment), lambda t: straight() if t < 2.0 else None, 3.0)
  assert any(m.selfdriveState.enabled for m in controls)
  last_plan_ns = feeder.last_plan_sent * 1e9
  after = [m for m in controls if m.logMonoTime > last_plan_ns]
  first_off = next(m for m in after if not m.selfdriveState.enabled)
  assert (first_off.logMonoTime - last_plan_ns) / 1e9 < 0.2
  assert first_off.selfdriveState.alertType == "planStale" and first_off.selfdriveState.alertStatus == "critical"
  assert not any(m.selfdriveState.enabled for m in after if m.logMonoTime > first_off.logMonoTime)


def test_a_stack_coming_up_is_initializing_not_faulty_then_alerts_as_usual(example_segment):
  """openpilot's controlsInitializing: until the CAN is valid and a plan came, that is the one
  alert and nothing engages; then the usual ones. A plan that stops later is planStale."""
  traces = sub_sock("controlsTrace")
  _, controls, _, feeder = run_controlsd(Segment(example_segment), lambda t: straight() if 1.0 < t < 2.5 else None, 3.5)
  steps = drain_sock(traces, "controlsTrace")[0]
  first_plan = next(k for k, s in enumerate(steps) if s.controlsTrace.modelMonoTime)
  assert first_plan > 50  # a second of steps without a plan
  assert all(list(s.controlsTrace.alerts) == ["controlsInitializing"] for s in steps[:first_plan])
  assert not any(m.selfdriveState.enabled for m in controls if m.logMonoTime < steps[first_plan].logMonoTime)
  assert any(m.selfdriveState.enabled for m in controls)
  alerts = {a for s in steps[first_plan + 10:] for a in s.controlsTrace.alerts}  # its inputs hold within 100 ms
  assert "controlsInitializing" not in alerts and "planStale" in alerts and "canError" not in alerts


def test_a_new_plan_is_acted_on_at_once_and_the_rate_stays_100_hz(example_segment):
  """A step runs when a plan comes, not at the next tick (up to 10 ms later; 5 ms on average), and
  the ticks follow the plans' phase, so the step rate stays openpilot's 100 Hz."""
  traces = sub_sock("controlsTrace")
  _, _, car_control, _ = run_controlsd(Segment(example_segment), lambda t: straight(), 3.0)
  steps = drain_sock(traces, "controlsTrace")[0]
  first: dict[int, int] = {}
  for s in steps:
    first.setdefault(s.controlsTrace.modelMonoTime, s.logMonoTime)
  waits = [(cc - plan) / 1e6 for plan, cc in first.items() if plan]
  step_ms = np.median([s.controlsTrace.loopTimeMs for s in steps])
  assert len(waits) > 40
  # the step's own compute, plus under 2 ms of waiting (the tick alone: 5 ms on average, here ~11)
  assert np.median(waits) < step_ms + 2.0, (step_ms, waits)
  span = (car_control[-1].logMonoTime - car_control[0].logMonoTime) / 1e9
  assert 97 <= (len(car_control) - 1) / span <= 103
