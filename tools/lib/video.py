"""Raw HEVC reading and writing with PyAV. Raw .hevc carries no timing: frames are counted by
decoding, and times come from the segment's global_pose/frame_times."""
from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import av
import numpy as np

from tools.lib.comma2k19 import DriveError, VideoFrame


def yuv420p_to_nv12(frame: av.VideoFrame) -> tuple[np.ndarray, np.ndarray]:
  planes = frame.to_ndarray(format="yuv420p")  # (H*3/2, W): Y, then U and V planes
  h, w = frame.height, frame.width
  y = planes[:h]
  chroma = planes[h:].reshape(2, h // 2, w // 2)  # U plane, then V plane
  u, v = chroma[0], chroma[1]
  uv = np.empty((h // 2, w), np.uint8)
  uv[:, 0::2], uv[:, 1::2] = u, v
  return y, uv


def decode_nv12(path: Path, start: int = 0) -> Iterator[VideoFrame]:
  """Every frame of a raw HEVC file in order. A packet that fails to decode yields a frame with
  y=None and the error, so the frame numbers after it stay right; decoding goes on."""
  try:
    container = av.open(str(path), format="hevc")
  except (av.error.FFmpegError, OSError) as e:
    raise DriveError(f"{path}: cannot open as raw HEVC ({e})") from None
  index = 0
  try:
    stream = container.streams.video[0]
    stream.thread_type = "AUTO"
    for packet in container.demux(stream):
      try:
        decoded = packet.decode()
      except av.error.FFmpegError as e:
        if packet.size:  # a packet that held a frame we could not decode
          if index >= start:
            yield VideoFrame(index, None, None, f"frame {index}: {e}")
          index += 1
        continue
      for frame in decoded:
        if index >= start:
          y, uv = yuv420p_to_nv12(frame)
          yield VideoFrame(index, y, uv)
        index += 1
  except av.error.FFmpegError as e:
    yield VideoFrame(index, None, None, f"frame {index}: stream ends in error ({e})")
  finally:
    container.close()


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
