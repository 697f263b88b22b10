"""The simulated road: a lane centre line in the world (x east, y north, m), sampled every metre,
with its heading and curvature; three lanes of LANE_WIDTH, the car in the middle one (as the
renderer draws it). Made straight, generated with curves and S-bends, read from a file, or taken
from a logged drive's path."""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tools.lib.synth import LANE_WIDTH

STEP_M = 1.0


@dataclass
class Road:
  x: np.ndarray
  y: np.ndarray
  heading: np.ndarray    # rad, counter-clockwise from east
  curvature: np.ndarray  # 1/m, left positive
  lane_width: float = LANE_WIDTH

  @property
  def length(self) -> float:
    return float(len(self.x) - 1) * STEP_M

  def locate(self, px: float, py: float, hint: int | None = None) -> tuple[float, float, int]:
    """(distance along the road, signed offset from the centre: left positive, the nearest
    sample) of the point; `hint` limits the search to near the last place."""
    lo, hi = (0, len(self.x)) if hint is None else (max(0, hint - 50), min(len(self.x), hint + 200))
    d2 = (self.x[lo:hi] - px) ** 2 + (self.y[lo:hi] - py) ** 2
    i = lo + int(np.argmin(d2))
    h = self.heading[i]
    along = (px - self.x[i]) * np.cos(h) + (py - self.y[i]) * np.sin(h)
    left = -(px - self.x[i]) * np.sin(h) + (py - self.y[i]) * np.cos(h)
    return float(i * STEP_M + along), float(left), i

  def points(self, s: np.ndarray, left: float | np.ndarray = 0.0) -> np.ndarray:
    """(N, 2) world points at distances `s` along the road (extended straight past the end),
    `left` m to the left of its centre line (one offset, or one per point)."""
    s = np.asarray(s, np.float64)
    k = np.clip(s / STEP_M, 0, len(self.x) - 1)
    i = np.arange(len(self.x))
    x, y, h = np.interp(k, i, self.x), np.interp(k, i, self.y), np.interp(k, i, np.unwrap(self.heading))
    past = np.maximum(s - self.length, 0.0)
    x, y = x + past * np.cos(self.heading[-1]), y + past * np.sin(self.heading[-1])
    return np.stack([x - left * np.sin(h), y + left * np.cos(h)], axis=1)

  def to_device(self, world: np.ndarray, px: float, py: float, yaw: float) -> np.ndarray:
    """World points into the car's device frame (x forward, y right)."""
    dx, dy = world[:, 0] - px, world[:, 1] - py
    return np.stack([np.cos(yaw) * dx + np.sin(yaw) * dy, np.sin(yaw) * dx - np.cos(yaw) * dy], axis=1)

  def to_json(self) -> str:
    return json.dumps({"x": self.x.round(4).tolist(), "y": self.y.round(4).tolist(), "lane_width": self.lane_width})


def from_curvature(curvature: np.ndarray, lane_width: float = LANE_WIDTH) -> Road:
  """The road whose centre line has this curvature every metre, from (0, 0) heading east."""
  k = np.asarray(curvature, np.float64)
  heading = np.concatenate([[0.0], np.cumsum(k[:-1] * STEP_M)])
  x = np.concatenate([[0.0], np.cumsum(np.cos(heading[:-1]) * STEP_M)])
  y = np.concatenate([[0.0], np.cumsum(np.sin(heading[:-1]) * STEP_M)])
  return Road(x, y, heading, k, lane_width)


def from_points(x: np.ndarray, y: np.ndarray, lane_width: float = LANE_WIDTH) -> Road:
  """The road along a polyline, resampled every metre (heading and curvature from it)."""
  x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
  s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
  keep = np.concatenate([[True], np.diff(s) > 1e-6])
  x, y, s = x[keep], y[keep], s[keep]
  if len(s) < 3 or s[-1] < 10 * STEP_M:
    raise ValueError("a road needs at least 10 m of path")
  grid = np.arange(0.0, s[-1], STEP_M)
  rx, ry = np.interp(grid, s, x), np.interp(grid, s, y)
  heading = np.unwrap(np.arctan2(np.gradient(ry), np.gradient(rx)))
  return Road(rx, ry, heading, np.gradient(heading) / STEP_M, lane_width)


def straight(length_m: float) -> Road:
  return from_curvature(np.zeros(int(length_m / STEP_M) + 1))


def curvy(length_m: float, min_radius_m: float = 300.0, seed: int = 0) -> Road:
  """Straights, curves and S-bends: each bend eases in and out over 60 m (a clothoid), holds a
  radius between `min_radius_m` and 3x it, left or right at random (seeded)."""
  rng = np.random.default_rng(seed)
  k: list[float] = [0.0] * 100  # a straight start
  while len(k) < length_m / STEP_M:
    sign = rng.choice([-1.0, 1.0])
    for turn in ([sign] if rng.random() < 0.5 else [sign, -sign]):  # a curve, or an S-bend
      peak = turn / rng.uniform(min_radius_m, 3 * min_radius_m)
      ease = np.linspace(0.0, 1.0, 60)
      k += list(peak * ease) + [peak] * int(rng.uniform(80, 250)) + list(peak * ease[::-1])
    k += [0.0] * int(rng.uniform(60, 200))
  return from_curvature(np.array(k[:int(length_m / STEP_M) + 1]))


def from_file(path: Path) -> Road:
  """A JSON road: {"x": [...], "y": [...]} (m) or {"curvature": [...]} (1/m, every metre), and an
  optional "lane_width"."""
  try:
    d = json.loads(Path(path).read_text())
    width = float(d.get("lane_width", LANE_WIDTH))
    if "curvature" in d:
      return from_curvature(np.asarray(d["curvature"], np.float64), width)
    return from_points(np.asarray(d["x"]), np.asarray(d["y"]), width)
  except (OSError, ValueError, KeyError, TypeError) as e:
    raise ValueError(f"{path}: not a road file ({e}): give {{\"x\": [...], \"y\": [...]}} or {{\"curvature\": [...]}}") from None


def return_path(t: np.ndarray, e0: float, e1: float, horizon: float) -> np.ndarray:
  """The plan's lateral distance from the lane centre over time: it starts where the car is (e0 m,
  moving sideways at e1 m/s relative to the centre — the plan leaves along the car's heading, as
  a driver's path does) and joins the centre by `horizon` with no lateral speed or acceleration
  left: the minimum-jerk (quintic) return."""
  T = horizon
  a = np.linalg.solve([[T**3, T**4, T**5], [3 * T**2, 4 * T**3, 5 * T**4], [6 * T, 12 * T**2, 20 * T**3]],
                      [-(e0 + e1 * T), -e1, 0.0])
  tt = np.minimum(t, T)
  e = e0 + e1 * tt + a[0] * tt**3 + a[1] * tt**4 + a[2] * tt**5
  return np.where(t < T, e, 0.0)
