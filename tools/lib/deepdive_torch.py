"""OP-Deepdive's SequencePlanningNetwork in PyTorch (extra `models`), layer for layer as in the
OpenDriveLab/Openpilot-Deepdive repo, so that its checkpoints load by state_dict, and its ONNX
export with the GRU state as an input and an output.

The one definition that training, export and the tests use. Its defaults are the repo's
(EfficientNet-B2, a 4096-wide tip); `backbone="convnet"` and a narrower tip make a network small
enough to train on a CPU and ship, with the same I/O contract: (6, 128, 256) in, the GRU state
(2, 1, 512) carried, 500 raw floats out. A checkpoint says which it is by its own tensors
(`architecture`).

`motion` adds a branch that reads how far the road moved between the two frames off a flat-road
patch, so the plan can follow the car's speed. Two kinds, the I/O contract the same:

- "learned" (`MotionBranch`): the match's costs go through an MLP into the GRU's input and a
  learned scale along the road, a moving average kept in the GRU state's last unit. One
  frame's estimate is a few per cent off; the tip also guesses the speed from the pictures.
- "matched" (`MatchedMotion`): the costs themselves are averaged over frames in the GRU state's
  last MATCH_SHIFTS units, and the speed is where their average is least, between two shifts.
  Every mode goes on at that speed for the whole 10 s: a point t seconds ahead lies speed * t
  along the road. No guess from the pictures reaches the distances: a picture shows where the
  road goes, not how the driver will speed up or slow down. Each point's offset and height are
  read off the tip's own path at the point's distance (`along_path`): the path bends as the tip
  saw the road, whatever speed the tip assumed."""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch
from efficientnet_pytorch import EfficientNet
from torch import nn

from common.constants import T_IDXS
from runtime.lib.camera import CAMERA_HEIGHT, MODEL_H, MODEL_INTRINSICS, MODEL_W, project_device_points
from runtime.lib.model_contract import CONTRACT_KEY, DEEPDIVE, WEIGHTS_KEY

M, NUM_PTS = 5, 33
CONVNET_WIDTHS = (16, 32, 48, 64, 96)
TIP_WIDTH = 4096


class ConvBackbone(nn.Module):
  """A plain stride-32 conv stack: per stage a 3x3 stride-2 conv and a 3x3 conv, each with
  BatchNorm and ReLU. (6, 128, 256) -> (widths[-1], 4, 8), as EfficientNet-B2's features."""

  def __init__(self, widths: tuple[int, ...] = CONVNET_WIDTHS, in_channels: int = 6):
    super().__init__()
    stages, c = [], in_channels
    for w in widths:
      stages.append(nn.Sequential(nn.Conv2d(c, w, 3, 2, 1, bias=False), nn.BatchNorm2d(w), nn.ReLU(inplace=True),
                                  nn.Conv2d(w, w, 3, 1, 1, bias=False), nn.BatchNorm2d(w), nn.ReLU(inplace=True)))
      c = w
    self.stages = nn.Sequential(*stages)
    self.out_channels = c

  def extract_features(self, x: torch.Tensor) -> torch.Tensor:
    return self.stages(x)

  def set_swish(self, memory_efficient: bool = True) -> None:
    """EfficientNet's export switch; this stack has no swish."""


# The motion branch's ground patch: where the model frame's rows are 0.07-0.5 m of road apart.
MOTION_AHEAD_M = (5.6, 17.6)
MOTION_SIDE_M = 3.0      # either side of the car
MOTION_STEP_M = 0.1      # the patch's row spacing along the road
MOTION_COLS = 24
MOTION_SHIFTS = 25       # 0-2.4 m between two frames: up to 48 m/s at 20 fps
MOTION_STRIPS = 3        # left, middle and right thirds of the patch, each its own costs
MOTION_WIDTH = 64
MOTION_MEMORY = 0.1      # how much of the speed memory each frame renews: a time constant of 10 frames (0.5 s)
MOTION_PREFIXES = ("motion.", "motion_in.", "motion_scale.", "motion_calib.")  # the branch's tensors in the network's state
MATCH_STEP_M = 0.05      # the matched kind's patch row spacing: half the learned kind's, a finer match
MATCH_SHIFTS = 49        # 0-2.4 m between two frames, as the learned kind's
MATCH_ROW_POWER = 3      # each row weighed by its pixels per metre to this power (BENCHMARKS.md, run W)
MATCH_MEMORY = 0.15      # the matched kind: how much of the averaged costs a sure frame renews (0.33 s)
MATCH_SURE = (1.0, 3.0)  # how far a frame's least cost lies below its mean, in standard deviations: from
                         # the first it counts, at the second fully (a sure frame)
MATCH_MIN_M = 0.05       # the least road moved a frame it reports (1 m/s): a car standing still has no log distance
MATCH_SAME = 1e-3        # a patch point this close in both frames (normalised; one luma level is ~0.02) was copied
MATCH_MIN_SHARE = 0.01   # a frame whose patch has fewer points that moved than this share tells nothing
CAMERA_FPS = 20.0        # the road camera's frame rate: the two frames are 50 ms apart
MIN_STEP_M = 0.01        # the least a plan's segment counts as, read along its distances
END_CHORD = 4            # beyond a plan's last point, it goes on along the chord of its last 4 segments
FIRST_T_S = 1e-3         # the plan's first point is at t = 0: its distance is read 1 ms on, so its log is finite


def ground_grid(step_m: float, width: int = 256, height: int = 128) -> tuple[torch.Tensor, torch.Tensor]:
  """grid_sample coordinates (1, rows, cols, 2) of a flat-road patch ahead of the car in the
  network's input frame, row k MOTION_AHEAD_M[0] + k * step_m ahead; and (rows, cols), 1 where
  the point is inside the frame."""
  ahead = np.arange(MOTION_AHEAD_M[0], MOTION_AHEAD_M[1] + 1e-9, step_m)
  side = np.linspace(-MOTION_SIDE_M, MOTION_SIDE_M, MOTION_COLS)
  x, y = np.meshgrid(ahead, side, indexing="ij")
  pts = np.stack([x.ravel(), y.ravel(), np.full(x.size, CAMERA_HEIGHT)], axis=1)
  uv = (project_device_points(pts, MODEL_INTRINSICS) + 0.5) * np.array([width / MODEL_W, height / MODEL_H]) - 0.5
  inside = (uv[:, 0] >= 0) & (uv[:, 0] <= width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= height - 1)
  norm = (2 * uv + 1) / np.array([width, height]) - 1  # grid_sample's align_corners=False
  return (torch.tensor(norm.reshape(1, len(ahead), MOTION_COLS, 2), dtype=torch.float32),
          torch.tensor(inside.reshape(len(ahead), MOTION_COLS), dtype=torch.float32))


def compared_points(inside: torch.Tensor, shifts: int) -> torch.Tensor:
  """(shifts, n, cols): 1 where the points compared at each shift are both inside the frame."""
  n = inside.shape[0] - shifts + 1
  return torch.stack([inside[s:s + n] * inside[:n] for s in range(shifts)])


def shift_weights(inside: torch.Tensor) -> torch.Tensor:
  """(shifts, n, cols): at each shift, the points compared, both inside the frame, weighed to a
  sum of 1 per strip."""
  w = compared_points(inside, MOTION_SHIFTS)
  n = w.shape[1]
  per_strip = w.reshape(MOTION_SHIFTS, n, MOTION_STRIPS, -1).sum(dim=(1, 3), keepdim=True)
  return (w.reshape(MOTION_SHIFTS, n, MOTION_STRIPS, -1) / per_strip.clamp(min=1)).reshape(w.shape)


def ground_patches(x: torch.Tensor, grid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
  """(B, rows, cols) each: the older and the newer frame's grey ground patch."""
  grid = grid.expand(x.shape[0], -1, -1, -1)
  older = nn.functional.grid_sample(x[:, 0:3].mean(1, keepdim=True), grid, align_corners=False)[:, 0]
  newer = nn.functional.grid_sample(x[:, 3:6].mean(1, keepdim=True), grid, align_corners=False)[:, 0]
  return older, newer


def shifted_diffs(older: torch.Tensor, newer: torch.Tensor, shifts: int) -> torch.Tensor:
  """(B, shifts, n, cols): the newer patch's first n rows against the older one's, shifted."""
  n = older.shape[1] - shifts + 1
  return torch.stack([(older[:, s:s + n] - newer[:, :n]).abs() for s in range(shifts)], 1)


def row_resolution(grid: torch.Tensor, step_m: float, height: int = 128) -> torch.Tensor:
  """(rows,) pixels of the network's frame per metre of road along each row of the patch, its
  rows step_m apart."""
  v = (grid[0, :, grid.shape[2] // 2, 1] + 1) * height / 2
  return torch.from_numpy(np.abs(np.gradient(v.numpy().astype(np.float64))) / step_m).float()


def least_shift(costs: torch.Tensor) -> torch.Tensor:
  """(B,) where each row of costs (B, shifts) is least, in shifts: the lowest one, and between
  it and a neighbour where two lines of equal and opposite slope through the three meet (at
  either end, those of the nearest three). A mean absolute difference is V-shaped about its
  least, not parabolic: a parabola pulls the answer towards the whole shift, by up to 1% of
  the speed here; the V fit leaves a third of that."""
  k = costs.argmin(1, keepdim=True).clamp(1, costs.shape[1] - 2)
  a, b, c = (costs.gather(1, k + d)[:, 0] for d in (-1, 0, 1))
  slope = (torch.maximum(a, c) - b).clamp(min=1e-6)
  return k[:, 0].to(costs.dtype) + (0.5 * (a - c) / slope).clamp(-1.0, 1.0)


def match_sureness(costs: torch.Tensor) -> torch.Tensor:
  """(B, 1) how sure each frame's match is, 0-1, from its normalised costs (B, shifts): the depth
  of their least below their mean, in standard deviations, from MATCH_SURE[0] (nothing) to
  MATCH_SURE[1] (sure). A straight V of costs is 1.7 deep; a clear dip in flat costs deeper.
  A least at the first or the last shift is not a match: nothing brackets it. The road moved
  less or more than the shifts reach (under 1 m/s, over 48 m/s), or the match failed."""
  lo, hi = MATCH_SURE
  k = costs.argmin(1, keepdim=True)
  bracketed = ((k > 0) & (k < costs.shape[1] - 1)).to(costs.dtype)
  return bracketed * ((-costs.amin(1, keepdim=True) - lo) / (hi - lo)).clamp(0.0, 1.0)


def sinh(v: torch.Tensor) -> torch.Tensor:
  """torch.sinh in operators the ONNX export has (it has no Sinh)."""
  return 0.5 * (v.exp() - (-v).exp())


def asinh(v: torch.Tensor) -> torch.Tensor:
  """torch.asinh in operators the ONNX export has, exact for either sign."""
  a = v.abs()
  return v.sign() * (a + (a * a + 1).sqrt()).log()


def along_path(x_new: torch.Tensor, x_old: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
  """values (..., n) given at distances x_old (..., n), read at x_new (..., n): linear between
  the two points either side, before the first along the first segment, and beyond the last
  along the chord of the last END_CHORD segments. A tip's plan can step back (near the car,
  and between far points): each distance counts as the furthest up to it, and a segment as
  at least MIN_STEP_M long, so no reading runs off to infinity."""
  n = x_old.shape[-1]
  up_to = torch.ones(n, n, dtype=x_old.dtype, device=x_old.device).tril()  # [i, j]: 1 where j <= i
  x_old = (x_old[..., None, :] * up_to).amax(-1)  # the running furthest (distances are positive)
  below = (x_old[..., None, :] <= x_new[..., :, None]).sum(-1) - 1  # (..., n): the point at or below each
  lo = below.clamp(0, n - 2)
  x0, x1 = x_old.gather(-1, lo), x_old.gather(-1, lo + 1)
  v0, v1 = values.gather(-1, lo), values.gather(-1, lo + 1)
  inside = v0 + (x_new - x0) / (x1 - x0).clamp(min=MIN_STEP_M) * (v1 - v0)
  end_slope = (values[..., -1:] - values[..., -1 - END_CHORD:-END_CHORD]) / \
    (x_old[..., -1:] - x_old[..., -1 - END_CHORD:-END_CHORD]).clamp(min=MIN_STEP_M)
  beyond = values[..., -1:] + (x_new - x_old[..., -1:]) * end_slope
  return torch.where(x_new > x_old[..., -1:], beyond, inside)


class MotionBranch(nn.Module):
  """How far the road moved between the two frames: the older frame's ground patch against the
  newer one's, shifted 0-2.4 m along the road; the mean absolute difference at each shift, per
  strip, over the points inside both. The car's speed is the shift where they match over the
  frame time. A small MLP turns the costs into features."""

  def __init__(self):
    super().__init__()
    grid, inside = ground_grid(MOTION_STEP_M)
    self.register_buffer("grid", grid, persistent=False)
    self.register_buffer("weights", shift_weights(inside), persistent=False)
    self.mlp = nn.Sequential(nn.Linear(MOTION_SHIFTS * MOTION_STRIPS, MOTION_WIDTH), nn.ELU(),
                             nn.Linear(MOTION_WIDTH, MOTION_WIDTH), nn.ELU())

  def costs(self, x: torch.Tensor) -> torch.Tensor:
    """(B, strips * shifts): each strip's costs, normalised over its shifts."""
    diffs = shifted_diffs(*ground_patches(x, self.grid), MOTION_SHIFTS)
    c = (diffs * self.weights).reshape(x.shape[0], MOTION_SHIFTS, diffs.shape[2], MOTION_STRIPS, -1).sum(dim=(2, 4))
    c = (c - c.mean(1, keepdim=True)) / (c.std(1, keepdim=True) + 1e-3)
    return c.transpose(1, 2).flatten(1)

  def forward(self, x: torch.Tensor) -> torch.Tensor:
    return self.mlp(self.costs(x))


class MatchedMotion(nn.Module):
  """The matched kind: at each shift, the mean absolute difference of the two ground patches,
  their rows MATCH_STEP_M apart, each row weighed by the cube of its pixels per metre (the far
  rows see the road too coarsely to place it), over the points inside both frames that the two
  frames do not share.
  A point the same in both is one the video coder copied from the older frame: it has not
  moved with the road, and would match best unshifted. The costs (normalised) are averaged
  over frames, and the log of how far the road moved a frame is where their average is least.
  Averaging the costs, not each frame's answer, outvotes a frame whose match failed. Each frame
  counts by how sure its match is (`match_sureness`): on a faint road the coder copies most of
  it, and a frame's costs are then nearly flat, with no clear least."""

  def __init__(self):
    super().__init__()
    grid, inside = ground_grid(MATCH_STEP_M)
    self.register_buffer("grid", grid, persistent=False)
    both = compared_points(inside, MATCH_SHIFTS)  # (shifts, n, cols)
    resolution = row_resolution(grid, MATCH_STEP_M)[:both.shape[1], None]
    self.register_buffer("weights", both * resolution ** MATCH_ROW_POWER, persistent=False)

  def frame_costs(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(this frame's costs (B, shifts), normalised over the shifts; 1 where the two frames differ
    enough to tell anything (B, 1))."""
    older, newer = ground_patches(x, self.grid)
    diffs = shifted_diffs(older, newer, MATCH_SHIFTS)
    moved_points = (diffs[:, 0] > MATCH_SAME).to(x.dtype)  # (B, n, cols)
    w = self.weights[None] * moved_points[:, None]
    c = (diffs * w).sum(dim=(2, 3)) / w.sum(dim=(2, 3)).clamp(min=1e-6)
    c = (c - c.mean(1, keepdim=True)) / (c.std(1, keepdim=True) + 1e-3)
    return c, (moved_points.mean(dim=(1, 2))[:, None] > MATCH_MIN_SHARE).to(x.dtype)

  def forward(self, x: torch.Tensor, memory: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(the averaged costs to keep (B, shifts), the log metres moved (B, 1), 1 where they say
    something (B, 1)) from the two frames and the averaged costs kept (zeros at a drive's start).
    A frame paired with itself (a sequence's first), or one the coder copied nearly whole, tells
    nothing of the speed, and leaves the average as it was."""
    c, two_frames = self.frame_costs(x)
    memory = memory + MATCH_MEMORY * match_sureness(c) * two_frames * (c - memory)
    known = (memory.amax(1, keepdim=True) - memory.amin(1, keepdim=True) > 1e-6).to(x.dtype)
    moved = (least_shift(memory) * MATCH_STEP_M).clamp(min=MATCH_MIN_M)
    return memory, moved.log()[:, None], known


def zero_linear(n_in: int, n_out: int) -> nn.Linear:
  """A Linear that starts at zero, so what it adds starts at nothing."""
  layer = nn.Linear(n_in, n_out)
  nn.init.zeros_(layer.weight)
  nn.init.zeros_(layer.bias)
  return layer


def make_backbone(name: str, widths: tuple[int, ...] = CONVNET_WIDTHS) -> tuple[nn.Module, int]:
  if name == "efficientnet-b2":
    # from_name: the architecture without downloading ImageNet weights (the repo used
    # from_pretrained; its checkpoints overwrite those weights anyway)
    return EfficientNet.from_name("efficientnet-b2", in_channels=6), 1408
  if name == "convnet":
    net = ConvBackbone(widths)
    return net, net.out_channels
  raise ValueError(f"unknown backbone {name!r}: efficientnet-b2 or convnet")


def motion_kind(motion: bool | str) -> str:
  """"" (none), "learned" or "matched"; True is "learned", the kind that came first."""
  kind = "learned" if motion is True else (motion or "")
  if kind not in ("", "learned", "matched"):
    raise ValueError(f"unknown motion branch {motion!r}: learned or matched")
  return kind


class SequencePlanningNetwork(nn.Module):
  def __init__(self, m: int = M, num_pts: int = NUM_PTS, backbone: str = "efficientnet-b2", tip_width: int = TIP_WIDTH,
               widths: tuple[int, ...] = CONVNET_WIDTHS, motion: bool | str = False):
    super().__init__()
    self.M, self.num_pts = m, num_pts
    self.motion_kind = motion_kind(motion)
    self.arch = {"backbone": backbone, "tip_width": tip_width, **({"widths": list(widths)} if backbone == "convnet" else {}),
                 **({"motion": self.motion_kind} if self.motion_kind else {})}
    self.backbone, channels = make_backbone(backbone, widths)
    self.plan_head = nn.Sequential(
      nn.BatchNorm2d(channels),
      nn.Conv2d(channels, 32, 1),
      nn.BatchNorm2d(32),
      nn.Flatten(),
      nn.ELU(),
    )
    self.motion: nn.Module | None = None
    if self.motion_kind == "learned":  # the branch's features join the GRU's input, and set the plan's scale along the road
      self.motion = MotionBranch()
      self.motion_in = zero_linear(MOTION_WIDTH, 1024)
      self.motion_scale = zero_linear(1024 + MOTION_WIDTH, 1)
      along = torch.zeros(m * (num_pts * 3 + 1))
      along[m::3] = 1.0  # every mode's x: the raw output's log distance ahead
      self.register_buffer("along", along, persistent=False)
    elif self.motion_kind == "matched":  # the plan goes on at the matched speed, along the tip's path
      self.motion = MatchedMotion()
      # what the match's log distance is off by, as a line in it: fitted by train (tools/train/calibrate.py)
      self.motion_calib = zero_linear(1, 1)
      # log of how many frames' travel each point lies ahead at a steady speed
      frames = CAMERA_FPS * np.maximum(T_IDXS[:num_pts].astype(np.float64), FIRST_T_S)
      self.register_buffer("log_frames", torch.tensor(np.log(frames), dtype=torch.float32), persistent=False)
    self.gru = nn.GRU(input_size=1024, hidden_size=512, bidirectional=True, batch_first=True)
    self.plan_head_tip = nn.Sequential(
      nn.Flatten(),
      nn.ELU(),
      nn.Linear(1024, tip_width),
      nn.ReLU(),
      nn.Linear(tip_width, m * (num_pts * 3 + 1)),
    )

  def raw(self, x: torch.Tensor, hidden: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    features = self.backbone.extract_features(x)
    raw = self.plan_head(features)
    if self.motion is None:
      raw, hidden = self.gru(raw[:, None, :], hidden)
      return self.plan_head_tip(raw), hidden
    if self.motion_kind == "matched":
      return self.raw_matched(x, raw, hidden)
    moved = self.motion(x)
    remembered = hidden[1, :, -1:]  # the speed memory: the state's last unit (its backward half's)
    raw, hidden = self.gru((raw + self.motion_in(moved))[:, None, :], hidden)
    raw = raw.flatten(1)
    frame_scale = self.motion_scale(torch.cat((raw, moved), 1))  # log of the speed over the one the tip assumes
    scale = remembered + MOTION_MEMORY * (frame_scale - remembered)
    raw = torch.cat((raw[:, :-1], scale), 1)
    hidden = torch.cat((hidden[:, :, :-1], torch.stack((hidden[0, :, -1:], scale))), 2)
    return self.plan_head_tip(raw) + scale * self.along, hidden

  def raw_matched(self, x: torch.Tensor, raw: torch.Tensor, hidden: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The matched kind. The state's backward half's last MATCH_SHIFTS units hold the averaged
    costs: the GRU is given zeros there, and its own values there are replaced."""
    s = MATCH_SHIFTS
    memory = hidden[1, :, -s:]
    gru_state = torch.cat((hidden[:, :, :-s], torch.zeros_like(hidden[:, :, -s:])), 2)
    out, hidden = self.gru(raw[:, None, :], gru_state)
    memory, moved, known = self.motion(x, memory)
    hidden = torch.cat((hidden[:, :, :-s], torch.stack((hidden[0, :, -s:], memory))), 2)
    tip = self.plan_head_tip(out)
    cls, traj = tip[:, :self.M], tip[:, self.M:].reshape(-1, self.M, self.num_pts, 3)
    log_x = traj[..., 0]
    per_frame = moved + self.motion_calib(moved)  # (B, 1): log metres a frame
    matched = (self.log_frames + per_frame)[:, None, :].expand_as(log_x)  # every mode at that speed
    # the path's shape is the tip's, in space: each point's offset and height are the tip's
    # path's where the point now lies along it (the controller reads the path by distance)
    x_tip, x_new = log_x.exp(), matched.exp()
    y = asinh(along_path(x_new, x_tip, sinh(traj[..., 1])))
    z = along_path(x_new, x_tip, traj[..., 2])
    known = known[:, :, None, None]
    traj = known * torch.stack((matched, y, z), 3) + (1 - known) * traj  # before any match: the tip's own plan
    return torch.cat((cls, traj.flatten(1)), 1), hidden

  def forward(self, x: torch.Tensor, hidden: torch.Tensor):
    raw, hidden = self.raw(x, hidden)
    pred_cls = raw[:, :self.M]
    traj = raw[:, self.M:].reshape(-1, self.M, self.num_pts, 3)
    xyz = torch.cat((traj[..., 0:1].exp(), traj[..., 1:2].sinh(), traj[..., 2:3]), dim=3)
    return pred_cls, xyz, hidden


class _RawExport(nn.Module):
  """What the ONNX file holds: raw outputs (parsing applies exp/sinh) and the GRU state."""

  def __init__(self, net: SequencePlanningNetwork):
    super().__init__()
    self.net = net

  def forward(self, input_imgs: torch.Tensor, hidden_state: torch.Tensor):
    return self.net.raw(input_imgs, hidden_state)


class CheckpointError(ValueError):
  """A checkpoint whose keys cannot be mapped onto SequencePlanningNetwork; one line."""


# The prefixes the repo's checkpoints carry: main.py saves `model.module.state_dict()` of its
# SequenceBaselineV1 wrapper (the network is its `.net`), a DDP model's own state_dict adds
# `module.`, and the bare network has none.
PREFIXES = ("module.net.", "net.", "module.", "")


def _unwrap(state: object) -> dict:
  if isinstance(state, dict):
    for key in ("state_dict", "model", "model_state_dict"):
      if key in state and isinstance(state[key], dict):
        state = state[key]
        break
  if not isinstance(state, dict) or not all(isinstance(k, str) for k in state):
    raise CheckpointError(f"not a state_dict (a {type(state).__name__})")
  return state


def architecture(state: object) -> dict:
  """The network a checkpoint holds, read off its tensors: the repo's EfficientNet-B2, or the
  conv stack with its stage widths; and the tip's width."""
  state = _unwrap(state)
  arch: dict = {"backbone": "efficientnet-b2", "tip_width": TIP_WIDTH}
  widths: dict[int, int] = {}
  for k, v in state.items():
    rest = k.split("backbone.stages.", 1)
    if len(rest) == 2 and rest[1].endswith(".0.weight") and hasattr(v, "shape") and len(v.shape) == 4:
      widths[int(rest[1].split(".")[0])] = int(v.shape[0])
    if k.endswith("plan_head_tip.2.weight") and hasattr(v, "shape"):
      arch["tip_width"] = int(v.shape[0])
    if "motion_scale." in k:
      arch["motion"] = "learned"
    if "motion_calib." in k:
      arch["motion"] = "matched"
  if widths:
    arch["backbone"], arch["widths"] = "convnet", [widths[i] for i in sorted(widths)]
  return arch


def build_network(arch: dict) -> SequencePlanningNetwork:
  return SequencePlanningNetwork(backbone=arch["backbone"], tip_width=arch["tip_width"],
                                 widths=tuple(arch.get("widths", CONVNET_WIDTHS)), motion=arch.get("motion") or "")


def network_state(state: object, arch: dict | None = None) -> dict:
  """The SequencePlanningNetwork state_dict inside a checkpoint of any layout the repo writes."""
  state = _unwrap(state)
  order = list(build_network(arch or architecture(state)).state_dict())
  expected = set(order)
  best, best_score = {}, (-1, -1)
  for prefix in PREFIXES:
    mapped = {k.removeprefix(prefix): v for k, v in state.items()}  # keys without the prefix stay as they are
    score = (len(expected & set(mapped)), sum(k.startswith(prefix) for k in state))  # the best fit, then the most used
    if score > best_score:
      best, best_score = mapped, score
  missing = [k for k in order if k not in best]  # in the network's order: the first is the first layer's
  unexpected = [k for k in best if k not in expected]
  if missing or unexpected:
    first = state and next(iter(state))
    raise CheckpointError(f"its keys do not map onto SequencePlanningNetwork ({len(missing)} missing, first "
                          f"{missing[0] if missing else '-'}; {len(unexpected)} unexpected, first "
                          f"{unexpected[0] if unexpected else '-'}; its first key is {first!r}; known prefixes: "
                          f"{', '.join(p or '(none)' for p in PREFIXES)})")
  return best


def load_network(checkpoint: Path | None = None, seed: int = 0) -> SequencePlanningNetwork:
  torch.manual_seed(seed)
  if checkpoint is None:
    net = SequencePlanningNetwork()
  else:
    state = torch.load(str(checkpoint), map_location="cpu", weights_only=False)
    arch = architecture(state)
    net = build_network(arch)
    net.load_state_dict(network_state(state, arch))  # SyncBatchNorm's keys are BatchNorm's
  net.backbone.set_swish(memory_efficient=False)  # the memory-efficient swish cannot be exported
  return net.eval()


def export_onnx(net: SequencePlanningNetwork, out: Path, stand_in: bool, weights: str | None = None) -> None:
  """The ONNX file modeld_deepdive runs. `weights` says where trained weights came from (e.g.
  "trained on synthetic drives"); reports show it."""
  import onnx
  x = torch.zeros(DEEPDIVE.inputs["input_imgs"])
  h = torch.zeros(DEEPDIVE.inputs["hidden_state"])
  with torch.no_grad(), warnings.catch_warnings():
    # torch warns of a GRU exported with a batch other than 1 and no state input: this file has
    # batch 1 and the state as an input, what the warning asks for
    warnings.filterwarnings("ignore", message="Exporting a model to ONNX with a batch_size other than 1")
    torch.onnx.export(_RawExport(net).eval(), (x, h), str(out), dynamo=False, opset_version=17,
                      input_names=list(DEEPDIVE.inputs), output_names=list(DEEPDIVE.outputs))
  model = onnx.load(str(out))
  props = {CONTRACT_KEY: DEEPDIVE.name, "dualpilot_stand_in": "true" if stand_in else "false",
           "dualpilot_source": f"OP-Deepdive SequencePlanningNetwork ({net.arch['backbone']})"}
  if weights:
    props[WEIGHTS_KEY] = weights
  onnx.helper.set_model_props(model, props)
  onnx.save(model, str(out))
