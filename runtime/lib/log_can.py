"""A drive's logged CAN as 10 ms batches on the drive's clock, for runs without a CAN bus
(lockstep, or no bus on this machine): camerad publishes them as `can` itself. With laps
(runtime/lib/drive_laps.py) the span's CAN plays again each lap, one lap later."""
from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from car.interface import CarInterface
from common.can import Frame, batches
from common.comma2k19 import Segment


class LogCan:
  def __init__(self, seg: Segment, car: str, start: float, lap_s: float, laps: int = 1):
    """The CAN of the span that starts at drive time `start`; each of its `laps` is `lap_s` long."""
    can = seg.raw_can()
    iface = CarInterface(car)
    self.t = can.t
    self.frames = [(float(t), int(a), iface.pad(int(a), bytes(d), int(b)), int(b))
                   for t, a, d, b in zip(can.t, can.address, can.data, can.src, strict=True)]
    self.start, self.lap_s, self.laps = start, lap_s, laps
    self.seek(start)

  def seek(self, t: float) -> None:
    """Batches from drive time t on (in whichever lap t falls)."""
    self._lap = max(0, min(self.laps - 1, int((t - self.start) // self.lap_s)))
    self._batches = self._lap_batches(t - self._lap * self.lap_s)
    self._next: tuple[float, list[Frame]] | None = None

  def _lap_batches(self, t: float) -> Iterator[tuple[float, list[Frame]]]:
    """This lap's batches from its time t (on the span's clock) to the lap's end, on the drive's clock."""
    offset = self._lap * self.lap_s
    lo, hi = np.searchsorted(self.t, [t, self.start + self.lap_s]) if self.laps > 1 else (np.searchsorted(self.t, t), None)
    for end, batch in batches(self.frames[lo:hi], start=t):
      yield end + offset, batch

  def peek(self) -> tuple[float, list[Frame]] | None:
    """The next 10 ms batch (its end time, its frames), lap after lap; None after the last."""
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
