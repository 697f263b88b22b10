"""The matched kind's calibration (`motion_calib`): what the match's log distance a frame is off
by, as a line in that log distance. It is fitted to the training drives' poses before the first
step and then held, not learned with the rest. Learned, it took up what the drives' speeds did
next: on drives whose speed changes at random, a slow car is likelier to speed up, so a learned
offset made every slow plan longer, and a steady one too long (BENCHMARKS.md, run U)."""
from __future__ import annotations

import numpy as np
import torch

from common.comma2k19 import Segment
from tools.lib.deepdive_torch import CAMERA_FPS, MATCH_SHIFTS, SequencePlanningNetwork
from tools.train.data import Drive, frame_pair

CALIBRATION_S = (1.5, 7.5)  # each drive's frames from when the average has settled, for 6 s
FIT_ROUNDS = 50             # reweighting rounds of the least-absolute fit


def match_errors(net: SequencePlanningNetwork, drives: list[Drive]) -> tuple[np.ndarray, np.ndarray]:
  """(log metres the match says the road moved a frame, how far off that is from the poses) at
  each frame of CALIBRATION_S of each drive, the branch run from each drive's first frame."""
  first, last = (round(s * CAMERA_FPS) for s in CALIBRATION_S)
  said, off = [], []
  with torch.no_grad():
    for drive in drives:
      steps = np.linalg.norm(np.diff(Segment(drive.path).positions, axis=0), axis=1)
      memory = torch.zeros(1, MATCH_SHIFTS)
      for i in range(min(last, len(drive.pixels), len(steps) + 1)):
        memory, moved, _ = net.motion(torch.from_numpy(frame_pair(drive, i)[None]), memory)
        if i >= max(first, 1):
          said.append(float(moved))
          off.append(float(np.log(max(steps[i - 1], 1e-3))) - float(moved))
  return np.array(said), np.array(off)


def least_absolute_line(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
  """(slope, intercept) of the line least far from the points in absolute terms: a few frames
  whose match failed pull a least-squares line, not this one."""
  a = np.stack([x, np.ones_like(x)], axis=1)
  w = np.ones_like(x)
  for _ in range(FIT_ROUNDS):
    coef = np.linalg.lstsq(a * w[:, None], y * w, rcond=None)[0]
    w = 1.0 / np.sqrt(np.maximum(np.abs(y - a @ coef), 1e-6))
  return float(coef[0]), float(coef[1])


def calibrate_match(net: SequencePlanningNetwork, drives: list[Drive]) -> dict:
  """Fit the matched branch's calibration to `drives` and hold it; what was fitted. Drives too
  short to have frames in CALIBRATION_S leave it as it was, held all the same."""
  net.motion_calib.requires_grad_(False)
  said, off = match_errors(net, drives)
  if len(said) < 2:
    return {"frames": len(said)}
  slope, intercept = least_absolute_line(said, off)
  with torch.no_grad():
    net.motion_calib.weight.fill_(slope)
    net.motion_calib.bias.fill_(intercept)
  return {"slope": slope, "intercept": intercept, "frames": len(said), "median_off": float(np.median(off))}
