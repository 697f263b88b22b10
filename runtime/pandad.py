"""pandad: the panda emulation. Bus RX -> the panda's safety RX hook -> `can` (100 Hz batches,
bus numbers as src; frames it sent come back as 128 + bus and those its safety refused as 192 +
bus, as the panda returns them); `sendcan`
-> the safety TX hook -> bus TX; `pandaStates` at 10 Hz. The safety is the panda firmware's own
code for the car's safety mode (car/panda_safety.py), with its heartbeat rules: controlsd's
carControl is the host's heartbeat (its `enabled` the engaged state), controls are dropped after
3 s of engaged-mismatch, and the panda goes SILENT after 5 s without one. As openpilot's pandad,
sendcan older than 1 s is dropped. In lockstep (--lockstep) it runs on the drive's clock: see
Pandad.run_lockstep.
"""
from __future__ import annotations

import argparse
import math
import operator
import sys
import time
from collections import deque

import zmq

from car.bus import DEFAULT_CAN, BusError, open_bus
from car.interface import DEFAULT_CAR, CarError, CarInterface
from car.panda_safety import PandaSafety, SafetyBuildError
from common.can import ECHO_BUS, REJECTED_BUS, Frame
from common.constants import LOCKSTEP_TIMEOUT
from msgs.cereal_can import can_frames
from msgs.messaging import PubMaster, drain_sock, new_message, poller, sub_sock
from runtime import graph
from runtime.lib.daemon import daemon_setup, fatal, mark_ready
from runtime.lib.frame_out import can_event
from runtime.lib.panda import STATES_NS, Panda

DAEMON = "pandad"
# frames taken off each bus channel per 10 ms tick at most, as 0.8.10's boardd reads at most
# RECV_SIZE (16 KiB: 1024 frames of 16 bytes) from the panda at a time: a flood cannot keep the
# loop from the host's commands
RX_PER_TICK = 1024
ARRIVAL = operator.itemgetter(3)  # of a received frame (address, dat, bus, when)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
  p = argparse.ArgumentParser(prog=DAEMON, description=__doc__)
  p.add_argument("--can", default=DEFAULT_CAN, help="socketcan:vcan0 | udp_multicast:GROUP | virtual:NAME")
  p.add_argument("--car", default=DEFAULT_CAR, help="opendbc platform whose safety configuration to enforce")
  p.add_argument("--lockstep", action="store_true", help="on the drive's clock, with its CAN from `can`: see run_lockstep")
  p.add_argument("--lockstep-timeout", type=float, default=LOCKSTEP_TIMEOUT, help="lockstep: s to wait for a step's sendcan")
  return p.parse_args(argv)


class Pandad:
  """The shell over the panda's logic (runtime/lib/panda.py): the bus, the sockets and the clock."""

  def __init__(self, args: argparse.Namespace):
    try:
      car = CarInterface(args.car)
      cfg = car.CP.safetyConfigs[0]
      safety = PandaSafety(cfg.safetyModel.raw, cfg.safetyParam)
    except (CarError, ValueError, SafetyBuildError) as e:
      fatal(DAEMON, str(e))
    try:
      self.bus = open_bus(args.can)
    except BusError as e:
      fatal(DAEMON, str(e))
    self.panda = Panda(safety, args.can)
    self.rx: deque = deque()
    self.sendcan = sub_sock("sendcan")
    self.heartbeat = sub_sock("carControl")
    self.pm = PubMaster(graph.pandad(args.lockstep).outputs)
    self.poller = poller([self.sendcan, self.heartbeat])

  def read_bus(self) -> None:
    """What the bus has for us, each frame with the time it arrived."""
    try:
      frames = self.bus.drain(RX_PER_TICK)
    except Exception as e:  # a bus error must not kill RX: count it (pandaDebug) and go on
      self.panda.rx_errors += 1
      if self.panda.rx_errors == 1:  # once: a failing bus fails every tick
        print(f"{DAEMON}: bus receive error: {e} (counted in pandaDebug.canRxErrs from now on)", file=sys.stderr)
      return
    self.rx.extend(frames)

  def send(self, frames: list[Frame], echo: bool) -> int:
    """Onto the bus; how many went."""
    sent = 0
    for address, dat, bus in frames:
      try:
        self.bus.send(address, dat, bus)
        self.panda.tx_count += 1
        sent += 1
        if echo:
          self.rx.append((address, dat, ECHO_BUS + bus, time.monotonic_ns()))  # the panda's TX echo
      except Exception as e:  # python-can raises CanError subclasses and OSError
        self.panda.send_errors += 1
        print(f"{DAEMON}: send failed: {e}", file=sys.stderr)
    return sent

  def drain_commands(self) -> tuple[list, list]:
    beats, bad_beats = drain_sock(self.heartbeat, "carControl")
    sends, bad_sends = drain_sock(self.sendcan, "sendcan")
    self.panda.malformed += bad_beats + bad_sends  # counted, dropped: never raised into the loop
    return beats, sends

  def handle_commands(self, beats: list, sends: list, now: int) -> None:
    """The host's heartbeat, then its commands through the safety onto the bus."""
    if beats:
      self.panda.heartbeat(beats[-1].carControl.enabled, now)
    for ev in sends:
      allowed, refused = self.panda.commands(ev, now)
      self.send(allowed, echo=True)
      self.rx.extend((a, d, REJECTED_BUS + bus, now) for a, d, bus in refused)  # as the panda returns them

  def publish_can(self) -> None:
    # in the order they happened, as the panda's one RX queue: bus frames of the tick and the echoes
    # of what was sent during it
    frames = list(self.rx)
    self.rx.clear()
    frames.sort(key=ARRIVAL)
    self.panda.receive(frames)
    msg = can_event([f[:3] for f in frames])
    self.pm.send("can", msg)
    times = new_message("canRecvTimes")
    times.logMonoTime = msg.logMonoTime  # names the can event it times
    times.canRecvTimes.recvMonoTime = list(map(ARRIVAL, frames))
    self.pm.send("canRecvTimes", times)

  def publish_step(self, step_ns: int, sent: int, refused: int) -> None:
    msg = new_message("pandaStep")
    msg.logMonoTime = step_ns
    msg.pandaStep.stepMonoTime, msg.pandaStep.sent, msg.pandaStep.refused = step_ns, sent, refused
    self.pm.send("pandaStep", msg)

  def publish_state(self, stamp: int | None = None) -> None:
    states, debug = new_message("pandaStates", 1), new_message("pandaDebug")
    if stamp is not None:
      states.logMonoTime = debug.logMonoTime = stamp
    self.panda.fill_state(states, debug)
    self.pm.send("pandaStates", states)
    self.pm.send("pandaDebug", debug)

  def run(self) -> None:
    """Live, as boardd: sendcan goes onto the bus as soon as it comes; the bus is read every 10 ms
    (boardd reads the panda's buffered CAN at 100 Hz) and published as that tick's `can`."""
    mark_ready(DAEMON)
    tick, interval = 0, 0.01
    next_tick = time.monotonic() + interval
    try:
      while True:
        # whole ms, rounded up: rounded down, the last millisecond before each tick spun in poll(0)
        if self.poller.poll(max(0, math.ceil((next_tick - time.monotonic()) * 1000))):
          self.handle_commands(*self.drain_commands(), time.monotonic_ns())
        if time.monotonic() >= next_tick:
          self.read_bus()
          self.publish_can()
          tick += 1
          if tick % 10 == 0:
            self.publish_state()
          next_tick = max(next_tick + interval, time.monotonic() - interval)
          self.panda.tick(time.monotonic_ns())
    finally:
      self.bus.close()

  def run_lockstep(self, timeout_s: float) -> None:
    """Lockstep: the drive's CAN comes from camerad's `can` (one per 10 ms of drive time), not the
    bus, and pandad's clock is the drive's. Each `can` goes through the RX hook, then the host's
    heartbeat and sendcan of that step (controlsd answers every `can`) through the TX hook and
    onto the bus, before the next `can`: the same inputs give the same verdicts and the same frames
    on the bus, whatever the machine's speed."""
    can_sock = sub_sock("can")
    self.poller.register(can_sock, zmq.POLLIN)
    cans, beats, sends = deque(), deque(), deque()
    step_ns: int | None = None  # the drive time of the `can` whose commands are awaited
    waiting_since, next_state_ns = 0.0, 0
    progressed = False
    mark_ready(DAEMON, self.pm, lockstep=True)
    try:
      while True:
        self.poller.poll(0 if progressed else 100)  # queued work goes on at once
        progressed = False
        events, bad = drain_sock(can_sock, "can")
        cans.extend(events)
        self.panda.malformed += bad
        b, s = self.drain_commands()
        beats.extend(b)
        sends.extend(s)
        if step_ns is not None:
          answered = bool(beats and sends and beats[-1].logMonoTime >= step_ns and sends[-1].logMonoTime >= step_ns)
          if not answered and time.monotonic() - waiting_since < timeout_s:
            continue
          if not answered:
            print(f"{DAEMON}: lockstep: no sendcan for the step at {step_ns / 1e9:.2f} s within {timeout_s} s",
                  file=sys.stderr)
          while beats and beats[0].logMonoTime <= step_ns:
            self.panda.heartbeat(beats.popleft().carControl.enabled, step_ns)
          sent = refused = 0
          while sends and sends[0].logMonoTime <= step_ns:
            allowed, denied = self.panda.commands(sends.popleft(), step_ns)
            sent, refused = sent + self.send(allowed, echo=False), refused + len(denied)
          self.publish_step(step_ns, sent, refused)
          step_ns, progressed = None, True
        if cans and step_ns is None:
          progressed = True
          ev = cans.popleft()
          step_ns, waiting_since = ev.logMonoTime, time.monotonic()
          self.panda.receive([(*f, step_ns) for f in can_frames(ev.can)])
          self.panda.tick(step_ns)
          if step_ns >= next_state_ns:
            self.publish_state(step_ns)
            next_state_ns = step_ns + STATES_NS
    finally:
      self.bus.close()


def main(argv: list[str] | None = None) -> int:
  daemon_setup(DAEMON, realtime=True)
  args = parse_args(argv)
  pandad = Pandad(args)
  if args.lockstep:
    pandad.run_lockstep(args.lockstep_timeout)
  else:
    pandad.run()
  return 0


if __name__ == "__main__":
  sys.exit(main())
