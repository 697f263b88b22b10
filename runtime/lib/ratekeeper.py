"""A loop at a fixed rate with absolute deadlines, as openpilot's Ratekeeper: it never drifts,
and reports how late it ran."""
from __future__ import annotations

import time


class Ratekeeper:
  def __init__(self, rate_hz: float):
    self.interval = 1.0 / rate_hz
    self.next_time = time.monotonic() + self.interval
    self.frame = 0
    self.lag = 0.0  # s behind schedule at the last keep_time()

  def keep_time(self) -> bool:
    """Sleep until the next tick; True when this tick was missed (ran late by > one period)."""
    self.frame += 1
    now = time.monotonic()
    remaining = self.next_time - now
    self.lag = max(0.0, -remaining)
    if remaining > 0:
      time.sleep(remaining)
    missed = remaining < -self.interval
    # after a long stall, restart the schedule instead of running a burst of late ticks
    self.next_time = max(self.next_time + self.interval, time.monotonic() - self.interval)
    return missed
