"""An oracle in a model's place (`--oracle`, closed-loop simulation): outputs in the model's exact
contract — Supercombo's 6472 floats, OP-Deepdive's 500 — whose plan is the road's true centre
line seen from the simulated car (the simulator's `simState` of that frame), so that the loop can
be checked without trained weights. Everything downstream (the parsers, the merger, controlsd)
runs as with a real model."""
from __future__ import annotations

import numpy as np

from common.constants import TRAJECTORY_SIZE
from runtime.lib import supercombo_layout as L
from runtime.lib.merge import plan_from_points
from runtime.lib.model_contract import DEEPDIVE, SUPERCOMBO, Contract

CONFIDENT = 10.0   # a logit for "this one" (softmax / sigmoid ~1)
UNLIKELY = -10.0   # a logit for "not this" (~0)
LOG_STD = np.log(0.1)  # the stds the oracle claims (m), as logs


def lane_lines(center_y: np.ndarray, lane_width: float) -> np.ndarray:
  """(4, 33) lane lines' y (device frame: right positive) at X_IDXS, from the lane centre's y: far
  left, left, right, far right (a three-lane road, the car in the middle lane)."""
  return np.stack([center_y + k * lane_width for k in (-1.5, -0.5, 0.5, 1.5)])


def encode_supercombo(points: np.ndarray, center_y: np.ndarray, lane_width: float) -> np.ndarray:
  """Supercombo's raw output whose best plan is `points` (33, 3 device frame at T_IDXS) and whose
  lanes follow the centre line: one confident hypothesis, no lead, no disengage signal."""
  out = np.zeros(L.OUTPUT_SIZE, np.float32)
  plans = out[:L.PLAN_MHP_N * L.PLAN_MHP_GROUP_SIZE].reshape(L.PLAN_MHP_N, L.PLAN_MHP_GROUP_SIZE)
  for h in range(L.PLAN_MHP_N):
    plans[h, :L.PLAN_MHP_VALS] = plan_from_points(points).ravel()
    plans[h, L.PLAN_MHP_VALS:2 * L.PLAN_MHP_VALS] = LOG_STD
    plans[h, -1] = CONFIDENT if h == 0 else 0.0
  ll = np.zeros((4, TRAJECTORY_SIZE, 2), np.float32)
  ll[:, :, 0] = lane_lines(center_y, lane_width)
  out[L.LL_IDX:L.LL_IDX + ll.size] = ll.ravel()
  out[L.LL_IDX + ll.size:L.LL_PROB_IDX] = LOG_STD
  out[L.LL_PROB_IDX:L.RE_IDX] = np.tile([UNLIKELY, CONFIDENT], 4)  # (not, is) visible per line
  re = np.zeros((2, TRAJECTORY_SIZE, 2), np.float32)
  re[:, :, 0] = center_y + np.array([[-1.5], [1.5]]) * lane_width
  out[L.RE_IDX:L.RE_IDX + re.size] = re.ravel()
  out[L.RE_IDX + re.size:L.LEAD_IDX] = LOG_STD
  out[L.LEAD_PROB_IDX:L.DESIRE_STATE_IDX] = UNLIKELY  # no lead
  out[L.DESIRE_STATE_IDX + L.DESIRE_LEN:L.DESIRE_STATE_IDX + L.DESIRE_LEN + L.OTHER_META_SIZE] = UNLIKELY
  return out[None]


def encode_deepdive(points: np.ndarray) -> np.ndarray:
  """OP-Deepdive's raw output whose best trajectory is `points` (x = exp(raw), y = sinh(raw))."""
  raw = np.zeros((1, 500), np.float32)
  raw[0, :5] = [CONFIDENT, 0, 0, 0, 0]
  traj = np.stack([np.log(np.maximum(points[:, 0], 1e-3)), np.arcsinh(points[:, 1]), points[:, 2]], axis=1)
  raw[0, 5:] = np.tile(traj.ravel(), 5)
  return raw


class OracleModel:
  """Where a ModelRunner would be: `run(feed, frame_id)` answers from that frame's simState, which
  the daemon's step hands it (`take_truth`) as it comes. A frame waits in the step until its
  truth came (`ready`): the simulator sends it first, but on another socket."""
  stand_in = False  # its plans are the truth, not untrained weights
  weights = "the simulator's truth (oracle)"
  KEEP = 100  # frames of truth kept behind the newest asked for

  def __init__(self, contract: Contract):
    self.contract = contract
    self.truth: dict[int, object] = {}

  def warm_up(self) -> None:
    pass

  def median_ms(self, feed: dict | None = None, runs: int = 5) -> float:
    return 0.0

  def take_truth(self, st) -> None:
    """A simState: the first naming a frame is that frame's (realtime sends 5 a frame)."""
    if st.frameId not in self.truth:
      self.truth[st.frameId] = st.as_builder()

  def ready(self, frame_id: int) -> bool:
    return frame_id in self.truth

  def state_of(self, frame_id: int):
    for old in [f for f in self.truth if f < frame_id - self.KEEP]:
      del self.truth[old]
    return self.truth.get(frame_id)

  def run(self, feed: dict[str, np.ndarray], frame_id: int | None = None) -> dict[str, np.ndarray]:
    st = self.state_of(frame_id)
    points = np.zeros((TRAJECTORY_SIZE, 3), np.float32)
    center_y = np.zeros(TRAJECTORY_SIZE, np.float32)
    width = 3.7
    if st is not None:
      points[:, 0], points[:, 1] = st.planX, st.planY
      center_y, width = np.asarray(st.laneCenterY, np.float32), st.laneWidth
    if self.contract is SUPERCOMBO:
      return {"outputs": encode_supercombo(points, center_y, width)}  # its recurrent state: zeros
    assert self.contract is DEEPDIVE
    return {"plan": encode_deepdive(points), "hidden_state_out": np.asarray(feed["hidden_state"], np.float32)}
