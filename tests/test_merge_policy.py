"""The merge policy without a process: which plan goes into modelV2, and what provenance says.
Times are literal nanoseconds; the expected values are written out, not read from the module."""
import numpy as np
import pytest

from common.constants import T_IDXS
from msgs.messaging import new_message
from runtime.lib.merge import MergePolicy, build_merged, plan_from_points


def dd_event(frame_id: int, eof_ns: int, best: int = 2, lateral: float = 0.0, stand_in: bool = False, mono: int = 0):
  ev = new_message("deepdivePlan")
  ev.logMonoTime = mono
  dp = ev.deepdivePlan
  dp.frameId, dp.timestampEof, dp.bestIndex, dp.standIn = frame_id, eof_ns, best, stand_in
  trajs = dp.init("trajectories", 5)
  for i in range(5):
    trajs[i].prob = 0.1 * (i + 1)
    trajs[i].x = (10.0 * T_IDXS).tolist()
    trajs[i].y = [lateral * (i + 1)] * 33
    trajs[i].z = [0.0] * 33
  return ev


def sc_event(frame_id: int, eof_ns: int, mono: int = 7):
  ev = new_message("modelV2Supercombo")
  ev.logMonoTime = mono
  md = ev.modelV2Supercombo
  md.frameId, md.timestampEof, md.frameAge, md.frameDropPerc = frame_id, eof_ns, 2, 12.5
  md.modelExecutionTime = 0.011
  for name, value in (("position", 20.0), ("velocity", 21.0), ("acceleration", 22.0), ("orientation", 23.0),
                      ("orientationRate", 24.0)):
    f = md.init(name)
    f.x, f.y, f.z, f.t = [value] * 33, [value + 0.5] * 33, [0.0] * 33, T_IDXS.tolist()
  md.init("laneLines", 4)[1].y = [1.75] * 33
  md.laneLineProbs = [0.1, 0.9, 0.8, 0.2]
  md.init("leadsV3", 3)[0].prob = 0.6
  md.init("meta").engagedProb = 0.4
  return ev


def test_same_frame_wins_over_a_newer_plan():
  p = MergePolicy()
  p.add_deepdive(dd_event(5, 1_000))
  p.add_deepdive(dd_event(6, 2_000))
  d = p.decide(5, 10_000)
  assert d.source == "deepdiveSameFrame" and d.plan.frameId == 5


def test_newest_is_used_up_to_the_max_age_inclusive_then_the_fallback():
  p = MergePolicy(max_age_ns=200_000_000)
  p.add_deepdive(dd_event(3, 1_000_000_000))
  p.add_deepdive(dd_event(4, 1_050_000_000))
  p.add_deepdive(dd_event(2, 900_000_000))  # arrived last, but older: "newest" is the last added
  d = p.decide(9, 1_100_000_000)
  assert d.source == "deepdiveNewest" and d.plan.frameId == 2
  assert p.decide(9, 1_100_000_000).plan.frameId == 2
  assert p.decide(10, 1_100_000_001).source == "supercomboFallback"  # 200 ms + 1 ns after its EOF
  assert p.counts == {"deepdiveSameFrame": 0, "deepdiveNewest": 2, "supercomboFallback": 1, "supercombo": 0, "noPlan": 0}


def test_nothing_remembered_falls_back_in_dual_and_has_no_plan_in_deepdive_mode():
  assert MergePolicy("dual").decide(1, 0).source == "supercomboFallback"
  d = MergePolicy("deepdive").decide(1, 0)
  assert d.source == "noPlan" and d.plan is None and d.deepdive is None


def test_supercombo_mode_never_merges_even_with_the_same_frame_at_hand():
  p = MergePolicy("supercombo")
  p.add_deepdive(dd_event(1, 0))
  assert p.decide(1, 0).source == "supercombo"
  assert p.counts["supercombo"] == 1 and p.counts["deepdiveSameFrame"] == 0


def test_only_the_last_keep_plans_are_remembered_by_arrival():
  p = MergePolicy(keep=3)
  for fid in (1, 2, 3, 4):
    p.add_deepdive(dd_event(fid, 0))
  p.add_deepdive(dd_event(2, 0))  # a repeat moves to the newest end
  assert list(p.plans) == [3, 4, 2]
  assert p.same_frame(1) is None and p.same_frame(3) is not None


def merged(sc, decision, policy, now_ns, wait_ns):
  out, prov = new_message("modelV2").modelV2, new_message("planProvenance").planProvenance
  build_merged(out, prov, sc, decision, policy, now_ns=now_ns, wait_ns=wait_ns)
  return out, prov


def test_merged_message_carries_the_deepdive_plan_and_supercombos_scene():
  p = MergePolicy()
  p.add_deepdive(dd_event(8, 1_000, best=3, lateral=0.5, stand_in=True, mono=4_000))
  d = p.decide(8, 5_000)
  out, prov = merged(sc_event(8, 2_000, mono=3_000), d, p, now_ns=5_000, wait_ns=1_234)
  assert out.frameId == 8 and out.frameAge == 2 and out.frameDropPerc == 12.5 and out.timestampEof == 2_000
  assert out.modelExecutionTime == pytest.approx(0.011)
  assert list(out.laneLines[1].y) == [1.75] * 33 and list(out.laneLineProbs) == pytest.approx([0.1, 0.9, 0.8, 0.2])
  assert out.leadsV3[0].prob == pytest.approx(0.6) and out.meta.engagedProb == pytest.approx(0.4)
  # the plan is the best trajectory's points (10 t forward, 2.0 m lateral for index 3), differentiated
  assert list(out.position.x) == pytest.approx((10.0 * T_IDXS).tolist(), abs=1e-5)
  assert list(out.position.y) == pytest.approx([2.0] * 33)
  assert list(out.velocity.x) == pytest.approx([10.0] * 33, abs=1e-3)
  assert str(prov.source) == "deepdiveSameFrame" and prov.mode == "dual" and prov.frameId == 8
  assert (prov.supercomboFrameId, prov.deepdiveFrameId, prov.planAgeNs, prov.waitNs) == (8, 8, 4_000, 1_234)
  assert (prov.supercomboLogMonoTime, prov.deepdiveLogMonoTime) == (3_000, 4_000)
  assert (prov.countSameFrame, prov.countNewest, prov.countFallback, prov.countSupercomboOnly, prov.countNoPlan) == (1, 0, 0, 0, 0)


def test_fallback_copies_supercombos_plan_and_no_plan_leaves_it_empty():
  p = MergePolicy()
  out, prov = merged(sc_event(3, 9_000), p.decide(3, 10_000), p, now_ns=10_000, wait_ns=0)
  assert list(out.position.x) == [20.0] * 33 and list(out.velocity.y) == [21.5] * 33
  assert list(out.acceleration.x) == [22.0] * 33 and list(out.orientation.x) == [23.0] * 33
  assert list(out.orientationRate.y) == [24.5] * 33
  assert str(prov.source) == "supercomboFallback" and prov.deepdiveFrameId == 0 and prov.deepdiveLogMonoTime == 0
  assert prov.planAgeNs == 1_000 and prov.countFallback == 1  # age from Supercombo's own frame
  p = MergePolicy("deepdive")
  out, prov = merged(sc_event(3, 20_000), p.decide(3, 10_000), p, now_ns=10_000, wait_ns=0)
  assert len(out.position.x) == 0 and str(prov.source) == "noPlan"
  assert prov.planAgeNs == 0 and prov.countNoPlan == 1 and prov.mode == "deepdive"


def test_plan_from_points_of_a_right_turning_circle():
  """A 50 m radius right turn at 10 m/s (device frame: y right): yaw = v t / r, yaw rate = v / r."""
  r, v = 50.0, 10.0
  a = v * T_IDXS / r
  plan = plan_from_points(np.stack([r * np.sin(a), r * (1 - np.cos(a)), 0 * a], 1))
  assert plan.shape == (33, 15) and plan.dtype == np.float32
  assert plan[:, 11] == pytest.approx(a, abs=2e-3)
  assert plan[5:28, 14] == pytest.approx(np.full(23, 0.2), abs=5e-3)
  assert np.hypot(plan[5:28, 3], plan[5:28, 4]) == pytest.approx(np.full(23, 10.0), abs=0.05)
  assert np.hypot(plan[5:28, 6], plan[5:28, 7]) == pytest.approx(np.full(23, 2.0), abs=0.05)  # v^2 / r
  assert not plan[:, [2, 5, 8, 9, 10, 12, 13]].any()


def test_a_stopped_plan_keeps_its_heading():
  """Noise in a standing plan's velocity must not swing the heading (arctan2 of ~0 is anything)."""
  x = np.where(T_IDXS < 2.0, 5.0 * T_IDXS, 10.0)  # 5 m/s straight ahead, then stopped at 10 m
  y = np.where(T_IDXS < 2.0, 0.0, 1e-4 * np.sin(40 * T_IDXS))
  plan = plan_from_points(np.stack([x, y, 0 * x], 1))
  assert np.abs(plan[:, 11]).max() < 0.05


def test_a_learnt_plans_centimetres_of_noise_do_not_become_its_heading():
  """A learnt plan is exact to a few cm, and its first points are 10-40 ms apart: their
  differences make a yaw rate now of radians per second (5 rad/s median at 2 cm of noise), which
  controlsd steers by. Fitted, it stays within a few hundredths, and the heading at 0.3 s within
  a few mrad (as differencing there)."""
  v, radius = 25.0, 400.0
  x = v * T_IDXS
  exact = np.stack([x, x**2 / (2 * radius), 0 * x], 1)
  rng = np.random.default_rng(0)
  want = plan_from_points(exact)
  yaw_err, rate_err = [], []
  for _ in range(50):
    noisy = exact + np.stack([0 * x, rng.normal(0.0, 0.02, 33), 0 * x], 1)
    plan = plan_from_points(noisy)
    yaw_err.append(abs(np.interp(0.3, T_IDXS, plan[:, 11]) - np.interp(0.3, T_IDXS, want[:, 11])))
    rate_err.append(abs(plan[0, 14] - want[0, 14]))
  assert np.median(yaw_err) < 0.004   # rad
  assert np.median(rate_err) < 0.15   # rad/s
  assert want[0, 14] == pytest.approx(v / radius, rel=1e-3)  # and the exact plan's own derivatives are kept


def test_a_few_centimetres_of_wiggle_near_the_car_do_not_turn_it_the_other_way():
  """A learnt plan bending right (400 m radius) whose first half second wiggles 4 cm left, as
  trained networks' plans do: its path still leaves the car along its heading and bends right, so
  the heading controlsd steers by (0.3 s ahead) and the yaw rate now both turn right."""
  v, radius = 25.0, 400.0
  x = v * T_IDXS
  y = x**2 / (2 * radius) - 0.04 * np.exp(-((T_IDXS - 0.6) / 0.25) ** 2)
  plan = plan_from_points(np.stack([x, y, 0 * x], 1))
  assert plan[0, 11] == 0.0 and plan[0, 4] == 0.0  # along its heading at the car
  assert np.interp(0.3, T_IDXS, plan[:, 11]) > 0 and plan[0, 14] > 0


def test_the_near_fit_computed_once_gives_the_fit_to_the_bit():
  """near_derivatives keeps what depends on the times alone between calls. Its result must be the
  one of the weighted least squares written out here, to the bit, for the plan's times and for
  others (the cache is per set of times)."""
  from runtime.lib.merge import NEAR_FIT_DEGREE, NEAR_FIT_S, NEAR_USE_S, near_derivatives

  def written_out(xyz, t):
    fit, use = t <= NEAR_FIT_S, t <= NEAR_USE_S
    weight = np.sqrt(np.gradient(t[fit]))[:, None]
    vel, acc = np.zeros((int(use.sum()), 3)), np.zeros((int(use.sum()), 3))
    for axis, powers in ((0, np.arange(NEAR_FIT_DEGREE + 1)), (1, np.arange(2, NEAR_FIT_DEGREE + 1)),
                         (2, np.arange(NEAR_FIT_DEGREE + 1))):
      coef, *_ = np.linalg.lstsq(t[fit, None] ** powers * weight, xyz[fit, axis:axis + 1] * weight, rcond=None)
      tu = t[use, None]
      d1 = np.where(powers >= 1, powers * tu ** np.maximum(powers - 1, 0), 0.0)
      d2 = np.where(powers >= 2, powers * (powers - 1) * tu ** np.maximum(powers - 2, 0), 0.0)
      vel[:, axis], acc[:, axis] = (d1 @ coef)[:, 0], (d2 @ coef)[:, 0]
    return use, vel, acc

  rng = np.random.default_rng(7)
  for t in (T_IDXS.astype(np.float64), np.linspace(0.0, 10.0, 21)):  # the callers pass float64 times
    for _ in range(50):
      xyz = np.stack([rng.uniform(0, 40) * t, rng.normal(0, 0.05) * t**2, 0 * t], 1) + rng.normal(0, 0.2, (len(t), 3))
      for got, want in zip(near_derivatives(xyz, t), written_out(xyz, t), strict=True):
        assert got.tobytes() == want.tobytes()
