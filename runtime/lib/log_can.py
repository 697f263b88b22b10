"""A drive's logged CAN as 10 ms batches on the drive's clock, for runs without a CAN bus
(lockstep, or no bus on this machine): camerad publishes them as `can` itself. With laps
(runtime/lib/drive_laps.py) the span's CAN plays again each lap, one lap later."""
from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from car.interface import CarInterface
from common.can import CanFrame, batches, seconds_ns
from common.comma2k19 import Segment

Batch = tuple[int, list[CanFrame]]  # its end on the drive's clock (ns), its frames


class LogCan:
  def __init__(self, seg: Segment, car: str, start: float, lap_s: float, laps: int = 1):
    """The CAN of the span that starts at drive time `start` (s); each of its `laps` is `lap_s` long."""
    self.frames = seg.can_frames(CarInterface(car).pad)
    self.t_ns = np.array([f.t_ns for f in self.frames], np.int64)
    self.start, self.lap_ns, self.laps = seconds_ns(start), seconds_ns(lap_s), laps
    self.seek(start)

  def seek(self, t: float) -> None:
    """Batches from drive time t (s) on (in whichever lap t falls)."""
    t_ns = seconds_ns(t)
    self._lap = max(0, min(self.laps - 1, (t_ns - self.start) // self.lap_ns))
    self._batches = self._lap_batches(t_ns - self._lap * self.lap_ns)
    self._next: Batch | None = None

  def _lap_batches(self, t_ns: int) -> Iterator[Batch]:
    """This lap's batches from its time t_ns (on the span's clock) to the lap's end, on the drive's clock."""
    offset = self._lap * self.lap_ns
    lo = int(np.searchsorted(self.t_ns, t_ns))
    hi = int(np.searchsorted(self.t_ns, self.start + self.lap_ns)) if self.laps > 1 else None
    for end, batch in batches(self.frames[lo:hi], start_ns=t_ns):
      yield end + offset, batch

  def peek(self) -> Batch | None:
    """The next 10 ms batch, lap after lap; None after the last."""
    while self._next is None:
      self._next = next(self._batches, None)
      if self._next is None:
        if self._lap + 1 >= self.laps:
          return None
        self._lap += 1  # the lap is over: the next one
        self._batches = self._lap_batches(self.start)
    return self._next

  def pop(self) -> None:
    """Past the batch peek gave."""
    self._next = None
