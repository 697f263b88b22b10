"""What a frame source publishes, the same for camerad and the simulator: a frame's two
announcements (roadCameraState, roadCameraBuffer) and the `can` event of a 10 ms batch."""
from __future__ import annotations

from common.can import CanFrame
from msgs.cereal_can import fill_can
from msgs.messaging import new_message
from runtime.lib.camera import FULL_H, FULL_W


def frame_state(fid: int, sof: int, eof: int, stamp: int | None = None):
  msg = new_message("roadCameraState")
  if stamp is not None:
    msg.logMonoTime = stamp
  f = msg.roadCameraState
  f.frameId, f.timestampSof, f.timestampEof = fid, sof, eof
  return msg


def frame_buffer(fid: int, eof: int, drive_time: float, idx: int, seq: int, stamp: int | None = None):
  """Where frame `fid` is in the ring, for the models."""
  msg = new_message("roadCameraBuffer")
  if stamp is not None:
    msg.logMonoTime = stamp
  b = msg.roadCameraBuffer
  b.frameId, b.timestampEof, b.bufferIndex, b.bufferSequence, b.driveTime = fid, eof, idx, seq, drive_time
  b.width, b.height, b.stride = FULL_W, FULL_H, FULL_W
  return msg


def can_event(frames: list[CanFrame], stamp: int | None = None):
  msg = new_message("can", len(frames))
  if stamp is not None:
    msg.logMonoTime = stamp
  fill_can(msg.can, frames)
  return msg
