"""Training throughput: `dualpilot train` for a fixed number of optimiser steps per setting
(threads, DDP workers), repeated; samples/s from its train.json (the epoch's own clock, after the
frames are cached) and the peak RSS of the largest training process (getrusage of the children).

  python -m tools.bench.train DRIVES... [--settings 1x1,2x1,1x2] [--steps 20] [--repeat 3]

A setting TxW is T torch threads in all shared by W workers. The network is the shipped model's
(conv backbone, 512-wide tip); `--backbone efficientnet-b2 --tip-width 4096` measures the repo's.
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from tools.bench.common import machine


def one(drives: list[str], threads: int, workers: int, steps: int, backbone: str, tip: int) -> tuple[float, float]:
  with tempfile.TemporaryDirectory() as out:
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    cmd = [sys.executable, "-m", "tools.cli", "train", *drives, "--val", drives[0], "--out", out, "--backbone", backbone,
           "--tip-width", str(tip), "--optimizer", "adamw", "--lr", "1e-3", "--batch-size", "8", "--optimize-per-n-step", "10",
           "--seq-len", "100", "--sampling", "all", "--labels", "exact", "--epochs", "1", "--max-steps", str(steps),
           "--threads", str(threads), "--workers", str(workers), "--quiet"]
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
      raise SystemExit(f"bench.train: {p.stderr.strip().splitlines()[-1] if p.stderr.strip() else p.returncode}")
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    rate = json.loads((Path(out) / "train.json").read_text())["history"][0]["samples_per_s"]
    return rate, max(peak, before) / 1024.0  # MiB (ru_maxrss is in KiB): the largest child so far


def main(argv: list[str] | None = None) -> int:
  p = argparse.ArgumentParser(prog="bench.train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("drives", nargs="+", help="training segments (their frames are cached by the first run)")
  p.add_argument("--settings", default="1x1,2x1,2x2", help="threads x workers, comma separated")
  p.add_argument("--steps", type=int, default=20)
  p.add_argument("--repeat", type=int, default=3)
  p.add_argument("--backbone", default="convnet")
  p.add_argument("--tip-width", type=int, default=512)
  p.add_argument("--json", type=Path, default=None)
  args = p.parse_args(argv)
  rows = []
  print(f"machine: {machine()}")
  for setting in args.settings.split(","):
    threads, workers = (int(v) for v in setting.split("x"))
    runs = [one(args.drives, threads, workers, args.steps, args.backbone, args.tip_width) for _ in range(args.repeat)]
    rates = [r for r, _ in runs]
    row = {"threads": threads, "workers": workers, "samples_per_s": {"median": float(np.median(rates)), "min": min(rates),
           "max": max(rates)}}
    rows.append(row)
    print(f"{threads} thread(s), {workers} worker(s): {row['samples_per_s']['median']:.1f} samples/s "
          f"[{min(rates):.1f}, {max(rates):.1f}] over {args.repeat} runs of {args.steps} steps")
  peak = max(m for _, m in runs)  # getrusage's children: the largest training process of every setting
  print(f"peak RSS of the largest training process: {peak:.0f} MiB")
  if args.json:
    args.json.write_text(json.dumps({"machine": machine(), "backbone": args.backbone, "tip_width": args.tip_width, "rows": rows,
                                     "peak_rss_mib": peak}, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
