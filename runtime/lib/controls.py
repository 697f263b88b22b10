"""What controlsd computes, without sockets: lateral and longitudinal commands from the merged
plan, forward-collision warning, lane changes, and the engagement state machine.

Conventions: plans are in the device frame (x forward, y right, z down; positive yaw turns
right). Commands follow openpilot: positive curvature, torque and steering angle turn left.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from common.constants import T_IDXS
from msgs.schema import log, names
from runtime.lib.lateral_mpc import Solution, references
from runtime.lib.lateral_mpc import T as MPC_T

# the schema owns the states: these are its spellings, checked at import
DISABLED, ENABLED, SOFT_DISABLING = names(log.SelfdriveState.OpenpilotState, "disabled", "enabled", "softDisabling")
LC_OFF, LC_PRE, LC_STARTING, LC_FINISHING = names(log.LaneChangeState, "off", "preLaneChange", "laneChangeStarting",
                                                  "laneChangeFinishing")

MIN_SPEED = 1.0          # m/s, below it curvature is computed as if at this speed
MAX_LAT_ACCEL = 3.0      # m/s^2, ISO 11270's limit, as openpilot
MAX_LAT_JERK = 5.0       # m/s^3
ACCEL_MIN, ACCEL_MAX = -3.5, 2.0  # m/s^2, openpilot's longitudinal limits
FOLLOW_TIME = 1.45       # s, time gap kept to the lead
STOP_DISTANCE = 4.0      # m, gap kept at standstill
LEAD_PROB = 0.5
FCW_TTC = 2.5            # s
LANE_CHANGE_MIN_SPEED = 50 / 3.6
LANE_CHANGE_TIME = 5.0   # s a lane change is given before it is called finished
DT_CTRL = 0.01
LAT_SMOOTH_TIME = 0.2    # s, openpilot 0.8.10 adds it to steerActuatorDelay for the lag-adjusted curvature
MIN_LONG_DELAY = 0.15    # s


def clip(x: float, lo: float, hi: float) -> float:
  """np.clip of one float (NaN stays NaN), without numpy's cost per call: controlsd clips 7 a step."""
  return min(max(x, lo), hi)


def lateral_delay(steer_actuator_delay: float) -> float:
  return steer_actuator_delay + LAT_SMOOTH_TIME


def longitudinal_delay(longitudinal_actuator_delay: float) -> float:
  return max(longitudinal_actuator_delay, MIN_LONG_DELAY)


@dataclass
class Plan:
  """The parts of a modelV2 controls use, as arrays."""
  yaw: np.ndarray
  vel_x: np.ndarray
  acc_x: np.ndarray
  dist: np.ndarray  # m from the car of each point (|position|): the path by distance
  y: np.ndarray     # m, each point's offset (device frame: right)
  lead_prob: float = 0.0
  lead_x: float = 0.0
  lead_v: float = 0.0
  hard_brake: bool = False
  lane_change_prob: float = 0.0

  @cached_property
  def vel_slope(self) -> np.ndarray:
    """The slope of the plan's velocity over its time axis: 0.8.10's acceleration (see desired_accel)."""
    return np.gradient(self.vel_x, T_IDXS)

  @cached_property
  def dist_along(self) -> np.ndarray:
    """The path's distance from the car, never decreasing: the axis the heading is read on."""
    return np.maximum.accumulate(self.dist)

  def finite(self) -> bool:
    """A model that produced NaN or inf gives no plan to act on (controlsd alerts, never crashes)."""
    arrays = (self.yaw, self.vel_x, self.acc_x, self.dist, self.y)
    return all(np.isfinite(a).all() for a in arrays) and np.isfinite([self.lead_prob, self.lead_x, self.lead_v,
                                                                      self.lane_change_prob]).all()

  @classmethod
  def from_model(cls, md) -> Plan | None:
    if len(md.position.x) != len(T_IDXS):
      return None
    lead = md.leadsV3[0] if len(md.leadsV3) else None
    desire = list(md.meta.desireState)
    dist = np.linalg.norm(np.stack([np.asarray(md.position.x), np.asarray(md.position.y), np.asarray(md.position.z)]), axis=0)
    return cls(yaw=np.asarray(md.orientation.z), vel_x=np.asarray(md.velocity.x), acc_x=np.asarray(md.acceleration.x),
               dist=dist, y=np.asarray(md.position.y),
               lead_prob=lead.prob if lead is not None else 0.0,
               lead_x=lead.x[0] if lead is not None and len(lead.x) else 0.0,
               lead_v=lead.v[0] if lead is not None and len(lead.v) else 0.0,
               hard_brake=md.meta.hardBrakePredicted,
               lane_change_prob=max(desire[3:5]) if len(desire) >= 5 else 0.0)


def lateral_references(plan: Plan, v_ego: float) -> tuple[np.ndarray, np.ndarray]:
  """What the lateral MPC follows: the path's offset and heading where the car will be at its
  own speed."""
  return references(plan.dist_along, plan.y, plan.yaw, v_ego)


def desired_curvature(solution: Solution, v_ego: float, delay: float, prev: float) -> float:
  """openpilot's lag-adjusted curvature: the heading the lateral MPC reaches after the actuator
  delay, as an average curvature, extrapolated from its current one; then limited in lateral
  acceleration and jerk. Positive turns left."""
  v = max(v_ego, MIN_SPEED)
  psi = float(np.interp(delay, MPC_T, solution.psi))
  current = float(solution.curvature[0])
  desired = 2.0 * psi / (v * delay) - current
  max_curvature = MAX_LAT_ACCEL / v**2
  max_step = MAX_LAT_JERK / v**2 * DT_CTRL
  return clip(clip(desired, prev - max_step, prev + max_step), -max_curvature, max_curvature)


@dataclass
class LatControlTorque:
  """Torque from lateral acceleration, as openpilot's torque controller: feedforward from the
  desired lateral acceleration plus a PI on its error against the one the steering angle gives."""
  lat_accel_factor: float
  steer_ratio: float
  wheelbase: float
  kp: float = 1.0
  ki: float = 0.1
  integral: float = 0.0

  def reset(self) -> None:
    self.integral = 0.0

  def update(self, active: bool, v_ego: float, steering_angle_deg: float, curvature: float) -> float:
    if not active:
      self.reset()
      return 0.0
    actual_curvature = np.radians(steering_angle_deg) / (self.steer_ratio * self.wheelbase)
    desired_lat = curvature * v_ego**2
    error = (curvature - actual_curvature) * v_ego**2
    self.integral = clip(float(self.integral + error * DT_CTRL), -2.0, 2.0)
    torque = (desired_lat + self.kp * error + self.ki * self.integral) / self.lat_accel_factor
    return clip(float(torque), -1.0, 1.0)


def desired_accel(plan: Plan, v_ego: float, delay: float, model_accel: bool = False) -> float:
  """The plan's acceleration at the actuator delay, corrected toward its speed there; then
  keeping a time gap to the lead when there is one. As in openpilot 0.8.10, the model's
  acceleration output is not used (0.8.10 never published it): the acceleration is the slope of
  the plan's velocity; `model_accel` uses the model's own instead."""
  acc = plan.acc_x if model_accel else plan.vel_slope
  a = float(np.interp(delay, T_IDXS, acc) + 0.3 * (np.interp(delay, T_IDXS, plan.vel_x) - v_ego))
  if plan.lead_prob > LEAD_PROB:
    gap_error = plan.lead_x - (STOP_DISTANCE + FOLLOW_TIME * v_ego)
    a = min(a, 0.2 * gap_error + 0.6 * (plan.lead_v - v_ego))
  return clip(float(a), ACCEL_MIN, ACCEL_MAX)


def forward_collision_warning(plan: Plan, v_ego: float) -> bool:
  closing = v_ego - plan.lead_v
  ttc_short = plan.lead_prob > LEAD_PROB and closing > 0.5 and plan.lead_x / closing < FCW_TTC
  return bool(ttc_short or plan.hard_brake)


DESIRE_NONE, DESIRE_LANE_CHANGE_LEFT, DESIRE_LANE_CHANGE_RIGHT = 0, 3, 4


@dataclass
class LaneChange:
  """Blinker above 50 km/h while engaged: off -> preLaneChange -> laneChangeStarting (the model
  is given the lane-change desire) -> laneChangeFinishing -> off once the blinker is released."""
  state: str = LC_OFF
  direction: int = DESIRE_NONE
  timer: float = 0.0

  def update(self, engaged: bool, v_ego: float, left_blinker: bool, right_blinker: bool, lane_change_prob: float) -> int:
    blinker = left_blinker != right_blinker
    if not engaged or v_ego < LANE_CHANGE_MIN_SPEED:
      self.state, self.direction = LC_OFF, DESIRE_NONE
    elif self.state == LC_OFF and blinker:
      self.state, self.timer = LC_PRE, 0.0
      self.direction = DESIRE_LANE_CHANGE_LEFT if left_blinker else DESIRE_LANE_CHANGE_RIGHT
    elif self.state == LC_PRE:
      self.state = LC_STARTING if blinker else LC_OFF
    elif self.state == LC_STARTING:
      self.timer += DT_CTRL
      if self.timer > LANE_CHANGE_TIME or (self.timer > 1.0 and lane_change_prob < 0.02):
        self.state, self.timer = LC_FINISHING, 0.0
    elif self.state == LC_FINISHING:
      self.timer += DT_CTRL
      if self.timer > 1.0 and not blinker:
        self.state, self.direction = LC_OFF, DESIRE_NONE
    return self.direction if self.state == LC_STARTING else DESIRE_NONE


MODELD_LAGGING_PERC = 20.0  # openpilot 0.8.10's controlsd: frameDropPerc above it is modeldLagging
SOFT_DISABLE_TIME = 3.0    # s, openpilot's: a soft-disable alert disengages after it
INIT_TIMEOUT_S = 3.5       # s, openpilot's controlsd: initialised once its inputs are valid, or after this


@dataclass
class Alert:
  name: str
  text1: str
  text2: str
  status: str            # normal | userPrompt | critical
  disengage: bool        # immediate disengage
  soft_disable: bool = False  # disengage after SOFT_DISABLE_TIME unless it clears


ALERTS = {
  # until the CAN is valid and a plan came (or INIT_TIMEOUT_S passed): no other alert, no engaging
  "controlsInitializing": Alert("controlsInitializing", "Controls Initializing", "", "normal", True),
  "planStale": Alert("planStale", "TAKE CONTROL IMMEDIATELY", "Driving plan is stale", "critical", True),
  "planInvalid": Alert("planInvalid", "TAKE CONTROL IMMEDIATELY", "Driving plan is invalid", "critical", True),
  "canError": Alert("canError", "TAKE CONTROL IMMEDIATELY", "CAN Error: Check Connections", "critical", True),
  "modeldLagging": Alert("modeldLagging", "TAKE CONTROL IMMEDIATELY", "Driving model lagging", "userPrompt", False,
                         soft_disable=True),
  "fcw": Alert("fcw", "BRAKE!", "Risk of Collision", "critical", False),
  # the EPS's own faults (openpilot's steerTempUnavailable warning, steerUnavailable immediate disable)
  "steerTempUnavailable": Alert("steerTempUnavailable", "TAKE CONTROL", "Steering Temporarily Unavailable", "userPrompt", False),
  "steerUnavailable": Alert("steerUnavailable", "TAKE CONTROL IMMEDIATELY", "LKAS Fault: Restart the Car", "critical", True),
}


@dataclass
class Engagement:
  """disabled / enabled / softDisabling, following the car's cruise (PCM) state unless forced
  engaged. Called every DT_CTRL. A soft-disable alert (openpilot's ET.SOFT_DISABLE) moves an
  engaged car to softDisabling, back to enabled if it clears within SOFT_DISABLE_TIME, else to
  disabled; a soft-disable alert also keeps a disengaged car from engaging (ET.NO_ENTRY)."""
  forced: bool = False
  state: str = DISABLED
  prev_cruise: bool = False
  blocked: bool = field(default=False)
  soft_steps: int = 0  # control steps left before a soft disable disengages

  def update(self, cruise_enabled: bool, brake_pressed: bool, alerts: list[Alert]) -> str:
    disengage = any(a.disengage for a in alerts)
    soft = any(a.soft_disable for a in alerts)
    want = self.forced or (cruise_enabled and not brake_pressed)
    if self.state in (ENABLED, SOFT_DISABLING):
      if disengage or not want:
        self.state = DISABLED
        self.blocked = disengage  # after a fault, wait for a fresh engagement
      elif soft:
        if self.state == ENABLED:
          self.state, self.soft_steps = SOFT_DISABLING, round(SOFT_DISABLE_TIME / DT_CTRL)
        self.soft_steps -= 1
        if self.soft_steps <= 0:
          self.state, self.blocked = DISABLED, True
      else:
        self.state = ENABLED
    elif want and not disengage and not soft:
      rising = cruise_enabled and not self.prev_cruise
      if self.forced or rising or not self.blocked:
        self.state, self.blocked = ENABLED, False
    self.prev_cruise = cruise_enabled
    return self.state
