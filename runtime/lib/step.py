"""One step, two drivers (DESIGN.md). A daemon's logic is a step: its ports (runtime/graph.py),
its state, and `step(events, now_ns)`, which returns the messages to publish. A step owns no
socket, reads no clock and never asks whether it runs live or in lockstep. The drivers feed it:

- live: whatever came, at the monotonic clock's now; between inputs it is woken at its own
  deadline (a wait it started, a tick);
- lockstep: each input at its drive time, its logMonoTime. Two publishers' messages may arrive in
  either order, so a step can be given an earlier time than the last: its outputs must depend on
  what it was given, not on when.

A step's messages are stamped by it (logMonoTime), or left at 0 for the driver to stamp: live
as they go out, in lockstep at the drive time of the inputs they answer.

A step's deadline passes only in a step given no input. Live, the driver gives one as soon as the
deadline is past. In lockstep, only once the deadline has stood for the lockstep timeout on the
wall clock: the input it waits for is not coming (its process died), so the drive goes on
without it, at the deadline's drive time. So a later input that came first never ends a wait.

Two kinds of step have drivers of their own: a ticked step (controlsd: live on a rate, in
lockstep on an input), and a drive's source (camerad: in lockstep its deadlines pass at once, as
soon as what it sent is answered), which ends when it is finished.
"""
from __future__ import annotations

import argparse
import sys
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from itertools import groupby
from typing import Any, Protocol

from common.constants import LOCKSTEP_TIMEOUT
from msgs.messaging import MalformedMessage, PubMaster, close_with_drain, decode_event, drain_sock_raw, sub_sock_of
from runtime.graph import Ports, readers_arg
from runtime.lib.frame_schedule import SCHEDULES
from runtime.lib.ratekeeper import Ratekeeper

Message = tuple[str, Any]  # (service, the message builder)
IDLE_MS = 100  # the longest a driver waits without looking at its step's deadline


class Step(Protocol):
  ports: Ports
  malformed: int  # its inputs' malformed messages: the driver keeps it at their count

  def step(self, events: list[Any], now_ns: int) -> Iterable[Message]: ...

  def deadline_ns(self) -> int | None:
    """When, on the step's clock, it must step again though nothing came (None: only on input).
    The drivers then give it no events: only such a step ends a wait."""
    ...


class Inputs:
  """A step's inputs on one SUB socket: one poll and one drain a wake-up, the order of arrival
  kept across services. A malformed message, or one of a service not declared, is counted and
  dropped.

  `wakes`, when given, names the inputs a wait ends for. The others come on a second socket that
  is never polled: what came there is drained at every wake-up, after the first socket's. A live
  daemon then wakes once for a burst it acts on together (controlsd's CAN at its tick), and the
  work runs in one wake-up while the caches are warm."""

  def __init__(self, ports: Ports, wakes: Iterable[str] | None = None):
    self.services = frozenset(ports.inputs)
    waking = self.services if wakes is None else self.services & frozenset(wakes)
    self.sock = sub_sock_of(s for s in ports.inputs if s in waking)
    self.queued = sub_sock_of(rest) if (rest := [s for s in ports.inputs if s not in waking]) else None
    self.malformed = 0

  def receive(self, timeout_ms: int) -> list[Any]:
    frames = drain_sock_raw(self.sock) if self.sock.poll(timeout_ms) else []
    if self.queued is not None:
      frames += drain_sock_raw(self.queued)
    events = []
    for dat in frames:
      try:
        ev = decode_event(dat)
      except MalformedMessage:
        self.malformed += 1
        continue
      if ev.which() in self.services:
        events.append(ev)
      else:
        self.malformed += 1
    return events


def publish(pm: PubMaster, messages: Iterable[Message], stamp_ns: int = 0) -> None:
  """Send a step's messages, each as soon as the step made it (a tick's commands before the rest
  are made); the ones it left unstamped (logMonoTime 0) get `stamp_ns`, one time for all of them."""
  for service, msg in messages:
    if msg.logMonoTime == 0:
      msg.logMonoTime = stamp_ns
    pm.send(service, msg)


def at_their_times(events: Iterable[Any]) -> Iterator[tuple[int, list[Any]]]:
  """Events grouped by logMonoTime, in time order: in lockstep each input is stepped at its own
  drive time, even when another publisher's later one came first."""
  ordered = sorted(events, key=lambda e: e.logMonoTime)
  return ((t, list(same)) for t, same in groupby(ordered, key=lambda e: e.logMonoTime))


def add_driver_arguments(p: argparse.ArgumentParser, lockstep: str, waits_for: str) -> None:
  """The drivers' two options, alike for every daemon: which driver (`lockstep` says what it means
  for this one) and how long a lockstep wait lasts (`waits_for`: for what)."""
  p.add_argument("--lockstep", action="store_true", help=f"the lockstep driver: {lockstep}")
  p.add_argument("--lockstep-timeout", type=float, default=LOCKSTEP_TIMEOUT, help=f"lockstep: s to wait for {waits_for}")


def add_source_arguments(p: argparse.ArgumentParser, schedule: str) -> None:
  """A drive source's options, alike for camerad and the simulator: the start handshake, the
  readers it waits for, the answers it reads and which frames it offers (`schedule`: its default)."""
  p.add_argument("--sync-file", default=None, help="start handshake with the manager: say ready, then start at the "
                 "monotonic ns written into this file (shared by every drive process)")
  p.add_argument("--readers", type=readers_arg, default="roadCameraBuffer=1,can=1", metavar="SERVICE=N,...",
                 help="how many readers of each output to wait for before the first frame (the process table's)")
  p.add_argument("--wait-subscriber", type=float, default=10.0, help="s to wait for those readers")
  p.add_argument("--model-outputs", default="modelV2", help="the models' output services it reads (comma-separated; "
                 "the process table's): lockstep lets frame N+1 go once each has answered frame N; `paired` offers "
                 "a frame once each has answered the last one offered")
  p.add_argument("--schedule", choices=SCHEDULES, default=schedule, help="realtime: which frames the models are offered")


def run_live(step: Step, inputs: Inputs, pm: PubMaster, clock: Callable[[], int] = time.monotonic_ns,
             finished: Callable[[], bool] = lambda: False) -> None:
  while not finished():
    deadline = step.deadline_ns()
    timeout_ms = IDLE_MS if deadline is None else min(IDLE_MS, max(0, (deadline - clock()) // 1_000_000))
    events = inputs.receive(timeout_ms)  # whole ms, rounded down: the rest is slept below
    step.malformed = inputs.malformed
    if events:
      out = step.step(events, clock())
      publish(pm, out, clock())  # as they go out: a model's run is in its outputs' time
    if (deadline := step.deadline_ns()) is None:
      continue
    if 0 < (left := deadline - clock()) < 1_000_000:
      time.sleep(left / 1e9)  # the sub-millisecond rest before the deadline (poll waits whole ms)
    if deadline <= (now := clock()):
      out = step.step([], now)
      publish(pm, out, clock())


def run_lockstep(step: Step, inputs: Inputs, pm: PubMaster, timeout_s: float) -> None:
  waiting: tuple[int | None, float] = (None, 0.0)  # the step's deadline, and since when (wall clock) it stands
  while True:
    events = inputs.receive(IDLE_MS)
    step.malformed = inputs.malformed
    if events:
      for stamp, same_time in at_their_times(events):
        publish(pm, step.step(same_time, stamp), stamp)
    deadline = step.deadline_ns()
    if deadline != waiting[0]:
      waiting = (deadline, time.monotonic())
    elif deadline is not None and time.monotonic() - waiting[1] > timeout_s:
      publish(pm, step.step([], deadline), deadline)
      waiting = (None, 0.0)


def drive(step: Step, inputs: Inputs, pm: PubMaster, lockstep: bool, timeout_s: float) -> None:
  """Feed the step its inputs, live or in lockstep, and publish what it answers. The inputs are
  subscribed before the daemon says it is ready, so that nothing sent after is lost."""
  if lockstep:
    run_lockstep(step, inputs, pm, timeout_s)
  else:
    run_live(step, inputs, pm)


class TickedStep(Step, Protocol):
  """A step that also runs on ticks (controlsd): live `rate_hz` on the monotonic clock, a `pulls`
  input running the tick at once; in lockstep each `tick_on` input is a tick at its drive time,
  once nothing it is `waiting_for` is missing. Its inputs are taken by `step` as they come."""
  rate_hz: float
  tick_on: str
  pulls: frozenset[str]

  def tick(self, now_ns: int, lag_s: float, stamp: Callable[[], int]) -> Iterable[Message]: ...

  def waiting_for(self, t_ns: int) -> list[Any]: ...

  def give_up(self, t_ns: int) -> None: ...


def ticked_inputs(step: TickedStep, lockstep: bool) -> Inputs:
  """A ticked step's inputs. Live, only what `pulls` the tick ends a wait: the rest waits in its
  socket and is taken at the tick, in the same wake-up. In lockstep every input ends one, for the
  driver steps each at its own time."""
  return Inputs(step.ports, wakes=None if lockstep else step.pulls)


def run_live_ticked(step: TickedStep, inputs: Inputs, pm: PubMaster, lead_s: float) -> None:
  rk = Ratekeeper(step.rate_hz)

  def take(timeout_ms: int) -> bool:
    """The inputs that came within timeout_ms; True when one of them pulls the tick."""
    events = inputs.receive(timeout_ms)
    if events:
      step.step(events, time.monotonic_ns())
    return any(e.which() in step.pulls for e in events)

  def wait(seconds: float) -> bool:
    """Until the next tick, taking the inputs as they come; True when one pulls the tick."""
    deadline = time.monotonic() + seconds
    while (left := deadline - time.monotonic()) > 0:
      if left < 1e-3:
        time.sleep(left)  # rate keeping: the sub-millisecond rest of the tick (poll waits whole ms)
        break
      if take(int(left * 1e3)):
        return True
    return False

  while True:
    take(0)  # what came since the wait ended
    step.malformed = inputs.malformed
    publish(pm, step.tick(time.monotonic_ns(), rk.lag, time.monotonic_ns))
    rk.keep_time(wait, lead_s)


def run_lockstep_ticked(step: TickedStep, inputs: Inputs, pm: PubMaster, timeout_s: float, name: str) -> None:
  ticks: deque = deque()

  def take(timeout_ms: int) -> None:
    """The inputs that came: each at its drive time, the ticks queued in their order."""
    events = inputs.receive(timeout_ms)
    for stamp, same_time in at_their_times(e for e in events if e.which() != step.tick_on):
      step.step(same_time, stamp)
    ticks.extend(e for e in events if e.which() == step.tick_on)

  while True:
    take(0 if ticks else IDLE_MS)
    if not ticks:
      continue
    ev = ticks.popleft()
    t = ev.logMonoTime
    deadline = time.monotonic() + timeout_s
    while missing := step.waiting_for(t):  # a handshake: what is due by this tick comes first
      if time.monotonic() > deadline:
        print(f"{name}: lockstep: {missing} not in for the tick at {t / 1e9:.2f} s within {timeout_s} s",
              file=sys.stderr, flush=True)
        step.give_up(t)
        break
      take(10)
    step.step([ev], t)
    step.malformed = inputs.malformed
    publish(pm, step.tick(t, 0.0, lambda stamp=t: stamp))


def drive_ticked(daemon: str, step: TickedStep, inputs: Inputs, pm: PubMaster, lockstep: bool, timeout_s: float,
                 lead_s: float) -> None:
  """A ticked step's drivers: live on the rate, lockstep on its tick input."""
  if lockstep:
    run_lockstep_ticked(step, inputs, pm, timeout_s, daemon)
  else:
    run_live_ticked(step, inputs, pm, lead_s)


class SourceStep(Step, Protocol):
  """A drive's source (camerad): it steps at its own deadlines (a frame, a batch of logged CAN)
  until it is `finished`. Live at each deadline on the monotonic clock; in lockstep at each
  deadline's drive time at once, but only once nothing it is `waiting_for` (the answers to what
  it sent) is missing, or the wait for them was given up."""
  finished: bool

  def waiting_for(self) -> list[str]: ...

  def give_up(self) -> None: ...


def run_lockstep_source(step: SourceStep, inputs: Inputs, pm: PubMaster, timeout_s: float, name: str) -> None:
  def take(timeout_ms: int) -> None:
    events = inputs.receive(timeout_ms)
    step.malformed = inputs.malformed
    for stamp, same_time in at_their_times(events):
      publish(pm, step.step(same_time, stamp), stamp)

  while not step.finished:
    deadline = time.monotonic() + timeout_s
    while missing := step.waiting_for():  # a handshake: what it sent is answered first
      if time.monotonic() > deadline:
        print(f"{name}: lockstep: no {', '.join(missing)} within {timeout_s} s", file=sys.stderr, flush=True)
        step.give_up()
        break
      take(10)
    if (t := step.deadline_ns()) is not None:
      publish(pm, step.step([], t), t)


def drive_source(daemon: str, step: SourceStep, inputs: Inputs, pm: PubMaster, lockstep: bool, timeout_s: float) -> None:
  """A source's drivers: live on the monotonic clock, lockstep on the answers; both until it is
  finished. Its last messages (the drive's end) are then drained before it exits."""
  if lockstep:
    run_lockstep_source(step, inputs, pm, timeout_s, daemon)
  else:
    run_live(step, inputs, pm, finished=lambda: step.finished)
  close_with_drain(timeout_s)


@dataclass(frozen=True)
class DriveClock:
  """A drive's time (s) on its source's step clock (ns). In lockstep the step clock is the drive's
  own, so every stamp is drive time. Live it starts where the start handshake put the drive's
  time `t0`, and runs at the replay's `speed`."""
  t0: float
  start_ns: int
  speed: float
  live: bool

  def ns(self, t: float) -> int:
    return self.start_ns + int((t - self.t0) / self.speed * 1e9) if self.live else int(round(t * 1e9))

  def at_ns(self, drive_ns: int) -> int:
    """ns, as `ns`, of a drive time already in ns (a CAN frame's)."""
    return self.start_ns + int((drive_ns - round(self.t0 * 1e9)) / self.speed) if self.live else drive_ns

  def readout_ns(self, sof_ns: int) -> int | None:
    """A frame's EOF: live the moment its copy into the ring completes (None: the ring's clock
    says); on the drive's clock it ends as it starts (a fixed readout would shift every time alike)."""
    return None if self.live else sof_ns

