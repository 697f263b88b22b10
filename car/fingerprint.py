"""Which opendbc platform a drive's CAN comes from, the way openpilot tells it from CAN alone:
opendbc's own CAN fingerprinting (`car_helpers.can_fingerprint`: every message seen on bus 0
or 1 in the first second must be in the platform's fingerprint, with its length).

opendbc 0.3.1 keeps CAN fingerprints for GM and the comma body only; every other brand is
identified by firmware versions queried over UDS, which logged drives (comma2k19) do not carry.
So a drive of another brand without a CAR file or logged carParams cannot be identified from its
CAN alone. A comma2k19 segment also names its car by its dongle id (the dataset's README: chunks 1
and 2 were driven by the RAV4, whose dongle is the example segment's); that car is taken only if
the drive's CAN is that platform's (its CarState messages are there). Otherwise `identify` says so
in one line instead of choosing a default.
"""
from __future__ import annotations

import contextlib
import io
import re
from collections.abc import Iterable, Iterator
from pathlib import Path

from opendbc.car import CanData
from opendbc.car.car_helpers import can_fingerprint
from opendbc.car.fingerprints import MIGRATION, all_legacy_fingerprint_cars
from opendbc.car.values import PLATFORMS

from car.interface import CarError, can_data
from common.can import BATCH_NS, CanFrame, batches

MAX_BATCHES = 250  # can_fingerprint gives up after 200
# comma2k19's cars by dongle id, only those checked here against their CAN (the example's RAV4)
DATASET_DONGLES = {"b0c9d2329ad1606b": "TOYOTA_RAV4"}
ROUTE_DIR = re.compile(r"^([0-9a-f]{16})\|\d{4}-\d{2}-\d{2}--\d{2}-\d{2}-\d{2}$")  # comma2k19's "dongle|time"
MAX_ABSENT = 0.2  # of the platform's bus-0 CarState messages: its own CAN lacks one or two at most
CHECK_BATCHES = 200  # 2 s: the first second fingerprints the message set (car/interface.py)


def can_data_batches(frames: Iterable[CanFrame]) -> Iterator[list[CanData]]:
  """10 ms batches of what the car sent, as opendbc's can_fingerprint reads pandad's `can`."""
  for _, batch in batches(frames):
    yield can_data(batch)


def first_batches(frames: Iterable[CanFrame], count: int) -> list[CanFrame]:
  """The frames of the log's first `count` batches."""
  out: list[CanFrame] = []
  for f in frames:
    if out and f.t_ns - out[0].t_ns >= count * BATCH_NS:
      break
    out.append(f)
  return out


def dataset_car(path: str) -> str | None:
  """The car a comma2k19 segment's dongle id names (`.../DONGLE|TIME/SEGMENT`), if this knows it."""
  parts = Path(path).resolve().parts
  match = ROUTE_DIR.match(parts[-2]) if len(parts) > 1 else None
  return DATASET_DONGLES.get(match.group(1)) if match else None


def carstate_fits(frames: list[CanFrame], platform: str) -> bool:
  """Whether the CAN is this platform's: its CarState parses valid from it, with at most
  MAX_ABSENT of the messages it reads on bus 0 never sent."""
  from car.interface import CarInterface
  car = CarInterface(platform)
  cs = None
  with contextlib.redirect_stderr(io.StringIO()):  # the parser's complaints about a wrong car
    for k, (_, batch) in enumerate(batches(f._replace(dat=car.pad(f.address, f.dat, f.bus)) for f in frames)):
      cs = car.update(k * BATCH_NS + 1, batch)
      if k >= CHECK_BATCHES:
        break
  wanted = sum(len(p.message_states) for p in car.ci.can_parsers.values() if p.bus == 0)
  absent = sum(1 for name in car.absent if name.endswith("@bus0"))
  return cs is not None and cs.canValid and wanted > 0 and absent <= MAX_ABSENT * wanted


def identify(frames: Iterable[CanFrame], source: str = "the drive") -> str:
  """The platform the CAN fingerprints as; else the one a comma2k19 dongle id in `source` names,
  if the CAN is that platform's; else CarError with one line asking for --car."""
  frames = first_batches(frames, MAX_BATCHES + 1)
  it = iter(can_data_batches(frames))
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
  named = dataset_car(source) if car is None else None
  if named is not None:
    if not carstate_fits(frames, named):
      raise CarError(f"{source}: comma2k19 names its car {named}, but its CAN is not that car's: name it with --car")
    car = named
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
