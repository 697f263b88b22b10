"""Does a figure trend upward? A least-squares line through it, with the 95% confidence interval
of its slope (Student's t), judged against how much growth would matter; then the same over its
later half, which tells a leak (still rising at the end) from a high-water mark that levelled off."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Student's t, two-sided 95%, by degrees of freedom; between rows the lower row's (a wider interval)
T_975 = ((1, 12.706), (2, 4.303), (3, 3.182), (4, 2.776), (5, 2.571), (6, 2.447), (7, 2.365), (8, 2.306),
         (9, 2.262), (10, 2.228), (12, 2.179), (15, 2.131), (20, 2.086), (25, 2.060), (30, 2.042), (40, 2.021),
         (60, 2.000), (120, 1.980))

LATE_MIN = 8  # windows a later half needs to be judged on its own: fewer cannot tell a leak from a level


def t_975(df: int) -> float:
  return next((t for d, t in reversed(T_975) if d <= df), T_975[0][1])


@dataclass(frozen=True)
class Trend:
  slope: float    # per window
  low: float      # the slope's 95% interval
  high: float
  growth: float   # the fitted line's rise over the windows fitted
  rises: bool     # the whole interval above zero, and the growth more than the tolerance


def fit(values: list[float] | np.ndarray, tolerance: float) -> Trend | None:
  """The trend of one value per window (None with fewer than 3). A figure rises when its slope is
  above zero with 95% confidence and the line grows by more than `tolerance` over the windows."""
  y = np.asarray(values, dtype=np.float64)
  if y.size < 3:
    return None
  x = np.arange(y.size, dtype=np.float64)
  sxx = float(((x - x.mean()) ** 2).sum())
  slope = float(((x - x.mean()) * (y - y.mean())).sum() / sxx)
  residual = y - (y.mean() + slope * (x - x.mean()))
  se = float(np.sqrt((residual ** 2).sum() / (y.size - 2) / sxx))
  half = t_975(y.size - 2) * se
  growth = slope * (y.size - 1)
  return Trend(slope, slope - half, slope + half, growth, bool(slope - half > 0 and growth > tolerance))


def judge(values: list[float] | np.ndarray, tolerance: float) -> dict | None:
  """`rises`: the whole line rises and so does its later half (when that has LATE_MIN windows);
  `levelled`: it rose, then its later half stayed flat; else `flat`. None with too few windows."""
  whole = fit(values, tolerance)
  if whole is None:
    return None
  half = values[len(values) // 2:]
  late = fit(half, 0.0) if len(half) >= LATE_MIN else None
  status = "flat"
  if whole.rises:
    status = "rises" if late is None or late.low > 0 else "levelled"
  return {**vars(whole), "late_slope": late.slope if late else None, "late_low": late.low if late else None,
          "late_high": late.high if late else None, "status": status}
