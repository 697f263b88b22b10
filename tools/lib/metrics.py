"""The paper's plan metrics. Plans and the human trajectory are (33, 3) points at T_IDXS in the
frame's device frame (x forward, y right, z down).

Imitation, per range of the human trajectory's x (0-10, 10-20, 20-30, 30-50, 50+ m), over every
point that falls in it: D.E. = mean 3D distance to the human point of the same time; D.E.x,
D.E.y = mean |dx|, |dy|; AP@d = fraction of points within d metres (3D).

`imitation_paper` computes them as the OP-Deepdive repo does (utils.get_val_metric, averaged in
main.py): per frame, the mean over that frame's points in the range, then the mean over the frames
that have any; AP counts distances strictly below d. Its labels come from
`comma2k19.paper_future_trajectory` (the repo's time axis). The default is physically exact:
points pooled over all frames, true timestamps, AP within d inclusive.

Comfort, with derivatives taken over the plan's own time points (np.gradient, second order):
velocity v = dp/dt, acceleration a = dv/dt, jerk j = da/dt; jerk = |j|; lateral acceleration =
|v_x a_y - v_y a_x| / |v| (the acceleration across the direction of travel, in the road plane).
"""
from __future__ import annotations

import numpy as np

from common.constants import T_IDXS_F64 as T_IDXS

RANGES = ((0.0, 10.0), (10.0, 20.0), (20.0, 30.0), (30.0, 50.0), (50.0, np.inf))
AP_THRESHOLDS = (0.5, 1.0, 2.0)


def range_name(lo: float, hi: float) -> str:
  return f"{lo:g}-{hi:g}" if np.isfinite(hi) else f"{lo:g}+"


def imitation(plans: np.ndarray, truths: np.ndarray) -> dict[str, dict[str, float | None]]:
  """plans, truths: (N, 33, 3). Points are binned by the truth's x."""
  plans, truths = np.asarray(plans, np.float64).reshape(-1, 3), np.asarray(truths, np.float64).reshape(-1, 3)
  err = plans - truths
  dist = np.linalg.norm(err, axis=1)
  out = {}
  for lo, hi in RANGES:
    m = (truths[:, 0] >= lo) & (truths[:, 0] < hi)
    if not m.any():
      out[range_name(lo, hi)] = {"n": 0, "de": None, "de_x": None, "de_y": None, **{f"ap@{d:g}": None for d in AP_THRESHOLDS}}
      continue
    out[range_name(lo, hi)] = {"n": int(m.sum()), "de": float(dist[m].mean()), "de_x": float(np.abs(err[m, 0]).mean()),
                               "de_y": float(np.abs(err[m, 1]).mean()),
                               **{f"ap@{d:g}": float((dist[m] <= d).mean()) for d in AP_THRESHOLDS}}
  return out


def imitation_paper(plans: np.ndarray, truths: np.ndarray) -> dict[str, dict[str, float | None]]:
  """As the repo: per-frame means, then the mean over frames with points in the range."""
  plans, truths = np.asarray(plans, np.float64).reshape(-1, 33, 3), np.asarray(truths, np.float64).reshape(-1, 33, 3)
  err = plans - truths
  dist = np.linalg.norm(err, axis=2)  # (N, 33)
  out = {}
  for lo, hi in RANGES:
    per_frame: dict[str, list[float]] = {"de": [], "de_x": [], "de_y": [], **{f"ap@{d:g}": [] for d in AP_THRESHOLDS}}
    for f in range(len(truths)):
      m = (truths[f, :, 0] >= lo) & (truths[f, :, 0] < hi)
      if not m.any():
        continue  # the repo skips a frame with no ground-truth point in the range
      per_frame["de"].append(dist[f, m].mean())
      per_frame["de_x"].append(np.abs(err[f, m, 0]).mean())
      per_frame["de_y"].append(np.abs(err[f, m, 1]).mean())
      for d in AP_THRESHOLDS:
        per_frame[f"ap@{d:g}"].append((dist[f, m] < d).mean())
    frames = len(per_frame["de"])
    out[range_name(lo, hi)] = {"frames": frames, **{k: float(np.mean(v)) if frames else None for k, v in per_frame.items()}}
  return out


def straight_ahead(truths: np.ndarray) -> np.ndarray:
  """The baseline plan of each human trajectory (N, 33, 3): straight on at the speed it starts
  with (over its first 39 ms)."""
  truths = np.asarray(truths, np.float64).reshape(-1, 33, 3)
  speed = np.linalg.norm(truths[:, 2] - truths[:, 0], axis=1) / (T_IDXS[2] - T_IDXS[0])
  out = np.zeros_like(truths)
  out[:, :, 0] = speed[:, None] * T_IDXS[None, :]
  return out


def mean_displacement(plans: np.ndarray, truths: np.ndarray) -> float | None:
  """D.E. over every point of every frame (all ranges together)."""
  if len(plans) == 0:
    return None
  return float(np.linalg.norm(np.asarray(plans, np.float64) - np.asarray(truths, np.float64), axis=-1).mean())


def derivatives(points: np.ndarray, t: np.ndarray = T_IDXS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  v = np.gradient(points, t, axis=0, edge_order=2)
  a = np.gradient(v, t, axis=0, edge_order=2)
  j = np.gradient(a, t, axis=0, edge_order=2)
  return v, a, j


def comfort_of(points: np.ndarray, t: np.ndarray = T_IDXS) -> tuple[np.ndarray, np.ndarray]:
  """(jerk magnitude, lateral acceleration) at each of the plan's time points."""
  v, a, j = derivatives(np.asarray(points, np.float64), t)
  speed = np.maximum(np.hypot(v[:, 0], v[:, 1]), 1e-3)
  lat = np.abs(v[:, 0] * a[:, 1] - v[:, 1] * a[:, 0]) / speed
  return np.linalg.norm(j, axis=1), lat


def comfort(plans: np.ndarray) -> dict[str, float | None]:
  if len(plans) == 0:
    return {"jerk_mean": None, "jerk_max": None, "lat_accel_mean": None, "lat_accel_max": None}
  jerks, lats = zip(*(comfort_of(p) for p in plans), strict=True)
  jerk, lat = np.concatenate(jerks), np.concatenate(lats)
  return {"jerk_mean": float(jerk.mean()), "jerk_max": float(jerk.max()),
          "lat_accel_mean": float(lat.mean()), "lat_accel_max": float(lat.max())}


def plan_distance(a: np.ndarray, b: np.ndarray) -> dict[str, float | None]:
  """Mean 3D distance between two plans of the same frames, overall and at 1, 2, 5 and 10 s."""
  if len(a) == 0:
    return {"mean": None}
  d = np.linalg.norm(np.asarray(a, np.float64) - np.asarray(b, np.float64), axis=2)  # (N, 33)
  out = {"mean": float(d.mean())}
  for t in (1.0, 2.0, 5.0, 10.0):
    k = int(np.argmin(np.abs(T_IDXS - t)))
    out[f"at_{t:g}s"] = float(d[:, k].mean())
  return out
