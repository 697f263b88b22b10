"""Supercombo 0.8.x output vector -> numpy blocks -> modelV2 / cameraOdometry fields.

Follows openpilot 0.8.10's driving.cc: the most probable plan hypothesis; lane lines and road
edges as (y, z) at X_IDXS with their t from the plan; probabilities through a sigmoid; stds as
exp; leads as the best hypothesis for each of the 3 time offsets.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.constants import T_IDXS, TRAJECTORY_SIZE, X_IDXS
from runtime.lib.supercombo_layout import (
  DESIRE_LEN,
  DESIRE_STATE_IDX,
  LEAD_IDX,
  LEAD_MHP_GROUP_SIZE,
  LEAD_MHP_N,
  LEAD_MHP_SELECTION,
  LEAD_MHP_VALS,
  LEAD_PRED_DIM,
  LEAD_PROB_IDX,
  LEAD_T,
  LEAD_T_OFFSETS,
  LEAD_TRAJ_LEN,
  LL_IDX,
  LL_PROB_IDX,
  META_STRIDE,
  NUM_META_INTERVALS,
  OTHER_META_SIZE,
  PLAN_MHP_COLUMNS,
  PLAN_MHP_GROUP_SIZE,
  PLAN_MHP_N,
  PLAN_MHP_VALS,
  POSE_IDX,
  RE_IDX,
  STATE_IDX,
  STATE_SIZE,
)


def sigmoid(x: np.ndarray) -> np.ndarray:
  return 1.0 / (1.0 + np.exp(-x))


def softmax(x: np.ndarray, axis: int = -1) -> np.ndarray:
  e = np.exp(x - np.max(x, axis=axis, keepdims=True))
  return e / e.sum(axis=axis, keepdims=True)


@dataclass
class SupercomboOutput:
  plan: np.ndarray            # (33, 15) means of the best hypothesis
  plan_std: np.ndarray        # (33, 15)
  plan_prob: float            # softmax over the hypotheses' weights
  plan_index: int
  lane_lines: np.ndarray      # (4, 33, 2) y, z at X_IDXS
  lane_line_stds: np.ndarray  # (4,) std of y at the nearest point
  lane_line_probs: np.ndarray # (4,)
  lane_line_t: np.ndarray     # (33,) when the plan reaches each X_IDXS
  road_edges: np.ndarray      # (2, 33, 2)
  road_edge_stds: np.ndarray  # (2,)
  leads: np.ndarray           # (3, 6, 4) x, y, v, a per time offset
  lead_stds: np.ndarray       # (3, 6, 4)
  lead_probs: np.ndarray      # (3,)
  desire_state: np.ndarray    # (8,)
  desire_pred: np.ndarray     # (4, 8)
  engaged_prob: float
  disengage: dict[str, np.ndarray]  # (5,) each, at t = 2, 4, 6, 8, 10 s
  pose: np.ndarray            # (6,) trans, rot
  pose_std: np.ndarray        # (6,)
  state: np.ndarray           # (512,) recurrent state for the next frame

  def finite(self) -> bool:
    """Everything a consumer computes with is finite (lane_line_t is NaN beyond the plan by design)."""
    return all(np.isfinite(a).all() for a in (self.plan, self.plan_std, self.lane_lines, self.road_edges, self.leads,
                                              self.lead_stds, self.lead_probs, self.desire_state, self.pose))


def plan_t_from_x(plan_x: np.ndarray) -> np.ndarray:
  """When the plan reaches each of X_IDXS (driving.cc's plan_t_arr): NaN beyond its reach,
  10 s at the first point it does not reach."""
  t = np.full(TRAJECTORY_SIZE, np.nan, np.float32)
  t[0] = 0.0
  tidx = 0
  for xidx in range(1, TRAJECTORY_SIZE):
    while tidx < TRAJECTORY_SIZE - 1 and plan_x[tidx + 1] < X_IDXS[xidx]:
      tidx += 1
    if tidx == TRAJECTORY_SIZE - 1 or plan_x[tidx + 1] < X_IDXS[xidx]:
      t[xidx] = T_IDXS[-1]
      break
    cur, nxt = plan_x[tidx], plan_x[tidx + 1]
    p = (X_IDXS[xidx] - cur) / (nxt - cur)
    t[xidx] = p * T_IDXS[tidx + 1] + (1 - p) * T_IDXS[tidx]
  return t


def parse(out: np.ndarray) -> SupercomboOutput:
  with np.errstate(over="ignore"):  # exp of a huge output: inf, caught by SupercomboOutput.finite()
    return _parse(np.asarray(out, np.float32).reshape(-1))


def _parse(out: np.ndarray) -> SupercomboOutput:
  plans = out[:PLAN_MHP_N * PLAN_MHP_GROUP_SIZE].reshape(PLAN_MHP_N, PLAN_MHP_GROUP_SIZE)
  weights = plans[:, -1]
  best = int(np.argmax(weights))
  plan = plans[best, :PLAN_MHP_VALS].reshape(TRAJECTORY_SIZE, PLAN_MHP_COLUMNS)
  plan_std = np.exp(plans[best, PLAN_MHP_VALS:2 * PLAN_MHP_VALS].reshape(TRAJECTORY_SIZE, PLAN_MHP_COLUMNS))

  ll = out[LL_IDX:LL_PROB_IDX]
  lane_lines = ll[:4 * TRAJECTORY_SIZE * 2].reshape(4, TRAJECTORY_SIZE, 2)
  lane_line_stds = np.exp(ll[4 * TRAJECTORY_SIZE * 2:].reshape(4, TRAJECTORY_SIZE, 2)[:, 0, 0])
  lane_line_probs = sigmoid(out[LL_PROB_IDX:RE_IDX].reshape(4, 2)[:, 1])
  re = out[RE_IDX:LEAD_IDX]
  road_edges = re[:2 * TRAJECTORY_SIZE * 2].reshape(2, TRAJECTORY_SIZE, 2)
  road_edge_stds = np.exp(re[2 * TRAJECTORY_SIZE * 2:].reshape(2, TRAJECTORY_SIZE, 2)[:, 0, 0])

  lead_groups = out[LEAD_IDX:LEAD_PROB_IDX].reshape(LEAD_MHP_N, LEAD_MHP_GROUP_SIZE)
  leads = np.zeros((LEAD_MHP_SELECTION, LEAD_TRAJ_LEN, LEAD_PRED_DIM), np.float32)
  lead_stds = np.zeros_like(leads)
  for k in range(LEAD_MHP_SELECTION):  # the best hypothesis for each time offset
    h = int(np.argmax(lead_groups[:, 2 * LEAD_MHP_VALS + k]))
    leads[k] = lead_groups[h, :LEAD_MHP_VALS].reshape(LEAD_TRAJ_LEN, LEAD_PRED_DIM)
    lead_stds[k] = np.exp(lead_groups[h, LEAD_MHP_VALS:2 * LEAD_MHP_VALS].reshape(LEAD_TRAJ_LEN, LEAD_PRED_DIM))
  lead_probs = sigmoid(out[LEAD_PROB_IDX:DESIRE_STATE_IDX])

  meta = out[DESIRE_STATE_IDX:POSE_IDX]
  desire_state = softmax(meta[:DESIRE_LEN])
  other = meta[DESIRE_LEN:DESIRE_LEN + OTHER_META_SIZE]
  columns = sigmoid(other[:NUM_META_INTERVALS * META_STRIDE].reshape(NUM_META_INTERVALS, META_STRIDE))
  disengage = {"gasDisengageProbs": columns[:, 1], "brakeDisengageProbs": columns[:, 2],
               "steerOverrideProbs": columns[:, 3], "brake3MetersPerSecondSquaredProbs": columns[:, 4],
               "brake4MetersPerSecondSquaredProbs": columns[:, 5], "brake5MetersPerSecondSquaredProbs": columns[:, 6]}
  desire_pred = softmax(meta[DESIRE_LEN + OTHER_META_SIZE:].reshape(4, DESIRE_LEN))

  pose = out[POSE_IDX:POSE_IDX + 12]
  return SupercomboOutput(
    plan=plan, plan_std=plan_std, plan_prob=float(softmax(weights)[best]), plan_index=best,
    lane_lines=lane_lines, lane_line_stds=lane_line_stds, lane_line_probs=lane_line_probs,
    lane_line_t=plan_t_from_x(plan[:, 0]), road_edges=road_edges, road_edge_stds=road_edge_stds,
    leads=leads, lead_stds=lead_stds, lead_probs=lead_probs, desire_state=desire_state, desire_pred=desire_pred,
    engaged_prob=float(sigmoid(other[0])), disengage=disengage,
    pose=pose[:6].copy(), pose_std=np.exp(pose[6:]), state=out[STATE_IDX:STATE_IDX + STATE_SIZE].copy())


class HardBrakePredictor:
  """driving.cc's FCW from the model: brake probabilities above thresholds for several frames."""
  THRESHOLD_5MS2_HIGH, THRESHOLD_5MS2_LOW, THRESHOLD_3MS2 = 0.15, 0.05, 0.7

  def __init__(self):
    self.prev_5 = np.zeros(5, np.float32)
    self.prev_3 = np.zeros(3, np.float32)

  def update(self, brake_3ms2: float, brake_5ms2: float) -> bool:
    self.prev_5 = np.roll(self.prev_5, -1)
    self.prev_3 = np.roll(self.prev_3, -1)
    self.prev_5[-1], self.prev_3[-1] = brake_5ms2, brake_3ms2
    thresholds = np.array([self.THRESHOLD_5MS2_LOW] * 2 + [self.THRESHOLD_5MS2_HIGH] * 3)
    return bool(np.all(self.prev_5 > thresholds) and np.all(self.prev_3 > self.THRESHOLD_3MS2))


def _xyzt(b, x, y, z, t, xs=None, ys=None, zs=None) -> None:
  b.x, b.y, b.z, b.t = x.tolist(), y.tolist(), z.tolist(), t.tolist()
  if xs is not None:
    b.xStd, b.yStd, b.zStd = xs.tolist(), ys.tolist(), zs.tolist()


def fill_plan(md, plan: np.ndarray, plan_std: np.ndarray | None = None) -> None:
  """position / velocity / acceleration / orientation / orientationRate of a (33, 15) plan."""
  t = T_IDXS
  std = plan_std if plan_std is not None else None
  for field, col in (("position", 0), ("velocity", 3), ("acceleration", 6), ("orientation", 9), ("orientationRate", 12)):
    stds = (std[:, col], std[:, col + 1], std[:, col + 2]) if std is not None else (None, None, None)
    _xyzt(md.init(field), plan[:, col], plan[:, col + 1], plan[:, col + 2], t, *stds)


def fill_model(md, o: SupercomboOutput, hard_brake: bool) -> None:
  fill_plan(md, o.plan, o.plan_std)
  lls = md.init("laneLines", 4)
  for i in range(4):
    _xyzt(lls[i], X_IDXS, o.lane_lines[i, :, 0], o.lane_lines[i, :, 1], o.lane_line_t)
  md.laneLineProbs = o.lane_line_probs.tolist()
  md.laneLineStds = o.lane_line_stds.tolist()
  res = md.init("roadEdges", 2)
  for i in range(2):
    _xyzt(res[i], X_IDXS, o.road_edges[i, :, 0], o.road_edges[i, :, 1], o.lane_line_t)
  md.roadEdgeStds = o.road_edge_stds.tolist()
  leads = md.init("leadsV3", 3)
  for k in range(3):
    ld, val, std = leads[k], o.leads[k], o.lead_stds[k]
    ld.prob, ld.probTime, ld.t = float(o.lead_probs[k]), LEAD_T_OFFSETS[k], list(LEAD_T)
    ld.x, ld.y, ld.v, ld.a = (val[:, j].tolist() for j in range(4))
    ld.xStd, ld.yStd, ld.vStd, ld.aStd = (std[:, j].tolist() for j in range(4))
  meta = md.init("meta")
  meta.engagedProb = o.engaged_prob
  meta.desireState = o.desire_state.tolist()
  meta.desirePrediction = o.desire_pred.reshape(-1).tolist()
  dp = meta.init("disengagePredictions")
  dp.t = [2.0, 4.0, 6.0, 8.0, 10.0]
  for k, v in o.disengage.items():
    setattr(dp, k, v.tolist())
  meta.hardBrakePredicted = hard_brake


def fill_odometry(co, o: SupercomboOutput) -> None:
  co.trans, co.rot = o.pose[:3].tolist(), o.pose[3:].tolist()
  co.transStd, co.rotStd = o.pose_std[:3].tolist(), o.pose_std[3:].tolist()
