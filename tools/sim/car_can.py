"""The simulated car's CAN, and the commands it takes off the bus, both through opendbc's DBC.

Out: every message a real drive of this car logged on bus 0, at its logged rate, with its signals
as logged at one moment with the cruise engaged, except those the simulation owns (wheel speeds,
steering angle and torque, cruise state, yaw rate); packed by opendbc's CANPacker (checksums,
counters). In: STEERING_LKA's torque and ACC_CONTROL's acceleration, decoded by opendbc's
CANParser from the frames the panda let onto the bus. Toyota platforms (the bundled drive's)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from opendbc.can.packer import CANPacker
from opendbc.can.parser import CANParser
from opendbc.car.toyota.values import EPS_SCALE, CarControllerParams

from car.interface import CarInterface, can_data
from common.can import CanFrame
from common.comma2k19 import Segment
from tools.sim.vehicle import Vehicle

LKA_FAULT = 9           # EPS_STATUS.LKA_STATE of a temporary fault (opendbc's TEMP_STEER_FAULTS)
STEER_ANGLE_STEP = 1.5  # deg: STEER_ANGLE's resolution; STEER_FRACTION carries the rest (0.1 deg steps)
MS_TO_KPH = 3.6


@dataclass
class Commands:
  torque: float | None = None  # -1..1 of the EPS's maximum; None: no steering command came
  requested: bool = False      # STEER_REQUEST: the controller wants the torque applied
  accel: float | None = None   # m/s^2; None: no ACC command came


class CarCan:
  def __init__(self, car: CarInterface, drive: Segment, engaged_at_s: float):
    if not car.name.startswith(("TOYOTA_", "LEXUS_")):
      raise ValueError(f"{car.name}: the simulator's CAN is Toyota's (the bundled drive's); use a Toyota platform")
    self.dbc = car.dbc_names[0]
    self.packer = CANPacker(self.dbc)
    self.steer_max = CarControllerParams(car.CP).STEER_MAX
    self.eps_scale = EPS_SCALE[car.name] / 100.0
    self.schedule: list[tuple[int, int, str | None, dict | bytes]] = []  # period (10 ms steps), address, name, template
    self._template(car, drive, engaged_at_s)
    self.commands = CANParser(self.dbc, [("STEERING_LKA", 0), ("ACC_CONTROL", 0)], 0)

  def _template(self, car: CarInterface, drive: Segment, at_s: float) -> None:
    raw = drive.raw_can()
    t0 = float(raw.t[0])
    window = (raw.t >= t0 + at_s - 2.0) & (raw.t < t0 + at_s) & (raw.src == 0)
    by_name = {m.address: m for m in self.packer.dbc.msgs.values()}
    parser = CANParser(self.dbc, [(m.name, 0) for m in by_name.values() if m.address in set(raw.address[window])], 0)
    frames = [CanFrame(int(a), car.pad(int(a), bytes(d)), 0) for a, d in zip(raw.address[window], raw.data[window], strict=True)]
    parser.update([(int(at_s * 1e9), can_data(frames))])
    for address in sorted(set(int(a) for a in raw.address[window])):
      times = raw.t[window][raw.address[window] == address]
      period = max(1, int(round(float(np.median(np.diff(times))) / 0.01))) if len(times) > 1 else 100
      msg = by_name.get(address)
      if msg is None:  # not in the DBC: its logged bytes, as they were
        last = [f.dat for f in frames if f.address == address][-1]
        self.schedule.append((period, address, None, last))
        continue
      values = {k: v for k, v in parser.vl[msg.name].items() if k not in ("CHECKSUM", "COUNTER")}
      self.schedule.append((period, address, msg.name, values))

  def owned(self, v: Vehicle) -> dict[str, dict[str, float]]:
    """The signals the simulation sets, by message."""
    kph = v.speed * MS_TO_KPH
    angle = v.steering_angle_deg
    coarse = STEER_ANGLE_STEP * round(angle / STEER_ANGLE_STEP)  # the fraction's 4 bits hold -0.8..0.7
    eps = v.lat_accel / max(v.lat_accel_factor, 1e-6) * self.steer_max / self.eps_scale
    return {
      "WHEEL_SPEEDS": {f"WHEEL_SPEED_{w}": kph for w in ("FL", "FR", "RL", "RR")},
      "SPEED": {"SPEED": kph},
      "STEER_ANGLE_SENSOR": {"STEER_ANGLE": coarse, "STEER_FRACTION": angle - coarse, "STEER_RATE": 0.0},
      "STEER_TORQUE_SENSOR": {"STEER_TORQUE_EPS": eps, "STEER_TORQUE_DRIVER": 0.0, "STEER_ANGLE": angle,
                              "STEER_OVERRIDE": 0.0, "STEER_ANGLE_INITIALIZING": 0.0},
      "PCM_CRUISE": {"CRUISE_ACTIVE": 1.0, "GAS_RELEASED": 1.0, "CANCEL_REQ": 0.0},
      "PCM_CRUISE_2": {"MAIN_ON": 1.0, "SET_SPEED": kph, "BRAKE_PRESSED": 0.0},
      "BRAKE_MODULE": {"BRAKE_PRESSED": 0.0},
      **({"EPS_STATUS": {"LKA_STATE": float(LKA_FAULT)}} if v.fault else {}),
    }

  def frames(self, step: int, v: Vehicle) -> list[CanFrame]:
    """The car's bus-0 frames of 10 ms step `step`."""
    owned = self.owned(v)
    out = []
    for period, address, name, template in self.schedule:
      if step % period:
        continue
      if name is None:
        out.append(CanFrame(address, template, 0))
      else:
        _, dat, _ = self.packer.make_can_msg(name, 0, {**template, **owned.get(name, {})})
        out.append(CanFrame(address, bytes(dat), 0))
    return out

  def read_commands(self, nanos: int, frames: list[CanFrame]) -> Commands:
    """What the bus carried for the car."""
    updated = self.commands.update([(nanos, can_data(frames))])
    out = Commands()
    if 0x2E4 in updated:
      lka = self.commands.vl["STEERING_LKA"]
      out.torque, out.requested = lka["STEER_TORQUE_CMD"] / self.steer_max, bool(lka["STEER_REQUEST"])
    if 0x343 in updated:
      out.accel = self.commands.vl["ACC_CONTROL"]["ACCEL_CMD"]
    return out
