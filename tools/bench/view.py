"""`dualpilot view` benchmark: the wall time of writing a run's .rrd (every service, the camera
frames, the plans, the latency), and the file's size, median over repeated runs.

  python -m tools.bench.view RUN [--repeat 5]
"""
from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from tools.bench.common import machine


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("run", type=Path, help="a run's folder (e.g. of `dualpilot run --lockstep --seconds 10`)")
  ap.add_argument("--repeat", type=int, default=5)
  args = ap.parse_args()
  from tools.view import view
  walls, sizes, line = [], [], ""
  with tempfile.TemporaryDirectory() as tmp:
    out = Path(tmp) / "run.rrd"
    for _ in range(args.repeat):
      t0 = time.perf_counter()
      line = view(args.run, out)
      walls.append(time.perf_counter() - t0)
      sizes.append(out.stat().st_size / 2**20)
  print(machine())
  print(line)
  print(f"view: median {statistics.median(walls):.2f} s (min {min(walls):.2f}, max {max(walls):.2f}, n={len(walls)}), "
        f"{statistics.median(sizes):.0f} MB")


if __name__ == "__main__":
  main()
