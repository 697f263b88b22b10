"""A loop at a fixed rate with absolute deadlines, as openpilot's Ratekeeper: it never drifts,
and reports how late it ran."""
from __future__ import annotations

import time
from collections.abc import Callable


class Ratekeeper:
  def __init__(self, rate_hz: float):
    self.interval = 1.0 / rate_hz
    self.next_time = time.monotonic() + self.interval
    self.frame = 0
    self.lag = 0.0  # s behind schedule at the last keep_time()

  def keep_time(self, wait: Callable[[float], bool] | None = None, lead: float = 0.0) -> bool:
    """Wait until the next tick; True when this tick was missed (ran late by > one period).

    `wait(seconds)`, when given, does the waiting and returns True when something came that should
    be acted on at once: its step runs then, in place of the pending tick, and the ticks move to
    the input's phase, `lead` after it, the next being the one of that phase nearest to the
    pending tick's successor. So each input takes one tick's place whatever its phase (the rate
    stays `rate_hz`), and a steady input (a plan every 5 ticks) pulls the ticks into its phase:
    its jitter then lands it just before a tick (a step moved earlier), not just after one."""
    self.frame += 1
    now = time.monotonic()
    remaining = self.next_time - now
    self.lag = max(0.0, -remaining)
    early = False
    if remaining > 0:
      if wait is None:
        time.sleep(remaining)
      else:
        early = wait(remaining)
    missed = remaining < -self.interval
    if early:
      now = time.monotonic()
      ahead = self.next_time - now  # how long before the pending tick it came
      self.next_time = now + lead + self.interval * (1 if ahead - lead <= self.interval / 2 else 2)
    else:  # after a long stall, restart the schedule instead of running a burst of late ticks
      self.next_time = max(self.next_time + self.interval, time.monotonic() - self.interval)
    return missed
