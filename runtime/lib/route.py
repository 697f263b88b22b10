"""An openpilot route's segment folder as a drive: its road camera video (fcamera.hevc, else the
small qcamera.ts scaled up to the camera's size), the times the route logged for each of its
frames (roadEncodeIdx / qRoadEncodeIdx, else roadCameraState), its CAN,
its car (carParams), its calibration (liveCalibration) and openpilot's own plans (modelV2), all
from its rlog (or qlog). It offers what camerad and the run need of a comma2k19 Segment.

The rlog's clock (logMonoTime, the frames' timestamps) is the drive's clock here, in seconds.
"""
from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import av
import cv2
import numpy as np

from common.can import ECHO_BUS, CanFrame
from common.comma2k19 import DriveError, Segment, VideoFrame
from common.video import decode_nv12, probe_video
from msgs.cereal_can import can_frames
from msgs.logreader import read_log, route_log
from runtime.lib.camera import FULL_H, FULL_W

CAMERA_FILE = "fcamera.hevc"  # the road camera at full rate and size (EON / comma two: 1164x874)
QCAMERA_FILE = "qcamera.ts"   # the same camera, H.264 at 526x330, as uploaded with qlogs


@dataclass
class Calibration:
  t: float                        # s, when the route logged it
  rpy: tuple[float, float, float]  # rad, rpyCalib
  calibrated: bool


@dataclass
class RouteLog:
  """What a drive needs from a route's log, read once."""
  frames: dict[int, tuple[int, int]] = field(default_factory=dict)      # fcamera index -> (camera frameId, SOF ns)
  qframes: dict[int, tuple[int, int]] = field(default_factory=dict)     # qcamera index -> (camera frameId, SOF ns)
  camera_states: list[tuple[int, int]] = field(default_factory=list)     # (frameId, SOF ns) of roadCameraState
  can: list[CanFrame] = field(default_factory=list)                      # at their events' logMonoTime
  fingerprint: str | None = None
  calibrations: list[Calibration] = field(default_factory=list)
  plans: dict[int, np.ndarray] = field(default_factory=dict)             # camera frameId -> (33, 3) modelV2 position


def read_route_log(path: Path) -> RouteLog:
  out = RouteLog()
  wanted = {"roadEncodeIdx", "qRoadEncodeIdx", "roadCameraState", "can", "carParams", "liveCalibration", "modelV2"}
  for ev in read_log(path, wanted):
    which = ev.which()
    if which in ("roadEncodeIdx", "qRoadEncodeIdx"):
      e = getattr(ev, which)
      index = {"fullHEVC": out.frames, "qcameraH264": out.qframes}.get(str(e.type))
      if index is not None:
        index[e.segmentId] = (e.frameId, e.timestampSof)
    elif which == "roadCameraState":
      out.camera_states.append((ev.roadCameraState.frameId, ev.roadCameraState.timestampSof))
    elif which == "can":
      out.can += can_frames(ev.can, ev.logMonoTime)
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
    self.video_path = next((self.path / n for n in (CAMERA_FILE, QCAMERA_FILE) if (self.path / n).exists()), None)
    if self.video_path is None:
      raise DriveError(f"{self.path}: no {CAMERA_FILE} (or {QCAMERA_FILE}): download the road camera with the route "
                       f"(the log alone has no frames to replay)")
    self.log = read_route_log(self.log_path)
    frames = self.log.frames if self.video_path.name == CAMERA_FILE else self.log.qframes
    indexed = [frames[k] for k in sorted(frames)]
    source = indexed if indexed else sorted(self.log.camera_states)  # frame k of the file is the k-th frame logged
    if not source:
      raise DriveError(f"{self.log_path}: no roadEncodeIdx and no roadCameraState: the frames' times are unknown")
    self.camera_frame_ids = np.array([fid for fid, _ in source], np.int64)
    self.frame_times = np.array([sof for _, sof in source], np.float64) / 1e9
    if (np.diff(self.frame_times) <= 0).any():
      raise DriveError(f"{self.log_path}: the logged frame times do not increase")

  def has_video(self) -> bool:
    return self.video_path.exists()

  @property
  def car(self) -> str | None:
    """The opendbc platform the route's carParams names (None: the route did not log one)."""
    return self.log.fingerprint

  def has_can(self) -> bool:
    return bool(self.log.can)

  def can_frames(self, pad: Callable[[int, bytes, int], bytes] | None = None) -> list[CanFrame]:
    """The logged CAN in time order, as Segment.can_frames gives it."""
    can = sorted(self.log.can, key=lambda f: f.t_ns)
    return can if pad is None else [f._replace(dat=pad(f.address, f.dat, f.bus % ECHO_BUS)) for f in can]

  @property
  def calibrations(self) -> list[Calibration]:
    return self.log.calibrations

  @property
  def logged_plans(self) -> dict[int, np.ndarray]:
    """openpilot's own modelV2 positions, by camera frameId."""
    return self.log.plans

  def probe(self) -> None:
    """Fail in one line, before a stack starts, when the camera file cannot be replayed."""
    if self.video_path.name == QCAMERA_FILE:
      next(decode_scaled(self.video_path), None)
    else:
      check_size(self.video_path)
      probe_video(self.video_path)

  def frames(self, start: int = 0) -> Iterator[VideoFrame]:
    if self.video_path.name == QCAMERA_FILE:
      yield from decode_scaled(self.video_path, start)
    else:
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


def decode_scaled(video: Path, start: int = 0) -> Iterator[VideoFrame]:
  """A qcamera.ts's frames in display order, scaled up to the road camera's size (qcamera is the
  whole field of view, downscaled), as NV12."""
  try:
    container = av.open(str(video))
  except (av.error.FFmpegError, OSError) as e:
    raise DriveError(f"{video}: cannot open ({e})") from None
  with container:
    try:
      for index, frame in enumerate(container.decode(video=0)):
        if index >= start:
          yield VideoFrame(index, *scaled_nv12(frame.to_ndarray(format="yuv420p"), frame.width, frame.height))
    except av.error.FFmpegError as e:
      raise DriveError(f"{video}: not a readable video ({e})") from None


def scaled_nv12(planes: np.ndarray, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
  y = cv2.resize(planes[:h], (FULL_W, FULL_H), interpolation=cv2.INTER_LINEAR)
  chroma = planes[h:].reshape(2, h // 2, w // 2)
  uv = np.empty((FULL_H // 2, FULL_W), np.uint8)
  for k in (0, 1):  # U into the even columns, V into the odd ones
    uv[:, k::2] = cv2.resize(chroma[k], (FULL_W // 2, FULL_H // 2), interpolation=cv2.INTER_LINEAR)
  return y, uv


def full_camera_video(path: str | Path) -> Path | None:
  """The full-size HEVC road video a drive folder holds (a comma2k19 segment's video.hevc, a
  route's fcamera.hevc), found by name without reading the drive; None when it has none (a route
  with only qcamera.ts, which is H.264 and smaller)."""
  p = Path(path)
  is_segment = (p / "global_pose").is_dir() or route_log(p) is None
  video = p / ("video.hevc" if is_segment else CAMERA_FILE)
  return video if video.is_file() else None


def open_drive(path: str | Path) -> Segment | Route:
  """A drive folder: a comma2k19-layout segment (global_pose/), else an openpilot route segment."""
  p = Path(path)
  if not p.is_dir():
    raise DriveError(f"{p}: no such drive folder")
  if (p / "global_pose").is_dir() or route_log(p) is None:
    return Segment(p)
  return Route(p)
