"""controlsd: at 100 Hz, car state from `can`, commands from the merged plan, CAN out on `sendcan`.

Engagement follows the car's cruise (PCM) state, or is forced with --engage for replays. A stale
or invalid plan and invalid CAN disengage at once with an alert; a model dropping more than 20%
of its frames (openpilot 0.8.10's modeldLagging) soft-disables.
"""
from __future__ import annotations

import argparse
import sys
import time

from car.interface import DEFAULT_CAR, CarError, CarInterface, Controls, fill_car_state
from msgs.messaging import PubMaster, SubMaster, drain_sock, new_message, sub_sock
from runtime.lib.controls import (
  ALERTS,
  MODELD_LAGGING_PERC,
  Engagement,
  LaneChange,
  LatControlTorque,
  Plan,
  desired_accel,
  desired_curvature,
  forward_collision_warning,
  lateral_delay,
  longitudinal_delay,
)
from runtime.lib.daemon import daemon_setup, fatal, mark_ready
from runtime.lib.ratekeeper import Ratekeeper

DAEMON = "controlsd"
CAN_TIMEOUT_S = 0.5


def parse_args(argv: list[str] | None) -> argparse.Namespace:
  p = argparse.ArgumentParser(prog=DAEMON, description=__doc__)
  p.add_argument("--car", default=DEFAULT_CAR, help="opendbc platform, e.g. LEXUS_ES_TSS2, TOYOTA_RAV4")
  p.add_argument("--engage", action="store_true", help="engaged whatever the car's cruise state (replays)")
  p.add_argument("--plan-timeout", type=float, default=0.12, help="s without a modelV2 before the plan is stale")
  p.add_argument("--lockstep", action="store_true", help="plans come when the replay steps: no staleness by time")
  p.add_argument("--model-accel", action="store_true",
                 help="follow the model's acceleration output (0.8.10 never used it: by default the slope of its velocity)")
  return p.parse_args(argv)


class Controlsd:
  def __init__(self, args: argparse.Namespace):
    try:
      self.car = CarInterface(args.car)
    except CarError as e:
      fatal(DAEMON, str(e))
    self.args = args
    cp = self.car.CP
    tune = cp.lateralTuning.torque if cp.lateralTuning.which() == "torque" else None
    self.lat = LatControlTorque(tune.latAccelFactor if tune else 2.5, cp.steerRatio, cp.wheelbase)
    self.lat_delay = lateral_delay(cp.steerActuatorDelay)
    self.long_delay = longitudinal_delay(cp.longitudinalActuatorDelay)
    self.engagement = Engagement(forced=args.engage)
    self.lane_change = LaneChange()
    self.can_sock = sub_sock("can")
    self.sm = SubMaster(["modelV2"], conflate=True)
    self.pm = PubMaster(["carState", "carControl", "controlsState", "selfdriveState", "controlsTrace", "sendcan"])
    self.curvature = 0.0
    self.malformed = 0
    self.last_can_time = 0.0
    self.last_can_mono = 0
    self.start = time.monotonic()

  def read_can(self):
    events, bad = drain_sock(self.can_sock, "can")
    self.malformed += bad
    cs = None
    for ev in events:  # every batch, in order: the parsers judge counters and timing per message
      frames = [(f.address, bytes(f.dat), f.src) for f in ev.can if f.src < 128]
      cs = self.car.update(ev.logMonoTime, frames)
      self.last_can_time, self.last_can_mono = time.monotonic(), ev.logMonoTime
    if cs is None:
      # no CAN this tick: let the parsers see time pass (in lockstep the CAN's own clock is the only one)
      cs = self.car.state if self.args.lockstep else self.car.update(time.monotonic_ns(), [])
    return cs

  def alerts(self, cs, plan_ok: bool, md_valid: bool, frame_drop: float, fcw: bool) -> list:
    out = []
    now = time.monotonic()
    can_ok = cs.canValid and (self.args.lockstep or now - self.last_can_time < CAN_TIMEOUT_S)
    if not can_ok and now - self.start > 1.0:
      out.append(ALERTS["canError"])
    if not plan_ok:
      out.append(ALERTS["planStale"])
    elif not md_valid:
      out.append(ALERTS["planInvalid"])
    if frame_drop > MODELD_LAGGING_PERC:
      out.append(ALERTS["modeldLagging"])
    if fcw:
      out.append(ALERTS["fcw"])
    return out

  def step(self, rk: Ratekeeper) -> None:
    t_start = time.perf_counter()
    cs = self.read_can()
    self.sm.update(0)
    md = self.sm["modelV2"]
    fresh = self.sm.seen["modelV2"] and (self.args.lockstep or time.monotonic() - self.sm.recv_time["modelV2"] < self.args.plan_timeout)
    plan = Plan.from_model(md) if fresh else None
    finite = plan is None or plan.finite()
    if not finite:
      plan = None
    v_ego = cs.vEgo
    fcw = plan is not None and forward_collision_warning(plan, v_ego)
    alerts = self.alerts(cs, plan is not None or not finite, self.sm.valid["modelV2"] and finite, md.frameDropPerc, fcw)
    state = self.engagement.update(cs.cruiseState.enabled, cs.brakePressed, alerts)
    enabled = state in ("enabled", "softDisabling")  # softDisabling still steers while it warns
    desire = self.lane_change.update(enabled, v_ego, cs.leftBlinker, cs.rightBlinker,
                                     plan.lane_change_prob if plan else 0.0)

    c = Controls(enabled=enabled, lat_active=enabled and plan is not None,
                 long_active=enabled and plan is not None and self.car.CP.openpilotLongitudinalControl,
                 left_blinker=cs.leftBlinker, right_blinker=cs.rightBlinker, fcw=fcw,
                 set_speed=cs.cruiseState.speed, lead_visible=plan is not None and plan.lead_prob > 0.5)
    accel = 0.0
    if plan is not None:
      self.curvature = desired_curvature(plan, v_ego, self.lat_delay, self.curvature)
      accel = desired_accel(plan, v_ego, self.long_delay, self.args.model_accel)
    else:
      self.curvature = 0.0
    c.curvature, c.accel = self.curvature, accel
    c.torque = self.lat.update(c.lat_active, v_ego, cs.steeringAngleDeg, self.curvature)
    now_ns = time.monotonic_ns()
    actuators, sends = self.car.apply(c, now_ns)
    self.publish(cs, c, actuators, sends, md, alerts, state, desire, rk, t_start)

  def publish(self, cs, c: Controls, actuators, sends, md, alerts, state, desire, rk, t_start: float) -> None:
    """cereal's carState, carControl, controlsState, selfdriveState and sendcan, and our trace."""
    valid = cs.canValid
    msg = new_message("carState", valid=valid)
    fill_car_state(msg.carState, cs)
    self.pm.send("carState", msg)

    msg = new_message("carControl", valid=valid)
    cc = msg.carControl
    cc.enabled, cc.latActive, cc.longActive = c.enabled, c.lat_active, c.long_active
    cc.leftBlinker, cc.rightBlinker = c.left_blinker, c.right_blinker
    a = cc.init("actuators")
    a.accel, a.torque, a.curvature = c.accel, actuators.torque, c.curvature
    a.longControlState = "pid" if c.long_active else "off"
    hud = cc.init("hudControl")
    hud.setSpeed, hud.leadVisible, hud.visualAlert = c.set_speed, c.lead_visible, "fcw" if c.fcw else "none"
    self.pm.send("carControl", msg)
    step_mono = msg.logMonoTime  # the trace carries the step's carControl time: latency chains join on it

    msg = new_message("controlsState")
    st = msg.controlsState
    st.desiredCurvature, st.curvature = c.curvature, c.curvature
    st.longControlState = a.longControlState
    self.pm.send("controlsState", msg)

    msg = new_message("selfdriveState")
    sd = msg.selfdriveState
    sd.state, sd.enabled, sd.active = state, c.enabled, c.lat_active
    if alerts:
      top = max(alerts, key=lambda al: (al.status == "critical", al.disengage))
      sd.alertText1, sd.alertText2, sd.alertType, sd.alertStatus = top.text1, top.text2, top.name, top.status
    self.pm.send("selfdriveState", msg)

    msg = new_message("controlsTrace")
    msg.logMonoTime = step_mono
    tr = msg.controlsTrace
    tr.modelFrameId, tr.modelMonoTime, tr.canMonoTime = md.frameId, self.sm.logMonoTime["modelV2"], self.last_can_mono
    tr.cumLagMs, tr.desire, tr.laneChangeState = rk.lag * 1e3, desire, self.lane_change.state
    tr.desiredAccel, tr.forwardCollisionWarning = c.accel, c.fcw
    tr.malformedMessages = self.malformed + self.sm.malformed["modelV2"]
    tr.loopTimeMs = (time.perf_counter() - t_start) * 1e3
    self.pm.send("controlsTrace", msg)

    msg = new_message("sendcan", len(sends), valid=valid)
    for f, (addr, dat, bus) in zip(msg.sendcan, sends, strict=True):
      f.address, f.dat, f.src = addr, dat, bus
    self.pm.send("sendcan", msg)


def main(argv: list[str] | None = None) -> int:
  daemon_setup(DAEMON)
  controls = Controlsd(parse_args(argv))
  rk = Ratekeeper(100)
  mark_ready(DAEMON)
  while True:
    controls.step(rk)
    rk.keep_time()


if __name__ == "__main__":
  sys.exit(main())
