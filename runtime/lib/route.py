"""An openpilot route's segment folder as a drive: its road camera video (fcamera.hevc), the
times the route logged for each of its frames (roadEncodeIdx, else roadCameraState), its CAN,
its car (carParams), its calibration (liveCalibration) and openpilot's own plans (modelV2), all
from its rlog (or qlog). It offers what camerad and the run need of a comma2k19 Segment.

The rlog's clock (logMonoTime, the frames' timestamps) is the drive's clock here, in seconds.
"""
from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import av
import numpy as np

from common.comma2k19 import DriveError, RawCan, Segment, VideoFrame
from common.video import decode_nv12
from msgs.logreader import read_log, route_log
from runtime.lib.camera import FULL_H, FULL_W

CAMERA_FILE = "fcamera.hevc"  # the road camera at full rate and size (EON / comma two: 1164x874)


@dataclass
class Calibration:
  t: float                        # s, when the route logged it
  rpy: tuple[float, float, float]  # rad, rpyCalib
  calibrated: bool


@dataclass
class RouteLog:
  """What a drive needs from a route's log, read once."""
  frames: dict[int, tuple[int, int]] = field(default_factory=dict)      # video index -> (camera frameId, SOF ns)
  camera_states: list[tuple[int, int]] = field(default_factory=list)     # (frameId, SOF ns) of roadCameraState
  can: list[tuple[float, int, bytes, int]] = field(default_factory=list)
  fingerprint: str | None = None
  calibrations: list[Calibration] = field(default_factory=list)
  plans: dict[int, np.ndarray] = field(default_factory=dict)             # camera frameId -> (33, 3) modelV2 position


def read_route_log(path: Path) -> RouteLog:
  out = RouteLog()
  wanted = {"roadEncodeIdx", "roadCameraState", "can", "carParams", "liveCalibration", "modelV2"}
  for ev in read_log(path, wanted):
    which = ev.which()
    if which == "roadEncodeIdx":
      e = ev.roadEncodeIdx
      if str(e.type) == "fullHEVC":
        out.frames[e.segmentId] = (e.frameId, e.timestampSof)
    elif which == "roadCameraState":
      out.camera_states.append((ev.roadCameraState.frameId, ev.roadCameraState.timestampSof))
    elif which == "can":
      out.can += [(ev.logMonoTime / 1e9, c.address, bytes(c.dat), c.src) for c in ev.can]
    elif which == "carParams":
      out.fingerprint = ev.carParams.carFingerprint or out.fingerprint
    elif which == "liveCalibration":
      c = ev.liveCalibration
      if len(c.rpyCalib) == 3:
        out.calibrations.append(Calibration(ev.logMonoTime / 1e9, tuple(c.rpyCalib), str(c.calStatus) == "calibrated"))
    elif which == "modelV2":
      p = ev.modelV2.position
      if len(p.x) == 33:
        out.plans[ev.modelV2.frameId] = np.stack([p.x, p.y, p.z], 1)
  return out


class Route:
  """One segment folder of an openpilot route, as a drive."""

  def __init__(self, path: str | Path):
    self.path = Path(path)
    self.log_path = route_log(self.path)
    if self.log_path is None:
      raise DriveError(f"{self.path}: no rlog or qlog in this folder: not an openpilot route segment")
    if not self.video_path.exists():
      raise DriveError(f"{self.path}: no {CAMERA_FILE}: download the road camera with the route "
                       f"(the log alone has no frames to replay)")
    self.log = read_route_log(self.log_path)
    indexed = [self.log.frames[k] for k in sorted(self.log.frames)]
    source = indexed if indexed else sorted(self.log.camera_states)  # frame k of the file is the k-th frame logged
    if not source:
      raise DriveError(f"{self.log_path}: no roadEncodeIdx and no roadCameraState: the frames' times are unknown")
    self.camera_frame_ids = np.array([fid for fid, _ in source], np.int64)
    self.frame_times = np.array([sof for _, sof in source], np.float64) / 1e9
    if (np.diff(self.frame_times) <= 0).any():
      raise DriveError(f"{self.log_path}: the logged frame times do not increase")

  @property
  def video_path(self) -> Path:
    return self.path / CAMERA_FILE

  def has_video(self) -> bool:
    return self.video_path.exists()

  @property
  def num_pose_frames(self) -> int:
    return len(self.frame_times)

  @property
  def car(self) -> str | None:
    """The opendbc platform the route's carParams names (None: the route did not log one)."""
    return self.log.fingerprint

  def has_can(self) -> bool:
    return bool(self.log.can)

  def raw_can(self) -> RawCan:
    can = sorted(self.log.can, key=lambda f: f[0])
    return RawCan(np.array([f[0] for f in can], np.float64), np.array([f[1] for f in can], np.int64),
                  np.array([f[2] for f in can], "S64"), np.array([f[3] for f in can], np.int64))

  def frames(self, start: int = 0) -> Iterator[VideoFrame]:
    check_size(self.video_path)
    yield from decode_nv12(self.video_path, start)


def check_size(video: Path) -> None:
  """The frame ring and the warp are the EON's road camera: say so when the video is another's."""
  try:
    with av.open(str(video), format="hevc") as container:
      stream = container.streams.video[0]
      w, h = stream.codec_context.width, stream.codec_context.height
  except (av.error.FFmpegError, OSError, IndexError) as e:
    raise DriveError(f"{video}: not a raw HEVC video ({e})") from None
  if (w, h) != (FULL_W, FULL_H) and w and h:
    raise DriveError(f"{video}: {w}x{h} frames; dualpilot replays the EON / comma two road camera "
                     f"({FULL_W}x{FULL_H}), as openpilot 0.8.10's Supercombo was trained on")


def open_drive(path: str | Path) -> Segment | Route:
  """A drive folder: a comma2k19-layout segment (global_pose/), else an openpilot route segment."""
  p = Path(path)
  if not p.is_dir():
    raise DriveError(f"{p}: no such drive folder")
  if (p / "global_pose").is_dir() or route_log(p) is None:
    return Segment(p)
  return Route(p)
