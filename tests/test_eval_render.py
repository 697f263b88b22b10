"""The paper's metrics on constructed cases with known answers, and the render on pixels."""
import numpy as np
import pytest

from msgs.messaging import new_message
from runtime.lib.camera import CAMERA_HEIGHT, EON_INTRINSICS
from runtime.lib.constants import T_IDXS_F64 as T_IDXS
from runtime.loggerd import Logger
from tools.lib.metrics import RANGES, comfort, comfort_of, imitation, range_name
from tools.render import COLORS, render


def human(v=20.0):
  return np.stack([v * T_IDXS, 0.3 * np.sin(T_IDXS), 0 * T_IDXS], 1)  # reaches 200 m: every range has points


def test_a_perfect_plan_has_zero_error_and_full_ap():
  truth = np.stack([human()] * 4)
  r = imitation(truth, truth)
  for lo, hi in RANGES:
    m = r[range_name(lo, hi)]
    assert m["n"] > 0 and m["de"] == 0 and m["de_x"] == 0 and m["de_y"] == 0
    assert m["ap@0.5"] == m["ap@1"] == m["ap@2"] == 1.0


def test_a_plan_offset_laterally_by_70cm():
  truth = np.stack([human()] * 4)
  plan = truth + np.array([0.0, 0.7, 0.0])
  r = imitation(plan, truth)
  for lo, hi in RANGES:
    m = r[range_name(lo, hi)]
    assert m["de_y"] == pytest.approx(0.7) and m["de"] == pytest.approx(0.7) and m["de_x"] == pytest.approx(0.0)
    assert m["ap@0.5"] == 0.0 and m["ap@1"] == 1.0 and m["ap@2"] == 1.0


def test_constant_acceleration_has_zero_jerk():
  pts = np.stack([5.0 * T_IDXS + 0.5 * 1.8 * T_IDXS**2, 0 * T_IDXS, 0 * T_IDXS], 1)
  jerk, lat = comfort_of(pts)
  assert np.abs(jerk).max() < 1e-6 and np.abs(lat).max() < 1e-6
  assert comfort(np.stack([pts]))["jerk_max"] < 1e-6


def test_constant_radius_has_lateral_acceleration_v2_over_r():
  v, radius = 15.0, 80.0
  w = v / radius
  pts = np.stack([radius * np.sin(w * T_IDXS), radius * (1 - np.cos(w * T_IDXS)), 0 * T_IDXS], 1)
  _, lat = comfort_of(pts)
  assert np.allclose(lat[1:-1], v**2 / radius, rtol=0.01)  # the end points carry one-sided differences
  assert comfort(np.stack([pts]))["lat_accel_mean"] == pytest.approx(v**2 / radius, rel=0.02)


def test_render_puts_a_straight_plan_on_the_centre_column(tmp_path, synth_drive_10s):
  run = tmp_path / "run"
  logger = Logger(run / "log", segment_seconds=60)
  for fid in range(3):
    cam = new_message("roadCameraState")
    cam.roadCameraState.frameId, cam.roadCameraState.timestampEof = fid, cam.logMonoTime
    logger.write("roadCameraState", cam.to_bytes())
    m = new_message("modelV2Supercombo")
    md = m.modelV2Supercombo
    md.frameId = fid
    pos = md.init("position")
    pos.x, pos.y, pos.z, pos.t = (20 * T_IDXS).tolist(), [0.0] * 33, [0.0] * 33, T_IDXS.tolist()
    logger.write("modelV2Supercombo", m.to_bytes())
  logger.close()
  out = tmp_path / "frames"
  assert render(run, synth_drive_10s, out) == 3
  import cv2
  img = cv2.imread(str(out / "frame_00001.png"))
  assert img.shape == (874, 1164 + 400, 3)
  cx, cy, f = EON_INTRINSICS[0, 2], EON_INTRINSICS[1, 2], EON_INTRINSICS[0, 0]
  want = np.array(COLORS["supercombo"])
  for x in (10.0, 20.0, 40.0):
    row = int(round(cy + f * CAMERA_HEIGHT / x))  # where the camera model puts the road x m ahead
    line = img[row, :1164].astype(int)
    hits = np.nonzero(np.abs(line - want).sum(axis=1) < 60)[0]
    assert len(hits) > 0 and abs(hits.mean() - cx) < 2.0, (x, hits)
