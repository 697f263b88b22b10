"""Which opendbc platform a drive's CAN comes from, the way openpilot tells it from CAN alone:
opendbc's own CAN fingerprinting (`car_helpers.can_fingerprint`: every message seen on bus 0
or 1 in the first second must be in the platform's fingerprint, with its length).

opendbc 0.3.1 keeps CAN fingerprints for GM and the comma body only; every other brand is
identified by firmware versions queried over UDS, which logged drives (comma2k19) do not carry.
So a drive of another brand without a CAR file or logged carParams cannot be identified from its
CAN: `identify` says so in one line instead of choosing a default.
"""
from __future__ import annotations

from collections.abc import Iterable, Iterator

from opendbc.car import CanData
from opendbc.car.car_helpers import can_fingerprint
from opendbc.car.fingerprints import MIGRATION, all_legacy_fingerprint_cars
from opendbc.car.values import PLATFORMS

from car.interface import CarError

BATCH_S = 0.01  # pandad's 100 Hz batches, as can_fingerprint counts them
MAX_BATCHES = 250  # can_fingerprint gives up after 200


def batches(frames: Iterable[tuple[float, int, bytes, int]]) -> Iterator[list[CanData]]:
  """(t, address, data, bus) in time order -> 10 ms batches of what the car sent (bus < 128)."""
  batch: list[CanData] = []
  end = None
  for t, address, data, bus in frames:
    if bus >= 128:
      continue
    if end is None:
      end = t + BATCH_S
    while t >= end:
      yield batch
      batch, end = [], end + BATCH_S
    batch.append(CanData(address, data, bus))
  yield batch


def identify(frames: Iterable[tuple[float, int, bytes, int]], source: str = "the drive") -> str:
  """The platform the CAN fingerprints as, or CarError with one line asking for --car."""
  it = iter(batches(frames))
  fed = 0

  def can_recv(wait_for_one: bool = False) -> list[list[CanData]]:
    nonlocal fed
    fed += 1
    if fed > MAX_BATCHES:
      raise StopIteration
    return [next(it, [])]  # after the log's end: empty batches, so its frame count still advances

  try:
    car, _ = can_fingerprint(can_recv)
  except StopIteration:
    car = None
  if car is None:
    raise CarError(f"{source}: its CAN does not single out one of opendbc's CAN fingerprints (it keeps them for "
                   f"{len(all_legacy_fingerprint_cars())} GM and comma body platforms; other brands are told apart "
                   f"by firmware versions, which a log does not carry): name the car with --car, e.g. --car TOYOTA_RAV4")
  return str(car)


def platform_of(fingerprint: str, source: str = "the route") -> str:
  """A logged carParams.carFingerprint as today's opendbc platform: older routes name their car
  the old way ("TOYOTA RAV4 2017"), which opendbc's MIGRATION maps."""
  name = str(MIGRATION.get(fingerprint, fingerprint))
  if name not in PLATFORMS:
    raise CarError(f"{source}: carFingerprint {fingerprint!r} is no opendbc platform this version knows: pass --car PLATFORM")
  return name
