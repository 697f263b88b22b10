"""controlsd: at 100 Hz, car state from `can`, commands from the merged plan, CAN out on `sendcan`.

Its logic is a ticked step (runtime/lib/step.py): it takes its inputs as they come and runs one
control step per tick. Live, the ticks are 100 Hz on the monotonic clock, and a new modelV2 is
acted on when it comes: that tick runs at once instead of waiting up to 10 ms for the clock (so
steady plans pull the ticks into their phase). In lockstep, each `can` is a tick at its drive
time (camerad sends one every 10 ms of drive time), with the newest modelV2 stamped at or
before it; a tick first waits for the plan of every frame announced that is due by then (models
stamp a frame's plan at its EOF + the declared model latency). The same drive gives the same
steps on any machine.

Engagement follows the car's cruise (PCM) state, or is forced with --engage for replays. A stale
or invalid plan and invalid CAN disengage at once with an alert; a model dropping more than 20%
of its frames (openpilot 0.8.10's modeldLagging) soft-disables.
"""
from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from car.faults import SteerFault, SteerInjector
from car.interface import DEFAULT_CAR, CarControl, CarError, CarInterface, fill_car_state
from common.can import BATCH_NS, CanFrame, is_echo
from common.constants import LOCKSTEP_MODEL_LATENCY
from msgs.cereal_can import can_frames, fill_can
from msgs.messaging import PubMaster, new_message
from runtime import graph
from runtime.lib.controls import (
  ALERTS,
  ENABLED,
  INIT_TIMEOUT_S,
  MODELD_LAGGING_PERC,
  SOFT_DISABLING,
  Alert,
  Engagement,
  LaneChange,
  LatControlTorque,
  Plan,
  desired_accel,
  desired_curvature,
  forward_collision_warning,
  lateral_delay,
  lateral_references,
  longitudinal_delay,
)
from runtime.lib.controls_msgs import fill_car_control, fill_controls_state, fill_selfdrive_state
from runtime.lib.daemon import daemon_setup, fatal, mark_ready
from runtime.lib.lateral_mpc import LateralPlanner, Solution
from runtime.lib.step import Message, add_driver_arguments, drive_ticked, ticked_inputs

DAEMON = "controlsd"
CAN_TIMEOUT_S = 0.5
PLAN_LEAD_S = 0.002  # the ticks run this far behind the plans' phase: more than a plan's usual jitter


def parse_args(argv: list[str] | None) -> argparse.Namespace:
  p = argparse.ArgumentParser(prog=DAEMON, description=__doc__)
  p.add_argument("--car", default=DEFAULT_CAR, help="opendbc platform, e.g. LEXUS_ES_TSS2, TOYOTA_RAV4")
  p.add_argument("--engage", action="store_true", help="engaged whatever the car's cruise state (replays)")
  p.add_argument("--plan-timeout", type=float, default=0.12, help="s without a modelV2 before the plan is stale")
  add_driver_arguments(p, "step on the drive's clock: once per `can`, see above", "a due plan")
  p.add_argument("--model-latency", type=float, default=LOCKSTEP_MODEL_LATENCY,
                 help="lockstep: s after its frame's EOF that a plan is stamped (and so used)")
  p.add_argument("--model-accel", action="store_true",
                 help="follow the model's acceleration output (0.8.10 never used it: by default the slope of its velocity)")
  p.add_argument("--inject-steer", type=SteerFault.parse, default=None, metavar="T:TORQUE[:SECONDS]",
                 help="fault injection (car/faults.py): an over-limit steering command from T s on, for the panda to stop")
  return p.parse_args(argv)


def car_frames(can) -> list[CanFrame]:
  """The car's own frames of a `can` event, the panda's echoes left out."""
  return [f for f in can_frames(can) if not is_echo(f.bus)]


@dataclass
class Step:
  """What one control step decided, to be published."""
  cs: Any                # opendbc's CarState
  cc: Any                # opendbc's CarControl: what controlsd asked of the car
  actuators: Any         # opendbc's CarControl.Actuators, as the car's controller applied them
  sends: list[CanFrame]
  alerts: list[Alert]
  state: str
  trace: Any             # the controlsTrace message, filled but for its stamps, lag and loop time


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
    try:
      self.injector = SteerInjector(self.car, args.inject_steer) if args.inject_steer else None
    except ValueError as e:
      fatal(DAEMON, str(e))
    self.ports = graph.controlsd(args.lockstep)
    self.plan_latency_ns = int(round(args.model_latency * 1e9))  # a frame's plan is due at its EOF + this
    self.plan_timeout_ns = int(args.plan_timeout * 1e9)
    self.plans: list[tuple[Any, int]] = []  # (modelV2 event, when it came), not yet superseded
    self.due: dict[int, int] = {}    # frameId -> when its plan is due (ns), until it comes
    self.planned: set[int] = set()   # frameIds whose plan came (maybe before their announcement)
    self.cs = None  # the car state of the CAN taken since the last tick
    self.intake_s = 0.0  # the time spent taking inputs since the last tick: part of its loop time
    self.curvature = 0.0
    self.malformed = 0  # the inputs' malformed messages (the driver's count)
    self.last_can_ns = 0  # when the car's CAN last came, on the step's clock
    self.last_can_mono = 0
    self.start: float | None = None  # s, the first step's time
    self.initialized = False  # its inputs have held once (see alerts)
    self.first_can: float | None = None  # s, when the car's CAN first came
    self.plan_key: tuple[int, int] | None = None  # (logMonoTime, frameId) of the modelV2 `plan` is of
    self.plan: Plan | None = None  # its plan, parsed and checked once: the steps between two plans reuse it
    self.plan_finite = True  # whether it is finite (a model's NaN or inf gives none to act on)
    self.lateral_planner = LateralPlanner()  # plannerd's lateral MPC: once per new plan
    self.lateral_key: tuple[int, int] | None = None  # the plan_key the solution is of
    self.lateral: Solution | None = None

  rate_hz = 100.0  # live: the ticks on the monotonic clock
  tick_on = "can"  # lockstep: each one is a tick at its drive time
  pulls = frozenset({"modelV2"})  # live: a new plan runs the tick at once

  def step(self, events: list[Any], now_ns: int) -> list[Message]:
    """Take the inputs that came: the car's CAN parsed (live, at the tick: see main), the plans
    kept, the frames' announcements noted as plans due."""
    t_start = time.perf_counter()
    for ev in events:  # every batch, in order: the parsers judge counters and timing per message
      which = ev.which()
      if which == "can":
        self.cs = self.car.update(ev.logMonoTime, car_frames(ev.can))
        self.last_can_ns, self.last_can_mono = now_ns, ev.logMonoTime
      elif which == "modelV2":
        self.due.pop(ev.modelV2.frameId, None)
        self.planned.add(ev.modelV2.frameId)
        self.plans.append((ev, now_ns))
      elif which == "roadCameraState" and ev.roadCameraState.frameId not in self.planned:
        self.due[ev.roadCameraState.frameId] = ev.roadCameraState.timestampEof + self.plan_latency_ns
    if len(self.planned) > 1000:  # only recent frames can still be announced
      self.planned = set(sorted(self.planned)[-100:])
    self.intake_s += time.perf_counter() - t_start
    return []

  def waiting_for(self, t_ns: int) -> list[int]:
    """The frames announced whose plan is due by t and has not come."""
    return sorted(f for f, due in self.due.items() if due <= t_ns)

  def give_up(self, t_ns: int) -> None:
    for f in self.waiting_for(t_ns):
      del self.due[f]

  def plan_at(self, now_ns: int) -> tuple[Any, int]:
    """The newest plan stamped at or before now and when it came (None, 0: none yet)."""
    usable = [pr for pr in self.plans if pr[0].logMonoTime <= now_ns]
    if not usable:
      return None, 0
    newest = max(usable, key=lambda pr: pr[0].logMonoTime)
    self.plans = [pr for pr in self.plans if pr[0].logMonoTime >= newest[0].logMonoTime]
    return newest

  def car_state(self, now_ns: int):
    """The car state for this tick: from the CAN since the last one. A tick between two of
    pandad's 10 ms batches (live, the ticks follow the plans' phase, not the CAN's) keeps the last
    batch's state, as openpilot's controlsd, which steps on each batch, never sees one without CAN.
    Once no CAN came for two batches, the parsers are shown that time passed, so that a lost bus
    times out."""
    if self.cs is not None:
      cs = self.cs
    elif self.last_can_ns and now_ns - self.last_can_ns < 2 * BATCH_NS:
      cs = self.car.state
    else:
      cs = self.car.update(now_ns, [])
    self.cs = None
    return cs

  def can_ok(self, cs, now: float) -> bool:
    return cs.canValid and now - self.last_can_ns / 1e9 < CAN_TIMEOUT_S

  def alerts(self, cs, now: float, plan_ok: bool, md_valid: bool, frame_drop: float, fcw: bool) -> list:
    """This step's alerts. Until its inputs first hold (valid CAN and a plan), or INIT_TIMEOUT_S
    after the car's first CAN, only controlsInitializing, as openpilot's controlsd: a stack coming
    up is no fault. (On the device the car's CAN is there when controlsd starts; here it comes
    with the drive, so the time counts from it.)"""
    can_ok = self.can_ok(cs, now)
    if self.first_can is None and self.last_can_ns > 0:
      self.first_can = now
    timed_out = self.first_can is not None and now - self.first_can > INIT_TIMEOUT_S
    self.initialized = self.initialized or (can_ok and plan_ok) or timed_out
    if not self.initialized:
      return [ALERTS["controlsInitializing"]]
    out = []
    if not can_ok:
      out.append(ALERTS["canError"])
    if not plan_ok:
      out.append(ALERTS["planStale"])
    elif not md_valid:
      out.append(ALERTS["planInvalid"])
    if frame_drop > MODELD_LAGGING_PERC:
      out.append(ALERTS["modeldLagging"])
    if cs.steerFaultPermanent:
      out.append(ALERTS["steerUnavailable"])
    elif cs.steerFaultTemporary:
      out.append(ALERTS["steerTempUnavailable"])
    if fcw:
      out.append(ALERTS["fcw"])
    return out

  def tick(self, now_ns: int, lag_s: float, stamp: Callable[[], int]) -> Iterator[Message]:
    """One control step at `now_ns`: the CAN since the last one, the newest plan stamped by then
    (stale after --plan-timeout). Each message is stamped with `stamp()` as it is made, and goes
    out before the next is made: sendcan first. Its loop time counts the inputs' intake since the
    last tick: live, the CAN is parsed in the same wake-up, just before."""
    t_start, self.intake_s = time.perf_counter() - self.intake_s, 0.0
    cs = self.car_state(now_ns)
    ev, came = self.plan_at(now_ns)
    step = self.control(cs, ev, ev is not None and now_ns - came < self.plan_timeout_ns, now_ns)
    step.trace.controlsTrace.cumLagMs = lag_s * 1e3
    yield from self.messages(step, stamp, t_start)

  def plan_of(self, md, model_mono: int) -> tuple[Plan | None, bool]:
    """The plan of modelV2 `md` and whether it is finite, both found when it is new (at 20 Hz),
    not at every 100 Hz step."""
    key = (model_mono, md.frameId)
    if key != self.plan_key:
      self.plan_key, self.plan = key, Plan.from_model(md)
      self.plan_finite = self.plan is None or self.plan.finite()
    return self.plan, self.plan_finite

  def control(self, cs, ev, fresh: bool, now_ns: int) -> Step:
    """The step itself: car state `cs` and the newest modelV2 event `ev` (None: none yet; acted on
    only when `fresh`) at time `now_ns` -> what to command and publish."""
    md = ev.modelV2 if fresh else None
    md_valid, model_mono = ev is not None and ev.valid, ev.logMonoTime if ev is not None else 0
    now = now_ns / 1e9
    self.start = now if self.start is None else self.start
    plan, finite = self.plan_of(md, model_mono) if md is not None else (None, True)
    if not finite:
      plan = None
    v_ego = cs.vEgo
    fcw = plan is not None and forward_collision_warning(plan, v_ego)
    alerts = self.alerts(cs, now, plan is not None or not finite, md_valid and finite, md.frameDropPerc if md else 0.0, fcw)
    state = self.engagement.update(cs.cruiseState.enabled, cs.brakePressed, alerts)
    enabled = state in (ENABLED, SOFT_DISABLING)  # softDisabling still steers while it warns
    desire = self.lane_change.update(enabled, v_ego, cs.leftBlinker, cs.rightBlinker,
                                     plan.lane_change_prob if plan else 0.0)

    # openpilot's rule: no torque while the EPS reports a fault (it cuts the request, so the
    # panda's torque history and the car controller's start again from zero together)
    steer_ok = not (cs.steerFaultTemporary or cs.steerFaultPermanent)
    cc = CarControl()
    cc.enabled, cc.leftBlinker, cc.rightBlinker = enabled, cs.leftBlinker, cs.rightBlinker
    cc.latActive = enabled and plan is not None and steer_ok
    cc.longActive = enabled and plan is not None and self.car.CP.openpilotLongitudinalControl
    cc.hudControl.setSpeed, cc.hudControl.leadVisible = cs.cruiseState.speed, plan is not None and plan.lead_prob > 0.5
    cc.hudControl.visualAlert = "fcw" if fcw else "none"
    a = cc.actuators
    a.accel = 0.0
    if plan is not None:
      if self.lateral is None or self.lateral_key != self.plan_key:
        self.lateral_key, self.lateral = self.plan_key, self.lateral_planner.update(*lateral_references(plan, v_ego), v_ego)
      self.curvature = desired_curvature(self.lateral, v_ego, self.lat_delay, self.curvature)
      a.accel = desired_accel(plan, v_ego, self.long_delay, self.args.model_accel)
    else:  # no plan: the planner and its last solution forget it
      self.curvature, self.lateral = 0.0, None
      self.lateral_planner.reset()
    a.curvature, a.longControlState = self.curvature, "pid" if cc.longActive else "off"
    a.torque = self.lat.update(cc.latActive, v_ego, cs.steeringAngleDeg, self.curvature)
    actuators, sends = self.car.apply(cc, now_ns)
    if self.injector is not None:
      sends = self.injector.apply(now - self.start, now_ns, sends)
    trace = new_message("controlsTrace")
    tr = trace.controlsTrace
    tr.modelFrameId, tr.modelMonoTime, tr.canMonoTime = md.frameId if md else 0, model_mono, self.last_can_mono
    tr.desire, tr.laneChangeState = desire, self.lane_change.state
    tr.desiredAccel, tr.forwardCollisionWarning = a.accel, fcw
    tr.malformedMessages = self.malformed
    tr.alerts = [a.name for a in alerts]
    return Step(cs, cc, actuators, sends, alerts, state, trace)

  def messages(self, step: Step, stamp: Callable[[], int], t_start: float) -> Iterator[Message]:
    """cereal's carState, carControl, controlsState, selfdriveState and sendcan, and our trace."""
    valid = step.cs.canValid

    def make(service: str, fill, size: int | None = None, valid: bool = True) -> Any:
      msg = new_message(service, size, valid=valid)
      msg.logMonoTime = stamp()
      fill(getattr(msg, service))
      return msg

    # the commands first, as openpilot's controlsd: sendcan goes out before the step's logs
    sendcan = make("sendcan", lambda m: fill_can(m, step.sends), len(step.sends), valid=valid)
    step.trace.controlsTrace.sendcanMonoTime = sendcan.logMonoTime
    yield "sendcan", sendcan
    # the logs go out together once made: ZeroMQ's I/O thread then wakes about once for them, not once each
    car_state = make("carState", lambda m: fill_car_state(m, step.cs), valid=valid)
    control = make("carControl", lambda m: fill_car_control(m, step.cc, step.actuators), valid=valid)
    logs = [("carState", car_state), ("carControl", control),
            ("controlsState", make("controlsState", lambda m: fill_controls_state(m, step.cc))),
            ("selfdriveState", make("selfdriveState", lambda m: fill_selfdrive_state(m, step.state, step.cc, step.alerts)))]
    step.trace.logMonoTime = control.logMonoTime  # the trace carries the step's carControl time: latency chains join on it
    step.trace.controlsTrace.loopTimeMs = (time.perf_counter() - t_start) * 1e3
    yield from logs
    yield "controlsTrace", step.trace


def main(argv: list[str] | None = None) -> int:
  daemon_setup(DAEMON, realtime=True)
  args = parse_args(argv)
  controls = Controlsd(args)
  inputs = ticked_inputs(controls, args.lockstep)  # live, the CAN waits for the plan's tick
  pm = PubMaster(controls.ports.outputs)
  mark_ready(DAEMON, pm, args.lockstep)  # lockstep: every output has a reader first
  drive_ticked(DAEMON, controls, inputs, pm, args.lockstep, args.lockstep_timeout, PLAN_LEAD_S)
  return 0


if __name__ == "__main__":
  sys.exit(main())
