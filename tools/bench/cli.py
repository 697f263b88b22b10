"""Wall time of a `dualpilot` call before its command does anything: a new interpreter that
builds the command line and prints a command's help.

  python -m tools.bench.cli [--commands run,report,sim,train] [--repeat 7] [--repo DIR]

Each repeat runs `python -m tools.cli COMMAND --help` in `--repo` (default: this checkout), so
another checkout can be measured the same way. Median [min, max] over the repeats, per command.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from tools.bench.common import machine

REPO = Path(__file__).resolve().parents[2]


def call_seconds(repo: Path, command: str) -> float:
  t0 = time.perf_counter()
  subprocess.run([sys.executable, "-m", "tools.cli", command, "--help"], cwd=repo, check=True,
                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
  return time.perf_counter() - t0


def main() -> None:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--commands", default="run,report,sim,train")
  p.add_argument("--repeat", type=int, default=7)
  p.add_argument("--repo", type=Path, default=REPO, help="the checkout whose command line is timed")
  args = p.parse_args()
  print(f"machine: {machine()}\nrepo: {args.repo}")
  print("| command | s a call, median [min, max] |\n|---|---:|")
  for command in args.commands.split(","):
    call_seconds(args.repo, command)  # the first call warms the file cache
    times = np.array([call_seconds(args.repo, command) for _ in range(args.repeat)])
    print(f"| {command} | {np.median(times):.2f} [{times.min():.2f}, {times.max():.2f}] |")


if __name__ == "__main__":
  main()
