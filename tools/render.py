"""`dualpilot render DIR [--drive SEG] --out FILE.mp4 | DIR/`: the run's camera frames with both
plans, the lane lines and road edges projected onto them, a bird's-eye panel with both plans and the
human trajectory, and the frameId and latencies written on each frame. A `dualpilot sim` run needs
no drive: its frames are drawn again from the log, and the bird's-eye panel shows the road's lane
lines and the path the car then drove.

Plans are drawn on the road: their points (device frame) are lowered by the camera's height,
as openpilot's UI does, then projected with the EON camera model.
"""
from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from common.comma2k19 import DriveError, Segment
from msgs.logreader import read_log
from runtime.lib.camera import CAMERA_HEIGHT, FULL_H, FULL_W, project_device_points
from runtime.lib.preprocess import nv12_to_bgr
from tools.eval import plan_points
from tools.lib.argtypes import run_folder
from tools.sim.view import is_sim_run, logged_frames

PANEL_W = 400
BEV_RANGE_X, BEV_RANGE_Y = 100.0, 20.0  # m ahead, m to each side
COLORS = {"supercombo": (255, 160, 0), "deepdive": (0, 140, 255), "merged": (0, 220, 0), "human": (255, 255, 255),
          "driven": (255, 255, 255), "lane": (110, 110, 110)}


def add_arguments(p: argparse.ArgumentParser) -> None:
  p.add_argument("dir", type=run_folder, help="a run's output folder, or one of its route's segment folders")
  p.add_argument("--drive", type=Path, default=None, help="the drive the run played (not for a `dualpilot sim` run)")
  p.add_argument("--out", type=Path, required=True, help="FILE.mp4, or a folder for PNG frames")
  p.add_argument("--max-frames", type=int, default=None)


def collect(run_dir: Path) -> dict:
  """Per frameId: the plans, lane lines, road edges and latencies the run produced for it."""
  frames: dict[int, dict] = defaultdict(dict)
  eof = {}
  for ev in read_log(run_dir, services={"roadCameraState", "modelV2Supercombo", "deepdivePlan", "modelV2", "planProvenance"}):
    w = ev.which()
    if w == "roadCameraState":
      eof[ev.roadCameraState.frameId] = ev.roadCameraState.timestampEof
      continue
    if w == "planProvenance":
      frames[ev.planProvenance.frameId]["source"] = str(ev.planProvenance.source)
      continue
    msg = getattr(ev, w)
    fid = msg.frameId
    name = {"modelV2Supercombo": "supercombo", "deepdivePlan": "deepdive", "modelV2": "merged"}[w]
    pts = plan_points(ev)
    if pts is not None:
      frames[fid][name] = pts
    if fid in eof:
      frames[fid][f"{name}_ms"] = (ev.logMonoTime - eof[fid]) / 1e6
    if w == "modelV2Supercombo":
      frames[fid]["lanes"] = [(np.stack([ln.x, ln.y, ln.z], 1), p) for ln, p in zip(msg.laneLines, msg.laneLineProbs,
                                                                                      strict=False) if len(ln.x)]
      frames[fid]["edges"] = [np.stack([e.x, e.y, e.z], 1) for e in msg.roadEdges if len(e.x)]
  return frames


def on_road(points: np.ndarray) -> np.ndarray:
  p = np.array(points, np.float64)
  p[:, 2] += CAMERA_HEIGHT
  return p


def draw_polyline(img: np.ndarray, points: np.ndarray, color: tuple, thickness: int) -> None:
  uv = project_device_points(on_road(points))
  good = np.isfinite(uv).all(axis=1) & (points[:, 0] > 2.0)
  pts = uv[good].round().astype(np.int32)
  if len(pts) >= 2:
    cv2.polylines(img, [pts], False, color, thickness, cv2.LINE_AA)


def bird_eye(info: dict, truth: np.ndarray | None, lanes: list[np.ndarray] = (), truth_name: str = "human") -> np.ndarray:
  panel = np.full((FULL_H, PANEL_W, 3), 30, np.uint8)

  def to_px(p: np.ndarray) -> np.ndarray:
    u = PANEL_W / 2 + p[:, 1] / BEV_RANGE_Y * (PANEL_W / 2)
    v = FULL_H - 20 - p[:, 0] / BEV_RANGE_X * (FULL_H - 40)
    return np.stack([u, v], 1).round().astype(np.int32)

  for x in range(0, int(BEV_RANGE_X) + 1, 20):
    v = int(FULL_H - 20 - x / BEV_RANGE_X * (FULL_H - 40))
    cv2.line(panel, (0, v), (PANEL_W, v), (60, 60, 60), 1)
    cv2.putText(panel, f"{x} m", (4, v - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (120, 120, 120), 1)
  for lane in lanes:
    cv2.polylines(panel, [to_px(lane)], False, COLORS["lane"], 1, cv2.LINE_AA)
  for name, pts in [(truth_name, truth), ("supercombo", info.get("supercombo")), ("deepdive", info.get("deepdive"))]:
    if pts is not None:
      cv2.polylines(panel, [to_px(pts)], False, COLORS[name], 2, cv2.LINE_AA)
  for i, name in enumerate(("supercombo", "deepdive", truth_name)):
    cv2.putText(panel, name, (PANEL_W - 110, 40 + 18 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.5, COLORS[name], 1)
  return panel


def render_frame(y: np.ndarray, uv: np.ndarray, fid: int, info: dict, truth: np.ndarray | None,
                 lanes: list[np.ndarray] = (), truth_name: str = "human") -> np.ndarray:
  img = nv12_to_bgr(y, uv)
  for pts, prob in info.get("lanes", []):
    shade = int(80 + 175 * float(np.clip(prob, 0, 1)))
    draw_polyline(img, pts, (shade, shade, shade), 2)
  for pts in info.get("edges", []):
    draw_polyline(img, pts, (0, 0, 255), 2)
  for name, thickness in (("supercombo", 4), ("deepdive", 4), ("merged", 1)):
    if name in info:
      draw_polyline(img, info[name], COLORS[name], thickness)
  text = [f"frame {fid}  plan: {info.get('source', '-')}"]
  lat = "  ".join(f"{n} {info[f'{n}_ms']:.0f} ms" for n in ("supercombo", "deepdive", "merged") if f"{n}_ms" in info)
  if lat:
    text.append(f"EOF -> {lat}")
  for i, line in enumerate(text):
    cv2.putText(img, line, (12, 30 + 28 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2, cv2.LINE_AA)
  return np.concatenate([img, bird_eye(info, truth, lanes, truth_name)], axis=1)


class Mp4Writer:
  def __init__(self, path: Path, width: int, height: int, fps: int = 20):
    import av
    self.container = av.open(str(path), "w")
    codec = "libx264" if "libx264" in av.codecs_available else "mpeg4"
    self.stream = self.container.add_stream(codec, rate=fps)
    self.stream.width, self.stream.height, self.stream.pix_fmt = width, height, "yuv420p"

  def write(self, bgr: np.ndarray) -> None:
    import av
    for packet in self.stream.encode(av.VideoFrame.from_ndarray(bgr, format="bgr24")):
      self.container.mux(packet)

  def close(self) -> None:
    for packet in self.stream.encode():
      self.container.mux(packet)
    self.container.close()


def drive_frames(drive: Path) -> Iterator:
  """(frameId, y, uv, the human's path, no lane lines) of each decoded frame of a drive; the drive
  is opened here, so that a bad one fails before anything is written."""
  seg = Segment(drive)

  def frames() -> Iterator:
    for vf in seg.frames():
      if vf.y is not None:
        gt, valid = seg.ground_truth(vf.index) if vf.index < seg.num_pose_frames else (None, False)
        yield vf.index, vf.y, vf.uv, gt if valid else None, []
  return frames()


def render(run_dir: Path, drive: Path | None, out: Path, max_frames: int | None = None) -> int:
  sim = drive is None and is_sim_run(run_dir)
  if drive is None and not sim:
    raise DriveError(f"{run_dir}: give --drive, the drive this run played (only a `dualpilot sim` run needs none)")
  source = logged_frames(run_dir) if sim else drive_frames(drive)
  frames = collect(run_dir)
  if not frames:
    raise DriveError(f"{run_dir}: the log has no model output to draw")
  to_mp4 = out.suffix.lower() == ".mp4"
  if to_mp4:
    out.parent.mkdir(parents=True, exist_ok=True)
    writer = Mp4Writer(out, FULL_W + PANEL_W, FULL_H)
  else:
    out.mkdir(parents=True, exist_ok=True)
  n = 0
  try:
    for fid, y, uv, truth, lanes in source:
      if fid not in frames:
        continue
      img = render_frame(y, uv, fid, frames[fid], truth, lanes, "driven" if sim else "human")
      if to_mp4:
        writer.write(img)
      else:
        cv2.imwrite(str(out / f"frame_{fid:05d}.png"), img)
      n += 1
      if max_frames and n >= max_frames:
        break
  finally:
    if to_mp4:
      writer.close()
  return n


def run(args: argparse.Namespace) -> int:
  try:
    n = render(args.dir, args.drive, args.out, args.max_frames)
  except (DriveError, FileNotFoundError) as e:
    print(f"render: {e}", file=sys.stderr)
    return 1
  print(f"render: {n} frames -> {args.out}")
  return 0
