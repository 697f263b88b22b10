"""The car interface on opendbc: CAN -> CarState, CarControl -> CAN frames, vehicle parameters.

Wraps opendbc's own CarInterface (commaai's DBCs, CAN parser and packer, car controllers); no
DBC parsing is written here. CAN travels as (address, data, bus) tuples.
"""
from __future__ import annotations

import os
import sys

from opendbc.can.dbc import DBC
from opendbc.car import CanData, gen_empty_fingerprint, structs
from opendbc.car.car_helpers import interfaces
from opendbc.car.carlog import carlog

from common.can import CanFrame

# opendbc's parser warns about every message during the first second of a replay; LOGPRINT=INFO shows them
carlog.setLevel(os.environ.get("LOGPRINT", "ERROR").upper())

DEFAULT_CAR = "LEXUS_ES_TSS2"  # the paper's test car
FINGERPRINT_S = 1.0  # s of traffic after which a message never seen is taken as absent from this car's bus

CarControl = structs.CarControl    # what controlsd asks of the car, built once a step (opendbc's: cereal's fields)


class CarError(Exception):
  pass


class CarInterface:
  def __init__(self, name: str = DEFAULT_CAR):
    if name not in interfaces:
      toyotas = ", ".join(sorted(n for n in interfaces if n.startswith(("TOYOTA_", "LEXUS_")))[:8])
      raise CarError(f"unknown car {name!r}: use an opendbc platform name, e.g. {toyotas}, ...")
    ci_class = interfaces[name]
    self.name = name
    self.CP = ci_class.get_params(name, gen_empty_fingerprint(), [], alpha_long=False, is_release=False, docs=False)
    self.ci = ci_class(self.CP)
    self.dbc_names = {cp.bus: cp.dbc_name for cp in self.ci.can_parsers.values()}
    self._sizes = {bus: {m.address: m.size for m in DBC(dbc).msgs.values()} for bus, dbc in self.dbc_names.items()}
    self.first_nanos: int | None = None
    self.absent: list[str] = []
    self._fingerprinted = False
    self.state: structs.CarState = structs.CarState()

  @property
  def safety_model(self) -> str:
    return str(self.CP.safetyConfigs[0].safetyModel)

  def frame_size(self, address: int, bus: int = 0) -> int | None:
    return self._sizes.get(bus, self._sizes.get(0, {})).get(address)

  def pad(self, address: int, dat: bytes, bus: int = 0) -> bytes:
    """Logs that strip trailing zero bytes (comma2k19's |S8 arrays) get their DBC length back."""
    size = self.frame_size(address, bus)
    return dat.ljust(size, b"\0") if size and len(dat) < size else dat

  def update(self, nanos: int, frames: list[CanFrame]) -> structs.CarState:
    if self.first_nanos is None and frames:
      self.first_nanos = nanos
    cs = self.ci.update([(nanos, can_data(frames))])
    if not self._fingerprinted and self.first_nanos is not None and nanos - self.first_nanos > FINGERPRINT_S * 1e9:
      self._mark_absent()
      cs = self.ci.update([(nanos, [])])  # re-judge validity without the absent messages
    self.state = cs
    return cs

  def _mark_absent(self) -> None:
    """Like a fingerprint: a message this car never sent in the first second is not expected
    later (comma2k19 logged no camera bus, and its openpilot sent some frames the stock ECUs
    send on a car without it). A message that was seen and then stops still fails validity."""
    self._fingerprinted = True
    for parser in self.ci.can_parsers.values():
      for state in parser.message_states.values():
        if not state.timestamps and not state.ignore_alive:
          state.ignore_alive = True
          self.absent.append(f"{state.name}@bus{parser.bus}")
    if self.absent:
      print(f"car: {self.name}: not on this bus, not required: {', '.join(self.absent)}", file=sys.stderr)

  def apply(self, cc: CarControl, nanos: int) -> tuple[structs.CarControl.Actuators, list[CanFrame]]:
    """controlsd's CarControl (opendbc's, built once per step) -> the car controller's applied
    actuators and CAN frames."""
    actuators_out, sends = self.ci.apply(cc.as_reader(), nanos)
    return actuators_out, [CanFrame(int(a), bytes(d), int(b)) for a, d, b in sends]


def can_data(frames: list[CanFrame]) -> list[CanData]:
  """Frames as opendbc's parsers take them (its CanData has no time: the batch has one)."""
  return [CanData(f.address, f.dat, f.bus) for f in frames]


def fill_car_state(out, cs: structs.CarState) -> None:
  """opendbc's CarState -> our carState payload (cereal's field names)."""
  out.vEgo, out.aEgo, out.vEgoRaw, out.yawRate, out.standstill = cs.vEgo, cs.aEgo, cs.vEgoRaw, cs.yawRate, cs.standstill
  out.steeringAngleDeg, out.steeringRateDeg = cs.steeringAngleDeg, cs.steeringRateDeg
  out.steeringTorque, out.steeringPressed = cs.steeringTorque, cs.steeringPressed
  out.gasPressed, out.brake, out.brakePressed = cs.gasPressed, cs.brake, cs.brakePressed
  out.leftBlinker, out.rightBlinker, out.canValid, out.canTimeout = cs.leftBlinker, cs.rightBlinker, cs.canValid, cs.canTimeout
  cr = out.init("cruiseState")
  cr.enabled, cr.available, cr.speed, cr.standstill = (cs.cruiseState.enabled, cs.cruiseState.available,
                                                       cs.cruiseState.speed, cs.cruiseState.standstill)
