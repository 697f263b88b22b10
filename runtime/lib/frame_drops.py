"""openpilot 0.8.10 modeld's frame-drop accounting, without sockets: the frames camerad announced
that the model never ran, through a first-order filter (RC 10 s at the model's 20 Hz), reported
as frameDropPerc = 100 * filtered / (1 + filtered)."""
from __future__ import annotations

from common.constants import MODEL_FREQ

DROP_FILTER_RC = 10.0  # s, modeld.cc's frame_dropped_filter
MAX_DROPS_COUNTED = 10  # a single gap counts at most this many frames (modeld.cc's std::min)
WARM_UP_RUNS = 10      # drops are not counted while the stack starts


class FirstOrderFilter:
  def __init__(self, x0: float, rc: float, dt: float):
    self.x, self.alpha = x0, dt / (rc + dt)

  def update(self, x: float) -> float:
    self.x = (1.0 - self.alpha) * self.x + self.alpha * x
    return self.x


class FrameDrops:
  def __init__(self):
    self.last_frame_id = -1
    self.run_count = 0
    self.filter = FirstOrderFilter(0.0, DROP_FILTER_RC, 1.0 / MODEL_FREQ)
    self.percent = 0.0

  def skipped(self, frame_id: int) -> int:
    """The frames announced between the last one seen and `frame_id` (none before the first)."""
    n = max(0, frame_id - self.last_frame_id - 1) if self.last_frame_id >= 0 else 0
    self.last_frame_id = frame_id
    return n

  def count(self, dropped: int) -> None:
    """One model run (or one frame lost in its place) with `dropped` frames lost before it."""
    filtered = self.filter.update(min(dropped, MAX_DROPS_COUNTED))
    if self.run_count < WARM_UP_RUNS:
      self.filter.x = filtered = 0.0
    self.run_count += 1
    self.percent = 100 * filtered / (1 + filtered)
