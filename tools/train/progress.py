"""A progress line for a terminal: done / total samples, samples/s, time left, and a note."""
from __future__ import annotations

import sys
import time


def clock(seconds: float) -> str:
  s = int(max(seconds, 0))
  return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


class Progress:
  WIDTH = 24

  def __init__(self, label: str, total: int, quiet: bool = False, every_s: float = 1.0):
    self.label, self.total, self.quiet, self.every_s = label, max(total, 1), quiet, every_s
    self.done = 0
    self.t0 = self.shown = time.monotonic()
    self.note = ""

  def rate(self) -> float:
    return self.done / max(time.monotonic() - self.t0, 1e-9)

  def line(self) -> str:
    frac = min(self.done / self.total, 1.0)
    bar = "#" * int(frac * self.WIDTH) + "." * (self.WIDTH - int(frac * self.WIDTH))
    rate = self.rate()
    eta = (self.total - self.done) / rate if rate > 0 else 0.0
    return f"{self.label} [{bar}] {self.done}/{self.total} samples, {rate:.1f} samples/s, ETA {clock(eta)}  {self.note}"

  def advance(self, n: int, note: str = "") -> None:
    self.done += n
    self.note = note
    if not self.quiet and time.monotonic() - self.shown >= self.every_s:
      self.shown = time.monotonic()
      print("\r" + self.line(), end="", file=sys.stderr, flush=True)

  def close(self) -> None:
    if not self.quiet:
      print("\r" + self.line(), file=sys.stderr, flush=True)
