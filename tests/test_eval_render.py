"""The paper's metrics on constructed cases with known answers, and the render on pixels."""
import numpy as np
import pytest

from common.comma2k19 import paper_future_trajectory
from common.constants import T_IDXS_F64 as T_IDXS
from msgs.messaging import new_message
from runtime.lib.camera import CAMERA_HEIGHT, EON_INTRINSICS
from runtime.loggerd import Logger
from tools.lib.metrics import RANGES, comfort, comfort_of, imitation, imitation_paper, range_name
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


@pytest.mark.process
def test_render_puts_a_straight_plan_on_the_centre_column(tmp_path, synth_drive_10s):
  run = tmp_path / "run"
  logger = Logger(run, segment_seconds=60)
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


def _straight(v: float) -> np.ndarray:
  return np.stack([v * T_IDXS, 0 * T_IDXS, 0 * T_IDXS], 1)


def test_paper_metrics_average_per_frame_and_the_default_pools_points():
  """Two frames: a slow one with 23 points in 0-10 m, all 1 m off; a fast one with 8 points
  there, all exact. The repo averages per frame: (1 + 0) / 2; pooled: 23 / 31."""
  truths = np.stack([_straight(2.0), _straight(20.0)])
  plans = truths + np.stack([np.full((33, 3), (0.0, 1.0, 0.0)), np.zeros((33, 3))])
  assert imitation(plans, truths)["0-10"]["n"] == 31
  assert imitation(plans, truths)["0-10"]["de"] == pytest.approx(23 / 31)
  paper = imitation_paper(plans, truths)["0-10"]
  assert paper["frames"] == 2 and paper["de"] == pytest.approx(0.5) and paper["de_y"] == pytest.approx(0.5)
  assert imitation_paper(plans, truths)["30-50"]["frames"] == 1  # only the fast frame reaches 30 m
  # AP: exactly 0.5 m off is within 0.5 m here, not below it as the repo counts
  half = truths + np.array([0.0, 0.5, 0.0])
  assert imitation(half, truths)["10-20"]["ap@0.5"] == 1.0 and imitation_paper(half, truths)["10-20"]["ap@0.5"] == 0.0


def test_paper_labels_sit_on_the_repos_time_axis():
  """Constant 20 m/s along x: the repo's label at t is the position at 199/200 t (frame k taken
  to be at 10 k / 199 s); the exact label is at t."""
  n = 400
  positions = np.stack([20.0 * np.arange(n) / 20.0, np.zeros(n), np.zeros(n)], 1)
  orientations = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
  label = paper_future_trajectory(positions, orientations, 10)
  assert label[:, 0] == pytest.approx(20.0 * T_IDXS * 199 / 200)
  assert label[-1, 0] == pytest.approx(199.0)  # 10 s: frame 199, 9.95 s of driving
  assert paper_future_trajectory(positions, orientations, n - 199) is None  # fewer than 200 frames left


@pytest.mark.process
def test_eval_command_gives_both_methods_by_name(tmp_path):
  import json
  import subprocess
  import sys

  from common.comma2k19 import Segment
  from tests.conftest import REPO
  from tools.synth_drive import DEFAULT_DRIVE  # the bundled 30 s of poses: eval needs no video
  gt, valid = Segment(DEFAULT_DRIVE).ground_truth(0)
  assert valid
  run = tmp_path / "run"
  logger = Logger(run, segment_seconds=60)
  m = new_message("modelV2Supercombo")
  md = m.modelV2Supercombo
  pos = md.init("position")
  pos.x, pos.y, pos.z, pos.t = gt[:, 0].tolist(), gt[:, 1].tolist(), gt[:, 2].tolist(), T_IDXS.tolist()
  logger.write("modelV2Supercombo", m.to_bytes())  # the human's own trajectory as the plan of frame 0
  run_record = new_message("supercomboRun")
  run_record.supercomboRun.standIn = True
  logger.write("supercomboRun", run_record.to_bytes())
  logger.close()
  r = subprocess.run([sys.executable, "-m", "tools.cli", "eval", str(run), "--drive", str(DEFAULT_DRIVE), "--paper",
                      "--json"], cwd=REPO, capture_output=True, text=True, timeout=120)
  assert r.returncode == 0, r.stderr
  out = json.loads(r.stdout)
  assert set(out["methods"]) == {"imitation", "imitation_paper"}
  assert out["stand_in_weights"] and out["stand_in_models"] == ["supercombo"]  # the note names the untrained model
  sc = out["sources"]["supercombo"]
  assert sc["imitation"]["10-20"]["de"] == pytest.approx(0.0, abs=1e-4)  # exact against exact labels
  assert 0.0 < sc["imitation_paper"]["50+"]["de"] < 1.5  # the repo's labels sit 0.5% short
