"""Model inputs from NV12 camera frames.

Supercombo (openpilot 0.8.x): Y and U/V warped into the 512x256 model frame (U/V at half
resolution), Y split into 4 phase-shifted 128x256 channels + U + V = 6 channels, uint8 values
as float; two consecutive frames make the 12 input channels.

OP-Deepdive (its repo's loader): the BGR camera image warped into the same 512x256 frame with
the fixed calibration, BGR->RGB, resized to 256x128 as torchvision does (PIL, antialiased),
scaled to [0, 1] and normalised with its mean/std; previous + current frame make the 6 channels.
"""
from __future__ import annotations

import cv2
import numpy as np
from PIL import Image

from runtime.lib.camera import MODEL_H, MODEL_W

DEEPDIVE_MEAN = np.array([0.3890, 0.3937, 0.3851], np.float32)
DEEPDIVE_STD = np.array([0.2172, 0.2141, 0.2209], np.float32)
WARP_FLAGS = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
DEEPDIVE_WARP_FLAGS = cv2.WARP_INVERSE_MAP  # the repo's loader: INTER_NEAREST (0) is implied

_HALF = np.diag([0.5, 0.5, 1.0])
_DOUBLE = np.diag([2.0, 2.0, 1.0])


def warp_nv12(y: np.ndarray, uv: np.ndarray, cam_from_model: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Y (256, 512), U and V (128, 256) in the model frame. The chroma transform is the luma one
  conjugated by the 2x subsampling (pixel-centre offsets ignored, as openpilot's loadyuv does)."""
  y_m = cv2.warpPerspective(y, cam_from_model, (MODEL_W, MODEL_H), flags=WARP_FLAGS, borderMode=cv2.BORDER_REPLICATE)
  uv_t = _HALF @ cam_from_model @ _DOUBLE
  u = np.ascontiguousarray(uv[:, 0::2])
  v = np.ascontiguousarray(uv[:, 1::2])
  size = (MODEL_W // 2, MODEL_H // 2)
  u_m = cv2.warpPerspective(u, uv_t, size, flags=WARP_FLAGS, borderMode=cv2.BORDER_REPLICATE)
  v_m = cv2.warpPerspective(v, uv_t, size, flags=WARP_FLAGS, borderMode=cv2.BORDER_REPLICATE)
  return y_m, u_m, v_m


def yuv_6ch(y_m: np.ndarray, u_m: np.ndarray, v_m: np.ndarray) -> np.ndarray:
  """(6, 128, 256): Y[0::2,0::2], Y[1::2,0::2], Y[0::2,1::2], Y[1::2,1::2], U, V."""
  return np.stack([y_m[0::2, 0::2], y_m[1::2, 0::2], y_m[0::2, 1::2], y_m[1::2, 1::2], u_m, v_m]).astype(np.float32)


class SupercomboInput:
  def __init__(self):
    self.frames = np.zeros((1, 12, 128, 256), np.float32)  # zeros before the first frame, as on device

  def update(self, y: np.ndarray, uv: np.ndarray, cam_from_model: np.ndarray) -> np.ndarray:
    self.frames[0, :6] = self.frames[0, 6:]
    self.frames[0, 6:] = yuv_6ch(*warp_nv12(y, uv, cam_from_model))
    return self.frames


def nv12_to_bgr(y: np.ndarray, uv: np.ndarray) -> np.ndarray:
  return cv2.cvtColor(np.concatenate([y, uv], axis=0), cv2.COLOR_YUV2BGR_NV12)


def deepdive_pixels(bgr: np.ndarray, cam_from_model: np.ndarray) -> np.ndarray:
  """(128, 256, 3) uint8 RGB of one camera image, as the OP-Deepdive loader makes it before its
  ToTensor: its warp (`flags=cv2.WARP_INVERSE_MAP` alone, i.e. nearest-neighbour, black outside
  the image), then torchvision's Resize((128, 256)) on a PIL image, which is PIL's antialiased
  bilinear resize (an exact 2x downscale weighs 4 pixels 1,3,3,1 / 8; cv2's linear resize weighs
  2). PIL itself does it, ~1 ms: faster than a numpy copy. Training keeps these bytes."""
  warped = cv2.warpPerspective(bgr, cam_from_model, (MODEL_W, MODEL_H), flags=DEEPDIVE_WARP_FLAGS)
  rgb = cv2.cvtColor(warped, cv2.COLOR_BGR2RGB)
  return np.asarray(Image.fromarray(rgb).resize((MODEL_W // 2, MODEL_H // 2), Image.BILINEAR))


def deepdive_normalize(pixels: np.ndarray) -> np.ndarray:
  """(..., 3, 128, 256) float32 of (..., 128, 256, 3) uint8 pixels: ToTensor's [0, 1], then
  Normalize with the repo's mean and std."""
  norm = (pixels.astype(np.float32) / 255.0 - DEEPDIVE_MEAN) / DEEPDIVE_STD
  return np.moveaxis(norm, -1, -3)


def deepdive_frame(bgr: np.ndarray, cam_from_model: np.ndarray) -> np.ndarray:
  """(3, 128, 256) normalised RGB of one camera image, as the OP-Deepdive loader makes it."""
  return deepdive_normalize(deepdive_pixels(bgr, cam_from_model))


MAX_PAIR_GAP = 10  # frames (0.5 s): a longer gap starts a new sequence


class SequenceStart:
  """When OP-Deepdive's input starts a new sequence, as its repo's sequences do (zero GRU state,
  a frame paired with its predecessor):
  - the first frame of a drive, frame ids going back (a new drive), or a gap of more than
    MAX_PAIR_GAP frames: a new sequence: the GRU state is reset and the frame is paired with
    itself (the repo pairs it with the frame before, which we do not have; a frame withheld
    instead would leave the merger without a plan for it);
  - a gap of up to MAX_PAIR_GAP frames (the model skipped frames under load): the sequence goes
    on, and the frame is paired with the last one the model took (the repo always pairs
    consecutive frames; keeping every skipped frame's pixels would cost the preprocessing the
    skip saved)."""

  def __init__(self):
    self.last: int | None = None

  def update(self, frame_id: int) -> bool:
    new = self.last is None or frame_id <= self.last or frame_id - self.last > MAX_PAIR_GAP
    self.last = frame_id
    return new


class DeepdiveInput:
  def __init__(self):
    self.frames = np.zeros((1, 6, 128, 256), np.float32)
    self.sequence = SequenceStart()

  def update(self, frame_id: int, y: np.ndarray, uv: np.ndarray, cam_from_model: np.ndarray) -> tuple[np.ndarray, bool]:
    """The 6-channel input of this frame, and whether it starts a new sequence (reset the GRU)."""
    cur = deepdive_frame(nv12_to_bgr(y, uv), cam_from_model)
    new = self.sequence.update(frame_id)
    self.frames[0, :3] = cur if new else self.frames[0, 3:]
    self.frames[0, 3:] = cur
    return self.frames, new

