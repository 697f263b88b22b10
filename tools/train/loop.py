"""The training loop of OP-Deepdive's main.py (SequenceBaselineV1), one process or one DDP rank:
per window, the GRU state starts at zero; every step adds (cls + alpha * reg) / n to the loss;
every `optimize_per_n_step` steps (and at the window's end) the state is detached, the loss is
back-propagated, the gradient clipped to norm 1.0 and the optimiser steps. After each epoch the
scheduler steps (StepLR(20, 0.9)), the checkpoint is saved in the repo's layout and the
validation drives are run as the daemon runs a drive, their plans scored with the paper's metrics
(tools/lib/metrics.py). With `ema` the checkpoints and the validation hold an exponential moving
average of the weights (and of BatchNorm's statistics) instead of the last step's."""
from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from torch import nn, optim
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from common.constants import T_IDXS_F64
from tools.lib.deepdive_torch import MOTION_PREFIXES, SequencePlanningNetwork
from tools.lib.metrics import imitation, imitation_paper, straight_ahead
from tools.train.calibrate import calibrate_match
from tools.train.config import Config
from tools.train.data import Drive, Window, batches, step_inputs, windows
from tools.train.from_onnx import start_from
from tools.train.loss import MTPLoss
from tools.train.progress import Progress

CHECKPOINT_PREFIX = "net."  # main.py saves SequenceBaselineV1's state_dict: the network is its `.net`
RESUME_FILE = "resume.pth"


SCHEDULE_EPOCHS, SCHEDULE_GAMMA = 20, 0.9  # main.py's StepLR


def base_rates(cfg: Config) -> list[float]:
  """The learning rate of each parameter group: the network's, then the motion branch's."""
  return [cfg.lr, cfg.motion_lr or cfg.lr] if cfg.motion else [cfg.lr]


def param_groups(net: SequencePlanningNetwork, cfg: Config) -> list[dict]:
  """The network's parameters; with the motion branch, its own in a second group at its own
  rate (new layers fine-tuned onto trained ones learn at a higher rate than those)."""
  named = list(net.named_parameters())
  groups = [[p for n, p in named if not n.startswith(MOTION_PREFIXES)], [p for n, p in named if n.startswith(MOTION_PREFIXES)]]
  return [{"params": params, "lr": lr} for params, lr in zip(groups, base_rates(cfg), strict=False)]  # no branch: one group


def make_optimizer(cfg: Config, params) -> tuple[optim.Optimizer, optim.lr_scheduler.StepLR]:
  """As main.py's configure_optimizers: SGD momentum 0.9 and Adam with weight decay 0.01, AdamW
  (the paper's) with torch's defaults; StepLR(20, 0.9) stepped per epoch. `params`: parameters
  or parameter groups."""
  if cfg.optimizer == "sgd":
    opt: optim.Optimizer = optim.SGD(params, lr=cfg.lr, momentum=0.9, weight_decay=0.01)
  elif cfg.optimizer == "adam":
    opt = optim.Adam(params, lr=cfg.lr, weight_decay=0.01)
  else:
    opt = optim.AdamW(params, lr=cfg.lr)
  return opt, optim.lr_scheduler.StepLR(opt, SCHEDULE_EPOCHS, SCHEDULE_GAMMA)


MODE_FAN = 0.2  # the modes' initial spread: at 10 s, mode k ends (k - 2) * 20% of the distance to the side


def init_plan_bias(net: SequencePlanningNetwork, drives: list[Drive]) -> None:
  """Start the plan's output bias at the training labels' mean trajectory in the raw space the
  network outputs (x = exp(raw), y = sinh(raw), z = raw), fanned out over the modes so that the
  MTP loss's best-mode choice has modes to tell apart."""
  labels = np.concatenate([d.labels for d in drives]).astype(np.float64)
  mean = labels.mean(axis=0)  # (33, 3)
  last = net.plan_head_tip[-1]
  bias = last.bias.detach().numpy().copy()
  m = net.M
  for k in range(m):
    y = mean[:, 1] + (k - (m - 1) / 2) * MODE_FAN * mean[:, 0] * (T_IDXS_F64 / T_IDXS_F64[-1])
    raw = np.stack([np.log(np.maximum(mean[:, 0], 1e-2)), np.arcsinh(y), mean[:, 2]], axis=1)
    bias[m + k * raw.size: m + (k + 1) * raw.size] = raw.ravel()
  bias[:m] = 0.0
  with torch.no_grad():
    last.bias.copy_(torch.from_numpy(bias.astype(np.float32)))


CALIBRATION_FRAMES = 64  # the frames a fine-tune measures the folded BatchNorms on (tools/train/from_onnx.py)


def spread_frames(drives: list[Drive], n: int) -> np.ndarray:
  """n network inputs (n, 6, 128, 256) spread evenly over the drives and through each."""
  wins = []
  for k in range(n):
    d = k % len(drives)
    i = (k // len(drives) * 2 + 1) * drives[d].labelled // (2 * -(-n // len(drives)))
    wins.append(Window(d, min(i, drives[d].labelled - 1), 1))
  return step_inputs(drives, wins, 0)[0]


def plans_of(net: nn.Module, drive: Drive, device: torch.device) -> np.ndarray:
  """The best trajectory at each labelled frame, run as modeld_deepdive runs a drive: from its
  first frame, the GRU state carried."""
  hidden = torch.zeros((2, 1, 512), device=device)
  out = np.empty((drive.labelled, 33, 3), np.float32)
  with torch.no_grad():
    for i in range(drive.labelled):
      imgs, _ = step_inputs([drive], [Window(0, i, 1)], 0)
      cls, traj, hidden = net(torch.from_numpy(imgs).to(device), hidden)
      out[i] = traj[0, int(cls[0].argmax())].cpu().numpy()
  return out


def validate(net: nn.Module, drives: list[Drive], device: torch.device) -> dict:
  net.eval()
  plans = np.concatenate([plans_of(net, d, device) for d in drives])
  truths = np.concatenate([d.labels for d in drives])
  net.train()
  de = np.linalg.norm(plans - truths, axis=2)
  base = np.linalg.norm(straight_ahead(truths) - truths, axis=2)
  return {"frames": len(truths), "de_mean": float(de.mean()), "de_at_10s": float(de[:, -1].mean()),
          "straight_de_mean": float(base.mean()), "imitation": imitation(plans, truths), "imitation_paper": imitation_paper(plans, truths)}


def save_checkpoint(net: nn.Module, path: Path) -> None:
  """The repo's layout: the network's tensors under `net.` (what export-deepdive reads)."""
  state = {CHECKPOINT_PREFIX + k: v.detach().cpu() for k, v in net.state_dict().items()}
  tmp = path.with_suffix(".tmp")
  torch.save(state, tmp)
  tmp.replace(path)


class Chunk(nn.Module):
  """One truncated back-propagation span of main.py's loop as one forward, so DDP sees one
  forward per backward: the steps' losses (cls + alpha * reg) / optimize_per_n_step summed, the
  GRU state carried from step to step."""

  def __init__(self, net: SequencePlanningNetwork, cfg: Config):
    super().__init__()
    self.net, self.loss, self.cfg = net, MTPLoss(cfg.loss_space, cfg.smooth_l1_beta, cfg.mode_loss, cfg.near_weight,
                                                  cfg.steer_weight), cfg

  def forward(self, imgs: torch.Tensor, labels: torch.Tensor, hidden: torch.Tensor):
    total = cls_sum = reg_sum = imgs.new_zeros(())
    for t in range(len(imgs)):
      cls, traj, hidden = self.net(imgs[t], hidden)
      cls_loss, reg_loss = self.loss(cls, traj, labels[t])
      total = total + (cls_loss + self.cfg.mtp_alpha * reg_loss.mean()) / self.cfg.optimize_per_n_step
      cls_sum, reg_sum = cls_sum + cls_loss.detach(), reg_sum + reg_loss.mean().detach()
    return total, cls_sum, reg_sum, hidden


class Trainer:
  def __init__(self, cfg: Config, train: list[Drive], val: list[Drive], out: Path, rank: int = 0, world: int = 1,
               ddp: bool = False, quiet: bool = False, resume_from: Path | None = None):
    self.cfg, self.train, self.val, self.out, self.rank, self.world = cfg, train, val, out, rank, world
    self.device = torch.device("cuda", rank % max(torch.cuda.device_count(), 1)) if torch.cuda.is_available() else torch.device("cpu")
    torch.manual_seed(cfg.seed)
    self.net = SequencePlanningNetwork(backbone=cfg.backbone, tip_width=cfg.tip_width, motion=cfg.motion)
    self.calibration: dict | None = None
    matched = self.net.motion_kind == "matched"
    if resume_from is not None:  # the weights, the calibration among them, come from the resumed state (below)
      if matched:
        self.net.motion_calib.requires_grad_(False)
    else:
      if cfg.init_from:  # every rank the same: the frames measured are
        start_from(self.net, Path(cfg.init_from), torch.from_numpy(spread_frames(train, CALIBRATION_FRAMES)))
      elif cfg.init_bias == "labels":
        init_plan_bias(self.net, train)  # every rank the same: the labels are
      if matched:  # the calibration is fitted to the drives' poses, not learned (every rank the same)
        self.calibration = calibrate_match(self.net, train)
    self.net.to(self.device)
    self.model: nn.Module = Chunk(self.net, cfg)
    if ddp:  # as main.py: gradients all-reduced, BatchNorm buffers each rank's own (SyncBatchNorm needs CUDA)
      self.model = nn.parallel.DistributedDataParallel(self.model, device_ids=[self.device.index] if self.device.type == "cuda" else None,
                                                       broadcast_buffers=False)
    self.opt, self.sched = make_optimizer(cfg, param_groups(self.net, cfg))
    self.ema = self.new_ema()
    self.history: list[dict] = []
    self.epoch = 0
    self.steps = 0
    self.wall_s = 0.0
    self.quiet = quiet or rank != 0
    self.untrained: dict | None = None  # the validation before the first step
    if resume_from is not None:
      self.restore(resume_from)

  def new_ema(self) -> AveragedModel | None:
    """The weights' moving average, started at the network's weights; None without `ema`."""
    if not self.cfg.ema:
      return None
    return AveragedModel(self.net, multi_avg_fn=get_ema_multi_avg_fn(self.cfg.ema), use_buffers=True)

  @property
  def kept(self) -> nn.Module:
    """The network that is validated and saved: the moving average when there is one."""
    return self.ema.module if self.ema is not None else self.net

  # --- resume ---

  def state(self) -> dict:
    return {"net": self.net.state_dict(), "opt": self.opt.state_dict(), "sched": self.sched.state_dict(), "epoch": self.epoch,
            "steps": self.steps, "history": self.history, "wall_s": self.wall_s, "config": asdict(self.cfg),
            "untrained": self.untrained, "calibration": self.calibration,
            "ema": self.ema.state_dict() if self.ema is not None else None}

  def restore(self, path: Path) -> None:
    st = torch.load(str(path), map_location=self.device, weights_only=False)
    self.net.load_state_dict(st["net"])
    self.opt.load_state_dict(st["opt"])
    self.sched.load_state_dict(st["sched"])
    rates = base_rates(self.cfg)
    for group, lr in zip(self.opt.param_groups, rates, strict=True):  # the rates asked for now, after StepLR's steps so far
      group["lr"] = lr * SCHEDULE_GAMMA ** (st["epoch"] // SCHEDULE_EPOCHS)
    self.sched.base_lrs = rates
    self.ema = self.new_ema()  # a run that had no average starts one at the weights it resumes
    if self.ema is not None and st.get("ema") is not None:
      self.ema.load_state_dict(st["ema"])
    self.epoch, self.steps, self.history, self.wall_s = st["epoch"], st["steps"], st["history"], st["wall_s"]
    self.untrained, self.calibration = st.get("untrained"), st.get("calibration")

  # --- one epoch ---

  def run_epoch(self) -> dict:
    cfg = self.cfg
    rng = np.random.default_rng([cfg.seed, self.epoch])
    all_batches = batches(windows(self.train, cfg.seq_len, cfg.sampling, rng, cfg.flip), cfg.batch_size, rng)
    mine = all_batches[self.rank::self.world]
    if self.world > 1:  # every rank steps as often: DDP's all-reduce waits for each
      mine = mine[:len(all_batches) // self.world]
    total = sum(b[0].length * len(b) for b in mine) * self.world
    progress = Progress(f"epoch {self.epoch + 1}/{cfg.epochs}", total, quiet=self.quiet)
    sums = {"cls": 0.0, "reg": 0.0, "n": 0}
    self.model.train()
    for batch in mine:
      if cfg.max_steps and self.steps >= cfg.max_steps:
        break
      hidden = torch.zeros((2, len(batch), 512), device=self.device)
      length = batch[0].length
      for t0 in range(0, length, cfg.optimize_per_n_step):
        steps = [step_inputs(self.train, batch, t) for t in range(t0, min(t0 + cfg.optimize_per_n_step, length))]
        imgs = torch.from_numpy(np.stack([s[0] for s in steps])).to(self.device)
        labels = torch.from_numpy(np.stack([s[1] for s in steps])).to(self.device)
        total_loss, cls_sum, reg_sum, hidden = self.model(imgs, labels, hidden)
        hidden = hidden.detach()
        self.opt.zero_grad()
        total_loss.backward()
        nn.utils.clip_grad_norm_(self.model.parameters(), 1.0)
        self.opt.step()
        if self.ema is not None:
          self.ema.update_parameters(self.net)
        self.steps += 1
        sums["cls"] += float(cls_sum) * len(batch)
        sums["reg"] += float(reg_sum) * len(batch)
        sums["n"] += len(steps) * len(batch)
        progress.advance(len(steps) * len(batch) * self.world,
                         f"loss {sums['cls'] / sums['n'] + cfg.mtp_alpha * sums['reg'] / sums['n']:.3f}")
    progress.close()
    self.sched.step()
    n = max(sums["n"], 1)
    return {"cls_loss": sums["cls"] / n, "reg_loss": sums["reg"] / n, "loss": (sums["cls"] + cfg.mtp_alpha * sums["reg"]) / n,
            "samples": sums["n"] * self.world, "samples_per_s": progress.rate()}

  def fit(self, on_epoch=None) -> None:
    if self.rank == 0 and self.val and not self.history:
      self.untrained = validate(self.net, self.val, self.device)
    while self.epoch < self.cfg.epochs and not (self.cfg.max_steps and self.steps >= self.cfg.max_steps):
      t0 = time.monotonic()
      record = {"epoch": self.epoch + 1, "lr": self.opt.param_groups[0]["lr"], **self.run_epoch()}
      self.epoch += 1
      if self.rank == 0:
        save_checkpoint(self.kept, self.out / f"epoch_{self.epoch - 1}.pth")  # the repo numbers from 0
        record["val"] = validate(self.kept, self.val, self.device) if self.val else None
        self.wall_s += time.monotonic() - t0
        record["wall_s"] = self.wall_s
        record["steps"] = self.steps
        self.history.append(record)
        torch.save(self.state(), self.out / RESUME_FILE)
        if on_epoch:
          on_epoch(self)


def write_json(path: Path, data: dict) -> None:
  tmp = path.with_suffix(".tmp")
  tmp.write_text(json.dumps(data, indent=1))
  tmp.replace(path)
