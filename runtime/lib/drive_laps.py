"""The part of a drive a run replays (its span), and laps of it.

`--laps N` plays the span N times over, as a looping camera would: each lap's frames and CAN come
one span later than the last lap's, and frame ids go on counting. Nothing the stack sees goes back
in time, so a long run (a soak) is one long drive.
"""
from __future__ import annotations

import numpy as np

from common.constants import MODEL_FREQ


def span(times: np.ndarray, start: float, seconds: float | None) -> tuple[int, int]:
  """The first frame and one past the last frame of the drive from `start` s on, `seconds` long."""
  origin = int((times < times[0] + start - 1e-3).sum())  # 1 ms: frame times jitter
  last = len(times) if seconds is None else int((times < times[origin] + seconds - 1e-3).sum())
  return origin, last


def lap_seconds(times: np.ndarray, origin: int, last: int) -> float:
  """How much later each lap plays than the one before: from the span's first frame to one frame
  interval past its last, so that the next lap's first frame comes when a next frame would."""
  step = float(np.median(np.diff(times[origin:last]))) if last - origin > 1 else 1.0 / MODEL_FREQ
  return float(times[last - 1] - times[origin]) + step
