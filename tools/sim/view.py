"""What the simulated car's camera sees, the same for the bridge (live frames) and `dualpilot
render` (the frames again, from the log's simState): the road's centre line ahead in the car's
device frame, drawn by tools/lib/synth's renderer, as the NV12 the frame ring carries."""
from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np

from msgs.logreader import read_log
from runtime.lib.camera import FULL_H, FULL_W
from tools.lib.synth import Look, RoadRenderer
from tools.sim.road import Road, from_file

AHEAD_M = 250.0
DRIVEN_STEPS = 1000  # the driven path drawn ahead of each frame: 10 s, the plans' horizon


def centre_ahead(road: Road, s: float, x: float, y: float, yaw: float) -> np.ndarray:
  """(501, 2) the lane centre from the car's place on the road to AHEAD_M on, device frame."""
  return road.to_device(road.points(s + np.linspace(0.0, AHEAD_M, 501)), x, y, yaw)


def renderer_for(road: Road, look: Look | None = None) -> RoadRenderer:
  """The renderer of this road: its lane width, in the default look unless given another."""
  return RoadRenderer(look=replace(look or Look(), lane_width=road.lane_width))


def picture(renderer: RoadRenderer, ahead: np.ndarray, s: float) -> np.ndarray:
  """The frame as the renderer's yuv420p (I420), what a video writer takes."""
  path = np.vstack([[-50.0, float(np.interp(0.0, ahead[:, 0], ahead[:, 1]))], ahead[ahead[:, 0] > 0]])
  return renderer.render(path, s)


def camera_frame(renderer: RoadRenderer, ahead: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray]:
  """(y, uv): the frame as NV12 (the renderer's I420 chroma planes interleaved)."""
  yuv = picture(renderer, ahead, s)
  quarter = (FULL_H // 2) * (FULL_W // 2)
  chroma = yuv[FULL_H:].ravel()
  uv = np.stack([chroma[:quarter], chroma[quarter:]], axis=1).reshape(FULL_H // 2, FULL_W)
  return yuv[:FULL_H], uv


def is_sim_run(run_dir: Path) -> bool:
  return (run_dir / "road.json").is_file()


def logged_frames(run_dir: Path) -> Iterator[tuple[int, np.ndarray, np.ndarray, np.ndarray, list[np.ndarray]]]:
  """A simulator run's frames again, from its log: (frameId, y, uv, the path the car then drove
  over the next 10 s, the lane lines), device frame; the pictures are the ones the models saw."""
  road = from_file(run_dir / "road.json")
  states = [e.simState for e in read_log(run_dir, services={"simState"})]
  xy = np.array([[st.x, st.y] for st in states])
  renderer = renderer_for(road)
  shown = -1
  for k, st in enumerate(states):
    if st.frameId <= shown:  # the frame's own step comes first; the next four carry its id on
      continue
    shown = st.frameId
    ahead = centre_ahead(road, st.distance, st.x, st.y, st.yaw)
    y, uv = camera_frame(renderer, ahead, st.distance)
    driven = road.to_device(xy[k:k + DRIVEN_STEPS], st.x, st.y, st.yaw)
    near = st.distance + np.linspace(0.0, 120.0, 121)
    lanes = [road.to_device(road.points(near, left), st.x, st.y, st.yaw) for left in (-road.lane_width / 2, road.lane_width / 2)]
    yield st.frameId, y, uv, driven, lanes
