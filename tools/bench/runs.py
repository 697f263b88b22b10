"""Whole-stack benchmark: realtime runs of a drive in dual and in supercombo mode with the full
stand-ins, compared (frame drop per model, same-frame merges, latency per hop, CPU per process).

  python -m tools.bench.runs [--drive SEG] [--seconds 60] [--out DIR]
  (default drive: the shared comma2k19 example, rendered by synth-drive; else the bundled one)
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tools.bench.common import machine

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO.parent / "shared/data/comma2k19/Example_1/b0c9d2329ad1606b|2018-08-02--08-34-47/40"


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--drive", type=Path, default=None)
  ap.add_argument("--seconds", type=float, default=60.0)
  ap.add_argument("--out", type=Path, default=Path("/tmp/dualpilot-bench-runs"))
  args = ap.parse_args()
  from tools.lib.cache import cache_dir, default_drive
  from tools.report import compare_text, load
  from tools.run import add_arguments, run
  drive = args.drive
  if drive is None:
    if EXAMPLE.is_dir():
      drive = cache_dir() / "drives" / "example-60s"
      if not (drive / "video.hevc").exists():
        from tools.synth_drive import synth_drive
        synth_drive(EXAMPLE, drive, progress=False)
        (drive / "CAR").write_text("TOYOTA_RAV4\n")
    else:
      drive = default_drive()
  for mode in ("dual", "supercombo"):
    p = argparse.ArgumentParser()
    add_arguments(p)
    rc = run(p.parse_args(["--drive", str(drive), "--out", str(args.out / mode), "--mode", mode,
                           "--seconds", str(args.seconds), "--quiet"]))
    if rc:
      sys.exit(rc)
  print(f"machine: {machine()}")
  print(f"drive: {drive}, {args.seconds:g} s realtime")
  print(compare_text(load(args.out / "dual"), load(args.out / "supercombo")))


if __name__ == "__main__":
  main()
