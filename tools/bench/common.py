"""Shared bits of the benchmarks: percentiles and the machine line BENCHMARKS.md records."""
from __future__ import annotations

import os
import platform
import time

import numpy as np


def percentiles(values_ms: list[float] | np.ndarray) -> dict[str, float]:
  a = np.asarray(values_ms, dtype=np.float64)
  return {"n": int(a.size), "p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)),
          "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def fmt(p: dict[str, float], unit: str = "ms") -> str:
  return f"p50 {p['p50']:.3f} {unit}, p90 {p['p90']:.3f}, p99 {p['p99']:.3f}, max {p['max']:.3f} (n={p['n']})"


def machine() -> str:
  cpu = platform.processor() or platform.machine()
  try:
    with open("/proc/cpuinfo") as f:
      cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
  except (OSError, StopIteration):
    pass
  return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, {time.strftime('%Y-%m-%d')}"
