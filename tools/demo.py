"""`dualpilot demo`: the main job on the embedded default drive.

Builds (once, cached) the full stand-in models and the default drive's synthetic video, runs the
dual-model stack and the Supercombo-only baseline in realtime, and compares them.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
  p.add_argument("--out", type=Path, default=Path("dualpilot-demo"), help="where the two runs go")
  p.add_argument("--seconds", type=float, default=None, help="replay only the first N s of the 30 s drive")
  p.add_argument("--can", default="auto", help="auto | log | socketcan:vcan0 | udp_multicast:GROUP")


def run(args: argparse.Namespace) -> int:
  from tools.lib.cache import default_drive, stand_in_models
  from tools.report import compare_text, load
  from tools.run import add_arguments as run_arguments
  from tools.run import run as run_stack

  models = stand_in_models("full")
  drive = default_drive()
  results = {}
  for mode in ("dual", "supercombo"):
    out = args.out / mode
    print(f"\ndemo: {mode} run on the default drive -> {out}", file=sys.stderr)
    p = argparse.ArgumentParser()
    run_arguments(p)
    argv = ["--drive", str(drive), "--out", str(out), "--mode", mode, "--can", args.can,
            "--supercombo", str(models["supercombo"]), "--deepdive", str(models["deepdive"]), "--quiet"]
    if args.seconds:
      argv += ["--seconds", str(args.seconds)]
    rc = run_stack(p.parse_args(argv))
    if rc != 0 or not (out / "report.json").exists():
      print(f"demo: the {mode} run failed (exit {rc}); see {out / 'stderr'}", file=sys.stderr)
      return 1
    results[mode] = out
  print("\n" + (args.out / "dual" / "report.txt").read_text())
  print(compare_text(load(results["dual"]), load(results["supercombo"])))
  print(f"\nplots: {args.out / 'dual' / 'latency.png'}, {args.out / 'dual' / 'timeline.png'} "
        f"(and the same under {args.out / 'supercombo'})")
  return 0
