"""controlsd: at 100 Hz, car state from `can`, commands from the merged plan, CAN out on `sendcan`.

Live, a new modelV2 is acted on when it comes: that step starts the next 10 ms at once (so steady
plans pull the 100 Hz ticks into their phase), instead of waiting up to a tick for the clock.

Engagement follows the car's cruise (PCM) state, or is forced with --engage for replays. A stale
or invalid plan and invalid CAN disengage at once with an alert; a model dropping more than 20%
of its frames (openpilot 0.8.10's modeldLagging) soft-disables.

--lockstep: no clock of its own. It steps once per `can` (camerad sends one every 10 ms of drive
time), at that message's time, with the newest modelV2 stamped at or before it (models stamp a
frame's plan at its EOF + the declared model latency); before a step it waits for the plan of
every frame announced that is due by then. The same drive gives the same steps on any machine.
"""
from __future__ import annotations

import argparse
import sys
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

from car.faults import SteerFault, SteerInjector
from car.interface import DEFAULT_CAR, CanFrame, CarControl, CarError, CarInterface, fill_car_state
from common.can import BATCH_S, is_echo
from common.constants import LOCKSTEP_MODEL_LATENCY, LOCKSTEP_TIMEOUT
from msgs.cereal_can import can_frames
from msgs.messaging import PubMaster, SubMaster, drain_sock, new_message, poller, sub_sock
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
  longitudinal_delay,
)
from runtime.lib.controls_msgs import fill_car_control, fill_controls_state, fill_selfdrive_state, fill_sendcan
from runtime.lib.daemon import daemon_setup, fatal, mark_ready
from runtime.lib.ratekeeper import Ratekeeper

DAEMON = "controlsd"
CAN_TIMEOUT_S = 0.5
PLAN_LEAD_S = 0.002  # the ticks run this far behind the plans' phase: more than a plan's usual jitter


def parse_args(argv: list[str] | None) -> argparse.Namespace:
  p = argparse.ArgumentParser(prog=DAEMON, description=__doc__)
  p.add_argument("--car", default=DEFAULT_CAR, help="opendbc platform, e.g. LEXUS_ES_TSS2, TOYOTA_RAV4")
  p.add_argument("--engage", action="store_true", help="engaged whatever the car's cruise state (replays)")
  p.add_argument("--plan-timeout", type=float, default=0.12, help="s without a modelV2 before the plan is stale")
  p.add_argument("--lockstep", action="store_true", help="step on the drive's clock: once per `can`, see above")
  p.add_argument("--model-latency", type=float, default=LOCKSTEP_MODEL_LATENCY,
                 help="lockstep: s after its frame's EOF that a plan is stamped (and so used)")
  p.add_argument("--lockstep-timeout", type=float, default=LOCKSTEP_TIMEOUT, help="lockstep: s to wait for a due plan")
  p.add_argument("--model-accel", action="store_true",
                 help="follow the model's acceleration output (0.8.10 never used it: by default the slope of its velocity)")
  p.add_argument("--inject-steer", type=SteerFault.parse, default=None, metavar="T:TORQUE[:SECONDS]",
                 help="fault injection (car/faults.py): an over-limit steering command from T s on, for the panda to stop")
  return p.parse_args(argv)


class LockstepFeed:
  """controlsd's inputs in lockstep: every `can` in order, each with the newest modelV2 stamped at
  or before its time. A plan is due at its frame's EOF + the model latency: before a step, the
  plans of every announced frame due by then are waited for (the frame announcements come long
  before: camerad sends the CAN after a frame only once that frame's plan is out)."""

  def __init__(self, latency_s: float, timeout_s: float):
    self.latency_ns, self.timeout_s = int(round(latency_s * 1e9)), timeout_s
    self.socks = {s: sub_sock(s) for s in graph.controlsd(lockstep=True).inputs}
    self.poller = poller(self.socks.values())
    self.can: deque = deque()
    self.due: dict[int, int] = {}   # frameId -> when its plan is due (ns), until it arrives
    self.planned: set[int] = set()  # frameIds whose plan came (maybe before their announcement: two sockets)
    self.plans: list = []           # modelV2 events not yet superseded, in arrival order
    self.malformed = 0

  def receive(self, timeout_ms: int) -> None:
    self.poller.poll(timeout_ms)
    for service, sock in self.socks.items():
      events, bad = drain_sock(sock, service)
      self.malformed += bad
      for ev in events:
        if service == "can":
          self.can.append(ev)
        elif service == "roadCameraState":
          if ev.roadCameraState.frameId not in self.planned:
            self.due[ev.roadCameraState.frameId] = ev.roadCameraState.timestampEof + self.latency_ns
        else:
          self.due.pop(ev.modelV2.frameId, None)
          self.planned.add(ev.modelV2.frameId)
          self.plans.append(ev)
    if len(self.planned) > 1000:  # only recent frames can still be announced
      self.planned = set(sorted(self.planned)[-100:])

  def next(self, timeout_ms: int = 100):
    """(the next can event, the plan for its step or None), or None when no CAN came."""
    self.receive(0 if self.can else timeout_ms)
    if not self.can:
      return None
    ev = self.can.popleft()
    now = ev.logMonoTime
    deadline = time.monotonic() + self.timeout_s
    while any(t <= now for t in self.due.values()):
      if time.monotonic() > deadline:
        late = sorted(f for f, t in self.due.items() if t <= now)
        print(f"{DAEMON}: lockstep: no modelV2 for frames {late} within {self.timeout_s} s", file=sys.stderr)
        for f in late:
          del self.due[f]
        break
      self.receive(10)
    usable = [p for p in self.plans if p.logMonoTime <= now]
    if not usable:
      return ev, None
    newest = max(usable, key=lambda p: p.logMonoTime)
    self.plans = [p for p in self.plans if p.logMonoTime >= newest.logMonoTime]
    return ev, newest


def car_frames(can) -> list[CanFrame]:
  """The car's own frames of a `can` event, the panda's echoes left out."""
  return [f for f in can_frames(can) if not is_echo(f[2])]


@dataclass
class Step:
  """What one control step decided, to be published."""
  cs: Any                # opendbc's CarState
  cc: Any                # opendbc's CarControl: what controlsd asked of the car
  actuators: Any         # opendbc's CarControl.Actuators, as the car's controller applied them
  sends: list[tuple[int, bytes, int]]
  alerts: list[Alert]
  state: str
  trace: Any             # the controlsTrace message, filled but for its stamp and loop time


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
    # live inputs (in lockstep LockstepFeed has its own)
    self.can_sock = sub_sock("can") if not args.lockstep else None
    self.sm = SubMaster(["modelV2"], conflate=True) if not args.lockstep else None
    self.live_poller = poller([self.can_sock, self.sm.sock["modelV2"]]) if not args.lockstep else None
    self.cs = None  # live: the car state of the CAN parsed since the last step
    self.pm = PubMaster(graph.controlsd(args.lockstep).outputs)
    self.curvature = 0.0
    self.malformed = 0
    self.last_can_time = 0.0
    self.last_can_mono = 0
    self.start: float | None = None  # s, the first step's time
    self.initialized = False  # its inputs have held once (see alerts)
    self.first_can: float | None = None  # s, when the car's CAN first came
    self.plan_key: tuple[int, int] | None = None  # (logMonoTime, frameId) of the modelV2 `plan` is of
    self.plan: Plan | None = None  # its plan, parsed once: the steps between two plans reuse it

  def read_can(self) -> None:
    """Parse the car's CAN that came (live, also while waiting for the tick: a plan's step then
    has none left to parse)."""
    events, bad = drain_sock(self.can_sock, "can")
    self.malformed += bad
    for ev in events:  # every batch, in order: the parsers judge counters and timing per message
      self.cs = self.car.update(ev.logMonoTime, car_frames(ev.can))
      self.last_can_time, self.last_can_mono = time.monotonic(), ev.logMonoTime

  def car_state(self):
    """The car state for this step: from the CAN since the last step. A step between two of
    pandad's 10 ms batches (the ticks follow the plans' phase, not the CAN's) keeps the last
    batch's state, as openpilot's controlsd, which steps on each batch, never sees one without CAN.
    Once no CAN came for two batches, the parsers are shown that time passed, so that a lost bus
    times out."""
    self.read_can()
    if self.cs is not None:
      cs = self.cs
    elif self.last_can_time and time.monotonic() - self.last_can_time < 2 * BATCH_S:
      cs = self.car.state
    else:
      cs = self.car.update(time.monotonic_ns(), [])
    self.cs = None
    return cs

  def can_ok(self, cs, now: float) -> bool:
    return cs.canValid and (self.args.lockstep or now - self.last_can_time < CAN_TIMEOUT_S)

  def alerts(self, cs, now: float, plan_ok: bool, md_valid: bool, frame_drop: float, fcw: bool) -> list:
    """This step's alerts. Until its inputs first hold (valid CAN and a plan), or INIT_TIMEOUT_S
    after the car's first CAN, only controlsInitializing, as openpilot's controlsd: a stack coming
    up is no fault. (On the device the car's CAN is there when controlsd starts; here it comes
    with the drive, so the time counts from it.)"""
    can_ok = self.can_ok(cs, now)
    if self.first_can is None and (self.args.lockstep or self.last_can_time > 0):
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

  def wait_for_plan(self, seconds: float) -> bool:
    """Live: wait up to `seconds` (until the next tick) for a new modelV2; True when one came, and
    the step runs at once instead of leaving the plan to wait up to 10 ms for the tick."""
    deadline = time.monotonic() + seconds
    while (left := deadline - time.monotonic()) > 0:
      if left < 1e-3:
        time.sleep(left)  # rate keeping: the sub-millisecond rest of the tick (poll waits whole ms)
        break
      ready = dict(self.live_poller.poll(int(left * 1e3)))
      if self.can_sock in ready:
        self.read_can()
      if self.sm.sock["modelV2"] in ready:  # a SubMaster update is a poll and a drain: only when one came
        self.sm.update(0)
        if self.sm.updated["modelV2"]:
          return True
    return False

  def step(self, rk: Ratekeeper) -> None:
    """One live step (the 100 Hz tick, or a new plan): the CAN since the last one, the newest plan."""
    t_start = time.perf_counter()
    cs = self.car_state()
    md = self.sm["modelV2"] if self.sm.seen["modelV2"] else None
    fresh = md is not None and time.monotonic() - self.sm.recv_time["modelV2"] < self.args.plan_timeout
    self.control(cs, md if fresh else None, self.sm.valid["modelV2"], self.sm.logMonoTime["modelV2"], time.monotonic_ns(),
                 rk.lag * 1e3, t_start)

  def step_lockstep(self, can_event, md_event) -> None:
    """One step at drive time `can_event.logMonoTime`, with its CAN and the plan due by then."""
    t_start = time.perf_counter()
    cs = self.car.update(can_event.logMonoTime, car_frames(can_event.can))
    self.last_can_mono = can_event.logMonoTime
    md = md_event.modelV2 if md_event is not None else None
    self.control(cs, md, md_event is not None and md_event.valid, md_event.logMonoTime if md_event is not None else 0,
                 can_event.logMonoTime, 0.0, t_start)

  def plan_of(self, md, model_mono: int) -> Plan | None:
    """The plan of modelV2 `md`, parsed when it is new (at 20 Hz), not at every 100 Hz step."""
    key = (model_mono, md.frameId)
    if key != self.plan_key:
      self.plan_key, self.plan = key, Plan.from_model(md)
    return self.plan

  def control(self, cs, md, md_valid: bool, model_mono: int, now_ns: int, lag_ms: float, t_start: float) -> None:
    """The step itself, the same live and in lockstep: car state `cs`, the plan `md` (None: none
    fresh) at time `now_ns` -> commands, published."""
    now = now_ns / 1e9
    self.start = now if self.start is None else self.start
    plan = self.plan_of(md, model_mono) if md is not None else None
    finite = plan is None or plan.finite()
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
      self.curvature = desired_curvature(plan, v_ego, self.lat_delay, self.curvature)
      a.accel = desired_accel(plan, v_ego, self.long_delay, self.args.model_accel)
    else:
      self.curvature = 0.0
    a.curvature, a.longControlState = self.curvature, "pid" if cc.longActive else "off"
    a.torque = self.lat.update(cc.latActive, v_ego, cs.steeringAngleDeg, self.curvature)
    actuators, sends = self.car.apply(cc, now_ns)
    if self.injector is not None:
      sends = self.injector.apply(now - self.start, now_ns, sends)
    trace = new_message("controlsTrace")
    tr = trace.controlsTrace
    tr.modelFrameId, tr.modelMonoTime, tr.canMonoTime = md.frameId if md else 0, model_mono, self.last_can_mono
    tr.cumLagMs, tr.desire, tr.laneChangeState = lag_ms, desire, self.lane_change.state
    tr.desiredAccel, tr.forwardCollisionWarning = a.accel, fcw
    tr.malformedMessages = self.malformed + (self.sm.malformed["modelV2"] if self.sm is not None else 0)
    tr.alerts = [a.name for a in alerts]
    self.publish(Step(cs, cc, actuators, sends, alerts, state, trace), now_ns if self.args.lockstep else None, t_start)

  def publish(self, step: Step, stamp: int | None, t_start: float) -> None:
    """cereal's carState, carControl, controlsState, selfdriveState and sendcan, and our trace,
    stamped `stamp` (lockstep: the step's drive time) or as they go out."""
    valid = step.cs.canValid

    def send(service: str, fill, size: int | None = None, valid: bool = True) -> int:
      msg = new_message(service, size, valid=valid)
      if stamp is not None:
        msg.logMonoTime = stamp
      fill(getattr(msg, service))
      self.pm.send(service, msg)
      return msg.logMonoTime

    # the commands first, as openpilot's controlsd: sendcan goes out before the step's logs
    step.trace.controlsTrace.sendcanMonoTime = send("sendcan", lambda m: fill_sendcan(m, step.sends), len(step.sends),
                                                    valid=valid)
    send("carState", lambda m: fill_car_state(m, step.cs), valid=valid)
    step_mono = send("carControl", lambda m: fill_car_control(m, step.cc, step.actuators), valid=valid)
    send("controlsState", lambda m: fill_controls_state(m, step.cc))
    send("selfdriveState", lambda m: fill_selfdrive_state(m, step.state, step.cc, step.alerts))
    step.trace.logMonoTime = step_mono  # the trace carries the step's carControl time: latency chains join on it
    step.trace.controlsTrace.loopTimeMs = (time.perf_counter() - t_start) * 1e3
    self.pm.send("controlsTrace", step.trace)


def main(argv: list[str] | None = None) -> int:
  daemon_setup(DAEMON, realtime=True)
  args = parse_args(argv)
  controls = Controlsd(args)
  if args.lockstep:
    feed = LockstepFeed(args.model_latency, args.lockstep_timeout)
    mark_ready(DAEMON, controls.pm, lockstep=True)
    while True:
      if (step := feed.next()) is not None:
        controls.malformed = feed.malformed
        controls.step_lockstep(*step)
  rk = Ratekeeper(100)
  mark_ready(DAEMON)
  while True:
    controls.step(rk)
    rk.keep_time(controls.wait_for_plan, PLAN_LEAD_S)


if __name__ == "__main__":
  sys.exit(main())
