"""Poses on a flat road as comma2k19's global_pose holds them: ECEF positions and device -> ECEF
quaternions (w, x, y, z). The synthetic drives are drawn on a flat road by a level camera, so
their poses are written here: on the plane tangent to the earth at the drive's first position,
the device's x forward along a heading, y to the right, z down."""
from __future__ import annotations

import numpy as np

from common.comma2k19 import rot_from_quat


def quat_from_rot(r: np.ndarray) -> np.ndarray:
  """(N, 4) w, x, y, z of rotation matrices (N, 3, 3): the inverse of comma2k19.rot_from_quat."""
  r = np.asarray(r, np.float64)
  w = np.sqrt(np.maximum(0.0, 1.0 + r[:, 0, 0] + r[:, 1, 1] + r[:, 2, 2])) / 2
  x = np.sqrt(np.maximum(0.0, 1.0 + r[:, 0, 0] - r[:, 1, 1] - r[:, 2, 2])) / 2
  y = np.sqrt(np.maximum(0.0, 1.0 - r[:, 0, 0] + r[:, 1, 1] - r[:, 2, 2])) / 2
  z = np.sqrt(np.maximum(0.0, 1.0 - r[:, 0, 0] - r[:, 1, 1] + r[:, 2, 2])) / 2
  x = np.copysign(x, r[:, 2, 1] - r[:, 1, 2])
  y = np.copysign(y, r[:, 0, 2] - r[:, 2, 0])
  z = np.copysign(z, r[:, 1, 0] - r[:, 0, 1])
  return np.stack([w, x, y, z], axis=1)


def enu_basis(ecef0: np.ndarray) -> np.ndarray:
  """Columns east, north, up at an ECEF point (geocentric latitude)."""
  x, y, z = ecef0
  lon, lat = np.arctan2(y, x), np.arctan2(z, np.hypot(x, y))
  east = [-np.sin(lon), np.cos(lon), 0.0]
  north = [-np.sin(lat) * np.cos(lon), -np.sin(lat) * np.sin(lon), np.cos(lat)]
  up = [np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)]
  return np.array([east, north, up]).T


def local_plane(ecef: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """ECEF positions (N, 3) as east and north metres from the first."""
  local = (np.asarray(ecef, np.float64) - ecef[0]) @ enu_basis(ecef[0])
  return local[:, 0], local[:, 1]


def flat_poses(east: np.ndarray, north: np.ndarray, yaw: np.ndarray, ecef0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """(positions (N, 3), orientations (N, 4)) of a level device at east/north metres from ecef0,
  its x axis `yaw` radians counter-clockwise from east."""
  basis = enu_basis(ecef0)
  positions = ecef0 + np.stack([east, north, np.zeros_like(east)], axis=1) @ basis.T
  c, s = np.cos(yaw), np.sin(yaw)
  zero = np.zeros_like(c)
  # device axes in east/north/up: forward along the yaw, right, down
  device = np.stack([np.stack([c, s, zero], 1), np.stack([s, -c, zero], 1), np.stack([zero, zero, zero - 1], 1)], axis=2)
  return positions, quat_from_rot(np.einsum("ij,njk->nik", basis, device))


def levelled(positions: np.ndarray, orientations: np.ndarray, velocities: np.ndarray) -> tuple[np.ndarray, ...]:
  """A drive's poses laid flat: its path and headings on the plane at its first position, the
  device level (no pitch or roll), its velocities along that plane."""
  basis = enu_basis(positions[0])
  east, north = local_plane(positions)
  forward = rot_from_quat(orientations)[:, :, 0] @ basis  # the device's x axis in east/north/up
  flat_pos, flat_quat = flat_poses(east, north, np.arctan2(forward[:, 1], forward[:, 0]), positions[0])
  v = np.asarray(velocities, np.float64) @ basis
  v[:, 2] = 0.0
  return flat_pos, flat_quat, v @ basis.T
