"""`dualpilot demo`: the main job on the embedded default drive."""
from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
  p.add_argument("--out", default=None, help="where runs, plots and caches go")


def run(args: argparse.Namespace) -> int:
  print("dualpilot demo: the whole stack is not complete yet (the bus, schema and frame transport are).")
  print("Try `dualpilot logcat` against a running publisher, or `python -m tools.bench.bus`.")
  return 0
