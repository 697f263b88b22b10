"""A drive's logged CAN as 10 ms batches on the drive's clock, for runs without a CAN bus
(lockstep, or no bus on this machine): camerad publishes them as `can` itself."""
from __future__ import annotations

import numpy as np

from car.interface import CarInterface
from common.comma2k19 import Segment

BATCH_S = 0.01


class LogCan:
  def __init__(self, seg: Segment, car: str):
    can = seg.raw_can()
    keep = can.src < 128  # the recording panda's own TX echoes are not the car's traffic
    iface = CarInterface(car)
    self.t = can.t[keep]
    self.frames = [(int(a), iface.pad(int(a), bytes(d), int(b)), int(b))
                   for a, d, b in zip(can.address[keep], can.data[keep], can.src[keep], strict=True)]
    self.next = 0
    self.batch_end = float(self.t[0]) + BATCH_S if len(self.t) else 0.0

  def seek(self, t: float) -> None:
    self.next = int(np.searchsorted(self.t, t))
    self.batch_end = t + BATCH_S

  def batches_until(self, t: float):
    """(batch end time, frames) of every 10 ms batch that ends by drive time `t`."""
    while self.next < len(self.t) and self.batch_end <= t:
      end = int(np.searchsorted(self.t, self.batch_end, "right"))
      yield self.batch_end, self.frames[self.next:end]
      self.next, self.batch_end = end, self.batch_end + BATCH_S
