"""Model inputs and outputs without a process, with values that tell every channel apart: which
half of the 12 Supercombo channels is the previous frame, U from V, BGR from RGB; frame-drop
accounting against openpilot 0.8.10's filter; the FCW predictor; the output fills."""
import numpy as np
import pytest

from common.constants import T_IDXS
from msgs.messaging import new_message
from runtime.lib import parse_deepdive, parse_supercombo
from runtime.lib.controls import Plan
from runtime.lib.frame_drops import FrameDrops
from runtime.lib.preprocess import DeepdiveInput, SupercomboInput

IDENTITY = np.eye(3)  # model pixel = camera pixel: the warp is an exact copy


def nv12(phases: tuple[int, int, int, int], u: int, v: int, h: int = 256, w: int = 512) -> tuple[np.ndarray, np.ndarray]:
  """Y with a distinct value in each of the 4 pixel phases, and flat U and V."""
  y = np.empty((h, w), np.uint8)
  y[0::2, 0::2], y[1::2, 0::2], y[0::2, 1::2], y[1::2, 1::2] = phases
  uv = np.empty((h // 2, w), np.uint8)
  uv[:, 0::2], uv[:, 1::2] = u, v
  return y, uv


def test_supercombo_input_is_the_previous_frame_then_the_current_one_y_phases_then_u_then_v():
  inp = SupercomboInput()
  first = inp.update(*nv12((10, 20, 30, 40), 100, 200), IDENTITY).copy()
  assert first.shape == (1, 12, 128, 256) and first.dtype == np.float32
  assert [first[0, c].mean() for c in range(12)] == [0] * 6 + [10, 20, 30, 40, 100, 200]  # zeros before frame 0
  second = inp.update(*nv12((11, 21, 31, 41), 101, 201), IDENTITY)
  assert [second[0, c].mean() for c in range(12)] == [10, 20, 30, 40, 100, 200, 11, 21, 31, 41, 101, 201]
  assert np.ptp(second[0, 4]) == 0 and np.ptp(second[0, 11]) == 0  # a flat plane stays flat through the warp


def _rgb(y: float, u: float, v: float) -> np.ndarray:
  """BT.601 video range, the NV12 the camera and the decoder carry."""
  c, d, e = 1.164 * (y - 16), u - 128, v - 128
  return np.clip([c + 1.596 * e, c - 0.813 * e - 0.391 * d, c + 2.018 * d], 0, 255)


def _normalised(rgb: np.ndarray) -> np.ndarray:
  return (rgb / 255.0 - np.array([0.3890, 0.3937, 0.3851])) / np.array([0.2172, 0.2141, 0.2209])  # the repo's


def test_deepdive_input_is_rgb_previous_then_current_with_u_and_v_apart():
  inp = DeepdiveInput()
  y, uv = nv12((100,) * 4, 90, 170, h=874, w=1164)  # reddish: V high, U low
  x, new = inp.update(0, y, uv, np.eye(3))
  want = _normalised(_rgb(100, 90, 170))
  assert new and x.shape == (1, 6, 128, 256)
  got = [float(x[0, c, 10:-10, 10:-10].mean()) for c in range(6)]
  assert got == pytest.approx(list(want) * 2, abs=0.03)  # the first frame is paired with itself
  y2, uv2 = nv12((60,) * 4, 170, 90, h=874, w=1164)  # bluish
  x, new = inp.update(1, y2, uv2, np.eye(3))
  got = [float(x[0, c, 10:-10, 10:-10].mean()) for c in range(6)]
  assert not new and got == pytest.approx(list(want) + list(_normalised(_rgb(60, 170, 90))), abs=0.03)


def test_frame_drops_follow_openpilots_filter_after_ten_warm_up_runs():
  """modeld.cc: dropped = min(gap, 10) through a first-order filter of RC 10 s at 20 Hz
  (alpha = 0.05 / 10.05); the first 10 runs count nothing; perc = 100 x / (1 + x)."""
  d = FrameDrops()
  assert d.percent == 0.0
  ids = list(range(9)) + [10, 12, 14, 16, 41]  # a gap in the 10th run (ignored), then three of 1, one of 24 (as 10)
  percs = []
  for f in ids:
    d.count(d.skipped(f))
    percs.append(d.percent)
  assert percs[:10] == [0.0] * 10
  alpha, x, want = 0.05 / 10.05, 0.0, []
  for gap in (1, 1, 1, 10):
    x = (1 - alpha) * x + alpha * gap
    want.append(100 * x / (1 + x))
  assert percs[10:] == pytest.approx(want, rel=1e-9)
  assert want[-1] == pytest.approx(6.06, abs=0.01)


def test_frame_drops_before_the_first_frame_and_a_lost_frame():
  assert (d := FrameDrops()).skipped(0) == 0 and d.skipped(5) == 4  # frame 0 is a frame seen
  d = FrameDrops()
  assert d.skipped(500) == 0  # the first frame seen: nothing was announced before it
  assert d.skipped(501) == 0 and d.skipped(505) == 3 and d.skipped(505) == 0
  for _ in range(10):
    d.count(0)
  d.count(2)  # e.g. one skipped frame plus the one lost in place of a run
  assert d.percent == pytest.approx(100 * (x := 2 * 0.05 / 10.05) / (1 + x))


def test_the_hard_brake_predictor_needs_five_frames_of_5ms2_and_three_of_3ms2():
  """driving.cc: the last five brake-5 probabilities above 0.05, 0.05, 0.15, 0.15, 0.15 and the
  last three brake-3 above 0.7."""
  p = parse_supercombo.HardBrakePredictor()
  assert [p.update(0.8, 0.2) for _ in range(5)] == [False] * 4 + [True]
  p = parse_supercombo.HardBrakePredictor()
  seq = [(0.8, 0.06), (0.8, 0.06), (0.8, 0.16), (0.8, 0.16), (0.8, 0.16)]
  assert [p.update(*s) for s in seq][-1] is True  # the two oldest need only the low threshold
  p = parse_supercombo.HardBrakePredictor()
  seq = [(0.8, 0.16), (0.8, 0.16), (0.8, 0.14), (0.8, 0.16), (0.8, 0.16)]
  assert not any(p.update(*s) for s in seq)  # the third-oldest is below 0.15
  p = parse_supercombo.HardBrakePredictor()
  seq = [(0.1, 0.2), (0.1, 0.2), (0.69, 0.2), (0.8, 0.2), (0.8, 0.2)]
  assert not any(p.update(*s) for s in seq)  # brake-3 of the third-newest at 0.69
  assert p.update(0.71, 0.2)  # now the last three are above 0.7


def test_deepdive_plan_and_odometry_fills_carry_every_value():
  raw = np.zeros(500, np.float32)
  raw[:5] = [0, 0, 0, 3, 0]
  raw[5:].reshape(5, 33, 3)[3, :, 1] = np.arcsinh(2.0)  # trajectory 3: y = 2 m
  o = parse_deepdive.parse(raw)
  dp = new_message("deepdivePlan").deepdivePlan
  parse_deepdive.fill_plan(dp, o)
  assert dp.bestIndex == 3 and list(dp.t) == pytest.approx(T_IDXS.tolist())
  assert len(dp.trajectories) == 5 and dp.trajectories[3].prob == pytest.approx(np.exp(3) / (np.exp(3) + 4))
  assert list(dp.trajectories[3].y) == pytest.approx([2.0] * 33) and list(dp.trajectories[3].x) == pytest.approx([1.0] * 33)
  assert list(dp.trajectories[0].y) == [0.0] * 33 and list(dp.trajectories[0].z) == [0.0] * 33
  out = np.zeros(parse_supercombo.POSE_IDX + 12 + 600, np.float32)
  out[parse_supercombo.POSE_IDX:parse_supercombo.POSE_IDX + 12] = [1, 2, 3, 4, 5, 6, 0, 0, 0, np.log(2), 0, 0]
  co = new_message("cameraOdometry").cameraOdometry
  parse_supercombo.fill_odometry(co, parse_supercombo._parse(np.resize(out, 6472)))
  assert list(co.trans) == [1, 2, 3] and list(co.rot) == [4, 5, 6]
  assert list(co.transStd) == [1, 1, 1] and list(co.rotStd) == pytest.approx([2, 1, 1])


def test_controls_read_a_modelv2_as_the_parser_filled_it():
  md = new_message("modelV2").modelV2
  plan = np.zeros((33, 15), np.float32)
  plan[:, 0], plan[:, 1], plan[:, 3], plan[:, 6], plan[:, 11] = 20.0 * T_IDXS, 0.5, 20.0, -1.0, 0.01 * T_IDXS
  parse_supercombo.fill_plan(md, plan)
  lead = md.init("leadsV3", 3)[0]
  lead.prob, lead.x, lead.v = 0.7, [35.0, 36.0], [18.0, 18.5]
  md.init("meta").desireState = [0.1, 0, 0, 0.6, 0.3, 0.9, 0, 0]
  md.meta.hardBrakePredicted = True
  p = Plan.from_model(md)
  assert p.vel_x[0] == 20.0 and p.acc_x[5] == -1.0 and p.yaw[32] == pytest.approx(0.1)
  assert p.y[7] == pytest.approx(0.5) and p.dist[32] == pytest.approx(np.hypot(200.0, 0.5))  # the path, by distance
  assert (p.lead_prob, p.lead_x, p.lead_v) == pytest.approx((0.7, 35.0, 18.0))
  assert p.hard_brake and p.lane_change_prob == pytest.approx(0.6)  # max of the two lane-change desires (3, 4)
  md.meta.desireState = [0, 0, 0, 0.2, 0.4]
  assert Plan.from_model(md).lane_change_prob == pytest.approx(0.4)
  assert p.finite()
  p.lead_v = float("nan")
  assert not p.finite()
  for field in ("y", "dist"):  # the lateral MPC reads the path: NaN there alone is no plan either
    broken = Plan.from_model(md)
    getattr(broken, field)[5] = np.nan
    assert not broken.finite(), field
  empty = new_message("modelV2").modelV2
  assert Plan.from_model(empty) is None  # no plan: noPlan from the merger
  bare = new_message("modelV2").modelV2  # a plan, but no leads and no desire
  parse_supercombo.fill_plan(bare, plan)
  p = Plan.from_model(bare)
  assert (p.lead_prob, p.lead_x, p.lead_v, p.lane_change_prob, p.hard_brake) == (0.0, 0.0, 0.0, 0.0, False)
  bare.init("leadsV3", 1)[0].prob = 0.9  # a lead without a trajectory
  bare.init("meta").desireState = [0.5, 0.5]
  p = Plan.from_model(bare)
  assert p.lead_prob == pytest.approx(0.9) and (p.lead_x, p.lead_v, p.lane_change_prob) == (0.0, 0.0, 0.0)


def test_deepdive_overflow_and_nan_become_zeros_of_an_invalid_plan():
  raw = np.zeros(500, np.float64)
  traj = raw[5:].reshape(5, 33, 3)
  traj[1, 4, 0] = 1000.0   # exp overflows: +inf
  traj[1, 5, 1] = -1000.0  # sinh: -inf
  traj[1, 6, 2] = np.nan
  o = parse_deepdive.parse(raw)
  assert not o.finite() and o.trajectories.dtype == np.float32 and o.probs.dtype == np.float32
  assert o.trajectories[1, 4, 0] == 0.0 and o.trajectories[1, 5, 1] == 0.0 and o.trajectories[1, 6, 2] == 0.0
  assert o.trajectories[1, 3, 0] == 1.0 and o.trajectories[2, 4, 0] == 1.0  # the rest is kept
  assert parse_deepdive.parse(np.zeros(500)).finite()
  logits = np.zeros(500)
  logits[2] = np.nan
  assert not parse_deepdive.parse(logits).finite()
  assert parse_deepdive.parse(np.zeros((1, 500), np.float32)).trajectories.shape == (5, 33, 3)  # as onnxruntime gives it


def test_softmax_is_per_row_and_safe_for_large_logits():
  assert parse_supercombo.softmax(np.array([1000.0, 1000.0])) == pytest.approx([0.5, 0.5])
  rows = parse_supercombo.softmax(np.array([[0.0, np.log(3.0)], [5.0, 5.0]]))
  assert rows == pytest.approx(np.array([[0.25, 0.75], [0.5, 0.5]]))
