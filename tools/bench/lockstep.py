"""Lockstep throughput: frames per second of a lockstep dual run against two bounds measured in
the same run: the slower model's (1 / its median execution + preprocessing time: the models run
side by side and nothing else costs) and the CPU's (the machine's cores / the CPU seconds the
whole stack spent per frame: what no scheduling can beat).

  python -m tools.bench.lockstep [--seconds 30] [--runs 3] [--size full|tiny]
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from msgs.logreader import read_log
from runtime.manager import Manager
from runtime.process_config import RunConfig
from tools.bench.common import machine
from tools.lib.cache import default_drive, stand_in_models
from tools.lib.standin import SIZES
from tools.report import analyse
from tools.run import choose_can


def drive_cpu_rate(out: Path, drive_started: float) -> float:
  """The stack's CPU seconds per wall second while the drive played: between the first and the
  last processStats sampled after its start (the monotonic clock, as the manager samples). The
  report's share cannot say this in lockstep: its drive is on its own clock, so it holds loading."""
  stats = [e for e in read_log(out, {"processStats"}) if e.logMonoTime >= drive_started * 1e9]
  if len(stats) < 2:
    raise RuntimeError(f"{out}: fewer than two processStats while the drive played: run longer (--seconds)")
  first, last = stats[0], stats[-1]
  before = {p.name: p.cpuSeconds for p in first.processStats.processes}
  spent = sum(p.cpuSeconds - before.get(p.name, 0.0) for p in last.processStats.processes)
  return spent / ((last.logMonoTime - first.logMonoTime) / 1e9)


def one_run(out: Path, seconds: float, size: str) -> dict[str, float]:
  drive = default_drive()
  models = stand_in_models(size)
  from common.comma2k19 import Segment
  seg = Segment(drive)
  cfg = RunConfig(drive=drive, out=out, supercombo=models["supercombo"], deepdive=models["deepdive"], lockstep=True,
                  seconds=seconds, drive_t0=float(seg.frame_times[0]))
  cfg.drive_seconds = seconds
  choose_can(cfg, "log", seg.has_can())
  manager = Manager(cfg, quiet=True)
  assert manager.run() == 0
  wall = time.monotonic() - manager.drive_started  # the drive's start to the stack's stop (~0.3 s of it)
  r = analyse(out)  # (its duration is the drive's: lockstep stamps drive time)
  per_frame = max(m.execution_ms.p50 + m.preprocess_ms.p50 for m in r.models.values() if m.execution_ms and m.preprocess_ms)
  cpu_s = drive_cpu_rate(out, manager.drive_started) * wall
  cpu_bound = (os.cpu_count() or 1) * r.frames / cpu_s
  return {"frames": r.frames, "fps": r.frames / wall, "bound_fps": 1e3 / per_frame, "slower_model_ms": per_frame,
          "cpu_ms": 1e3 * cpu_s / r.frames, "cpu_bound_fps": cpu_bound}


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--seconds", type=float, default=30.0)
  ap.add_argument("--runs", type=int, default=3)
  ap.add_argument("--size", choices=SIZES, default="full")
  args = ap.parse_args()
  print(f"machine: {machine()}")
  results = []
  with tempfile.TemporaryDirectory() as tmp:
    for k in range(args.runs):
      res = one_run(Path(tmp) / f"run{k}", args.seconds, args.size)
      results.append(res)
      print(f"run {k + 1}: {res['frames']} frames, {res['fps']:.1f} frames/s; the slower model "
            f"{res['slower_model_ms']:.1f} ms a frame -> bound {res['bound_fps']:.1f} frames/s "
            f"({100 * res['fps'] / res['bound_fps']:.0f}%); the stack {res['cpu_ms']:.1f} CPU ms a frame -> "
            f"CPU bound {res['cpu_bound_fps']:.1f} frames/s ({100 * res['fps'] / res['cpu_bound_fps']:.0f}%)")
  fps, bound, cpu = (float(np.median([r[k] for r in results])) for k in ("fps", "bound_fps", "cpu_bound_fps"))
  print(f"median of {args.runs}: {fps:.1f} frames/s against a model bound of {bound:.1f} ({100 * fps / bound:.0f}%) "
        f"and a CPU bound of {cpu:.1f} ({100 * fps / cpu:.0f}%)")


if __name__ == "__main__":
  main()
