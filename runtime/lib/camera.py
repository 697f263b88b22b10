"""Camera geometry of the EON road camera and of the models' input frame (openpilot 0.8.x).

Frames: device (x forward, y right, z down), view (x right, y down, z forward), road (device with
y left, z up, origin on the road under the camera).
"""
from __future__ import annotations

import numpy as np

FULL_W, FULL_H = 1164, 874
EON_FOCAL = 910.0
EON_INTRINSICS = np.array([[EON_FOCAL, 0.0, 582.0], [0.0, EON_FOCAL, 437.0], [0.0, 0.0, 1.0]])

MODEL_W, MODEL_H = 512, 256  # openpilot's "medmodel" frame; both models are fed from it
MODEL_INTRINSICS = np.array([[EON_FOCAL, 0.0, 256.0], [0.0, EON_FOCAL, 47.6], [0.0, 0.0, 1.0]])
CAMERA_HEIGHT = 1.22  # m above the road

VIEW_FROM_DEVICE = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
DEVICE_FROM_ROAD = np.diag([1.0, -1.0, -1.0])


def rot_from_euler(roll: float, pitch: float, yaw: float) -> np.ndarray:
  cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
  rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
  ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
  rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
  return rz @ ry @ rx


def view_frame_from_road_frame(rpy: tuple[float, float, float] = (0.0, 0.0, 0.0), height: float = CAMERA_HEIGHT) -> np.ndarray:
  """3x4 extrinsic: road frame -> camera view frame, the camera `height` above the road."""
  view_from_road = VIEW_FROM_DEVICE @ rot_from_euler(*rpy) @ DEVICE_FROM_ROAD
  return np.hstack((view_from_road, [[0.0], [height], [0.0]]))


def camera_frame_from_model_frame(rpy: tuple[float, float, float] = (0.0, 0.0, 0.0),
                                  camera_intrinsics: np.ndarray = EON_INTRINSICS) -> np.ndarray:
  """Homography from model-frame pixels to camera pixels, through the road plane (as openpilot)."""
  cam_from_ground = (camera_intrinsics @ view_frame_from_road_frame(rpy))[:, (0, 1, 3)]
  model_from_ground = (MODEL_INTRINSICS @ view_frame_from_road_frame())[:, (0, 1, 3)]
  return cam_from_ground @ np.linalg.inv(model_from_ground)


def project_device_points(points: np.ndarray, intrinsics: np.ndarray = EON_INTRINSICS) -> np.ndarray:
  """(N,3) points in the device frame -> (N,2) pixels; NaN for points behind the camera."""
  view = np.asarray(points, dtype=np.float64) @ VIEW_FROM_DEVICE.T
  with np.errstate(divide="ignore", invalid="ignore"):
    px = view @ np.asarray(intrinsics).T
    uv = px[:, :2] / px[:, 2:3]
  uv[view[:, 2] <= 0.1] = np.nan
  return uv


def ground_from_pixels(width: int = FULL_W, height: int = FULL_H, intrinsics: np.ndarray = EON_INTRINSICS,
                       camera_height: float = CAMERA_HEIGHT) -> tuple[np.ndarray, np.ndarray]:
  """For every pixel, where its ray meets a flat road: forward x and right y in metres (device
  frame); NaN above the horizon."""
  u, v = np.meshgrid(np.arange(width) + 0.0, np.arange(height) + 0.0)
  k = np.asarray(intrinsics)
  right = (u - k[0, 2]) / k[0, 0]
  down = (v - k[1, 2]) / k[1, 1]
  with np.errstate(divide="ignore", invalid="ignore"):
    x = np.where(down > 1e-3, camera_height / down, np.nan)
  return x, x * right
