"""Reader of comma2k19 segments: video, global_pose, raw and decoded CAN, ground-truth plans.

A segment is a folder holding `video.hevc` (raw HEVC, 1164x874, 20 fps, no timing: frames are
counted by decoding), `global_pose/frame_{times,positions,orientations,velocities}` (ECEF; the
quaternion w,x,y,z rotates device -> ECEF) and `processed_log/CAN/...`.
"""
from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.can import ECHO_BUS, CanFrame
from common.constants import T_IDXS
from common.frames import DriveError, VideoFrame
from common.video import decode_nv12, probe_video


def rot_from_quat(q: np.ndarray) -> np.ndarray:
  """Rotation matrices (N,3,3) of quaternions (N,4) given as w, x, y, z."""
  q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
  q = q / np.linalg.norm(q, axis=1, keepdims=True)
  w, x, y, z = q.T
  return np.stack([
    np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
    np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
    np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
  ], 1)


def _load(path: Path) -> np.ndarray:
  if not path.exists():
    raise DriveError(f"{path}: missing; a comma2k19 segment needs it")
  try:
    return np.load(path, allow_pickle=False)
  except (OSError, ValueError) as e:
    raise DriveError(f"{path}: unreadable ({str(e).splitlines()[0]})") from None


def _check_poses(pose: Path, times: np.ndarray, positions: np.ndarray, orientations: np.ndarray) -> None:
  """One line naming the file and what is wrong with it, before anything plays."""
  if times.ndim != 1 or len(times) < 2:
    raise DriveError(f"{pose / 'frame_times'}: expected a list of at least 2 times, got shape {times.shape}")
  n = len(times)
  for name, arr, width in (("frame_positions", positions, 3), ("frame_orientations", orientations, 4)):
    if arr.shape != (n, width):
      raise DriveError(f"{pose / name}: expected shape ({n}, {width}) to match frame_times, got {arr.shape}")
  for name, arr in (("frame_times", times), ("frame_positions", positions), ("frame_orientations", orientations)):
    bad = np.flatnonzero(~np.isfinite(arr).reshape(len(arr), -1).all(axis=1))
    if len(bad):
      raise DriveError(f"{pose / name}: frame {bad[0]} is not a finite number ({len(bad)} such frames)")
  if (np.diff(times) <= 0).any():
    k = int(np.flatnonzero(np.diff(times) <= 0)[0]) + 1
    raise DriveError(f"{pose / 'frame_times'}: times must increase; frame {k} ({times[k]}) is not after frame {k - 1}")


@dataclass
class RawCan:
  t: np.ndarray        # s, the drive's clock
  address: np.ndarray
  data: np.ndarray     # |S8: numpy strips trailing zero bytes; pad to the DBC's length when packing
  src: np.ndarray      # bus; 128+ are the panda's echoes of frames it sent

  def __len__(self) -> int:
    return len(self.t)

  def frames(self, pad: Callable[[int, bytes, int], bytes] | None = None) -> list[CanFrame]:
    """The columns as CanFrames in time order. `pad(address, dat, bus)` gives each frame the
    length the log stripped; an echo is padded as the frame on its own bus was."""
    order = np.argsort(self.t, kind="stable")
    t_ns = np.round(self.t[order] * 1e9).astype(np.int64).tolist()
    address, src = self.address[order].tolist(), self.src[order].tolist()
    data = [bytes(d) for d in self.data[order]]
    if pad is not None:
      data = [pad(a, d, b % ECHO_BUS) for a, d, b in zip(address, data, src, strict=True)]
    return [CanFrame(*f) for f in zip(address, data, src, t_ns, strict=True)]


class Segment:
  def __init__(self, path: str | Path):
    self.path = Path(path)
    if not self.path.is_dir():
      raise DriveError(f"{self.path}: no such segment folder")
    pose = self.path / "global_pose"
    self.frame_times = _load(pose / "frame_times").astype(np.float64)
    self.positions = _load(pose / "frame_positions").astype(np.float64)
    self.orientations = _load(pose / "frame_orientations").astype(np.float64)
    _check_poses(pose, self.frame_times, self.positions, self.orientations)
    self._velocities: np.ndarray | None = None

  # --- poses ---

  @property
  def velocities(self) -> np.ndarray:
    if self._velocities is None:
      self._velocities = _load(self.path / "global_pose/frame_velocities").astype(np.float64)
    return self._velocities

  @property
  def num_pose_frames(self) -> int:
    return len(self.frame_times)

  @property
  def video_path(self) -> Path:
    return self.path / "video.hevc"

  def has_video(self) -> bool:
    return self.video_path.exists()

  @property
  def car(self) -> str | None:
    """The opendbc platform of the car that was driven, when the segment says (a CAR file)."""
    p = self.path / "CAR"
    return (p.read_text().strip() or None) if p.exists() else None

  def has_can(self) -> bool:
    return (self.path / "processed_log/CAN/raw_can/t").exists()

  # what an openpilot route also has (runtime/lib/route.py): a comma2k19 segment logged neither
  @property
  def calibrations(self) -> tuple:
    return ()

  @property
  def logged_plans(self) -> dict:
    return {}

  def probe(self) -> None:
    """Fail in one line, before a stack starts, when the video cannot be replayed."""
    probe_video(self.video_path)

  def device_from_ecef(self, i: int) -> np.ndarray:
    return rot_from_quat(self.orientations[i])[0].T

  def path_in_frame(self, i: int, j_end: int | None = None) -> np.ndarray:
    """Positions of frames i..j_end-1 expressed in frame i's device frame (x fwd, y right, z down)."""
    j_end = self.num_pose_frames if j_end is None else j_end
    return (self.positions[i:j_end] - self.positions[i]) @ self.device_from_ecef(i).T

  def ground_truth(self, i: int) -> tuple[np.ndarray, bool]:
    """The human's future trajectory of frame i at T_IDXS: (33,3) in frame i's device frame, and
    whether 10 s of drive remain after it (if not, the tail is held at the last pose)."""
    return future_trajectory(self.frame_times, self.positions, self.orientations, i)

  # --- CAN ---

  def raw_can(self) -> RawCan:
    d = self.path / "processed_log/CAN/raw_can"
    can = RawCan(_load(d / "t").astype(np.float64), _load(d / "address").astype(np.int64),
                 _load(d / "data"), _load(d / "src").astype(np.int64))
    if not (len(can.t) == len(can.address) == len(can.data) == len(can.src)):
      raise DriveError(f"{d}: t, address, data and src disagree in length")
    return can

  def can_frames(self, pad: Callable[[int, bytes, int], bytes] | None = None) -> list[CanFrame]:
    """raw_can's frames in time order (see RawCan.frames)."""
    return self.raw_can().frames(pad)

  def decoded_can(self, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(t, value) of processed_log/CAN/<name> (`speed` in m/s, `steering_angle` in degrees)."""
    d = self.path / "processed_log/CAN" / name
    return _load(d / "t").astype(np.float64), _load(d / "value").astype(np.float64).reshape(-1)

  # --- video ---

  def frames(self, start: int = 0) -> Iterator[VideoFrame]:
    if not self.has_video():
      raise DriveError(f"{self.video_path}: missing; render one with `dualpilot synth-drive`")
    yield from decode_nv12(self.video_path, start)


PAPER_FUTURE_FRAMES = 200  # the repo's labels: 10 s * 20 Hz


def paper_future_trajectory(positions: np.ndarray, orientations: np.ndarray, i: int,
                            t_idxs: np.ndarray = T_IDXS) -> np.ndarray | None:
  """The OP-Deepdive repo's label of frame i (data.py, Comma2k19SequenceDataset): the positions of
  frames i .. i+199 in frame i's device frame, taken to lie at linspace(0, 10, 200) s and
  interpolated at t_idxs. Frame k is really at k/20 s, so its label at t is the position at
  0.995 t. None when fewer than 200 frames remain."""
  if i + PAPER_FUTURE_FRAMES > len(positions):
    return None
  local = (positions[i:i + PAPER_FUTURE_FRAMES] - positions[i]) @ rot_from_quat(orientations[i])[0]
  t = np.linspace(0, 10, num=PAPER_FUTURE_FRAMES)
  return np.stack([np.interp(t_idxs, t, local[:, k]) for k in range(3)], axis=1)


def future_trajectory(times: np.ndarray, positions: np.ndarray, orientations: np.ndarray, i: int,
                      t_idxs: np.ndarray = T_IDXS) -> tuple[np.ndarray, bool]:
  """Positions after frame i, in frame i's device frame, interpolated at t_idxs by the real
  timestamps. Valid when the drive lasts t_idxs[-1] beyond frame i."""
  dt = times[i:] - times[i]
  local = (positions[i:] - positions[i]) @ rot_from_quat(orientations[i])[0]  # == R.T applied to rows
  out = np.stack([np.interp(t_idxs, dt, local[:, k]) for k in range(3)], axis=1)
  return out, bool(dt[-1] >= t_idxs[-1] - 1e-6)
