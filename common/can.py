"""CAN as every layer handles it: one frame type, the recording panda's echoes, and the 10 ms
batches pandad publishes as `can`. Other shapes exist only at the edges: python-can's Message
(car/bus.py), cereal's CanData (msgs/cereal_can.py), opendbc's CanData, the panda safety's
arguments (car/panda_safety.py) and comma2k19's columns (common/comma2k19.py)."""
from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import NamedTuple

BATCH_NS = 10_000_000  # pandad's 100 Hz `can` batches
ECHO_BUS = 128      # a panda reports a frame it sent on bus n as 128 + n ...
REJECTED_BUS = 192  # ... and one its safety refused as 192 + n (panda's CAN_REJECTED_BUS_OFFSET)


class CanFrame(NamedTuple):
  """One CAN frame: opendbc's and cereal's (address, dat, src), the bus named as the panda's,
  and when it was logged (the log's clock) or arrived (the monotonic clock), in ns. A frame
  still to be sent has no time (0)."""
  address: int
  dat: bytes
  bus: int
  t_ns: int = 0


def is_echo(bus: int) -> bool:
  """A frame the panda itself sent, not the car's traffic."""
  return bus >= ECHO_BUS


def seconds_ns(t: float) -> int:
  """A time in seconds (a log's float clock) as the frames' ns."""
  return int(round(t * 1e9))


def batches(frames: Iterable[CanFrame], start_ns: int | None = None) -> Iterator[tuple[int, list[CanFrame]]]:
  """The car's frames (echoes left out), time-ordered, in consecutive 10 ms batches [end - 10 ms,
  end) from `start_ns` (default: the first frame's time), each with its end time; a batch without
  a frame is yielded empty, as pandad publishes one."""
  end = None if start_ns is None else start_ns + BATCH_NS
  batch: list[CanFrame] = []
  for f in frames:
    if end is None:
      end = f.t_ns + BATCH_NS
    if f.t_ns < end - BATCH_NS:
      continue  # before `start_ns`
    while f.t_ns >= end:
      yield end, batch
      batch, end = [], end + BATCH_NS
    if not is_echo(f.bus):
      batch.append(f)
  if end is not None:
    yield end, batch
