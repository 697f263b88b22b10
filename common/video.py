"""Raw HEVC reading and writing with PyAV. Raw .hevc carries no timing: frames are counted by
decoding, and times come from the segment's global_pose/frame_times."""
from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import av
import numpy as np

from common.frames import DriveError, VideoFrame
from common.hevc import display_order


def yuv420p_to_nv12(frame: av.VideoFrame) -> tuple[np.ndarray, np.ndarray]:
  """The decoder's yuv420p picture as NV12's two planes: Y, and U and V interleaved. Reads the
  planes where the decoder left them (rows padded to their line size), copying each byte once."""
  h, w = frame.height, frame.width
  luma, cb, cr = frame.planes
  y = np.frombuffer(luma, np.uint8).reshape(h, luma.line_size)[:, :w].copy()
  uv = np.empty((h // 2, w), np.uint8)
  uv[:, 0::2] = np.frombuffer(cb, np.uint8).reshape(h // 2, cb.line_size)[:, :w // 2]
  uv[:, 1::2] = np.frombuffer(cr, np.uint8).reshape(h // 2, cr.line_size)[:, :w // 2]
  return y, uv


def probe_video(path: Path, packets: int = 3) -> None:
  """Fail in one line, before a stack starts, when `path` is not a raw HEVC video."""
  units = []
  try:
    with av.open(str(path), format="hevc") as container:
      for packet in container.demux(container.streams.video[0]):
        if packet.size:
          units.append(bytes(packet))
        if len(units) >= packets:
          break
  except (av.error.FFmpegError, OSError, IndexError) as e:
    raise DriveError(f"{path}: not a raw HEVC video ({e})") from None
  if not any(n is not None for n in display_order(units)):
    raise DriveError(f"{path}: no HEVC picture at its start (not a raw .hevc video?)")


def decode_nv12(path: Path, start: int = 0) -> Iterator[VideoFrame]:
  """Every frame of a raw HEVC file in display order, numbered by its place in the stream (its
  POC, see tools/lib/hevc.py), not by how many frames the decoder returned: a picture that
  cannot be decoded, or that the decoder drops, yields a frame with y=None and the reason, and
  the frames after it keep their numbers."""
  try:
    container = av.open(str(path), format="hevc")
  except (av.error.FFmpegError, OSError) as e:
    raise DriveError(f"{path}: cannot open as raw HEVC ({e})") from None
  try:
    stream = container.streams.video[0]
    stream.thread_type = "AUTO"
    try:
      packets = [p for p in container.demux(stream) if p.size]
    except av.error.FFmpegError as e:
      raise DriveError(f"{path}: not a readable raw HEVC stream ({e})") from None
    order = display_order([bytes(p) for p in packets])
    total = max((o + 1 for o in order if o is not None), default=0)
    if packets and not total:
      raise DriveError(f"{path}: no HEVC picture in it (not a raw .hevc video?)")
    expected, errors = 0, {}
    for dts, (packet, number) in enumerate(zip(packets, order, strict=True)):
      packet.dts, packet.pts = dts, number if number is not None else -1
      for frame in _decode(stream.codec_context, packet, number, errors):
        yield from _lost(expected, frame.pts, start, errors)
        expected = max(expected, frame.pts + 1)
        if frame.pts >= start:
          yield VideoFrame(frame.pts, *yuv420p_to_nv12(frame))
    for frame in _decode(stream.codec_context, None, None, errors):  # what the decoder still holds
      yield from _lost(expected, frame.pts, start, errors)
      expected = max(expected, frame.pts + 1)
      if frame.pts >= start:
        yield VideoFrame(frame.pts, *yuv420p_to_nv12(frame))
    yield from _lost(expected, total, start, errors)
  finally:
    container.close()


def _decode(codec, packet, number: int | None, errors: dict[int, str]) -> list:
  """Frames the decoder returns for this packet (None: flush), only those with a known place."""
  try:
    frames = codec.decode(packet)
  except av.error.FFmpegError as e:
    if number is not None:
      errors[number] = str(e)
    return []
  return [f for f in frames if f.pts is not None and f.pts >= 0]


def _lost(expected: int, upto: int, start: int, errors: dict[int, str]) -> Iterator[VideoFrame]:
  for i in range(max(expected, start), upto):
    yield VideoFrame(i, None, None, f"frame {i}: {errors.get(i, 'lost: the decoder returned no picture for it')}")


class HevcWriter:
  """Raw HEVC (libx265) writer of yuv420p frames."""

  def __init__(self, path: Path, width: int, height: int, fps: int = 20, crf: int = 28, preset: str = "ultrafast"):
    self.container = av.open(str(path), mode="w", format="hevc")
    self.stream = self.container.add_stream("libx265", rate=fps)
    self.stream.width, self.stream.height, self.stream.pix_fmt = width, height, "yuv420p"
    self.stream.options = {"crf": str(crf), "preset": preset, "x265-params": "log-level=error"}

  def write(self, yuv420p: np.ndarray) -> None:
    frame = av.VideoFrame.from_ndarray(yuv420p, format="yuv420p")
    for packet in self.stream.encode(frame):
      self.container.mux(packet)

  def close(self) -> None:
    for packet in self.stream.encode():
      self.container.mux(packet)
    self.container.close()
