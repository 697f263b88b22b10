"""`dualpilot synth-drives OUT --count N [--seed S]`: training drives for OP-Deepdive, each a
comma2k19-layout segment on a generated road, most starting off centre and recovering
(tools/sim/drives.py). Writes OUT/<name>/ per drive and OUT/index.txt listing them, the file
`dualpilot train` takes as a split."""
from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import time
from pathlib import Path
from typing import Any

from tools.lib.argtypes import positive_float
from tools.sim.drives import MIN_RADII, make_drive

INDEX = "index.txt"


def add_arguments(p: argparse.ArgumentParser) -> None:
  p.add_argument("out", type=Path, help="folder of the drives")
  p.add_argument("--count", type=int, default=8, help="how many drives")
  p.add_argument("--seed", type=int, default=0, help="the first drive's seed; drive k has seed + k")
  p.add_argument("--seconds", type=positive_float, default=25.0, help="each drive's length (at most the bundled drive's 30 s)")
  p.add_argument("--speed", type=positive_float, default=None, help="m/s of every drive (default: each its own, 15-33)")
  p.add_argument("--speed-change", type=float, default=0.0, metavar="M/S", help="change each drive's speed every 3-7 s, "
                 "up to this far either side of its own (at most 2 m/s^2): the speed must then be read from the motion, "
                 "not the look (default: 0, one speed a drive)")
  p.add_argument("--radius", type=positive_float, nargs=2, default=MIN_RADII, metavar=("MIN", "MAX"),
                 help="m: each road's bends have radii from R to 3R, R drawn from MIN-MAX (default %(default)s)")
  p.add_argument("--recover", type=float, default=0.75, help="the share of drives that start off centre and recover")
  p.add_argument("--max-offset", type=positive_float, default=1.3, help="m: the furthest off centre a drive starts")
  p.add_argument("--max-heading", type=positive_float, default=4.0, help="degrees: the furthest off the road's heading")
  p.add_argument("--wander", type=float, default=0.0, help="m: how far (std) each car drifts about the centre all drive "
                 "long, its labels the way back from each place (default 0: it holds the centre)")
  p.add_argument("--kicks", type=float, default=0.0, metavar="SECONDS", help="nudge each car off its heading this often "
                 "on average, each time to return to the centre (default 0: never)")
  p.add_argument("--jumps", type=float, default=0.0, metavar="SECONDS", help="put each car elsewhere in its lane this often "
                 "on average, up to --max-offset and --max-heading off, each time to return (default 0: never)")
  p.add_argument("--returns", type=float, nargs=2, default=(1.5, 3.5), metavar=("MIN", "MAX"),
                 help="s: how quickly a car is back on the centre after its start and each nudge (default 1.5 3.5)")
  p.add_argument("--workers", type=int, default=2, help="drives rendered at once")
  p.add_argument("--default-look", action="store_true", help="every drive in the closed loop's own look (no lighting or "
                 "texture variety)")
  p.add_argument("--quiet", action="store_true")


def _one(job: tuple[Path, int, float, bool, dict[str, Any]]) -> str:
  from tools.synth_drive import DEFAULT_DRIVE
  out, seed, seconds, default_look, options = job
  make_drive(out, seed, seconds, DEFAULT_DRIVE, default_look, **options)
  return out.name


def drive_options(args: argparse.Namespace) -> dict[str, Any]:
  """The options of each drive's random spec (`DriveSpec.random`), from the command line."""
  return {"speed": args.speed, "recover": args.recover, "max_offset": args.max_offset, "max_heading": args.max_heading,
          "wander": args.wander, "kick_every": args.kicks, "returns": tuple(args.returns), "jump_every": args.jumps,
          "speed_change": args.speed_change, "radii": tuple(args.radius)}


def run(args: argparse.Namespace) -> int:
  if args.count < 1 or args.workers < 1:
    print("synth-drives: --count and --workers must be at least 1", file=sys.stderr)
    return 1
  if not 0 < args.returns[0] <= args.returns[1]:
    print("synth-drives: --returns MIN MAX needs 0 < MIN <= MAX (s)", file=sys.stderr)
    return 1
  if args.wander < 0 or args.kicks < 0 or args.jumps < 0 or args.speed_change < 0:
    print("synth-drives: --wander, --kicks, --jumps and --speed-change must be 0 or more", file=sys.stderr)
    return 1
  if args.radius[0] > args.radius[1]:
    print("synth-drives: --radius MIN MAX needs MIN <= MAX (m)", file=sys.stderr)
    return 1
  if args.seconds > 30.0:
    print("synth-drives: --seconds is at most 30 (the bundled drive's CAN and clock)", file=sys.stderr)
    return 1
  args.out.mkdir(parents=True, exist_ok=True)
  options = drive_options(args)
  jobs = [(args.out / f"drive-{args.seed + k:05d}", args.seed + k, args.seconds, args.default_look, options)
          for k in range(args.count)]
  done: list[str] = []
  t0 = time.monotonic()
  with mp.get_context("spawn").Pool(min(args.workers, len(jobs))) as pool:
    for name in pool.imap(_one, jobs):
      done.append(name)
      if not args.quiet:
        print(f"\rsynth-drives: {len(done)}/{len(jobs)} drives ({time.monotonic() - t0:.0f} s)", end="", file=sys.stderr, flush=True)
  if not args.quiet:
    print(file=sys.stderr)
  index = args.out / INDEX
  names = sorted(set(done) | (set(index.read_text().split()) if index.exists() else set()))
  index.write_text("".join(f"{n}\n" for n in names))
  print(f"{args.out}: {len(done)} drives ({args.seconds:g} s each); the split file {index} lists {len(names)}")
  return 0
