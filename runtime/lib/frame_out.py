"""What a frame source publishes, the same for camerad and the simulator: a frame's two
announcements (roadCameraState, roadCameraBuffer) and the `can` event of a 10 ms batch; and the
models' answers it waits on (each model's output names the frame it ran)."""
from __future__ import annotations

import time

from common.can import CanFrame
from msgs.cereal_can import fill_can
from msgs.messaging import SubMaster, new_message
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


class ModelAnswers:
  """The newest frame each model has answered."""

  def __init__(self, services: list[str]):
    self.services = services
    self.sm = SubMaster(services)
    self.taken = dict.fromkeys(services, -1)

  def update(self, timeout_ms: int) -> list[tuple[str, int]]:
    """Wait up to timeout_ms; the (model's service, frameId) answers that came."""
    self.sm.update(timeout_ms)
    came = [(s, self.sm[s].frameId) for s in self.services if self.sm.updated[s]]
    for s, fid in came:
      self.taken[s] = max(self.taken[s], fid)
    return came

  def wait_for(self, frame_id: int, timeout_s: float) -> list[str]:
    """Until every model answered `frame_id` (or later), at most timeout_s; the ones still behind."""
    deadline = time.monotonic() + timeout_s
    while min(self.taken.values()) < frame_id and time.monotonic() < deadline:
      self.update(20)
    return [s for s, fid in self.taken.items() if fid < frame_id]
