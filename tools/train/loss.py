"""OP-Deepdive's MTP loss (model.py, MultipleTrajectoryPredictionLoss, distance_type "angle"):
the mode whose end point points most nearly where the label's does (cosine similarity) is the
target; cross-entropy on its index, SmoothL1 between its trajectory and the label, per axis.

`space="raw"` takes the SmoothL1 in the network's own output space instead of metres (log x with x
floored at 1 m, asinh y, z): in metres the far points' x (hundreds of metres, the speed) carry
nearly all of the gradient, and a network trained from scratch learns the near lateral path (what
steers the car) last. In the raw space every error is below 1, SmoothL1's quadratic part with
torch's beta of 1.0: a smaller `beta` keeps the near-linear part, so a 10% speed error (0.1 in
log x) pulls as hard as 0.1 m of lateral error.

`modes="all"` regresses every mode onto the label, not only the chosen one (the classifier is
trained as before). On roads with one way ahead the modes then agree, and which one the
classifier picks no longer changes the plan: a near-uniform classifier otherwise hands the car a
different mode's path from frame to frame.

`near_weight=S` weighs each of the 33 points by 1 / (1 + t / S), t its time in seconds, scaled
to a mean of 1. With every point alike, the far points carry most of the loss: their errors are
large and hard to shed (the speed, the road 250 m ahead). The first second is what steers the car,
and its errors of a few decimetres then go unlearnt.

The weights start at 1 for t = 0, halve at t = S and fall to about 0.1 at 10 s for S = 1.

`steer_weight=W` adds W times the SmoothL1 of the path's lateral acceleration at STEER_AT_S to the
lateral axis' loss, in m/s^2. That is the bend the steering acts on: planmerger fits a cubic to
the plan's first 2 s, and openpilot's lag-adjusted curvature of a cubic path is its lateral
acceleration at the actuator delay over v^2. controlsd runs the lateral MPC over that path, and
the near bend weighs most in it. It is one fixed linear sum of the plan's y, the
same for the plan and its label. A plan can be close point by point and still ask for too little
there: one that turns hard at first and eases by then (BENCHMARKS.md)."""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from common.constants import T_IDXS_F64
from runtime.lib.controls import lateral_delay
from runtime.lib.merge import near_derivatives

STEER_AT_S = lateral_delay(0.12)  # a Toyota's steerActuatorDelay (opendbc): the sim's RAV4, the paper's Lexus


def to_raw(xyz: torch.Tensor) -> torch.Tensor:
  """Points in the network's output space: log x (x floored at 1 m), asinh y, z."""
  return torch.stack((torch.log(xyz[..., 0].clamp(min=1.0)), torch.asinh(xyz[..., 1]), xyz[..., 2]), dim=-1)


def point_weights(near_weight: float) -> torch.Tensor:
  """(33, 1) weights over the plan's points, mean 1; all ones for 0 (every point alike)."""
  w = np.ones_like(T_IDXS_F64) if near_weight == 0 else 1.0 / (1.0 + T_IDXS_F64 / near_weight)
  return torch.tensor(w / w.mean(), dtype=torch.float32)[:, None]


def steer_sum(at_s: float = STEER_AT_S) -> torch.Tensor:
  """(33,) w such that w . y is the lateral acceleration at `at_s` of planmerger's near fit of a
  path with lateral points y (runtime/lib/merge.py's near_derivatives, which is linear in y)."""
  w = np.zeros(len(T_IDXS_F64))
  for k in range(len(w)):
    xyz = np.zeros((len(w), 3))
    xyz[k, 1] = 1.0
    use, _, acc = near_derivatives(xyz, T_IDXS_F64)
    w[k] = np.interp(at_s, T_IDXS_F64[use], acc[:, 1])  # the cubic's acceleration is linear in t: exact
  return torch.tensor(w, dtype=torch.float32)


class MTPLoss(nn.Module):
  def __init__(self, space: str = "metres", beta: float = 1.0, modes: str = "best", near_weight: float = 0.0,
               steer_weight: float = 0.0):
    super().__init__()
    self.space, self.modes, self.steer_weight = space, modes, steer_weight
    self.register_buffer("weights", point_weights(near_weight), persistent=False)
    self.register_buffer("steer", steer_sum(), persistent=False)
    self.cosine = nn.CosineSimilarity(dim=2)
    self.cls_loss = nn.CrossEntropyLoss()
    self.reg_loss = nn.SmoothL1Loss(reduction="none", beta=beta)

  def forward(self, pred_cls: torch.Tensor, pred_traj: torch.Tensor, gt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """pred_cls (B, M), pred_traj (B, M, 33, 3), gt (B, 33, 3) -> (cls loss, reg loss per axis (3,))."""
    with torch.no_grad():
      ends = pred_traj[:, :, -1, :]                         # (B, M, 3)
      gt_end = gt[:, -1:, :].expand(-1, ends.shape[1], -1)  # (B, M, 3)
      best = (1 - self.cosine(ends, gt_end)).argmin(dim=1)  # (B,)
    if self.modes == "all":
      chosen, gt = pred_traj, gt[:, None].expand_as(pred_traj)  # (B, M, 33, 3) each
    else:
      chosen = pred_traj[torch.arange(len(best), device=best.device), best]  # (B, 33, 3)
    steer = None
    if self.steer_weight:  # in metres, before any change of space
      steer = self.reg_loss(chosen[..., 1] @ self.steer, gt[..., 1] @ self.steer).mean()
    if self.space == "raw":
      chosen, gt = to_raw(chosen), to_raw(gt)
    reg = (self.reg_loss(chosen, gt) * self.weights).reshape(-1, 3).mean(dim=0)
    if steer is not None:
      reg = reg + torch.stack((torch.zeros_like(steer), self.steer_weight * steer, torch.zeros_like(steer)))
    return self.cls_loss(pred_cls, best), reg
