"""Model benchmarks on one onnxruntime thread: preprocessing (NV12 frame -> model input) and
inference, for the full stand-ins and, with the `models` extra, the exported OP-Deepdive
architecture (EfficientNet-B2, random weights).

  python -m tools.bench.models [--runs 200]
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from runtime.lib.camera import FULL_H, FULL_W, camera_frame_from_model_frame
from runtime.lib.model_contract import DEEPDIVE, SUPERCOMBO
from runtime.lib.model_runner import ModelRunner
from runtime.lib.preprocess import DeepdiveInput, SupercomboInput
from tools.bench.common import fmt, machine, percentiles
from tools.lib.standin import build_all


def timed(fn, runs: int) -> dict[str, float]:
  for _ in range(5):
    fn()
  ts = []
  for _ in range(runs):
    t = time.perf_counter()
    fn()
    ts.append((time.perf_counter() - t) * 1e3)
  return percentiles(ts)


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--runs", type=int, default=200)
  args = ap.parse_args()
  os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
  print(f"machine: {machine()} (pinned to one core)")
  rng = np.random.default_rng(0)
  y = rng.integers(0, 256, (FULL_H, FULL_W), dtype=np.uint8)
  uv = rng.integers(0, 256, (FULL_H // 2, FULL_W), dtype=np.uint8)
  m = camera_frame_from_model_frame()
  sc_in, dd_in = SupercomboInput(), DeepdiveInput()
  print(f"preprocess supercombo (warp Y/U/V, 6-channel split, 2 frames): {fmt(timed(lambda: sc_in.update(y, uv, m), args.runs))}")
  frame_ids = iter(range(10**9))
  print(f"preprocess deepdive (NV12->BGR, warp, RGB, PIL resize, normalise): "
        f"{fmt(timed(lambda: dd_in.update(next(frame_ids), y, uv, m), args.runs))}")
  with tempfile.TemporaryDirectory() as tmp:
    paths = build_all(Path(tmp), "full")
    models = [("supercombo stand-in (full)", paths["supercombo"], SUPERCOMBO),
              ("deepdive stand-in (full)", paths["deepdive"], DEEPDIVE)]
    try:
      from tools.lib.deepdive_torch import export_onnx, load_network
      export_onnx(load_network(), Path(tmp) / "exported.onnx", stand_in=True)
      models.append(("OP-Deepdive exported (EfficientNet-B2)", Path(tmp) / "exported.onnx", DEEPDIVE))
    except ImportError:
      print("(torch not installed: the exported OP-Deepdive architecture is skipped)")
    for name, path, contract in models:
      runner = ModelRunner(path, contract, threads=1)
      feeds = {n: rng.standard_normal(s).astype(np.float32) for n, s in contract.inputs.items()}
      print(f"inference {name}: {fmt(timed(lambda r=runner, f=feeds: r.run(f), args.runs))}")


if __name__ == "__main__":
  main()
