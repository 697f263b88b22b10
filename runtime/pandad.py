"""pandad: the panda emulation. Bus RX -> the panda's safety RX hook -> `can` (100 Hz batches,
bus numbers as src; frames it sent come back as 128 + bus and those its safety refused as 192 +
bus, as the panda returns them); `sendcan` -> the safety TX hook -> bus TX; `pandaStates` at
10 Hz. The safety is the panda firmware's own code for the car's safety mode
(car/panda_safety.py), with its heartbeat rules: controlsd's carControl is the host's heartbeat
(its `enabled` the engaged state), controls are dropped after 3 s of engaged-mismatch, and the
panda goes SILENT after 5 s without one. As openpilot's pandad, sendcan older than 1 s is dropped.

The daemon is a step (runtime/lib/step.py) on the shared drivers. Where the graph wires the
drive's `can` in (lockstep), that is its RX instead of the bus: see PandaStep.
"""
from __future__ import annotations

import argparse
import operator
import sys
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from car.bus import DEFAULT_CAN, BusError, CanBus, open_bus
from car.interface import DEFAULT_CAR, CarError, CarInterface
from car.panda_safety import PandaSafety, SafetyBuildError
from common.can import ECHO_BUS, REJECTED_BUS, CanFrame
from msgs.cereal_can import can_frames
from msgs.messaging import PubMaster, new_message
from runtime import graph
from runtime.graph import Ports
from runtime.lib.daemon import daemon_setup, fatal, mark_ready
from runtime.lib.frame_out import can_event
from runtime.lib.panda import STATES_NS, Panda
from runtime.lib.step import Inputs, Message, add_driver_arguments, drive

DAEMON = "pandad"
# frames taken off each bus channel per 10 ms tick at most, as 0.8.10's boardd reads at most
# RECV_SIZE (16 KiB: 1024 frames of 16 bytes) from the panda at a time: a flood cannot keep the
# loop from the host's commands
RX_PER_TICK = 1024
READ_NS = 10_000_000  # boardd reads the panda's buffered CAN at 100 Hz
STATES_EVERY = STATES_NS // READ_NS  # reads
ARRIVAL = operator.attrgetter("t_ns")  # a received frame's


def parse_args(argv: list[str] | None) -> argparse.Namespace:
  p = argparse.ArgumentParser(prog=DAEMON, description=__doc__)
  p.add_argument("--can", default=DEFAULT_CAN, help="socketcan:vcan0 | udp_multicast:GROUP | virtual:NAME")
  p.add_argument("--car", default=DEFAULT_CAR, help="opendbc platform whose safety configuration to enforce")
  add_driver_arguments(p, "on the drive's clock, with its CAN from `can`: see PandaStep", "a step's sendcan")
  return p.parse_args(argv)


class PandaStep:
  """The panda's logic (runtime/lib/panda.py) over its bus, as a step. Its RX is one of two:

  - the bus, as boardd: read every 10 ms and published as that read's `can`. The host's commands
    go through the TX hook and onto the bus as soon as they come, each frame sent echoed back.
  - the drive's `can`, where the graph wires it in: each `can` goes through the RX hook at its
    time. The heartbeat and sendcan of that time (controlsd answers every `can`) then go through
    the TX hook and onto the bus, before the next `can`, and `pandaStep` says what went. So the
    same inputs give the same verdicts and the same frames on the bus, whatever the machine's
    speed. A step whose commands never come ends when the driver gives up its wait.
  """

  def __init__(self, panda: Panda, bus: CanBus, ports: Ports, bus_clock: Callable[[], int] = time.monotonic_ns):
    self.panda, self.bus, self.ports = panda, bus, ports
    self.bus_clock = bus_clock  # when a frame went onto the bus: its echo's time, as the panda's
    self.from_drive = "can" in ports.inputs
    self.malformed = 0  # the inputs' (the driver's count)
    self.cans: deque = deque()
    self.beats: deque = deque()
    self.sends: deque = deque()
    self.open_ns: int | None = None  # from the drive: the `can` whose commands are awaited
    self.rx: list[CanFrame] = []  # from the bus: the frames since the last read, at their arrival
    self.next_read_ns, self.reads, self.next_state_ns = 0, 0, 0

  def deadline_ns(self) -> int | None:
    return self.open_ns if self.from_drive else self.next_read_ns

  def step(self, events: list[Any], now_ns: int) -> list[Message]:
    for ev in events:
      {"can": self.cans, "carControl": self.beats, "sendcan": self.sends}[ev.which()].append(ev)
    self.panda.malformed = self.malformed
    if self.from_drive:
      return self.drive_steps(gave_up=not events)
    self.command(now_ns, float("inf"), echo=True)
    return self.read(now_ns) if now_ns >= self.next_read_ns else []

  # --- RX from the bus

  def read(self, now_ns: int) -> list[Message]:
    """The bus's frames since the last read, in the order they happened, as the panda's one RX
    queue: the car's, and the echoes and refusals of what was sent meanwhile."""
    try:
      self.rx += self.bus.drain(RX_PER_TICK)
    except Exception as e:  # a bus error must not kill RX: count it (pandaDebug) and go on
      self.panda.rx_errors += 1
      if self.panda.rx_errors == 1:  # once: a failing bus fails every read
        print(f"{DAEMON}: bus receive error: {e} (counted in pandaDebug.canRxErrs from now on)", file=sys.stderr)
    frames, self.rx = sorted(self.rx, key=ARRIVAL), []
    self.panda.receive(frames)
    msg, times = can_event(frames), new_message("canRecvTimes")
    msg.logMonoTime = times.logMonoTime = 0  # one stamp, as they go out: it names the can event it times
    times.canRecvTimes.recvMonoTime = [f.t_ns for f in frames]
    out: list[Message] = [("can", msg), ("canRecvTimes", times)]
    self.reads += 1
    if self.reads % STATES_EVERY == 0:
      out += self.states(0)
    self.panda.tick(now_ns)
    # on a fixed schedule from the first read; after a stall, one read at once and on from there
    first = self.reads == 1
    self.next_read_ns = now_ns + READ_NS if first else max(self.next_read_ns + READ_NS, now_ns - READ_NS)
    return out

  # --- RX from the drive

  def drive_steps(self, gave_up: bool) -> list[Message]:
    """Each `can` in turn: its RX, then, once its commands came (or the wait was given up), its
    commands and its pandaStep."""
    out: list[Message] = []
    while True:
      if self.open_ns is not None:
        t = self.open_ns
        answered = bool(self.beats and self.sends and self.beats[-1].logMonoTime >= t and self.sends[-1].logMonoTime >= t)
        if not (answered or gave_up):
          return out
        if not answered:
          print(f"{DAEMON}: lockstep: no sendcan for the step at {t / 1e9:.2f} s", file=sys.stderr)
        out.append(self.finish(t))
        gave_up = False
      if not self.cans:
        return out
      ev = self.cans.popleft()
      t = self.open_ns = ev.logMonoTime
      self.panda.receive(can_frames(ev.can, t))
      self.panda.tick(t)
      if t >= self.next_state_ns:
        out += self.states(t)
        self.next_state_ns = t + STATES_NS

  def finish(self, t: int) -> Message:
    sent, refused = self.command(t, t, echo=False)
    msg = new_message("pandaStep")
    msg.logMonoTime = msg.pandaStep.stepMonoTime = t
    msg.pandaStep.sent, msg.pandaStep.refused = sent, refused
    self.open_ns = None
    return ("pandaStep", msg)

  # --- both

  def command(self, now_ns: int, through_ns: float, echo: bool) -> tuple[int, int]:
    """The host's heartbeats, then its sendcan through the TX hook onto the bus, those sent up to
    `through_ns`; the frames sent and refused."""
    while self.beats and self.beats[0].logMonoTime <= through_ns:
      self.panda.heartbeat(self.beats.popleft().carControl.enabled, now_ns)
    sent = refused = 0
    while self.sends and self.sends[0].logMonoTime <= through_ns:
      allowed, denied = self.panda.commands(self.sends.popleft(), now_ns)
      sent, refused = sent + self.send(allowed, echo), refused + len(denied)
      if echo:
        self.rx += [f._replace(bus=REJECTED_BUS + f.bus, t_ns=now_ns) for f in denied]  # as the panda returns them
    return sent, refused

  def send(self, frames: list[CanFrame], echo: bool) -> int:
    """Onto the bus; how many went."""
    sent = 0
    for f in frames:
      try:
        self.bus.send(f)
      except Exception as e:  # python-can raises CanError subclasses and OSError
        self.panda.send_errors += 1
        print(f"{DAEMON}: send failed: {e}", file=sys.stderr)
        continue
      self.panda.tx_count += 1
      sent += 1
      if echo:
        self.rx.append(f._replace(bus=ECHO_BUS + f.bus, t_ns=self.bus_clock()))  # the panda's TX echo, when it went
    return sent

  def states(self, stamp: int) -> list[Message]:
    states, debug = new_message("pandaStates", 1), new_message("pandaDebug")
    states.logMonoTime = debug.logMonoTime = stamp
    self.panda.fill_state(states, debug)
    return [("pandaStates", states), ("pandaDebug", debug)]


def main(argv: list[str] | None = None) -> int:
  daemon_setup(DAEMON, realtime=True)
  args = parse_args(argv)
  try:
    car = CarInterface(args.car)
    cfg = car.CP.safetyConfigs[0]
    safety = PandaSafety(cfg.safetyModel.raw, cfg.safetyParam)
  except (CarError, ValueError, SafetyBuildError) as e:
    fatal(DAEMON, str(e))
  try:
    bus = open_bus(args.can)
  except BusError as e:
    fatal(DAEMON, str(e))
  step = PandaStep(Panda(safety, args.can), bus, graph.pandad(args.lockstep))
  inputs, pm = Inputs(step.ports), PubMaster(step.ports.outputs)
  mark_ready(DAEMON, pm, args.lockstep)
  try:
    drive(step, inputs, pm, args.lockstep, args.lockstep_timeout)
  finally:
    bus.close()
  return 0


if __name__ == "__main__":
  sys.exit(main())
