"""Drive readers, ground truth and synthetic drives: real comma2k19 data, real HEVC video."""
import shutil
import subprocess
import sys

import numpy as np
import pytest

from common.comma2k19 import DriveError, Segment, future_trajectory, rot_from_quat
from common.constants import T_IDXS
from common.video import decode_nv12
from runtime.lib.camera import project_device_points
from tools.lib.synth import LANE_LINES, ROAD_EDGES, path_ahead


def _quat_from_rot(r):
  w = np.sqrt(max(1e-12, 1 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
  return np.array([w, (r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w), (r[1, 0] - r[0, 1]) / (4 * w)])


def _drive(local_fn, yaw_fn, n=400, seed=0):
  """Poses of a drive given in the first frame's device frame, placed in 'ECEF' by an arbitrary
  rotation, with jittered (real-looking) timestamps."""
  rng = np.random.default_rng(seed)
  times = 1000.0 + np.cumsum(rng.uniform(0.04, 0.06, n))
  t = times - times[0]
  ecef_from_dev0 = rot_from_quat(np.array([0.3, -0.8, -0.4, -0.35]))[0]
  origin = np.array([-2712087.5, -4261670.1, 3881014.5])
  pos = origin + local_fn(t) @ ecef_from_dev0.T
  quats = []
  for yaw in yaw_fn(t):
    c, s = np.cos(yaw), np.sin(yaw)
    dev0_from_dev = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    quats.append(_quat_from_rot(ecef_from_dev0 @ dev0_from_dev))
  return times, pos, np.array(quats)


def test_ground_truth_of_a_straight_path_is_exact():
  v = 23.0
  times, pos, quats = _drive(lambda t: np.stack([v * t, 0 * t, 0 * t], 1), lambda t: 0 * t)
  for i in (0, 17, 150):
    gt, valid = future_trajectory(times, pos, quats, i)
    assert valid
    want = np.stack([v * T_IDXS, 0 * T_IDXS, 0 * T_IDXS], 1)
    assert np.abs(gt - want).max() <= 0.01


def test_ground_truth_of_a_constant_curvature_path_is_exact():
  v, radius = 20.0, 150.0
  w = v / radius  # a right turn: y (right) grows
  times, pos, quats = _drive(lambda t: np.stack([radius * np.sin(w * t), radius * (1 - np.cos(w * t)), 0 * t], 1),
                             lambda t: w * t)
  for i in (0, 33, 120):
    gt, valid = future_trajectory(times, pos, quats, i)
    assert valid
    want = np.stack([radius * np.sin(w * T_IDXS), radius * (1 - np.cos(w * T_IDXS)), 0 * T_IDXS], 1)
    assert np.abs(gt - want).max() <= 0.01


def test_ground_truth_is_flagged_invalid_near_the_end():
  times, pos, quats = _drive(lambda t: np.stack([10 * t, 0 * t, 0 * t], 1), lambda t: 0 * t, n=300)
  assert future_trajectory(times, pos, quats, 50)[1]
  assert not future_trajectory(times, pos, quats, 250)[1]


def test_ground_truth_on_the_real_example_drive(example_segment):
  seg = Segment(example_segment)
  t_can, speed = seg.decoded_can("speed")
  prev = None
  n_valid = 0
  for i in range(0, seg.num_pose_frames, 5):
    gt, valid = seg.ground_truth(i)
    if not valid:
      continue
    n_valid += 1
    # x grows with speed x time: the integral of the logged CAN speed over each horizon
    t0 = seg.frame_times[i]
    for k in (8, 16, 24, 32):
      tt = np.linspace(t0, t0 + T_IDXS[k], 200)
      dist = np.trapezoid(np.interp(tt, t_can, speed), tt)
      assert gt[k, 0] == pytest.approx(dist, rel=0.05)
    assert np.all(np.diff(gt[:, 0]) >= 0)
    assert np.all(np.abs(gt[:, 1]) < 0.03 * gt[:, 0] + 0.5)  # a mostly straight highway
    if prev is not None:  # continuous: 5 frames later the 1 s point moved by about 5 frames of travel
      assert np.abs(gt[16] - prev[16]).max() < 2.0
    prev = gt
  assert n_valid >= 0.9 * (seg.num_pose_frames - 200) / 5  # every frame with 10 s of drive ahead of it


def test_missing_part_of_a_segment_is_named(tmp_path, example_segment):
  seg = tmp_path / "seg"
  shutil.copytree(example_segment, seg)
  (seg / "global_pose/frame_orientations").unlink()
  with pytest.raises(DriveError, match="frame_orientations: missing"):
    Segment(seg)


def _patch(img, u, v):
  r, c = int(round(v)), int(round(u))
  return img[r - 1:r + 2, c - 1:c + 2]


def test_synth_drive_reads_back_with_lane_markings_where_the_camera_puts_them(synth_drive_10s):
  seg = Segment(synth_drive_10s)
  assert seg.num_pose_frames == 201  # 10 s at 20 fps, both ends
  assert np.all(np.abs(np.diff(seg.frame_times) - 0.05) < 0.005)
  assert (synth_drive_10s / "preview.png").stat().st_size > 10_000
  assert (synth_drive_10s / "LICENSE").exists()
  frames = list(decode_nv12(seg.video_path))
  assert [f.index for f in frames] == list(range(201))
  assert all(f.y is not None and f.y.shape == (874, 1164) and f.uv.shape == (437, 1164) for f in frames)

  for i in (0, 100, 200):
    path = path_ahead(seg.path_in_frame(i))
    y_img = frames[i].y.astype(int)
    for x in (10.0, 20.0):
      yc = np.interp(x, path[:, 0], path[:, 1])
      edges = project_device_points(np.array([[x, yc + e, 1.22] for e in ROAD_EDGES]))
      centre = project_device_points(np.array([[x, yc, 1.22]]))[0]
      for u, v in edges:  # the solid road edges are painted (a 3x3 patch: HEVC blurs thin lines)
        assert _patch(y_img, u, v).max() > 160, (i, x, u, v)
      assert _patch(y_img, *centre).max() < 130  # asphalt between
    # the dashed lane lines: along each, paint shows over several metres of road
    for offset in LANE_LINES:
      xs = np.linspace(8, 30, 60)
      pts = np.stack([xs, np.interp(xs, path[:, 0], path[:, 1]) + offset, np.full_like(xs, 1.22)], 1)
      vals = [_patch(y_img, u, v).max() for u, v in project_device_points(pts)]
      assert sum(v > 160 for v in vals) >= 5 and sum(v < 130 for v in vals) >= 5


def test_synth_drive_labels_the_flat_road_its_level_camera_shows(synth_drive_10s):
  """The video is a flat road seen by a level camera, so the labels are too: the source's hills
  and the device's pitch are laid flat, and each frame's step along the road is kept."""
  from tools.synth_drive import DEFAULT_DRIVE
  src, seg = Segment(DEFAULT_DRIVE), Segment(synth_drive_10s)
  assert abs(src.ground_truth(0)[0][-1, 2]) > 1.0  # the real drive climbs, seen from a pitched device
  for i in (0, 100, 200):
    np.testing.assert_allclose(seg.path_in_frame(i)[:, 2], 0.0, atol=1e-6)
  n = seg.num_pose_frames
  steps = np.linalg.norm(np.diff(seg.positions, axis=0), axis=1)
  np.testing.assert_allclose(steps, np.linalg.norm(np.diff(src.positions[:n], axis=0), axis=1), rtol=3e-3)
  np.testing.assert_allclose(np.linalg.norm(seg.velocities, axis=1), np.linalg.norm(src.velocities[:n], axis=1), rtol=3e-3)


def test_truncated_video_decodes_what_is_there(tmp_path, synth_drive_10s):
  seg = tmp_path / "trunc"
  shutil.copytree(synth_drive_10s, seg)
  data = (seg / "video.hevc").read_bytes()
  (seg / "video.hevc").write_bytes(data[: len(data) // 2])
  frames = list(decode_nv12(seg / "video.hevc"))
  good = [f for f in frames if f.y is not None]
  assert 20 < len(good) < 201


def test_synth_drive_command_fails_in_one_line_on_a_bad_source(tmp_path):
  r = subprocess.run([sys.executable, "-m", "tools.cli", "synth-drive", str(tmp_path / "out"), "--from", str(tmp_path / "nope")],
                     capture_output=True, text=True, timeout=60)
  assert r.returncode == 1
  assert r.stderr.strip().count("\n") == 0 and "no such segment folder" in r.stderr
