"""Drive benchmarks: HEVC decode throughput of camerad's reader (frames/s on one core), and
synth-drive render + encode time per minute of drive.

  python -m tools.bench.drive [--seconds 20]
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from common.comma2k19 import Segment
from tools.bench.common import machine
from tools.synth_drive import DEFAULT_DRIVE, synth_drive


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--seconds", type=float, default=20.0, help="length of the synthetic drive to time")
  args = ap.parse_args()
  print(f"machine: {machine()}")
  with tempfile.TemporaryDirectory() as tmp:
    t0 = time.monotonic()
    seg = synth_drive(DEFAULT_DRIVE, Path(tmp) / "seg", args.seconds, progress=False)
    dt = time.monotonic() - t0
    n = seg.num_pose_frames
    print(f"synth-drive: {n} frames in {dt:.1f} s = {n / dt:.1f} frames/s -> {dt * 60 / args.seconds:.0f} s per minute of drive")
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # one core, as camerad gets
    for _ in range(2):
      t0, c0 = time.monotonic(), time.process_time()
      count = sum(1 for f in Segment(seg.path).frames() if f.y is not None)
      dt, cpu = time.monotonic() - t0, time.process_time() - c0
      print(f"decode to NV12 on one core: {count} frames in {dt:.2f} s = {count / dt:.0f} frames/s (cpu {cpu:.2f} s)")


if __name__ == "__main__":
  main()
