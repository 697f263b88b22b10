"""Training data as OP-Deepdive's repository makes it (data.py, Comma2k19SequenceDataset), from
comma2k19-layout segments:

- inputs: every frame warped and resized by runtime/lib/preprocess (the code modeld_deepdive
  runs), kept as the 128x256 RGB bytes before normalisation (a 98 KB frame; cached on disk), and
  normalised when a batch is made; a frame is stacked with the one before it (the first frame of
  a drive with itself, as the daemon pairs it);
- labels: the car's future positions from global_pose in the frame's device frame at the 33
  anchor times over 10 s, the repo's way (the next 200 frames taken to lie at linspace(0, 10,
  200) s) or at the drive's true timestamps (`exact`); a frame has a label when 10 s of drive
  follow it;
- sequences: windows of consecutive labelled frames, the GRU state zero at each window's start.
  `random` is the repo's sampling (one window of `seq_len` frames at a random place per segment
  per epoch); `all` tiles every labelled frame once per epoch. `flip` mirrors half the windows,
  as the repo's augmentation (off by default there too).
"""
from __future__ import annotations

import hashlib
import multiprocessing as mp
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.comma2k19 import Segment, future_trajectory, paper_future_trajectory
from common.constants import T_IDXS_F64
from common.frames import DriveError
from common.paths import cache_dir
from runtime.lib.camera import camera_frame_from_model_frame
from runtime.lib.preprocess import deepdive_normalize, deepdive_pixels, nv12_to_bgr

HORIZON_S = float(T_IDXS_F64[-1])


def find_data(paths: Iterable[Path], root: Path | None = None) -> list[Path]:
  """Segments named by the arguments: a segment folder, a folder holding segments (at any depth),
  or a split file (the repo's train/val .txt: one segment a line, relative to `root`, else to the
  file's folder)."""
  from tools.batch import find_segments
  found: list[Path] = []
  for p in map(Path, paths):
    if p.is_file():
      base = root or p.parent
      lines = [ln.strip() for ln in p.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
      if not lines:
        raise DriveError(f"{p}: a split file with no segments")
      found += [base / ln for ln in lines]
    elif not p.exists():
      raise DriveError(f"{p}: no such segment, folder or split file")
    else:
      found += find_segments([p])
  return list(dict.fromkeys(found))


def labels_of(seg: Segment, kind: str) -> np.ndarray:
  """(n, 33, 3) the labels of the first n frames: those 10 s of drive follow."""
  out = []
  for i in range(seg.num_pose_frames):
    if kind == "repo":
      gt = paper_future_trajectory(seg.positions, seg.orientations, i)
      if gt is None:
        break
    else:
      gt, valid = future_trajectory(seg.frame_times, seg.positions, seg.orientations, i)
      if not valid:
        break
    out.append(gt)
  return np.asarray(out, np.float32).reshape(-1, 33, 3)


def _key(seg: Segment) -> str:
  st = seg.video_path.stat()
  return hashlib.sha1(f"{seg.video_path.resolve()}|{st.st_size}|{st.st_mtime_ns}".encode()).hexdigest()[:20]


def frames_path(seg: Segment) -> Path:
  return cache_dir() / "train-frames" / f"{_key(seg)}.npy"


def decode_pixels(path: Path) -> Path:
  """The segment's frames as the model's pixels, (n, 128, 256, 3) uint8, cached on disk; a video
  with fewer frames than poses is refused."""
  seg = Segment(path)
  if not seg.has_video():
    raise DriveError(f"{seg.video_path}: missing; a training segment needs its video")
  out = frames_path(seg)
  if out.exists():
    return out
  cam_from_model = camera_frame_from_model_frame()  # the calibration modeld_deepdive warps with by default
  n = seg.num_pose_frames
  pixels = np.zeros((n, 128, 256, 3), np.uint8)
  k = 0
  for frame in seg.frames():
    if k == n:
      break
    if frame.y is None:  # a picture the decoder could not make: no input to train on
      raise DriveError(f"{seg.video_path}: {frame.error}; a training segment needs every frame")
    pixels[k] = deepdive_pixels(nv12_to_bgr(frame.y, frame.uv), cam_from_model)
    k += 1
  if k < n:
    raise DriveError(f"{seg.video_path}: {k} frames for {n} poses; the video is shorter than its poses")
  out.parent.mkdir(parents=True, exist_ok=True)
  tmp = out.with_suffix(f".{mp.current_process().pid}.tmp")
  with open(tmp, "wb") as f:
    np.save(f, pixels)
  tmp.replace(out)
  return out


@dataclass
class Drive:
  path: Path
  pixels: np.ndarray  # (n, 128, 256, 3) uint8, memory-mapped
  labels: np.ndarray  # (m, 33, 3), m <= n: the labelled frames

  @property
  def labelled(self) -> int:
    return len(self.labels)


def load_drives(paths: list[Path], labels: str, workers: int = 1, progress=None) -> list[Drive]:
  """Every segment's pixels (decoded once, `workers` at a time) and labels; one line for a
  segment that cannot be used."""
  segs = [Segment(p) for p in paths]  # poses checked before any decoding
  for seg in segs:
    if seg.frame_times[-1] - seg.frame_times[0] < HORIZON_S:
      raise DriveError(f"{seg.path}: {seg.frame_times[-1] - seg.frame_times[0]:.1f} s long; a label needs {HORIZON_S:g} s of "
                       f"drive after its frame")
    if not seg.has_video():
      raise DriveError(f"{seg.video_path}: missing; a training segment needs its video")
  todo = [seg.path for seg in segs if not frames_path(seg).exists()]
  if todo:
    if workers > 1 and len(todo) > 1:
      with mp.get_context("spawn").Pool(min(workers, len(todo))) as pool:
        for k, _ in enumerate(pool.imap_unordered(decode_pixels, todo)):
          if progress:
            progress(k + 1, len(todo))
    else:
      for k, p in enumerate(todo):
        decode_pixels(p)
        if progress:
          progress(k + 1, len(todo))
  return [Drive(seg.path, np.load(frames_path(seg), mmap_mode="r"), labels_of(seg, labels)) for seg in segs]


@dataclass(frozen=True)
class Window:
  drive: int
  start: int
  length: int
  flip: bool = False  # mirrored left to right, its labels' y negated (the repo's random flip)


def windows(drives: list[Drive], seq_len: int, sampling: str, rng: np.random.Generator, flip: bool = False) -> list[Window]:
  """An epoch's windows; with `flip`, each mirrored with probability 1/2 (a whole window, so its
  GRU sequence stays one world)."""
  out = []
  for d, drive in enumerate(drives):
    n = drive.labelled
    if sampling == "random":
      length = min(seq_len, n)
      out.append(Window(d, int(rng.integers(0, n - length + 1)), length))
    else:
      out += [Window(d, s, min(seq_len, n - s)) for s in range(0, n, seq_len)]
  if flip:
    out = [Window(w.drive, w.start, w.length, bool(rng.random() < 0.5)) for w in out]
  return out


def batches(wins: list[Window], batch_size: int, rng: np.random.Generator) -> list[list[Window]]:
  """Windows shuffled, then grouped by length (a batch steps its windows together)."""
  order = [wins[i] for i in rng.permutation(len(wins))]
  by_len: dict[int, list[Window]] = {}
  for w in order:
    by_len.setdefault(w.length, []).append(w)
  out = [group[i:i + batch_size] for group in by_len.values() for i in range(0, len(group), batch_size)]
  return [out[i] for i in rng.permutation(len(out))]


def frame_pair(drive: Drive, i: int, out: np.ndarray | None = None) -> np.ndarray:
  """The network's input (6, 128, 256) at frame i: the frame before (frame 0 twice), then frame i."""
  out = np.empty((6, 128, 256), np.float32) if out is None else out
  out[:3] = deepdive_normalize(drive.pixels[max(i - 1, 0)])
  out[3:] = deepdive_normalize(drive.pixels[i])
  return out


def step_inputs(drives: list[Drive], batch: list[Window], t: int) -> tuple[np.ndarray, np.ndarray]:
  """The batch's inputs (B, 6, 128, 256) and labels (B, 33, 3) at step t of its windows."""
  imgs = np.empty((len(batch), 6, 128, 256), np.float32)
  labels = np.empty((len(batch), 33, 3), np.float32)
  for b, w in enumerate(batch):
    drive, i = drives[w.drive], w.start + t
    frame_pair(drive, i, imgs[b])
    labels[b] = drive.labels[i]
    if w.flip:  # the model frame is symmetric about its centre column (cx 256 of 512), as the road
      imgs[b] = imgs[b, :, :, ::-1]
      labels[b, :, 1] *= -1
  return imgs, labels
