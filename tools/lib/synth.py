"""Synthetic road video consistent with a drive's poses: a flat three-lane road laid along the
driven path (the car keeps the middle lane), seen by the EON road camera (1164x874, focal 910,
1.22 m above the road). Rendered straight into YUV 4:2:0.

Markings: lane lines 0.15 m wide at ±LANE_WIDTH/2 (dashed: 3 m paint, 9 m gap) and solid road
edges at ±1.5·LANE_WIDTH. The asphalt carries a fixed grain pattern in road coordinates, so the
image moves with the car as a real road does.

A `Look` varies what a training set needs varied (lane width, paint, asphalt, verge, sky, the
grain and its seed, the dash pattern); the default look is the one every drive and the closed
loop have always used.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from runtime.lib.camera import EON_FOCAL, FULL_H, FULL_W, ground_from_pixels

LANE_WIDTH = 3.7
LINE_WIDTH = 0.15
DASH, GAP = 3.0, 9.0
MAX_RANGE = 300.0  # m; beyond it the road fades into haze
LANE_LINES = (-LANE_WIDTH / 2, LANE_WIDTH / 2)
ROAD_EDGES = (-1.5 * LANE_WIDTH, 1.5 * LANE_WIDTH)

Y_ASPHALT, Y_PAINT, Y_GRASS, Y_SKY, Y_HAZE = 85.0, 215.0, 95.0, 185.0, 150.0


@dataclass(frozen=True)
class Look:
  lane_width: float = LANE_WIDTH
  asphalt: float = Y_ASPHALT
  paint: float = Y_PAINT
  grass: float = Y_GRASS
  sky: float = Y_SKY
  haze: float = Y_HAZE
  grain: float = 6.0          # the asphalt's grain, +- this much luma
  texture_seed: int = 2019
  dash: float = DASH
  gap: float = GAP
  grass_uv: tuple[int, int] = (105, 110)

  @classmethod
  def random(cls, rng: np.random.Generator) -> Look:
    """A plausible other road: lane width 3.0-4.2 m, darker or lighter asphalt, worn or fresh
    paint, dusk to noon (everything scaled), another grain and dash pattern."""
    light = rng.uniform(0.55, 1.25)
    return cls(lane_width=float(rng.uniform(3.0, 4.2)), asphalt=float(rng.uniform(60, 115) * light),
               paint=float(min(250.0, rng.uniform(150, 235) * light)), grass=float(rng.uniform(60, 130) * light),
               sky=float(min(250.0, rng.uniform(140, 220) * light)), haze=float(rng.uniform(110, 190) * light),
               grain=float(rng.uniform(2.0, 12.0)), texture_seed=int(rng.integers(1 << 30)),
               dash=float(rng.uniform(2.0, 4.0)), gap=float(rng.uniform(6.0, 12.0)),
               grass_uv=(int(rng.integers(95, 120)), int(rng.integers(100, 135))))


class RoadRenderer:
  def __init__(self, width: int = FULL_W, height: int = FULL_H, look: Look = Look()):
    self.w, self.h, self.look = width, height, look
    self.lane_lines = (-look.lane_width / 2, look.lane_width / 2)
    self.road_edges = (-1.5 * look.lane_width, 1.5 * look.lane_width)
    gx, gy = ground_from_pixels(width, height)
    self.rows = np.nonzero(np.isfinite(gx).any(axis=1) & (np.nanmax(np.nan_to_num(gx, nan=np.inf), axis=1) > 0))[0]
    self.top = int(self.rows[0])  # first row below the horizon
    gx, gy = gx[self.top:], gy[self.top:]
    self.gx = np.minimum(gx, MAX_RANGE).astype(np.float32)
    assert (self.gx == self.gx[:, :1]).all(), "render() takes one distance per row"
    self.gy = gy.astype(np.float32)
    self.texture = np.random.default_rng(look.texture_seed).uniform(-look.grain, look.grain, (4096, 256)).astype(np.float32)
    # per row: metres one pixel spans across at that range, and the haze there
    self.footprint = (self.gx[:, :1] / EON_FOCAL).astype(np.float32)
    haze = np.clip((gx - 120.0) / (MAX_RANGE - 120.0), 0.0, 1.0).astype(np.float32)
    assert (haze == haze[:, :1]).all()
    self.haze = haze[:, :1]
    self.hazy_from = int(np.count_nonzero(self.haze[:, 0] > 0))  # rows run from the horizon down
    assert (self.haze[self.hazy_from:] == 0).all()
    sky_rows = np.arange(self.top, dtype=np.float64)
    self.sky_y = ((look.sky + 40.0 * (1 - sky_rows / max(self.top, 1)))[:, None] * np.ones((1, width))).astype(np.uint8)

  def render(self, path_xy: np.ndarray, s0: float) -> np.ndarray:
    """One frame as yuv420p (H*3/2, W) uint8. `path_xy`: (N,2) driven path ahead in this frame's
    device frame (x forward, y right), x increasing; `s0`: distance driven so far (m)."""
    px, py = path_xy[:, 0], path_xy[:, 1]
    ps = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(px), np.diff(py)))])
    # a row of the picture is one distance ahead (the camera has no roll): per row, not per pixel
    ahead = self.gx[:, 0]
    d = self.gy - np.interp(ahead, px, py).astype(np.float32)[:, None]  # lateral distance from the lane centre
    s = (s0 + np.interp(ahead, px, ps)).astype(np.float32)[:, None]      # distance along the road
    abs_d = np.abs(d)
    look = self.look

    texture_rows = ((s * 6.0).astype(np.int32) & (self.texture.shape[0] - 1)) * self.texture.shape[1]
    d *= 6.0
    cols = d.astype(np.int32)
    cols &= self.texture.shape[1] - 1
    cols += texture_rows
    grain = self.texture.ravel().take(cols)
    on_road = abs_d < self.road_edges[1] + 0.3
    lum = np.multiply(grain, 0.5)
    lum += look.grass                                  # the verge
    np.copyto(lum, np.add(grain, look.asphalt, out=grain), where=on_road)  # the road

    # the road is symmetric about its centre line: one distance per kind of marking. Paint covers
    # a few pixels of each row: mixed only there (elsewhere its share is exactly 0)
    dashed = np.fmod(s, look.dash + look.gap) < look.dash
    reach = LINE_WIDTH / 2 + self.footprint / 2
    lines = self._coverage(abs_d, self.lane_lines[1], reach)
    lines *= dashed
    paint = np.maximum(lines, self._coverage(abs_d, self.road_edges[1], reach, out=d), out=lines)
    painted = paint > 0
    share = paint[painted]
    lum[painted] = lum[painted] * (1 - share) + look.paint * share
    # the haze is 0 but for the few farthest rows
    far = self.hazy_from
    lum[:far] = lum[:far] * (1 - self.haze[:far]) + look.haze * self.haze[:far]

    frame = np.empty((self.h * 3 // 2, self.w), np.uint8)  # yuv420p: Y, then U and V planes back to back
    y = frame[:self.h]
    y[:self.top] = self.sky_y
    np.clip(lum, 0, 255, out=lum)
    y[self.top:] = lum

    # chroma at half resolution, sampled at the even rows and columns: green verge, grey road, pale blue sky
    chroma = frame.reshape(-1)[self.h * self.w:].reshape(2, self.h // 2, self.w // 2)
    chroma.fill(128)
    u, v = chroma
    first = (self.top + 1) // 2  # the first half row whose full row is below the horizon
    grass_half = ~on_road[2 * first - self.top::2, ::2] & (self.haze[2 * first - self.top::2] < 0.5)
    u[first:][grass_half], v[first:][grass_half] = look.grass_uv
    u[: self.top // 2] = 140
    return frame

  def _coverage(self, abs_d: np.ndarray, at: float, reach: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """How much of each pixel a marking centred `at` m either side of the centre line covers, 0-1:
    its half width plus half a pixel (`reach`) less the pixel's distance from it, in pixels."""
    c = np.subtract(abs_d, at, out=out)
    np.abs(c, out=c)
    np.subtract(reach, c, out=c)
    c /= self.footprint
    return np.clip(c, 0.0, 1.0, out=c)


def path_ahead(local: np.ndarray, extend_m: float = MAX_RANGE + 20.0) -> np.ndarray:
  """The driven path (x, y) ahead of the car from positions in its device frame: kept while x
  increases, then extended straight along its last heading so the road reaches the horizon."""
  xy = local[:, :2]
  keep = np.concatenate([[True], np.diff(np.maximum.accumulate(xy[:, 0])) > 1e-3])
  xy = xy[keep & (xy[:, 0] >= np.maximum.accumulate(xy[:, 0]) - 1e-9)]
  if len(xy) < 2:
    heading = np.array([1.0, 0.0])
    xy = np.array([[0.0, 0.0]])
  else:
    heading = xy[-1] - xy[max(len(xy) - 10, 0)]
    heading = heading / max(np.linalg.norm(heading), 1e-6)
    if heading[0] <= 0.05:
      heading = np.array([1.0, 0.0])
  start = np.array([[-50.0, 0.0]])  # behind the camera: a straight stub so interp is defined
  tail = xy[-1] + heading * max(extend_m - xy[-1, 0], 1.0)
  return np.vstack([start, xy, tail])
