"""Time per frame of the synthetic road's renderer (tools/lib/synth.py), which draws every frame
of `synth-drive`, `synth-drives` and the closed loop's camera.

  python -m tools.bench.render [--frames 40] [--repeat 5]

Each repeat renders `frames` frames of bending paths, each from its own place on the road, in
the closed loop's look and in five random ones. Median [min, max] over the repeats of each
repeat's median ms a frame.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from tools.bench.common import machine
from tools.lib.synth import Look, RoadRenderer, path_ahead


def bending_path(seed: int) -> tuple[np.ndarray, float]:
  """A path ahead of the car that bends and is off the lane centre, and a distance driven."""
  rng = np.random.default_rng(seed)
  x = np.linspace(0.0, 200.0, 80)
  y = 0.5 * rng.uniform(-3e-3, 3e-3) * x**2 + rng.uniform(-1.5, 1.5) + rng.uniform(-0.05, 0.05) * x
  return path_ahead(np.stack([x, y], axis=1)), float(rng.uniform(0.0, 5000.0))


def one_repeat(renderers: list[RoadRenderer], frames: int) -> float:
  times = []
  for k in range(frames):
    path, s0 = bending_path(k)
    renderer = renderers[k % len(renderers)]
    t0 = time.perf_counter()
    renderer.render(path, s0)
    times.append(time.perf_counter() - t0)
  return float(np.median(times)) * 1e3


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--frames", type=int, default=40)
  ap.add_argument("--repeat", type=int, default=5)
  args = ap.parse_args()
  rng = np.random.default_rng(0)
  renderers = [RoadRenderer()] + [RoadRenderer(look=Look.random(rng)) for _ in range(5)]
  one_repeat(renderers, 6)  # warm: the first frames touch the arrays' memory
  values = sorted(one_repeat(renderers, args.frames) for _ in range(args.repeat))
  print(f"machine: {machine()}; {args.frames} frames x {args.repeat} repeats, 1164x874")
  print(f"render {values[len(values) // 2]:.2f} ms/frame [{values[0]:.2f}, {values[-1]:.2f}]")


if __name__ == "__main__":
  main()
