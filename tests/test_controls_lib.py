"""controlsd's logic without sockets: FCW, lane changes, engagement, curvature and accel limits."""

import numpy as np
import pytest

from common.constants import T_IDXS
from runtime.lib.controls import (
  ALERTS,
  DISABLED,
  ENABLED,
  MAX_LAT_ACCEL,
  SOFT_DISABLING,
  Engagement,
  LaneChange,
  Plan,
  desired_accel,
  desired_curvature,
  forward_collision_warning,
  lateral_references,
)
from runtime.lib.lateral_mpc import DT_MDL, LateralPlanner, Solution
from runtime.lib.lateral_mpc import T as MPC_T
from runtime.lib.merge import plan_from_points
from runtime.lib.ratekeeper import Ratekeeper


def plan(points, lead=(0.0, 0.0, 0.0), hard_brake=False) -> Plan:
  """A plan through the points, with its path, as controlsd parses modelV2 (device frame: y right)."""
  p = plan_from_points(points)
  return Plan(yaw=p[:, 11], vel_x=p[:, 3], acc_x=p[:, 6], dist=np.linalg.norm(p[:, 0:3], axis=1), y=p[:, 1],
              lead_prob=lead[0], lead_x=lead[1], lead_v=lead[2], hard_brake=hard_brake)


def ahead(vel_x: np.ndarray, acc_x: np.ndarray, **lead) -> Plan:
  """A straight plan with the speeds and accelerations given as they are, consistent or not; its
  path is where those speeds take the car."""
  x = np.concatenate([[0.0], np.cumsum(np.diff(T_IDXS) * (vel_x[1:] + vel_x[:-1]) / 2)])
  return Plan(yaw=np.zeros(33), vel_x=vel_x, acc_x=acc_x, dist=x, y=np.zeros(33), **lead)


STRAIGHT = np.stack([20 * T_IDXS, 0 * T_IDXS, 0 * T_IDXS], 1)


def arc(radius: float, v: float) -> np.ndarray:
  """The points of an arc driven at `v`: a left turn for a positive radius (y < 0 ahead)."""
  a = v * T_IDXS / abs(radius)
  return np.stack([abs(radius) * np.sin(a), -np.sign(radius) * abs(radius) * (1 - np.cos(a)), 0 * a], 1)


def steer(plan: Plan, v: float, delay: float = 0.32, steps: int = 300, c: float = 0.0) -> float:
  """controlsd's lateral control on one plan: the lateral MPC once per plan (every 5th step of
  10 ms, as plans come at 20 Hz) and the lag-adjusted curvature at every step."""
  planner = LateralPlanner()
  solution = None
  for i in range(steps):
    if i % 5 == 0:
      solution = planner.update(*lateral_references(plan, v), v)
    c = desired_curvature(solution, v, delay, c)
  return c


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
  c = steer(plan(arc(30.0, 25.0)), 25.0, 0.3, steps=500)  # a tight left turn at speed
  assert c > 0 and abs(c * 25.0**2 - MAX_LAT_ACCEL) < 1e-6
  assert steer(plan(arc(-30.0, 25.0)), 25.0, 0.3, steps=500) == pytest.approx(-c)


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


# openpilot's test_state_machine.py style: every state x every event, the next state written out
EVENTS = {  # (cruise enabled, brake pressed, alerts)
  "none": (True, False, []), "cruise off": (False, False, []), "brake": (True, True, []),
  "immediate disable": (True, False, ["planStale"]), "soft disable": (True, False, ["modeldLagging"]),
}
NEXT = {  # start state -> the state after one step of each event
  "disabled": {"none": ENABLED, "cruise off": DISABLED, "brake": DISABLED, "immediate disable": DISABLED,
               "soft disable": DISABLED},  # a soft-disable alert is also no-entry
  "disabled after a fault": {"none": DISABLED, "cruise off": DISABLED, "brake": DISABLED, "immediate disable": DISABLED,
                             "soft disable": DISABLED},  # needs the cruise's rising edge
  "enabled": {"none": ENABLED, "cruise off": DISABLED, "brake": DISABLED, "immediate disable": DISABLED,
              "soft disable": SOFT_DISABLING},
  "softDisabling": {"none": ENABLED, "cruise off": DISABLED, "brake": DISABLED, "immediate disable": DISABLED,
                    "soft disable": SOFT_DISABLING},
}


def _engagement_in(start: str) -> Engagement:
  e = Engagement(prev_cruise=True)  # the cruise was already on: no rising edge in the step
  e.state = DISABLED if start.startswith("disabled") else start
  e.blocked = start == "disabled after a fault"
  e.soft_steps = 150 if start == SOFT_DISABLING else 0
  return e


@pytest.mark.parametrize("start", list(NEXT))
@pytest.mark.parametrize("event", list(EVENTS))
def test_every_engagement_state_and_event(start, event):
  cruise, brake, alerts = EVENTS[event]
  assert _engagement_in(start).update(cruise, brake, [ALERTS[a] for a in alerts]) == NEXT[start][event]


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

  from runtime.controlsd import Controlsd, parse_args
  c = Controlsd(parse_args(["--car", "TOYOTA_RAV4", "--engage", "--lockstep"]))
  cs, c.start, c.initialized = c.car.state, 0.0, True  # past its initialisation
  names = lambda drop: [a.name for a in c.alerts(cs, 0.0, True, True, drop, False)]  # noqa: E731
  assert "modeldLagging" not in names(19.9) and "modeldLagging" not in names(5.0)  # 0.8.10 only warns past 20%
  assert "modeldLagging" in names(20.1)


def test_acceleration_follows_the_plans_velocity_not_the_models_acceleration_output():
  t = T_IDXS
  vel = 20.0 - 2.0 * t  # slowing at 2 m/s^2
  plan = ahead(vel, np.full(33, 1.5))  # an inconsistent output
  assert desired_accel(plan, 20.0, 0.5) == pytest.approx(-2.0 + 0.3 * (19.0 - 20.0), abs=0.02)
  assert desired_accel(plan, 20.0, 0.5, model_accel=True) == pytest.approx(1.5 + 0.3 * (19.0 - 20.0), abs=0.02)


def test_the_warp_ignores_calibration_roll_as_0_8_10():
  from runtime.lib.modeld_loop import warp_rpy
  assert warp_rpy((0.05, 0.02, -0.03)) == (0.0, 0.02, -0.03)


def test_a_steady_turn_is_steered_at_its_curvature_and_a_right_turn_is_negative():
  from runtime.lib.controls import lateral_delay, longitudinal_delay
  assert lateral_delay(0.12) == pytest.approx(0.32) and longitudinal_delay(0.1) == 0.15 and longitudinal_delay(0.4) == 0.4
  assert steer(plan(arc(400.0, 20.0)), 20.0) == pytest.approx(1 / 400, rel=0.03)
  assert steer(plan(arc(-600.0, 20.0)), 20.0) == pytest.approx(-1 / 600, rel=0.03)
  assert steer(plan(STRAIGHT), 20.0) == 0.0


def test_a_path_that_lies_to_the_side_is_steered_for_though_its_heading_is_straight():
  """openpilot's lateral MPC follows the path's offsets, not only its heading: a path parallel to
  the car, 0.5 m to its left, has heading 0 everywhere and still turns the car left."""
  left = STRAIGHT + np.array([0.0, -0.5, 0.0])
  left[0, 1] = 0.0  # the path starts at the car
  c = steer(plan(left), 20.0, steps=20)
  assert c > 1e-4
  assert steer(plan(left * np.array([1.0, -1.0, 1.0])), 20.0, steps=20) == pytest.approx(-c)


def test_curvature_steps_at_most_the_jerk_limit_and_is_judged_at_1_m_s_below_it():
  turn = Solution(psi=0.002 * 20.0 * MPC_T, curvature=np.full(len(MPC_T), 0.002))  # held at 0.002 /m
  assert desired_curvature(turn, 20.0, 0.32, 0.0) == pytest.approx(5.0 / 400 * 0.01)  # 5 m/s^3 / v^2 x 10 ms
  assert desired_curvature(turn, 20.0, 0.32, 0.01) == pytest.approx(0.0075)  # 3 m/s^2 / v^2
  still = Solution(psi=np.zeros(len(MPC_T)), curvature=np.zeros(len(MPC_T)))
  assert desired_curvature(still, 0.0, 0.32, 0.0) == 0.0
  creeping = Solution(psi=0.5 * MPC_T, curvature=np.full(len(MPC_T), 0.5))  # 0.5 /m at 1 m/s
  assert desired_curvature(creeping, 0.5, 0.32, 0.5) == pytest.approx(0.5, rel=1e-3)  # at 1 m/s, not 0.5


def test_the_mpc_follows_a_path_it_can_drive_exactly_and_eases_into_one_it_cannot():
  """An arc begun at its own curvature costs nothing to follow, so the solution is the arc (small
  angles, openpilot's sign). Begun straight, the curvature rate costs: it reaches the arc's
  curvature later, not at once."""
  from runtime.lib.lateral_mpc import solve
  v, k = 20.0, 1 / 300
  y_ref, psi_ref = k * (v * MPC_T) ** 2 / 2, k * v * MPC_T
  exact = solve(y_ref, psi_ref, v, k)
  assert np.allclose(exact.psi, psi_ref, atol=1e-9) and np.allclose(exact.curvature, k, atol=1e-9)
  eased = solve(y_ref, psi_ref, v, 0.0)
  assert eased.curvature[0] == 0.0 and 0.0 < eased.curvature[1] < k and np.all(eased.psi[1:] > 0)


def test_each_solve_starts_where_the_last_one_planned_50_ms_on_and_a_bad_one_starts_again():
  planner = LateralPlanner()
  y_ref, psi_ref = lateral_references(plan(arc(300.0, 20.0)), 20.0)
  first = planner.update(y_ref, psi_ref, 20.0)
  assert first.curvature[0] == 0.0 and planner.curvature0 == pytest.approx(np.interp(DT_MDL, MPC_T, first.curvature))
  second = planner.update(y_ref, psi_ref, 20.0)
  assert second.curvature[0] == pytest.approx(np.interp(DT_MDL, MPC_T, first.curvature))
  bad = planner.update(np.full(len(MPC_T), np.nan), psi_ref, 20.0)
  assert planner.curvature0 == 0.0 and not bad.psi.any() and not bad.curvature.any()
  assert bad.psi.shape == bad.curvature.shape == MPC_T.shape


def lateral_cost(curvature_rates: np.ndarray, y_ref: np.ndarray, psi_ref: np.ndarray, v: float, curvature0: float,
                 steer_rate_cost: float) -> float:
  """0.8.10's lateral MPC cost, written out from its model (y' = v psi, psi' = v curvature,
  curvature' = u) by fine Euler steps, for a check of the solve's optimum that shares none of its
  algebra: each point's squared offset error, (v + 5) x its heading error and (v + 5) x 4 x the
  rate after it, weighed by the interval after it, the last point's by 3/20."""
  y = psi = 0.0
  c, states = curvature0, [(0.0, 0.0)]
  for u, dt in zip(curvature_rates, np.diff(MPC_T), strict=True):
    for _ in range(2000):
      y, psi, c = y + v * psi * dt / 2000 + v * v * c * (dt / 2000) ** 2 / 2, psi + v * c * dt / 2000, c + u * dt / 2000
    states.append((y, psi))
  ys, psis = np.array(states).T
  w = np.append(np.diff(MPC_T), 3 / 20)
  speed = v + 5.0
  rate = steer_rate_cost * np.diff(MPC_T) * (speed * 4.0 * curvature_rates) ** 2
  return float(np.sum(w * ((ys - y_ref) ** 2 + (speed * (psis - psi_ref)) ** 2)) + np.sum(rate))


@pytest.mark.parametrize(("v", "steer_rate_cost"), [(3.0, 1.0), (20.0, 1.0), (30.0, 0.5)])
def test_the_solve_is_the_minimum_of_0_8_10s_cost(v, steer_rate_cost):
  """A path it cannot follow exactly (an offset that comes and goes, a heading that swings): every
  small change of the solution's curvature rates costs more. Below 5 m/s the MPC plans at 5."""
  from runtime.lib.lateral_mpc import MPC_MIN_SPEED, solve
  y_ref = 0.6 * np.sin(MPC_T * 2.0)
  psi_ref = 0.02 * np.cos(MPC_T * 3.0)
  sol = solve(y_ref, psi_ref, v, 0.001, steer_rate_cost)
  rates = np.diff(sol.curvature) / np.diff(MPC_T)
  v_mpc = max(v, MPC_MIN_SPEED)
  best = lateral_cost(rates, y_ref, psi_ref, v_mpc, 0.001, steer_rate_cost)
  step = 1e-3 * np.abs(rates).max()
  for j in range(len(rates)):
    for sign in (-1.0, 1.0):
      nudged = rates.copy()
      nudged[j] += sign * step
      assert lateral_cost(nudged, y_ref, psi_ref, v_mpc, 0.001, steer_rate_cost) > best, (j, sign)


def test_the_references_are_read_by_distance_at_the_cars_speed_and_at_the_path_start_when_standing():
  from runtime.lib.lateral_mpc import references
  dist = np.array([0.0, 10.0, 20.0, 40.0])
  y, yaw = np.array([0.0, 1.0, 2.0, 4.0]), np.array([0.0, 0.1, 0.2, 0.3])
  y_ref, psi_ref = references(dist, y, yaw, 8.0)
  assert y_ref == pytest.approx(-np.interp(8.0 * MPC_T, dist, y)) and psi_ref == pytest.approx(-np.interp(8.0 * MPC_T, dist, yaw))
  standing = references(dist, y, yaw, 0.0)
  assert not standing[0].any() and not standing[1].any()


def test_torque_is_feedforward_plus_pi_over_the_lat_accel_factor():
  from runtime.lib.controls import LatControlTorque
  lat = LatControlTorque(lat_accel_factor=2.5, steer_ratio=15.0, wheelbase=2.7)
  # actual curvature: radians(5) / (15 * 2.7) = 0.0021547; error (0.002 - 0.0021547) * 400 = -0.061889
  assert lat.update(True, 20.0, 5.0, 0.002) == pytest.approx((0.8 - 0.061889 - 0.1 * 0.00061889) / 2.5, abs=1e-5)
  assert lat.integral == pytest.approx(-0.00061889, abs=1e-7)
  assert lat.update(False, 20.0, 5.0, 0.002) == 0.0 and lat.integral == 0.0
  for _ in range(1000):
    torque = lat.update(True, 30.0, 0.0, 0.01)
  assert torque == 1.0 and lat.integral == 2.0  # both clipped
  for _ in range(2000):
    torque = lat.update(True, 30.0, 0.0, -0.01)
  assert torque == -1.0 and lat.integral == -2.0


def test_accel_keeps_the_time_gap_to_a_believed_lead_and_its_limits():
  steady = ahead(np.full(33, 20.0), np.zeros(33))
  assert desired_accel(steady, 20.0, 0.15) == pytest.approx(0.0, abs=1e-5)
  steady.lead_prob, steady.lead_x, steady.lead_v = 0.9, 30.0, 18.0
  # gap 30 - (4 + 1.45 x 20) = -3 m: 0.2 x -3 + 0.6 x (18 - 20) = -1.8
  assert desired_accel(steady, 20.0, 0.15) == pytest.approx(-1.8)
  steady.lead_prob = 0.5  # not believed: only above 0.5
  assert desired_accel(steady, 20.0, 0.15) == pytest.approx(0.0, abs=1e-5)
  fast = ahead(20.0 + 5.0 * T_IDXS, np.zeros(33))
  assert desired_accel(fast, 10.0, 0.15) == 2.0  # 5 + 0.3 x 10.75: clipped to openpilot's +2


def test_fcw_thresholds_are_strict():
  lead = ahead(np.full(33, 20.0), np.zeros(33), lead_prob=0.9,
              lead_x=25.0, lead_v=10.0)
  assert not forward_collision_warning(lead, 20.0)  # time to collision exactly 2.5 s
  lead.lead_x = 24.9
  assert forward_collision_warning(lead, 20.0)
  lead.lead_x, lead.lead_v = 1.0, 19.5
  assert not forward_collision_warning(lead, 20.0)  # closing at exactly 0.5 m/s
  lead.lead_v = 19.0
  assert forward_collision_warning(lead, 20.0)  # 1 m at 1 m/s closing
  lead.lead_prob, lead.lead_v = 0.5, 10.0
  assert not forward_collision_warning(lead, 20.0)


def test_lane_change_goes_through_every_state_with_its_timers():
  lc = LaneChange()
  assert lc.update(True, 20.0, False, True, 0.0) == 0 and lc.state == "preLaneChange" and lc.direction == 4
  assert lc.update(True, 20.0, False, True, 0.5) == 4 and lc.state == "laneChangeStarting"  # right
  outs = [lc.update(True, 20.0, False, True, 0.5) for _ in range(499)]
  assert set(outs) == {4} and lc.state == "laneChangeStarting"  # 4.99 s with the model still changing lanes
  lc.update(True, 20.0, False, True, 0.5)
  lc.update(True, 20.0, False, True, 0.5)
  assert lc.state == "laneChangeFinishing"  # after 5 s whatever the model says
  assert lc.update(True, 20.0, False, True, 0.5) == 0
  for _ in range(200):
    lc.update(True, 20.0, False, True, 0.5)
  assert lc.state == "laneChangeFinishing"  # the blinker is still on
  lc.update(True, 20.0, False, False, 0.5)
  assert lc.state == "off" and lc.direction == 0
  # finishing lasts 1 s even when the blinker is released at once
  lc = LaneChange(state="laneChangeStarting", direction=3, timer=5.0)
  lc.update(True, 20.0, True, False, 0.5)
  assert lc.state == "laneChangeFinishing"
  steps = next(k for k in range(1, 500) if lc.update(True, 20.0, False, False, 0.5) == 0 and lc.state == "off")
  assert 100 <= steps <= 102
  # the model done with the change (prob < 0.02) after more than 1 s ends it early
  lc = LaneChange()
  lc.update(True, 20.0, True, False, 0.0)
  lc.update(True, 20.0, True, False, 0.0)
  states = [(lc.update(True, 20.0, True, False, 0.01), lc.state)[1] for _ in range(102)]
  assert states[98] == "laneChangeStarting" and states[101] == "laneChangeFinishing"
  # releasing the blinker before the change starts cancels it; both blinkers are no blinker
  lc = LaneChange()
  lc.update(True, 20.0, True, False, 0.0)
  assert lc.update(True, 20.0, False, False, 0.0) == 0 and lc.state == "off"
  assert LaneChange().update(True, 20.0, True, True, 0.0) == 0
  slow = LaneChange()
  slow.update(True, 13.8, True, False, 0.0)
  assert slow.state == "off"  # below 50 km/h
  at = LaneChange()
  at.update(True, 50 / 3.6, True, False, 0.0)
  assert at.state == "preLaneChange"  # 50 km/h itself is enough


def test_a_soft_disable_that_runs_out_needs_a_fresh_engagement():
  e = Engagement()
  e.update(True, False, [])
  for _ in range(300):
    e.update(True, False, [ALERTS["modeldLagging"]])
  assert e.state == "disabled" and e.blocked
  assert e.update(True, False, []) == "disabled"  # the cruise is still on, but it has not risen again
  e.update(False, False, [])
  assert e.update(True, False, []) == "enabled"


def test_engagement_blocked_after_a_fault_until_the_cruise_rises_again():
  e = Engagement()
  e.update(True, False, [])
  assert e.update(True, False, [ALERTS["canError"]]) == "disabled" and e.blocked
  assert e.update(True, False, []) == "disabled"
  assert e.update(True, False, [ALERTS["fcw"]]) == "disabled"  # fcw does not disengage, nor engage
  e.update(False, False, [])
  assert e.update(True, False, [ALERTS["modeldLagging"]]) == "disabled"  # no entry while lagging
  e.update(False, False, [])
  assert e.update(True, False, []) == "enabled" and not e.blocked
  assert e.update(True, False, [ALERTS["fcw"]]) == "enabled"
  assert e.update(False, False, []) == "disabled" and not e.blocked  # cruise off is no fault
  assert e.update(True, False, []) == "enabled"


class _Clock:
  """Simulated time for the Ratekeeper: inputs arrive at given instants, waits take no real time."""

  def __init__(self, inputs: list[float]):
    self.now, self.inputs = 0.0, sorted(inputs)

  def monotonic(self) -> float:
    return self.now

  def sleep(self, seconds: float) -> None:
    self.now += seconds

  def wait(self, seconds: float) -> bool:
    """As controlsd's wait_for_plan: until the tick, or an input that comes first."""
    while self.inputs and self.inputs[0] <= self.now:
      self.inputs.pop(0)
    if self.inputs and self.inputs[0] < self.now + seconds:
      self.now = self.inputs.pop(0)
      return True
    self.now += seconds
    return False


def _steps(monkeypatch, inputs: list[float], seconds: float) -> list[float]:
  import runtime.lib.ratekeeper as ratekeeper
  clock = _Clock(inputs)
  monkeypatch.setattr(ratekeeper, "time", clock)
  rk, steps = Ratekeeper(100), []
  while clock.now < seconds:
    steps.append(clock.now)  # a step, then the wait for the next
    rk.keep_time(clock.wait, lead=0.002)
  return steps


def test_ratekeeper_acts_on_each_input_at_once_and_keeps_its_rate_whatever_the_inputs_phase(monkeypatch):
  """Plans at 20 Hz whose arrival wanders by up to 30 ms, as a loaded model's do: each is acted on
  when it comes, and takes a tick's place instead of adding a step (an extra step after each plan
  that came just after a tick ran the steps at ~104 Hz)."""
  rng = np.random.default_rng(0)
  plans = [0.05 * k + rng.uniform(0, 0.03) for k in range(1, 200)]
  steps = _steps(monkeypatch, plans, 10.0)
  assert set(plans) <= set(steps)  # every plan stepped on the instant it came
  assert 995 <= len(steps) <= 1005  # 100 Hz over 10 s


def test_ratekeeper_locks_to_a_steady_input_lead_after_it(monkeypatch):
  plans = [0.0137 + 0.05 * k for k in range(200)]  # any phase
  steps = np.array(_steps(monkeypatch, plans, 10.0))
  later = steps[steps > 0.2]
  assert 999 <= len(steps) <= 1001
  # after the first plans, the ticks run 2 ms after the plans' phase: a plan's step moves a tick
  # 2 ms earlier (8 ms after the tick before it, 12 before the next), never adds one
  assert sorted({round(d, 6) for d in np.diff(later)}) == [0.008, 0.010, 0.012]


def test_ratekeeper_restarts_its_schedule_from_an_input_that_came_early(monkeypatch):
  import runtime.lib.ratekeeper as ratekeeper
  clock = _Clock([0.005, 0.0175])
  monkeypatch.setattr(ratekeeper, "time", clock)
  rk = Ratekeeper(100)  # first tick at 10 ms
  assert not rk.keep_time(clock.wait, lead=0.002)  # the input at 5 ms takes its place
  assert rk.next_time == pytest.approx(0.005 + 0.012)  # one interval + the lead on from it
  rk.keep_time(clock.wait, lead=0.002)  # nothing came: a full tick, at 17 ms
  assert clock.now == pytest.approx(0.017) and rk.next_time == pytest.approx(0.027)
  # an input 0.5 ms after that tick stands in for the one at 27 ms, and the tick nearest to the
  # one after that (37 ms) in its phase is at 39.5 ms: not one at 29.5 ms, an extra step
  rk.keep_time(clock.wait, lead=0.002)
  assert clock.now == pytest.approx(0.0175) and rk.next_time == pytest.approx(0.0395)


def test_a_plan_wrong_about_the_speed_still_steers_along_its_path():
  """openpilot's lateral planner reads the path by distance at the car's own speed. A left turn of
  400 m radius planned at 12.5 m/s while the car drives 25 m/s asks the path's curvature, not half
  of it; a plan at the car's speed asks the same."""
  for v_plan in (12.5, 25.0):
    assert steer(plan(arc(400.0, v_plan)), 25.0) == pytest.approx(1 / 400, rel=0.03), v_plan
