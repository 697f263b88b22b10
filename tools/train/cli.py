"""`dualpilot train DATA... --out DIR`: OP-Deepdive trained as its repository's main.py trains it
(extra `models`: PyTorch). DATA are comma2k19-layout segments, folders of them, or the repo's
split files. Writes DIR/epoch_N.pth every epoch (the repo's checkpoint layout, which `dualpilot
models export-deepdive --checkpoint` reads), DIR/resume.pth (`--resume` goes on from it),
DIR/train.json (the configuration, each epoch's loss and validation metrics, wall time) and
DIR/train.png. `--workers N` trains N DDP processes here; `--address HOST:PORT` with `--nodes` and
`--node-rank` joins them across machines (torch.distributed)."""
from __future__ import annotations

import argparse
import os
import platform
import sys
from dataclasses import asdict, fields
from pathlib import Path

from common.frames import DriveError
from tools.lib.argtypes import non_negative_float, positive_float, unit_fraction
from tools.train.config import (
  BACKBONES,
  INIT_BIAS,
  LABELS,
  LOSS_SPACES,
  MODE_LOSSES,
  MOTION_KINDS,
  OPTIMIZERS,
  SAMPLING,
  Config,
)

DEFAULTS = {f.name: f.default for f in fields(Config)}


def add_arguments(p: argparse.ArgumentParser) -> None:
  p.add_argument("data", type=Path, nargs="+", help="segments, folders of segments, or split files (.txt, one segment a line)")
  p.add_argument("--out", type=Path, required=True, help="folder for checkpoints, train.json and train.png")
  p.add_argument("--val", type=Path, nargs="+", default=None,
                 help="validation segments (default: every 10th training segment when there are 5 or more)")
  p.add_argument("--data-root", type=Path, default=None, help="what a split file's lines are relative to (default: its folder)")
  p.add_argument("--epochs", type=int, default=DEFAULTS["epochs"])
  p.add_argument("--batch-size", type=int, default=DEFAULTS["batch_size"], help="sequences stepped together")
  p.add_argument("--lr", type=positive_float, default=DEFAULTS["lr"])
  p.add_argument("--optimizer", choices=OPTIMIZERS, default=DEFAULTS["optimizer"], help="the repo's SGD, or the paper's AdamW")
  p.add_argument("--mtp-alpha", type=positive_float, default=DEFAULTS["mtp_alpha"])
  p.add_argument("--loss-space", choices=LOSS_SPACES, default=DEFAULTS["loss_space"],
                 help="metres: the repo's SmoothL1 on the points; raw: on log x, asinh y, z (the near path weighs as much)")
  p.add_argument("--smooth-l1-beta", type=positive_float, default=DEFAULTS["smooth_l1_beta"],
                 help="SmoothL1's quadratic-to-linear point (the repo's 1.0; with --loss-space raw, 0.1 weighs speed)")
  p.add_argument("--mode-loss", choices=MODE_LOSSES, default=DEFAULTS["mode_loss"],
                 help="best: regress the mode nearest the label (the repo's); all: every mode, so that they agree")
  p.add_argument("--ema", type=unit_fraction, default=DEFAULTS["ema"], metavar="DECAY",
                 help="checkpoints hold the weights' moving average, DECAY per optimiser step, e.g. 0.995 (0: the last step's, the repo's)")
  p.add_argument("--near-weight", type=non_negative_float, default=DEFAULTS["near_weight"], metavar="S",
                 help="weigh each plan point 1 / (1 + t / S), so the first seconds count most (0: every point alike, the repo's)")
  p.add_argument("--steer-weight", type=non_negative_float, default=DEFAULTS["steer_weight"], metavar="W",
                 help="add W x the error of the path's lateral acceleration 0.32 s ahead, what controlsd steers by (0: none, the repo's)")
  p.add_argument("--optimize-per-n-step", type=int, default=DEFAULTS["optimize_per_n_step"],
                 help="frames between optimiser steps (truncated back-propagation through the GRU)")
  p.add_argument("--seq-len", type=int, default=DEFAULTS["seq_len"], help="frames in a window (the GRU state starts at zero)")
  p.add_argument("--sampling", choices=SAMPLING, default=DEFAULTS["sampling"],
                 help="random: one window per segment per epoch, as the repo; all: every labelled frame once per epoch")
  p.add_argument("--flip", action="store_true", help="mirror half the windows left to right, their labels' y negated "
                 "(the repo's augmentation)")
  p.add_argument("--labels", choices=LABELS, default=DEFAULTS["labels"],
                 help="repo: its time axis (200 frames taken as linspace(0, 10)); exact: the drive's timestamps")
  p.add_argument("--backbone", choices=BACKBONES, default=DEFAULTS["backbone"])
  p.add_argument("--motion", nargs="?", const="learned", default="", choices=MOTION_KINDS,
                 help="add a motion branch: how far the road moved between the two frames, so the plan follows the car's "
                      "speed (same I/O contract; a run from a file without it starts it fresh). learned (the default): an "
                      "MLP on the match's costs sets a scale; matched: every mode goes on at the speed where the costs averaged over "
                      "frames are least, its offsets read along the tip's path (tools/lib/deepdive_torch.py)")
  p.add_argument("--motion-lr", type=non_negative_float, default=DEFAULTS["motion_lr"], metavar="LR",
                 help="the learned motion branch's learning rate (default: --lr); a fine-tune's new branch learns faster "
                      "than the rest. The matched kind's calibration is fitted to the drives' poses, not learned")
  p.add_argument("--tip-width", type=int, default=DEFAULTS["tip_width"], help="the MLP's hidden width (the repo's 4096)")
  p.add_argument("--init-bias", choices=INIT_BIAS, default=DEFAULTS["init_bias"],
                 help="labels: the plan's output bias starts at the training labels' mean, one fan of headings over the "
                      "modes (a plan from step 0); torch: PyTorch's own init, as the repo")
  p.add_argument("--init-from", type=Path, default=None, metavar="MODEL.onnx",
                 help="start from the weights of a file `dualpilot models export-deepdive` wrote, e.g. the shipped model, to fine-tune it")
  p.add_argument("--seed", type=int, default=DEFAULTS["seed"])
  p.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="torch threads in all, shared by the workers")
  p.add_argument("--workers", type=int, default=1, help="DDP processes on this machine")
  p.add_argument("--address", default=None, metavar="HOST:PORT", help="the DDP rendezvous of several machines (rank 0's)")
  p.add_argument("--nodes", type=int, default=1, help="machines taking part (with --address)")
  p.add_argument("--node-rank", type=int, default=0, help="this machine's place among them (0 writes the outputs)")
  p.add_argument("--max-steps", type=int, default=0, help="stop after this many optimiser steps")
  p.add_argument("--resume", action="store_true", help="go on from OUT/resume.pth")
  p.add_argument("--quiet", action="store_true")


def check_args(args: argparse.Namespace) -> str | None:
  for name in ("epochs", "batch_size", "optimize_per_n_step", "seq_len", "tip_width", "threads", "workers", "nodes"):
    if getattr(args, name) < 1:
      return f"--{name.replace('_', '-')} must be at least 1"
  if args.nodes > 1 and args.address is None:
    return "--nodes needs --address HOST:PORT (the rendezvous of rank 0's machine)"
  if not 0 <= args.node_rank < args.nodes:
    return f"--node-rank must be in 0..{args.nodes - 1}"
  if args.init_from is not None and args.resume:
    return "--init-from starts a run and --resume goes on with one: give one of them"
  if args.init_from is not None and not args.init_from.is_file():
    return f"--init-from: {args.init_from} not found"
  if args.resume and not (args.out / "resume.pth").exists():
    return f"--resume: {args.out / 'resume.pth'} not found; start without --resume"
  return None


def init_problem(cfg: Config) -> str | None:
  """Why the network cannot start from `cfg.init_from`, found before any frame is prepared."""
  from tools.lib.deepdive_torch import SequencePlanningNetwork
  from tools.train.from_onnx import InitError, load_weights
  try:
    load_weights(SequencePlanningNetwork(backbone=cfg.backbone, tip_width=cfg.tip_width, motion=cfg.motion), Path(cfg.init_from))
  except InitError as e:
    return str(e)
  return None


def run(args: argparse.Namespace) -> int:
  if (msg := check_args(args)) is not None:
    print(f"train: {msg}", file=sys.stderr)
    return 1
  try:
    import torch  # noqa: F401
  except ImportError:
    print("train: needs PyTorch (not installed): pip install -e '.[models]'", file=sys.stderr)
    return 1
  from tools.train.data import find_data, load_drives
  try:
    train_paths = find_data(args.data, args.data_root)
    val_paths = find_data(args.val, args.data_root) if args.val else []
  except DriveError as e:
    print(f"train: {e}", file=sys.stderr)
    return 1
  note = None
  if not val_paths:
    if len(train_paths) >= 5:
      val_paths = train_paths[9::10] or train_paths[-1:]
      train_paths = [p for p in train_paths if p not in val_paths]
    else:
      val_paths, note = list(train_paths), "fewer than 5 segments and no --val: validating on the training segments"
  if note and not args.quiet:
    print(f"train: {note}", file=sys.stderr)
  given = {f.name: getattr(args, f.name) for f in fields(Config) if hasattr(args, f.name)}
  cfg = Config(**{**given, "init_from": str(args.init_from or "")})  # a path in train.json as text
  cfg.threads = max(1, args.threads // args.workers)
  if cfg.init_from and (msg := init_problem(cfg)) is not None:
    print(f"train: --init-from {cfg.init_from}: {msg}", file=sys.stderr)
    return 1
  args.out.mkdir(parents=True, exist_ok=True)

  def shown(k: int, n: int) -> None:
    if not args.quiet:
      print(f"\rtrain: preparing frames of segment {k}/{n}", end="" if k < n else "\n", file=sys.stderr, flush=True)
  try:
    load_drives(train_paths + [p for p in val_paths if p not in train_paths], cfg.labels, workers=args.threads, progress=shown)
  except DriveError as e:
    print(f"train: {e}", file=sys.stderr)
    return 1
  world = args.workers * args.nodes
  job = {"cfg": asdict(cfg), "train": [str(p) for p in train_paths], "val": [str(p) for p in val_paths], "out": str(args.out),
         "resume": args.resume, "quiet": args.quiet, "world": world, "node_rank": args.node_rank, "workers": args.workers,
         "address": args.address, "machine": f"{platform.machine()}, {os.cpu_count()} cores"}
  from tools.train.worker import launch
  return launch(job)
