"""The panda's real safety code: the pinned opendbc's `opendbc/safety` C sources (what the panda
firmware compiles), built by car/safety_library.py, driven through `car/panda_safety.c`'s entry
points.

Around it, what the firmware's main loop does and opendbc's safety code does not (board/main.c,
1 Hz): the heartbeat counter, `controls_allowed` dropped after 3 ticks of engaged-mismatch with
the host's heartbeat, SILENT mode once no heartbeat came for HEARTBEAT_IGNITION_CNT_ON seconds,
and the safety tick. One PandaSafety per process: the library holds the panda's globals.
"""
from __future__ import annotations

import ctypes
from collections import Counter

from car.safety_library import SafetyBuildError, load

__all__ = ["PandaSafety", "SafetyBuildError", "sendcan_fresh"]

SAFETY_SILENT, SAFETY_NOOUTPUT = 0, 19
HEARTBEAT_IGNITION_CNT_ON = 5  # s without a heartbeat before SILENT, ignition on (board/main.c)
HEARTBEAT_ENGAGED_MISMATCHES = 3  # 1 Hz ticks with controls allowed but the host not engaged
SENDCAN_MAX_AGE = 1.0  # s: openpilot's pandad drops older sendcan (host side)


def sendcan_fresh(log_mono_ns: int, now_ns: int) -> bool:
  """openpilot's pandad sends a sendcan at most SENDCAN_MAX_AGE after it was published."""
  return now_ns - log_mono_ns <= SENDCAN_MAX_AGE * 1e9


def timer_us(now_s: float) -> int:
  """The panda's 32-bit microsecond timer at `now_s` (it wraps, as the firmware's)."""
  return int(now_s * 1e6) & 0xFFFFFFFF


def _fits(dat: bytes, bus: int) -> bool:
  """A length and a bus a CAN frame can have: the library takes both as bytes, so a longer frame
  would reach it cut to its length modulo 256 (a 264-byte frame as an 8-byte one)."""
  return len(dat) <= 64 and 0 <= bus <= 7


def _buf(dat: bytes):
  return (ctypes.c_uint8 * max(len(dat), 1)).from_buffer_copy(dat or b"\0")


def _firmware_state(function: str, kind: type) -> property:
  """A read-only attribute that calls the safety library's `function` (a getter of its globals)."""
  return property(lambda self: kind(getattr(self.lib, function)()))


class PandaSafety:
  """The panda's safety state machine for one car: `set_timer` with the caller's clock before
  each call, `rx` every frame read off the bus, `tx` every frame before it is sent, `heartbeat`
  on every heartbeat from the host, `tick_1hz` once a second."""

  def __init__(self, mode: int, param: int, lib: ctypes.CDLL | None = None):
    self.lib = lib or load()
    self.mode, self.param = mode, param
    self.blocked: Counter[int] = Counter()  # address -> TX frames refused
    self.rx_invalid = 0
    self.heartbeat_counter = 0
    self.heartbeat_engaged = False
    self.heartbeat_lost = False
    if self.lib.dp_set_safety_hooks(mode, param) != 0:
      raise ValueError(f"the panda firmware has no safety mode {mode} (param {param})")

  def set_timer(self, now_s: float) -> None:
    self.lib.dp_set_timer(timer_us(now_s))

  def rx(self, address: int, dat: bytes, bus: int) -> bool:
    valid = _fits(dat, bus) and bool(self.lib.dp_rx(address, bus, _buf(dat), len(dat)))
    self.rx_invalid += not valid
    return valid

  def rx_batch(self, frames: list[tuple[int, bytes, int, float]]) -> int:
    """`rx` of each (address, dat, bus, time in s) in order, each after `set_timer` of its time,
    in one call into the library; how many were invalid."""
    n = len(frames)
    if n == 0:
      return 0
    addresses, dats, buses, times = zip(*frames, strict=True)
    u32 = ctypes.c_uint32 * n
    invalid = self.lib.dp_rx_batch(n, u32(*addresses), u32(*buses), _buf(b"".join(dats)), u32(*map(len, dats)),
                                   u32(*map(timer_us, times)))
    self.rx_invalid += invalid
    return invalid

  def tx(self, address: int, dat: bytes, bus: int) -> bool:
    allowed = _fits(dat, bus) and bool(self.lib.dp_tx(address, bus, _buf(dat), len(dat)))
    if not allowed:
      self.blocked[address] += 1
    return allowed

  def heartbeat(self, engaged: bool) -> None:
    """The host's heartbeat (openpilot's pandad sends one with the engaged state)."""
    self.heartbeat_counter = 0
    self.heartbeat_engaged = engaged
    self.heartbeat_lost = False

  def tick_1hz(self) -> None:
    """board/main.c's 1 Hz safety work, in its order."""
    self.heartbeat_counter += 1
    if self.controls_allowed and not self.heartbeat_engaged:
      mismatches = self.lib.dp_heartbeat_engaged_mismatches() + 1
      self.lib.dp_set_heartbeat_engaged_mismatches(mismatches)
      if mismatches >= HEARTBEAT_ENGAGED_MISMATCHES:
        self.lib.dp_set_controls_allowed(False)
    else:
      self.lib.dp_set_heartbeat_engaged_mismatches(0)
    if self.heartbeat_counter >= HEARTBEAT_IGNITION_CNT_ON and self.safety_mode not in (SAFETY_SILENT, SAFETY_NOOUTPUT):
      self.heartbeat_lost, self.heartbeat_engaged = True, False
      self.lib.dp_set_safety_hooks(SAFETY_SILENT, 0)
    self.lib.dp_tick()

  def restore_mode(self) -> None:
    """After a lost heartbeat the host sets the car's mode again once heartbeats are back."""
    if self.safety_mode == SAFETY_SILENT and self.mode != SAFETY_SILENT:
      self.lib.dp_set_safety_hooks(self.mode, self.param)

  # the firmware's own state, read from the library each time
  controls_allowed = _firmware_state("dp_controls_allowed", bool)
  relay_malfunction = _firmware_state("dp_relay_malfunction", bool)
  rx_checks_invalid = _firmware_state("dp_rx_checks_invalid", bool)
  safety_mode = _firmware_state("dp_safety_mode", int)
