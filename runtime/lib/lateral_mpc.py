"""openpilot 0.8.10's lateral MPC (plannerd's lateral planner), solved as the linear
least-squares problem it is at small angles.

The car's offset y, heading psi and curvature follow y' = v psi, psi' = v curvature and
curvature' = u, over the first 17 points of T_IDXS (2.5 s). The cost is 0.8.10's: the offset
from the path, (v + 5) times the heading error, and (v + 5) * 4 times the curvature rate, with
weights PATH_COST, HEADING_COST and the car's steer rate cost. Each point weighs by the interval
after it, and the last by 3/20 of a stage (0.8.10's terminal weight). acados solves the
nonlinear problem in one SQP step. With sin psi taken as psi the problem is linear, so numpy
solves it exactly. Offsets, headings and curvatures are openpilot's: positive turns left."""
from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np

from common.constants import T_IDXS

N = 16  # intervals: 0.8.10's LAT_MPC_N
T = np.asarray(T_IDXS[:N + 1], dtype=np.float64)
PATH_COST = 1.0     # 0.8.10's MPC_COST_LAT.PATH
HEADING_COST = 1.0  # ... MPC_COST_LAT.HEADING
STEER_RATE_COST = 1.0  # 0.8.10's CP.steerRateCost for Toyota
TERMINAL_SCALE = 3 / 20
MPC_MIN_SPEED = 5.0  # m/s: the MPC's speed floor (0.8.10's v_ego_mpc)
DT_MDL = 0.05    # s between two plans: the next solve starts this far on


@cache
def responses() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Each input's effect on the offset, heading and curvature at T, per unit speed: the input
  u_j is held over interval j, so at a point after it the curvature has risen by u_j h_j, the
  heading by v times its integral and the offset by v squared times the heading's. Exact, and
  computed once: the gains of the offset, heading and curvature, times v**2, v and 1."""
  h = np.diff(T)
  after = T[:, None] >= T[None, 1:]   # point k lies after interval j
  s = np.where(after, T[:, None] - T[None, 1:], 0.0)  # time since interval j ended
  hj = np.where(after, h[None, :], 0.0)
  return hj**3 / 6 + hj**2 / 2 * s + hj * s**2 / 2, hj**2 / 2 + hj * s, hj


WEIGHT = np.append(np.diff(T), TERMINAL_SCALE)   # each point's share of the cost


@dataclass(frozen=True)
class Solution:
  psi: np.ndarray        # rad at T
  curvature: np.ndarray  # 1/m at T


def references(dist_along: np.ndarray, y: np.ndarray, yaw: np.ndarray, v_ego: float) -> tuple[np.ndarray, np.ndarray]:
  """The path's offset and heading where the car will be at T at its own speed (0.8.10's y_pts
  and heading_pts), from a plan in the device frame (y right, yaw right)."""
  d = max(v_ego, 0.0) * T
  return -np.interp(d, dist_along, y), -np.interp(d, dist_along, yaw)


def solve(y_ref: np.ndarray, psi_ref: np.ndarray, v_ego: float, curvature0: float,
          steer_rate_cost: float = STEER_RATE_COST) -> Solution:
  """The curvature rates that follow the references best, from offset 0, heading 0 and
  `curvature0`; the headings and curvatures they give."""
  v = max(v_ego, MPC_MIN_SPEED)
  y_unit, psi_unit, curvature_gain = responses()
  y_gain, psi_gain = v * v * y_unit, v * psi_unit
  y_free, psi_free = curvature0 * v * v * T * T / 2, curvature0 * v * T  # with no input
  w_y = np.sqrt(PATH_COST * WEIGHT)
  w_psi = np.sqrt(HEADING_COST * WEIGHT) * (v + 5.0)
  w_rate = np.sqrt(steer_rate_cost * WEIGHT[:-1]) * (v + 5.0) * 4.0
  rows = np.vstack([w_y[:, None] * y_gain, w_psi[:, None] * psi_gain, np.diag(w_rate)])
  rhs = np.concatenate([w_y * (y_ref - y_free), w_psi * (psi_ref - psi_free), np.zeros(N)])
  u = np.linalg.solve(rows.T @ rows, rows.T @ rhs)  # the curvature-rate cost keeps this well posed
  return Solution(psi=psi_free + psi_gain @ u, curvature=curvature0 + curvature_gain @ u)


class LateralPlanner:
  """The MPC run once per plan. Each solve starts at the curvature the last one planned 50 ms
  on, as 0.8.10's does; a solution that is not finite starts it again from zero."""

  def __init__(self):
    self.curvature0 = 0.0

  def reset(self) -> None:
    self.curvature0 = 0.0

  def update(self, y_ref: np.ndarray, psi_ref: np.ndarray, v_ego: float) -> Solution:
    sol = solve(y_ref, psi_ref, v_ego, self.curvature0)
    if not (np.isfinite(sol.psi).all() and np.isfinite(sol.curvature).all()):
      self.reset()
      zero = np.zeros(N + 1)
      return Solution(psi=zero, curvature=zero)
    self.curvature0 = float(np.interp(DT_MDL, T, sol.curvature))
    return sol
