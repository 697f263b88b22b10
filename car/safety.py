"""The panda's Toyota safety model, in Python: what may go out on the bus, as the firmware decides.

Written from the firmware's rules (opendbc/safety/modes/toyota.h and lateral.h; the numbers are
theirs): allowed TX addresses only; controls allowed on the rising edge of the PCM's cruise, lost
on cruise off, a gas press or a brake press; steering torque within 1500, ramping at most 15 up /
25 down a frame, within 350 of the torque the EPS measures, and 450 per 250 ms; acceleration in
[-3.5, 2.0] m/s^2 and 0 unless controls are allowed; no AEB and no LTA actuation.
dualpilot adds the shim's own rules: a heartbeat from controlsd, and `sendcan` older than 1 s dropped.
"""
from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass, field

# (address, bus, length) the firmware lets through
BASE_TX = {(0x191, 0, 8), (0x412, 0, 8), (0x1D2, 0, 8)}  # LTA, LKAS HUD, PCM cancel
COMMON_TX = BASE_TX | {(0x2E4, 0, 5), (0x343, 0, 8)}  # LKA torque, ACC (cancel only on stock long)
LONG_TX = COMMON_TX | {
  (0x283, 0, 7), (0x2E6, 0, 8), (0x2E7, 0, 8), (0x33E, 0, 7), (0x344, 0, 8), (0x365, 0, 7), (0x366, 0, 7), (0x4CB, 0, 8),
  (0x128, 1, 6), (0x141, 1, 4), (0x160, 1, 8), (0x161, 1, 7), (0x470, 1, 4), (0x411, 0, 8), (0x750, 0, 8),
}

PARAM_OFFSET = 8
PARAM_ALT_BRAKE = 1 << PARAM_OFFSET
PARAM_STOCK_LONGITUDINAL = 2 << PARAM_OFFSET
PARAM_LTA = 4 << PARAM_OFFSET

MAX_TORQUE = 1500
MAX_RATE_UP, MAX_RATE_DOWN = 15, 25
MAX_TORQUE_ERROR = 350
MAX_RT_DELTA, RT_INTERVAL = 450, 0.25
MIN_VALID_REQUEST_FRAMES, MAX_INVALID_REQUEST_FRAMES, MIN_VALID_REQUEST_RT_INTERVAL = 17, 1, 0.162
MAX_ACCEL, MIN_ACCEL = 2000, -3500  # m/s^2 * 1000, as ACC_CONTROL carries it
SAMPLES = 6

HEARTBEAT_TIMEOUT = 0.08  # s without a carControl from controlsd before TX stops
SENDCAN_MAX_AGE = 1.0     # s


def to_signed(v: int, bits: int) -> int:
  return v - (1 << bits) if v & (1 << (bits - 1)) else v


def get_bit(dat: bytes, bit: int) -> bool:
  return bool((dat[bit // 8] >> (bit % 8)) & 1) if bit // 8 < len(dat) else False


@dataclass
class Sample:
  values: deque = field(default_factory=lambda: deque([0], maxlen=SAMPLES))

  def update(self, v: int) -> None:
    self.values.append(v)

  @property
  def min(self) -> int:
    return min(self.values) - 1  # the firmware widens by 1 for rounding

  @property
  def max(self) -> int:
    return max(self.values) + 1


@dataclass
class ToyotaSafety:
  param: int = 0
  controls_allowed: bool = False
  cruise_engaged_prev: bool = False
  gas_pressed_prev: bool = False
  brake_pressed_prev: bool = False
  vehicle_moving: bool = False
  torque_meas: Sample = field(default_factory=Sample)
  desired_torque_last: int = 0
  rt_torque_last: int = 0
  ts_rt_last: float = 0.0
  valid_steer_req_count: int = 0
  invalid_steer_req_count: int = 0
  ts_steer_req_mismatch_last: float = -1e9
  last_heartbeat: float = -1e9
  blocked: Counter = field(default_factory=Counter)  # address -> frames refused
  rx_invalid: int = 0

  @property
  def name(self) -> str:
    return "toyota"

  @property
  def stock_long(self) -> bool:
    return bool(self.param & PARAM_STOCK_LONGITUDINAL)

  @property
  def lta(self) -> bool:
    return bool(self.param & PARAM_LTA)

  @property
  def eps_factor(self) -> int:
    return (self.param & ((1 << PARAM_OFFSET) - 1)) or 100

  @property
  def tx_allowed(self) -> set[tuple[int, int, int]]:
    return COMMON_TX if self.stock_long else LONG_TX

  # --- rx ---

  def rx(self, address: int, dat: bytes, bus: int) -> None:
    if bus != 0:
      return
    if address == 0x260 and len(dat) >= 7:  # STEER_TORQUE_SENSOR: EPS torque
      self.torque_meas.update(to_signed((dat[5] << 8) | dat[6], 16) * self.eps_factor // 100)
    elif address == 0x1D2 and len(dat) >= 1:  # PCM_CRUISE
      engaged = get_bit(dat, 5)
      if engaged and not self.cruise_engaged_prev:
        self.controls_allowed = True
      if not engaged:
        self.controls_allowed = False
      self.cruise_engaged_prev = engaged
      gas = not get_bit(dat, 4)  # GAS_RELEASED
      if gas and not self.gas_pressed_prev:
        self.controls_allowed = False
      self.gas_pressed_prev = gas
    elif (address == 0x224 and self.param & PARAM_ALT_BRAKE) or (address == 0x226 and not self.param & PARAM_ALT_BRAKE):
      brake = get_bit(dat, 5 if address == 0x224 else 37)
      if brake and (not self.brake_pressed_prev or self.vehicle_moving):
        self.controls_allowed = False
      self.brake_pressed_prev = brake
    elif address == 0xAA and len(dat) >= 8:  # WHEEL_SPEEDS
      self.vehicle_moving = sum(((dat[i] << 8) | dat[i + 1]) - 6767 for i in range(0, 8, 2)) != 0

  # --- heartbeat ---

  def heartbeat(self, now: float) -> None:
    self.last_heartbeat = now

  def heartbeat_ok(self, now: float) -> bool:
    return now - self.last_heartbeat < HEARTBEAT_TIMEOUT

  # --- tx ---

  def tx(self, address: int, dat: bytes, bus: int, now: float) -> bool:
    """May this frame go out? Refusals are counted by address."""
    ok = self.heartbeat_ok(now) and (address, bus, len(dat)) in self.tx_allowed and self._tx_hook(address, dat, bus, now)
    if not ok:
      self.blocked[address] += 1
    return ok

  def _tx_hook(self, address: int, dat: bytes, bus: int, now: float) -> bool:
    if bus != 0:
      return True
    if address == 0x343:  # ACC_CONTROL
      accel = to_signed((dat[0] << 8) | dat[1], 16)
      violation = not self.controls_allowed and accel != 0 or not (MIN_ACCEL <= accel <= MAX_ACCEL)
      if self.stock_long:
        violation |= not get_bit(dat, 24) or accel != 0  # only a cancel request, with no accel
      return not violation
    if address == 0x283:  # PRE_COLLISION: AEB never actuates from here
      return not any(dat[:6])
    if address == 0x191:  # STEERING_LTA
      if not self.lta:
        return not (get_bit(dat, 0) or get_bit(dat, 25) or to_signed((dat[1] << 8) | dat[2], 16) or dat[5])
      return False  # LTA angle control is not emulated: refuse its actuation
    if address == 0x2E4:  # STEERING_LKA
      torque = to_signed((dat[1] << 8) | dat[2], 16)
      return not self._torque_violation(torque, get_bit(dat, 0), now)
    if address == 0x750:  # UDS: only tester present to the radar
      return dat == b"\x0f\x02\x3e\x00\x00\x00\x00\x00"
    return True

  def _torque_violation(self, torque: int, steer_req: bool, now: float) -> bool:
    violation = False
    if self.controls_allowed:
      violation |= not (-MAX_TORQUE <= torque <= MAX_TORQUE)
      violation |= self._dist_to_meas_violation(torque)
      self.desired_torque_last = torque
      rt_last = self.rt_torque_last
      violation |= not (min(rt_last, 0) - MAX_RT_DELTA <= torque <= max(rt_last, 0) + MAX_RT_DELTA)
      if now - self.ts_rt_last > RT_INTERVAL:
        self.rt_torque_last, self.ts_rt_last = torque, now
    elif torque != 0:
      violation = True
    if not steer_req and torque != 0:  # cutting the request while torque stays: tolerated rarely
      if self.invalid_steer_req_count == 0:
        violation |= self.valid_steer_req_count < MIN_VALID_REQUEST_FRAMES
        violation |= now - self.ts_steer_req_mismatch_last < MIN_VALID_REQUEST_RT_INTERVAL
      else:
        violation |= self.invalid_steer_req_count >= MAX_INVALID_REQUEST_FRAMES
      self.valid_steer_req_count = 0
      self.ts_steer_req_mismatch_last = now
      self.invalid_steer_req_count = min(self.invalid_steer_req_count + 1, MAX_INVALID_REQUEST_FRAMES)
    else:
      self.valid_steer_req_count = min(self.valid_steer_req_count + 1, MIN_VALID_REQUEST_FRAMES)
      self.invalid_steer_req_count = 0
    if violation or not self.controls_allowed:
      self.desired_torque_last = self.rt_torque_last = 0
      self.ts_rt_last = now
    return violation

  def _dist_to_meas_violation(self, torque: int) -> bool:
    """The firmware's dist_to_meas_check: ramp limits, and no more than 350 beyond the EPS."""
    last, meas = self.desired_torque_last, self.torque_meas
    highest = min(max(last, 0) + MAX_RATE_UP, max(last - MAX_RATE_DOWN, max(meas.max, 0) + MAX_TORQUE_ERROR))
    lowest = max(min(last, 0) - MAX_RATE_UP, min(last + MAX_RATE_DOWN, min(meas.min, 0) - MAX_TORQUE_ERROR))
    return not (lowest <= torque <= highest)


def safety_for(safety_model: str, param: int) -> ToyotaSafety:
  if safety_model != "toyota":
    raise ValueError(f"safety model {safety_model!r} is not emulated (only toyota); all TX would be blocked")
  return ToyotaSafety(param=param)
