"""The panda's logic without sockets or a clock: what pandad does with each input, given the time
it happens at (ns on pandad's clock: monotonic live, the drive's in lockstep). pandad's step
(runtime/pandad.py) feeds it; so can a test, frame by frame."""
from __future__ import annotations

from typing import Any

from car.panda_safety import PandaSafety, sendcan_fresh
from common.can import CanFrame, is_echo
from msgs.cereal_can import can_frames
from msgs.schema import car

SAFETY_MODELS = {v: k for k, v in car.CarParams.SafetyModel.schema.enumerants.items()}  # number -> the schema's name
SAFETY_TICK_NS = 1_000_000_000  # the firmware's 1 Hz tick
STATES_NS = 100_000_000  # pandaStates at 10 Hz


class Panda:
  def __init__(self, safety: PandaSafety, spec: str):
    self.safety, self.spec = safety, spec
    self.rx_count = self.tx_count = self.send_errors = self.rx_errors = self.stale = self.malformed = 0
    self.next_tick_ns: int | None = None
    self.latest_ns = 0  # the latest time the firmware's timer was given

  def clock(self, now_ns: int) -> int:
    """The firmware's timer at `now_ns`, never behind a time it was given. pandad stamps a frame
    as it is drained, a moment after its step's own time was read. The 1 Hz tick would otherwise
    see the newest frame's age as 2^32 us less a little: lagging, and controls dropped."""
    self.latest_ns = max(self.latest_ns, now_ns)
    self.safety.set_timer(self.latest_ns / 1e9)
    return self.latest_ns

  def receive(self, frames: list[CanFrame]) -> None:
    """Frames read off the bus: the safety's RX hook, as the panda, on each frame's arrival
    (`t_ns`); the panda's own echoes (bus 128 + n) are not the car's."""
    car = [f for f in frames if not is_echo(f.bus)]
    self.safety.rx_batch([(f.address, f.dat, f.bus, f.t_ns / 1e9) for f in car])
    self.rx_count += len(car)
    self.latest_ns = max([self.latest_ns, *(f.t_ns for f in car)])

  def heartbeat(self, enabled: bool, now_ns: int) -> None:
    self.clock(now_ns)
    self.safety.heartbeat(enabled)
    self.safety.restore_mode()  # the host sets the car's mode again after a lost heartbeat

  def commands(self, sendcan: Any, now_ns: int) -> tuple[list[CanFrame], list[CanFrame]]:
    """The frames of one sendcan event that may go out now (fresh, and allowed by the TX hook),
    and those the TX hook refused."""
    self.clock(now_ns)
    if not sendcan_fresh(sendcan.logMonoTime, now_ns):
      self.stale += 1
      return [], []
    allowed, refused = [], []
    for frame in can_frames(sendcan.sendcan):
      (allowed if self.safety.tx(frame.address, frame.dat, frame.bus) else refused).append(frame)
    return allowed, refused

  def tick(self, now_ns: int) -> None:
    """The firmware's 1 Hz safety work, on a fixed schedule from the first call."""
    now_ns = self.clock(now_ns)  # never behind a frame: the RX checks measure from their last one
    if self.next_tick_ns is None:
      self.next_tick_ns = now_ns + SAFETY_TICK_NS
    while now_ns >= self.next_tick_ns:
      self.safety.tick_1hz()
      self.next_tick_ns += SAFETY_TICK_NS

  def fill_state(self, states: Any, debug: Any) -> None:
    """pandaStates[0] (cereal's fields) and pandaDebug (ours) from the firmware's state."""
    s = self.safety
    ps = states.pandaStates[0]
    ps.controlsAllowed, ps.safetyModel, ps.safetyParam = s.controls_allowed, SAFETY_MODELS[s.safety_mode], s.param
    ps.safetyRxChecksInvalid, ps.heartbeatLost = s.rx_checks_invalid, s.heartbeat_lost
    ps.safetyTxBlocked, ps.safetyRxInvalid = sum(s.blocked.values()), s.rx_invalid
    d = debug.pandaDebug
    d.rxCount, d.txCount, d.canSendErrs, d.canRxErrs = self.rx_count, self.tx_count, self.send_errors, self.rx_errors
    d.sendcanStale, d.busChannel, d.blockedAddresses = self.stale, self.spec, sorted(s.blocked)
    d.relayMalfunction, d.heartbeatEngagedMismatches = s.relay_malfunction, s.lib.dp_heartbeat_engaged_mismatches()
    d.malformedMessages = self.malformed
