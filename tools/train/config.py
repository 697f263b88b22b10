"""What a training run is set to, with the repository's defaults (main.py's get_hyperparameters,
SequenceBaselineV1). Free of torch, so that `dualpilot --help` needs none."""
from __future__ import annotations

from dataclasses import dataclass

OPTIMIZERS = ("sgd", "adam", "adamw")
LABELS = ("repo", "exact")
SAMPLING = ("random", "all")
BACKBONES = ("efficientnet-b2", "convnet")
MOTION_KINDS = ("learned", "matched")  # tools/lib/deepdive_torch.py
INIT_BIAS = ("labels", "torch")
LOSS_SPACES = ("metres", "raw")  # as tools/train/loss.py
MODE_LOSSES = ("best", "all")  # ditto


@dataclass
class Config:
  epochs: int = 100
  batch_size: int = 1
  lr: float = 1e-4
  optimizer: str = "sgd"
  mtp_alpha: float = 1.0
  loss_space: str = "metres"  # the SmoothL1 in metres (the repo's) or in the network's raw output space
  smooth_l1_beta: float = 1.0  # where SmoothL1 turns from quadratic to linear (torch's and the repo's 1.0)
  mode_loss: str = "best"     # the regression on the mode nearest the label (the repo's), or on every mode
  ema: float = 0.0            # d in (0, 1): keep the weights' moving average, decay d per step; 0: the last step's (the repo's)
  near_weight: float = 0.0    # S > 0 weighs each point 1 / (1 + t / S); 0 weighs every point alike (the repo's)
  steer_weight: float = 0.0   # W > 0 adds W x the error of what controlsd steers by (loss.py); 0: none (the repo's)
  optimize_per_n_step: int = 40
  seq_len: int = 800          # the repo's fix_seq_length
  sampling: str = "random"
  flip: bool = False          # the repo's random left-right flip (its `enable_aug`, off by default)
  labels: str = "repo"
  backbone: str = "efficientnet-b2"
  tip_width: int = 4096
  motion: str = ""            # the motion branch (tools/lib/deepdive_torch.py): "", "learned" or "matched"
  motion_lr: float = 0.0      # the motion branch's learning rate (0: lr)
  init_bias: str = "labels"   # the plan's output bias: the training labels' mean (fanned out per mode), or torch's
  init_from: str = ""         # an exported OP-Deepdive ONNX file whose weights the run starts from ("": fresh weights)
  seed: int = 0
  threads: int = 2            # torch threads of each worker
  max_steps: int = 0          # stop after this many optimiser steps (0: run every epoch)
