"""Fault injection: a controller gone wrong, to show that the panda's safety stops it.

`dualpilot sim --inject-steer T:TORQUE` has controlsd replace its steering command from the
drive's second T on with one asking TORQUE (the DBC's raw units), every other field as the car
controller packed it. A sane controller never sends that: opendbc's car controller keeps to the
same limits the panda checks. Toyota platforms (their STEERING_LKA)."""
from __future__ import annotations

from dataclasses import dataclass

from opendbc.can.packer import CANPacker
from opendbc.can.parser import CANParser

from car.interface import CarInterface, can_data
from common.can import CanFrame

STEER_MESSAGE = "STEERING_LKA"
STEER_SIGNAL = "STEER_TORQUE_CMD"


@dataclass(frozen=True)
class SteerFault:
  at_s: float      # from the first step
  torque: int      # raw, as STEER_TORQUE_CMD carries it
  seconds: float = 0.1

  @staticmethod
  def parse(text: str) -> SteerFault:
    """'T:TORQUE' or 'T:TORQUE:SECONDS'."""
    try:
      parts = text.split(":")
      if len(parts) not in (2, 3):
        raise ValueError
      return SteerFault(float(parts[0]), int(parts[1]), *(float(p) for p in parts[2:]))
    except ValueError:
      raise ValueError(f"{text!r}: give T:TORQUE[:SECONDS], e.g. 3:1500 (from 3 s on, 1500 raw, 0.1 s)") from None

  def active(self, t_s: float) -> bool:
    return self.at_s <= t_s < self.at_s + self.seconds


class SteerInjector:
  def __init__(self, car: CarInterface, fault: SteerFault):
    if not car.name.startswith(("TOYOTA_", "LEXUS_")):
      raise ValueError(f"{car.name}: steering faults are injected into Toyota's {STEER_MESSAGE}")
    dbc = car.dbc_names[0]
    self.fault = fault
    self.packer = CANPacker(dbc)
    self.address = self.packer.dbc.name_to_msg[STEER_MESSAGE].address
    self.parser = CANParser(dbc, [(STEER_MESSAGE, 0)], 0)

  def apply(self, t_s: float, nanos: int, sends: list[CanFrame]) -> list[CanFrame]:
    """`sends` with its steering command replaced while the fault is active."""
    if not self.fault.active(t_s):
      return sends
    out = []
    for f in sends:
      if f.address == self.address and f.bus == 0:
        self.parser.update([(nanos, can_data([f]))])
        values = {k: v for k, v in self.parser.vl[STEER_MESSAGE].items() if k != "CHECKSUM"}
        values[STEER_SIGNAL] = self.fault.torque
        _, dat, _ = self.packer.make_can_msg(STEER_MESSAGE, 0, values)
        f = f._replace(dat=bytes(dat))
      out.append(f)
    return out
