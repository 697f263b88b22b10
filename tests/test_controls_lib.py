"""controlsd's logic without sockets: FCW, lane changes, engagement, curvature and accel limits."""
import numpy as np

from runtime.lib.constants import T_IDXS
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
  assert forced.update(False, False, [ALERTS["modeldLagging"]]) == "enabled"  # an alert, not a disengagement
