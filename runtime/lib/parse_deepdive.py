"""OP-Deepdive output (500 raw floats) -> 5 trajectories with confidences (the repo's forward():
5 class logits, then 5 x 33 x 3 with x = exp(raw), y = sinh(raw), z = raw)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.constants import T_IDXS, TRAJECTORY_SIZE
from runtime.lib.parse_supercombo import softmax

M = 5


@dataclass
class DeepdiveOutput:
  probs: np.ndarray         # (5,) softmax of the class logits
  trajectories: np.ndarray  # (5, 33, 3) x forward, y, z in metres
  best: int
  all_finite: bool = True  # False: the raw output overflowed; trajectories were zeroed there

  @property
  def plan(self) -> np.ndarray:
    return self.trajectories[self.best]

  def finite(self) -> bool:
    return self.all_finite


def parse(raw: np.ndarray) -> DeepdiveOutput:
  raw = np.asarray(raw, np.float64).reshape(-1)
  logits = raw[:M]
  traj = raw[M:].reshape(M, TRAJECTORY_SIZE, 3)
  with np.errstate(over="ignore"):  # an overflow is caught by finite(): the plan is published invalid
    xyz = np.stack([np.exp(traj[..., 0]), np.sinh(traj[..., 1]), traj[..., 2]], axis=-1).astype(np.float32)
  probs = softmax(logits).astype(np.float32)
  finite = bool(np.isfinite(xyz).all() and np.isfinite(probs).all())
  return DeepdiveOutput(np.nan_to_num(probs), np.nan_to_num(xyz, nan=0.0, posinf=0.0, neginf=0.0), int(np.argmax(logits)),
                        finite)


def fill_plan(dp, o: DeepdiveOutput) -> None:
  dp.t = T_IDXS.tolist()
  dp.bestIndex = o.best
  trajs = dp.init("trajectories", M)
  for i in range(M):
    trajs[i].prob = float(o.probs[i])
    trajs[i].x, trajs[i].y, trajs[i].z = (o.trajectories[i, :, k].tolist() for k in range(3))
