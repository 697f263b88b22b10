"""`dualpilot synth-drive OUT [--from SEGMENT] [--seconds N]`: a complete comma2k19-layout segment
whose video is rendered from the drive's poses (see tools/lib/synth.py)."""
from __future__ import annotations

import argparse
import contextlib
import multiprocessing as mp
import shutil
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from common.comma2k19 import DriveError, Segment
from common.poses import levelled
from common.video import HevcWriter
from runtime.lib.camera import FULL_H, FULL_W
from tools.lib.synth import RoadRenderer, path_ahead

DEFAULT_DRIVE = Path(__file__).resolve().parent / "data" / "default_drive"
KEPT_POSE_FILES = ("frame_times", "frame_gps_times")
FLAT_POSE_FILES = ("frame_positions", "frame_orientations", "frame_velocities")  # written laid flat
CAN_DIRS = ("raw_can", "speed", "steering_angle", "wheel_speed", "radar")


def add_arguments(p: argparse.ArgumentParser) -> None:
  p.add_argument("out", type=Path, help="segment folder to write")
  p.add_argument("--from", dest="source", type=Path, default=None,
                 help="comma2k19 segment whose poses and CAN to use (default: the bundled example drive)")
  p.add_argument("--seconds", type=float, default=None, help="keep only the first N seconds")
  p.add_argument("--quiet", action="store_true")


def run(args: argparse.Namespace) -> int:
  try:
    synth_drive(args.source or DEFAULT_DRIVE, args.out, args.seconds, progress=not args.quiet)
  except DriveError as e:
    print(f"synth-drive: {e}", file=sys.stderr)
    return 1
  return 0


def _save(path: Path, arr: np.ndarray) -> None:
  path.parent.mkdir(parents=True, exist_ok=True)
  with open(path, "wb") as f:  # comma2k19 files are .npy without the extension
    np.save(f, arr)


def trim_segment(src: Path, out: Path, seconds: float | None) -> Segment:
  """Copy poses and CAN of `src` into `out`, keeping the first `seconds` of frames. The poses
  are laid flat (`levelled`): the video shows a flat road from a level camera, so its labels
  have no hills and no pitch either."""
  seg = Segment(src)
  t0 = seg.frame_times[0]
  n = seg.num_pose_frames if seconds is None else int(np.searchsorted(seg.frame_times, t0 + seconds - 1e-6))
  if n < 2:
    raise DriveError(f"{src}: fewer than 2 frames in the first {seconds} s")
  for name in KEPT_POSE_FILES:
    p = src / "global_pose" / name
    if p.exists():
      _save(out / "global_pose" / name, np.load(p)[:n])
  logged = (src / "global_pose/frame_velocities").exists()
  velocities = seg.velocities[:n] if logged else np.gradient(seg.positions[:n], seg.frame_times[:n], axis=0)
  flat = levelled(seg.positions[:n], seg.orientations[:n], velocities)
  for name, arr in zip(FLAT_POSE_FILES, flat, strict=True):
    _save(out / "global_pose" / name, arr)
  copy_can(src, out, seg.frame_times[n - 1] + 0.05)
  return Segment(out)


def copy_can(src: Path, out: Path, t_end: float) -> None:
  """The CAN of `src` before `t_end` (its clock) into `out`, and its car (a CAR file, or what its
  CAN fingerprints as)."""
  for name in CAN_DIRS:
    d = src / "processed_log/CAN" / name
    if not (d / "t").exists():
      continue
    t = np.load(d / "t")
    keep = t < t_end
    for f in d.iterdir():
      _save(out / "processed_log/CAN" / name / f.name, np.load(f)[keep])
  for extra in ("LICENSE", "SOURCE.md", "CAR"):
    if (src / extra).exists():
      shutil.copy(src / extra, out / extra)
  if not (out / "CAR").exists() and Segment(src).has_can():  # the car its CAN fingerprints as, when it can be told
    from car.fingerprint import identify
    from car.interface import CarError
    from msgs.can_logs import read_can_log
    with contextlib.suppress(CarError):
      (out / "CAR").write_text(identify(read_can_log(src), str(src)) + "\n")


_worker: tuple[Segment, RoadRenderer, np.ndarray] | None = None


def _init_worker(path: Path) -> None:
  global _worker
  seg = Segment(path)
  travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(seg.positions, axis=0), axis=1))])
  _worker = (seg, RoadRenderer(), travelled)


def _render_frame(i: int) -> np.ndarray:
  seg, renderer, travelled = _worker
  return renderer.render(path_ahead(seg.path_in_frame(i, i + 400)), float(travelled[i]))


def render_video(seg: Segment, progress: bool = True) -> None:
  n = seg.num_pose_frames
  writer = HevcWriter(seg.video_path, FULL_W, FULL_H)
  t_start = t_last = time.monotonic()
  # render in another process while x265 encodes here: both are CPU-bound and hold the GIL
  with mp.get_context("spawn").Pool(1, initializer=_init_worker, initargs=(seg.path,)) as pool:
    try:
      for i, yuv in enumerate(pool.imap(_render_frame, range(n), chunksize=2)):
        writer.write(yuv)
        if i == min(n - 1, 20):
          cv2.imwrite(str(seg.path / "preview.png"), cv2.cvtColor(yuv, cv2.COLOR_YUV2BGR_I420))
        if progress and (time.monotonic() - t_last > 1.0 or i == n - 1):
          t_last = time.monotonic()
          fps = (i + 1) / max(t_last - t_start, 1e-6)
          print(f"\rsynth-drive: rendering + encoding frame {i + 1}/{n} ({fps:.0f} frames/s)", end="", file=sys.stderr, flush=True)
    finally:
      writer.close()
  if progress:
    print(file=sys.stderr)


def synth_drive(src: Path, out: Path, seconds: float | None = None, progress: bool = True) -> Segment:
  out.mkdir(parents=True, exist_ok=True)
  seg = trim_segment(Path(src), out, seconds)
  render_video(seg, progress)
  return seg
