"""controlsd's logic without sockets: FCW, lane changes, engagement, curvature and accel limits."""
import numpy as np
import pytest

from common.constants import T_IDXS
from runtime.lib.controls import (
  ALERTS,
  MAX_LAT_ACCEL,
  Engagement,
  LaneChange,
  Plan,
  desired_accel,
  desired_curvature,
  forward_collision_warning,
)
from runtime.lib.merge import plan_from_points


def plan(points, lead=(0.0, 0.0, 0.0), hard_brake=False):
  p = plan_from_points(points)
  return Plan(yaw=p[:, 11], yaw_rate=p[:, 14], vel_x=p[:, 3], acc_x=p[:, 6], lead_prob=lead[0], lead_x=lead[1],
              lead_v=lead[2], hard_brake=hard_brake)


STRAIGHT = np.stack([20 * T_IDXS, 0 * T_IDXS, 0 * T_IDXS], 1)


def test_fcw_on_a_closing_lead_or_a_predicted_hard_brake():
  assert not forward_collision_warning(plan(STRAIGHT, lead=(0.9, 60.0, 20.0)), 20.0)  # same speed
  assert forward_collision_warning(plan(STRAIGHT, lead=(0.9, 20.0, 5.0)), 20.0)     # 15 m/s closing at 20 m
  assert not forward_collision_warning(plan(STRAIGHT, lead=(0.2, 20.0, 5.0)), 20.0)  # not believed
  assert forward_collision_warning(plan(STRAIGHT, hard_brake=True), 20.0)


def test_lead_caps_acceleration():
  free = desired_accel(plan(STRAIGHT), 20.0, 0.15)
  following = desired_accel(plan(STRAIGHT, lead=(0.9, 15.0, 10.0)), 20.0, 0.15)
  assert abs(free) < 0.2 and following == -3.5  # too close, much slower: brake at the limit


def test_curvature_is_limited_in_lateral_acceleration():
  radius, v = 30.0, 25.0  # a tight left turn at speed
  w = v / radius
  pts = np.stack([radius * np.sin(w * T_IDXS), -radius * (1 - np.cos(w * T_IDXS)), 0 * T_IDXS], 1)
  c = 0.0
  for _ in range(500):
    c = desired_curvature(plan(pts), v, 0.3, c)
  assert c > 0 and abs(c * v**2 - MAX_LAT_ACCEL) < 1e-6


def test_lane_change_needs_blinker_speed_and_engagement():
  lc = LaneChange()
  assert lc.update(True, 10.0, True, False, 0.0) == 0 and lc.state == "off"  # below 50 km/h
  assert lc.update(True, 20.0, True, False, 0.0) == 0 and lc.state == "preLaneChange"
  assert lc.update(True, 20.0, True, False, 0.0) == 3 and lc.state == "laneChangeStarting"  # desire: left
  for _ in range(600):
    lc.update(True, 20.0, False, False, 0.0)
  assert lc.state == "off"
  assert lc.update(False, 20.0, False, True, 0.0) == 0  # not engaged


def test_engagement_follows_cruise_and_disengages_on_critical_alerts():
  e = Engagement()
  assert e.update(True, False, []) == "enabled"
  assert e.update(True, False, [ALERTS["planStale"]]) == "disabled"
  assert e.update(True, False, []) == "disabled"  # a fault needs a fresh engagement
  assert e.update(False, False, []) == "disabled"
  assert e.update(True, False, []) == "enabled"  # the cruise's rising edge
  assert e.update(True, True, []) == "disabled"  # brake
  forced = Engagement(forced=True)
  assert forced.update(False, False, []) == "enabled"
  assert forced.update(False, False, [ALERTS["modeldLagging"]]) == "softDisabling"  # a warning first


def test_a_lagging_model_soft_disables_after_three_seconds_unless_it_recovers():
  """openpilot 0.8.10: modeldLagging is ET.SOFT_DISABLE; the soft-disable lasts 3 s at 100 Hz."""
  lagging = [ALERTS["modeldLagging"]]
  e = Engagement(forced=True)
  assert e.update(False, False, []) == "enabled"
  states = [e.update(False, False, lagging) for _ in range(300)]
  assert states[:299] == ["softDisabling"] * 299 and states[299] == "disabled"
  assert e.update(False, False, lagging) == "disabled"  # no entry while it lags
  e = Engagement(forced=True)
  e.update(False, False, [])
  assert [e.update(False, False, lagging) for _ in range(150)][-1] == "softDisabling"
  assert e.update(False, False, []) == "enabled"  # recovered within 3 s: engaged again


def test_controlsd_raises_modeld_lagging_above_20_percent_frame_drop(bus_namespace):
  import argparse

  from runtime.controlsd import Controlsd
  c = Controlsd(argparse.Namespace(car="TOYOTA_RAV4", engage=True, lockstep=True, plan_timeout=0.12, model_accel=False))
  cs = c.car.state
  names = lambda drop: [a.name for a in c.alerts(cs, True, True, drop, False)]  # noqa: E731
  assert "modeldLagging" not in names(19.9) and "modeldLagging" not in names(5.0)  # 0.8.10 only warns past 20%
  assert "modeldLagging" in names(20.1)


def test_acceleration_follows_the_plans_velocity_not_the_models_acceleration_output():
  t = T_IDXS
  vel = 20.0 - 2.0 * t  # slowing at 2 m/s^2
  plan = Plan(yaw=np.zeros(33), yaw_rate=np.zeros(33), vel_x=vel, acc_x=np.full(33, 1.5))  # an inconsistent output
  assert desired_accel(plan, 20.0, 0.5) == pytest.approx(-2.0 + 0.3 * (19.0 - 20.0), abs=0.02)
  assert desired_accel(plan, 20.0, 0.5, model_accel=True) == pytest.approx(1.5 + 0.3 * (19.0 - 20.0), abs=0.02)


def test_the_warp_ignores_calibration_roll_as_0_8_10():
  from runtime.lib.modeld_loop import warp_rpy
  assert warp_rpy((0.05, 0.02, -0.03)) == (0.0, 0.02, -0.03)
