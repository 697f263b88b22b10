"""The closed-loop simulator as the stack's drive process, in camerad's place (openpilot's
tools/sim bridge): it is the camera and the car.

Lockstep, on the simulation's clock, every 10 ms step k:
  - every 5th step: the frame the car's camera sees from its simulated pose (tools/lib/synth's
    renderer, straight into the frame ring: no video encode), announced as camerad does, with the
    step's simState first (the oracle models answer from it); then it waits, as camerad in
    lockstep, for every model's output of that frame;
  - the car's CAN of that step from the simulated state (tools/sim/car_can.py) as `can`, stamped
    at the step's time: pandad runs it through the panda's RX hook, controlsd steps on it, and
    pandad puts that step's commands that its safety allows onto the bus;
  - it reads those frames off the bus, as many as pandad's pandaStep says went (the car sees
    only what the panda let through), decodes them with opendbc and moves the car 10 ms
    (tools/sim/vehicle.py).
The same road, start and stack give the same log on any machine. It is a drive's source on the
stack's shared drivers (runtime/lib/step.py), as camerad is: `LockstepSim` here, and in realtime
`RealtimeSim` (tools/sim/realtime.py) on the live driver.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Iterable, Iterator
from itertools import chain
from pathlib import Path
from typing import Any

import numpy as np

from car.bus import BusError, open_bus
from car.interface import CarInterface
from common.can import CanFrame
from common.comma2k19 import Segment
from common.constants import LOCKSTEP_TIMEOUT, T_IDXS, X_IDXS
from msgs.messaging import PubMaster, new_message
from msgs.visionipc import VisionIpcServer
from runtime import graph
from runtime.lib.camera import FULL_H, FULL_W
from runtime.lib.daemon import daemon_setup, fatal, wait_for_readers, wait_for_start
from runtime.lib.frame_out import can_event, frame_buffer, frame_state
from runtime.lib.step import Inputs, Message, add_source_arguments, drive_source
from tools.sim.car_can import CarCan
from tools.sim.road import from_file, return_path
from tools.sim.vehicle import Vehicle
from tools.sim.view import camera_frame, centre_ahead, renderer_for

DAEMON = "simulator"
STREAM = "road"
STEP_NS = 10_000_000
T0_NS = 1_000_000_000       # the simulation's clock starts at 1 s (0 reads as "unset" in places)
RETURN_S = 1.5              # the oracle's plan joins the lane centre this long ahead


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
  p = argparse.ArgumentParser(prog=DAEMON, description=__doc__)
  p.add_argument("--config", type=Path, required=True, help="sim.json written by `dualpilot sim`")
  p.add_argument("--can", required=True, help="the bus pandad puts the commands on")
  p.add_argument("--lockstep-timeout", type=float, default=LOCKSTEP_TIMEOUT, help="lockstep: s to wait for each step's answers")
  add_source_arguments(p, "paired")
  return p.parse_args(argv)


class Simulator:
  def __init__(self, args: argparse.Namespace, realtime: bool = False):
    self.args, self.realtime = args, realtime
    self.cfg = json.loads(args.config.read_text())
    self.road = from_file(Path(self.cfg["road"]))
    car = CarInterface(self.cfg["car"])
    tune = car.CP.lateralTuning.torque if car.CP.lateralTuning.which() == "torque" else None
    self.vehicle = Vehicle(car.CP.wheelbase, car.CP.steerRatio, tune.latAccelFactor if tune else 2.5,
                           speed=self.cfg["speed"])
    # the start: on the centre line, `offset` m to its left, along the road
    h = float(self.road.heading[0])
    off = float(self.cfg.get("offset", 0.0))
    self.vehicle.x, self.vehicle.y = float(self.road.x[0] - off * math.sin(h)), float(self.road.y[0] + off * math.cos(h))
    self.vehicle.yaw = h
    self.can_out = CarCan(car, Segment(Path(self.cfg["template_drive"])), self.cfg.get("engaged_at_s", 12.0))
    self.renderer = renderer_for(self.road) if not realtime else None  # realtime: the camera process has its own
    self.server = VisionIpcServer(STREAM, FULL_W, FULL_H)
    self.ports = graph.simulator(not realtime, tuple(args.model_outputs.split(",")))
    self.models = [s for s in self.ports.inputs if s != "pandaStep"]
    self.pm = PubMaster(self.ports.outputs)
    try:
      self.bus = open_bus(args.can)
    except BusError as e:
      fatal(DAEMON, str(e))
    self.steps = int(round(self.cfg["seconds"] * 100))
    self.hint: int | None = None
    self.frame_id = 0
    self.missing = self.timeouts = 0

  # --- the truth, the frame ---

  def where(self) -> tuple[float, float]:
    v = self.vehicle
    s, left, self.hint = self.road.locate(v.x, v.y, self.hint)
    return s, left

  def state(self, k: int, stamp_ns: int) -> object:
    """Step k's simState (stamped stamp_ns) and the lane centre ahead."""
    v = self.vehicle
    s, left = self.where()
    ahead = centre_ahead(self.road, s, v.x, v.y, v.yaw)
    center_y = np.interp(X_IDXS, ahead[:, 0], ahead[:, 1])
    speed = max(v.speed, 1.0)
    plan = self.road.to_device(self.road.points(s + speed * T_IDXS), v.x, v.y, v.yaw)
    # the centre relative to the car, device frame: where (y0) and its slope (per m); the plan
    # bends with the road from the start
    y0, y1 = np.interp([0.0, 2.0], ahead[:, 0], ahead[:, 1])
    plan[:, 1] += return_path(T_IDXS, -y0, -(y1 - y0) / 2.0 * speed, RETURN_S)
    i = min(int(s), len(self.road.heading) - 1)
    msg = new_message("simState")
    msg.logMonoTime = stamp_ns
    st = msg.simState
    st.frameId, st.t, st.x, st.y, st.yaw, st.speed = self.frame_id, k * STEP_NS / 1e9, v.x, v.y, v.yaw, v.speed
    st.laneOffset, st.distance = float(left), float(s)
    st.headingError = float((v.yaw - self.road.heading[i] + math.pi) % (2 * math.pi) - math.pi)
    st.planX, st.planY, st.laneCenterY = plan[:, 0].tolist(), plan[:, 1].tolist(), center_y.tolist()
    st.laneWidth, st.steeringAngleDeg, st.steerTorque = self.road.lane_width, v.steering_angle_deg, v.torque
    st.latAccel, st.accel, st.curvature, st.roadCurvature = v.lat_accel, v.accel, v.curvature, float(self.road.curvature[i])
    st.commandsMissing = self.missing
    return msg, ahead

  def show_frame(self, k: int, t_ns: int) -> list[Message]:
    """Step k's simState, then its frame into the ring, announced."""
    msg, ahead = self.state(k, t_ns)
    y, uv = camera_frame(self.renderer, ahead, msg.simState.distance)
    idx, seq, eof = self.server.send(y, uv, self.frame_id, t_ns, t_ns)
    return [("simState", msg), ("roadCameraBuffer", frame_buffer(self.frame_id, eof, t_ns / 1e9, idx, seq, eof)),
            ("roadCameraState", frame_state(self.frame_id, t_ns, eof, eof))]

  # --- the car ---

  def act(self, t_ns: int, received: list[CanFrame]) -> None:
    """The car moves 10 ms with what came off the bus for it."""
    cmd = self.can_out.read_commands(t_ns, received)
    if cmd.torque is None:
      self.missing += 1
    self.vehicle.step(cmd.torque, cmd.accel, requested=cmd.requested)

  def replay_state(self, done: bool, sent: int, stamp_ns: int | None = None, skipped: int = 0) -> Message:
    msg = new_message("cameraReplayState")
    if stamp_ns is not None:
      msg.logMonoTime = stamp_ns
    st = msg.cameraReplayState
    st.framesSent, st.lastFrameId, st.done, st.speed = sent, self.frame_id, done, 1.0
    st.lockstep, st.lockstepTimeouts, st.framesSkipped = not self.realtime, self.timeouts, skipped
    st.schedule = self.args.schedule if self.realtime else "paired"
    return "cameraReplayState", msg

  def start(self) -> int:
    """Every reader connected, the manager's start: the monotonic ns the drive starts at."""
    # the log is to hold every step's simState, and lockstep loses no CAN either
    wait_for_readers(DAEMON, [self.pm], self.args.readers, self.args.wait_subscriber)
    return wait_for_start(self.args.sync_file, DAEMON)


class LockstepSim:
  """The simulator in lockstep, as a drive's source step: step k at k * 10 ms of simulated time,
  once step k-1 is answered. A step sends the car's CAN as `can`, then its simState (and every
  5th step a frame). It is answered when every model has answered its frame (a step without one
  waits for none) and pandad's pandaStep says how many of its commands went onto the bus. Those
  are read off the bus, and the car moves 10 ms with them, at the start of the next step."""

  def __init__(self, sim: Simulator):
    self.sim, self.ports = sim, sim.ports
    self.malformed = 0  # the driver's count
    self.k = 0  # the next step to begin
    self.open_ns: int | None = None  # the time of the step begun last, until it is finished
    self.frame_open = False  # whether it showed a frame
    self.sent: int | None = None  # how many of its commands pandad put onto the bus
    self.taken = dict.fromkeys(sim.models, -1)  # the newest frame each model answered
    self.finished = False

  def deadline_ns(self) -> int | None:
    return None if self.finished else T0_NS + self.k * STEP_NS

  def waiting_for(self) -> list[str]:
    if self.open_ns is None:
      return []
    behind = [s for s, fid in self.taken.items() if fid < self.sim.frame_id] if self.frame_open else []
    return behind + (["pandaStep"] if self.sent is None else [])

  def give_up(self) -> None:
    """The answers are not coming: the step goes on without them (a model behind is counted)."""
    if self.frame_open and any(fid < self.sim.frame_id for fid in self.taken.values()):
      self.sim.timeouts += 1
    self.frame_open = False
    if self.sent is None:
      self.sent = -1  # read only what is on the bus now

  def step(self, events: list[Any], now_ns: int) -> Iterable[Message]:
    for ev in events:
      which = ev.which()
      if which == "pandaStep":
        if self.open_ns is not None and ev.pandaStep.stepMonoTime >= self.open_ns:
          self.sent = ev.pandaStep.sent
      else:
        self.taken[which] = max(self.taken[which], getattr(ev, which).frameId)
    if events:
      return []
    out: list[Message] = []
    if self.open_ns is not None:
      out += self.finish()
    if self.k == self.sim.steps:
      self.finished = True
      self.sim.bus.close()
      return [*out, self.sim.replay_state(True, self.sim.frame_id + 1, now_ns)]
    return chain(out, self.begin(now_ns))

  def begin(self, t_ns: int) -> Iterator[Message]:
    """Step k opened, and its messages, each made as the last goes out: the car's CAN is on its
    way to pandad and controlsd while the frame is drawn."""
    k = self.k
    self.k += 1
    self.frame_open = k % 5 == 0
    self.open_ns, self.sent = t_ns, None
    if self.frame_open:
      self.sim.frame_id = k // 5
    return self.messages(k, t_ns)

  def messages(self, k: int, t_ns: int) -> Iterator[Message]:
    sim = self.sim
    yield "can", can_event(sim.can_out.frames(k, sim.vehicle), t_ns)
    if k % 5 == 0:  # from k, not from frame_open: a give_up may clear that before these are made
      yield from sim.show_frame(k, t_ns)
    else:
      yield "simState", sim.state(k, t_ns)[0]

  def finish(self) -> list[Message]:
    """The open step's commands off the bus, the car moved with them."""
    t_ns, k = self.open_ns, self.k - 1
    self.sim.act(t_ns, self.commands(self.sent))
    self.open_ns = None
    return [self.sim.replay_state(False, self.sim.frame_id + 1, t_ns)] if k % 100 == 99 else []

  def commands(self, sent: int) -> list[CanFrame]:
    """As many frames as pandad let through for the step, all on the bus by now (pandad sends
    them before its pandaStep); -1: pandad never said, so only what is there."""
    frames: list[CanFrame] = []
    deadline = time.monotonic() + self.sim.args.lockstep_timeout
    while (sent < 0 or len(frames) < sent) and (left := deadline - time.monotonic()) > 0:
      got = self.sim.bus.recv(min(0.02, left) if sent >= 0 else 0.0)
      if got is None and sent < 0:
        break
      if got is not None:
        frames.append(got)
    return frames


def main(argv: list[str] | None = None) -> int:
  daemon_setup(DAEMON)
  sim = Simulator(parse_args(argv))
  step = LockstepSim(sim)
  inputs = Inputs(sim.ports)  # subscribed before the start: no answer is lost
  sim.start()
  drive_source(DAEMON, step, inputs, sim.pm, True, sim.args.lockstep_timeout)
  return 0


if __name__ == "__main__":
  sys.exit(main())
