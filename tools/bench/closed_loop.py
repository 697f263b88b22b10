"""A trained OP-Deepdive in the closed loop, road after road: `dualpilot sim --curvy --lockstep
--oracle supercombo` (OP-Deepdive's own plan drives; Supercombo's perception is the road's truth)
on each seed, one table row each: the tightest curve, lane-centre deviation p95 / max,
departures, disengagements, lateral acceleration, wall time.

  python -m tools.bench.closed_loop [--seeds 1,2,3,4,5] [--seconds 60] [--deepdive F.onnx] [--oracle both]

The shipped model was trained on drives of road seeds 6000-6047, 7000-7047, 8000-8031 and
8200-8231 (tools/data/models/deepdive-synthetic.md): the default seeds are roads it never saw.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import tempfile
import time
from pathlib import Path

from tools.bench.common import machine
from tools.sim.cli import add_arguments as sim_arguments
from tools.sim.cli import run as sim_once


def one(out: Path, seed: int, seconds: float, oracle: str, deepdive: Path | None, extra: list[str]) -> dict:
  p = argparse.ArgumentParser(prog="dualpilot sim")
  sim_arguments(p)
  argv = ["--curvy", "--lockstep", "--seed", str(seed), "--seconds", str(seconds), "--oracle", oracle, "--out", str(out),
          "--quiet", "--json", *extra, *(["--deepdive", str(deepdive)] if deepdive else [])]
  args = p.parse_args(argv)
  t0 = time.monotonic()
  with contextlib.redirect_stdout(io.StringIO()):
    rc = sim_once(args)
  if rc:
    raise SystemExit(f"bench.closed_loop: seed {seed} failed (exit {rc}); its log is in {out}")
  m = json.loads((out / "sim.json").read_text())
  m["wall_s"] = time.monotonic() - t0
  return m


def main(argv: list[str] | None = None) -> int:
  ap = argparse.ArgumentParser(prog="bench.closed_loop", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--seeds", default="1,2,3,4,5")
  ap.add_argument("--seconds", type=float, default=60.0)
  ap.add_argument("--oracle", default="supercombo", choices=("supercombo", "both"))
  ap.add_argument("--deepdive", type=Path, default=None, help="the OP-Deepdive file (default: the shipped model)")
  ap.add_argument("--extra", default="", help="more `dualpilot sim` options, space separated (e.g. '--offset 1.0')")
  ap.add_argument("--out", type=Path, default=None, help="keep the runs here")
  ap.add_argument("--json", type=Path, default=None)
  args = ap.parse_args(argv)
  print(f"machine: {machine()}; {args.seconds:g} s per road, lockstep, --oracle {args.oracle}, "
        f"OP-Deepdive {args.deepdive or 'shipped'} {args.extra}")
  print("| road | tightest radius | lane-centre deviation p95 / max | departures | disengagements "
        "| |lateral accel| p90 / max | wall time |")
  print("|---|---:|---:|---:|---:|---:|---:|")
  rows = {}
  with tempfile.TemporaryDirectory() as tmp:
    base = args.out or Path(tmp)
    for seed in (int(s) for s in args.seeds.split(",")):
      m = one(base / f"seed{seed}", seed, args.seconds, args.oracle, args.deepdive, args.extra.split())
      rows[seed] = m
      radius = 1 / m["max_road_curvature"] if m["max_road_curvature"] > 1e-6 else float("inf")
      print(f"| curvy, seed {seed} | {radius:.0f} m | {m['lane_center_deviation_p95_m']:.3f} / {m['lane_center_deviation_max_m']:.3f} m | "
            f"{m['lane_departures']} | {m['disengagements']} | {m['lateral_accel_ms2']['p90']:.2f} / "
            f"{m['lateral_accel_ms2']['max']:.2f} m/s² | {m['wall_s']:.0f} s |", flush=True)
  if args.json:
    args.json.write_text(json.dumps({"machine": machine(), "seconds": args.seconds, "oracle": args.oracle, "rows": rows}, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
