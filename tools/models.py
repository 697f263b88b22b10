"""`dualpilot models build|export-deepdive|check`: stand-in models, the real OP-Deepdive
architecture exported from its checkpoint, and what a model file is."""
from __future__ import annotations

import argparse
import pickle
import sys
import time
from pathlib import Path

import numpy as np

from tools.lib.standin import SIZES


def add_arguments(p: argparse.ArgumentParser) -> None:
  sub = p.add_subparsers(dest="models_command", required=True, metavar="SUBCOMMAND")
  b = sub.add_parser("build", help="stand-in supercombo.onnx and deepdive.onnx with the exact contracts (no torch)")
  b.add_argument("dir", type=Path)
  b.add_argument("--size", choices=SIZES, default="full",
                 help="full: the real architectures' operators and cost (EfficientNet-B2 trunks); light: a plain "
                      "conv stack of the same FLOPs, ~1.4x faster; tiny: same I/O, fast, for tests")
  e = sub.add_parser("export-deepdive", help="OP-Deepdive's SequencePlanningNetwork to ONNX (extra `models`)")
  e.add_argument("out", type=Path)
  e.add_argument("--checkpoint", type=Path, default=None, help="the repo's .pth state_dict (or `dualpilot train`'s "
                 "epoch_N.pth); random weights without")
  e.add_argument("--weights", default=None, metavar="TEXT", help="where the weights came from, as reports show it "
                 "(default: the checkpoint's path)")
  c = sub.add_parser("check", help="which contract a file matches, its I/O, FLOPs and latency here")
  c.add_argument("file", type=Path)
  c.add_argument("--threads", type=int, default=1)
  c.add_argument("--runs", type=int, default=30)
  c.add_argument("--against", type=Path, default=None, metavar="FP32.onnx",
                 help="also: speed-up and output error against this (the file's fp32 source) on a drive's frames")
  c.add_argument("--drive", type=Path, default=None, help="--against: the drive whose frames are compared (default: "
                 "the bundled drive)")
  q = sub.add_parser("quantize", help="an int8 model (onnxruntime static quantization) calibrated on a drive's frames")
  q.add_argument("src", type=Path, metavar="IN.onnx")
  q.add_argument("out", type=Path, metavar="OUT.onnx")
  q.add_argument("--drive", type=Path, default=None, help="calibration frames from this drive (default: the bundled one)")
  q.add_argument("--frames", type=int, default=40, help="how many of its first frames calibrate")


def run(args: argparse.Namespace) -> int:
  commands = {"build": build, "export-deepdive": export_deepdive, "check": check, "quantize": quantize}
  return commands[args.models_command](args)


def build(args: argparse.Namespace) -> int:
  from tools.lib.standin import build_all
  for name, path in build_all(args.dir, args.size).items():
    print(f"{name}: {path} ({path.stat().st_size / 1e6:.1f} MB, stand-in weights, size {args.size})")
  return 0


def export_deepdive(args: argparse.Namespace) -> int:
  try:
    from tools.lib.deepdive_torch import export_onnx, load_network
  except ImportError as e:
    print(f"export-deepdive: needs PyTorch and efficientnet-pytorch ({e.name} missing): pip install -e '.[models]'",
          file=sys.stderr)
    return 1
  if args.checkpoint is not None and not args.checkpoint.is_file():
    print(f"export-deepdive: {args.checkpoint}: no such checkpoint file", file=sys.stderr)
    return 1
  try:
    net = load_network(args.checkpoint)
  except (RuntimeError, KeyError, ValueError, OSError, EOFError, pickle.UnpicklingError) as e:
    detail = str(e).splitlines()[0][:300] if str(e) else type(e).__name__
    print(f"export-deepdive: {args.checkpoint}: not an OP-Deepdive checkpoint: {detail}", file=sys.stderr)
    return 1
  args.out.parent.mkdir(parents=True, exist_ok=True)
  export_onnx(net, args.out, stand_in=args.checkpoint is None,
              weights=args.weights or (f"trained: {args.checkpoint}" if args.checkpoint else None))
  weights = f"weights from {args.checkpoint}" if args.checkpoint else "random weights (stand-in: no checkpoint given)"
  print(f"{args.out}: OP-Deepdive SequencePlanningNetwork, {weights}")
  return 0


def check(args: argparse.Namespace) -> int:
  import onnxruntime as ort

  from runtime.lib.model_contract import CONTRACTS, matches, session_io, weights_note
  from tools.lib.onnx_flops import estimate_flops
  opts = ort.SessionOptions()
  opts.intra_op_num_threads, opts.inter_op_num_threads, opts.log_severity_level = args.threads, 1, 3
  try:
    sess = ort.InferenceSession(str(args.file), opts, providers=["CPUExecutionProvider"])
  except Exception as e:  # onnxruntime's own exception types
    print(f"check: {args.file}: not a loadable ONNX model ({str(e).splitlines()[0][:200]})", file=sys.stderr)
    return 1
  ins, outs = session_io(sess)
  found = [c.name for c in CONTRACTS.values() if matches(sess, c)]
  meta = sess.get_modelmeta().custom_metadata_map
  print(f"file:      {args.file}")
  print(f"contract:  {', '.join(found) if found else 'none (matches neither supercombo-0.8 nor deepdive)'}")
  print(f"weights:   {weights_note(meta)}")
  print("inputs:    " + "  ".join(f"{n}{s}" for n, s in ins.items()))
  print("outputs:   " + "  ".join(f"{n}{s}" for n, s in outs.items()))
  print(f"compute:   {estimate_flops(args.file) / 1e9:.3f} GFLOPs (Conv/Gemm/MatMul/GRU)")
  feeds = {i.name: np.random.default_rng(0).standard_normal([d if isinstance(d, int) else 1 for d in i.shape])
           .astype(np.float32) for i in sess.get_inputs()}
  for _ in range(3):
    sess.run(None, feeds)
  times = []
  for _ in range(args.runs):
    t = time.perf_counter()
    sess.run(None, feeds)
    times.append((time.perf_counter() - t) * 1e3)
  print(f"latency:   p50 {np.median(times):.2f} ms, p99 {np.percentile(times, 99):.2f} ms "
        f"({args.threads} thread{'s' if args.threads > 1 else ''}, {args.runs} runs)")
  if found and args.against is not None:
    return against(args)
  return 0 if found else 2


def against(args: argparse.Namespace) -> int:
  from runtime.lib.model_contract import ContractError
  from tools.lib.cache import default_drive
  from tools.lib.quantize import compare
  try:
    r = compare(args.against, args.file, args.drive or default_drive(), runs=args.runs)
  except ContractError as e:
    print(f"check: {e}", file=sys.stderr)
    return 1
  print(f"against:   {args.against}: {r['fp32_ms']:.2f} ms there, {r['other_ms']:.2f} ms here: "
        f"{r['speedup']:.2f}x")
  print(f"error:     plan points p50 {r['plan_error_m']['p50']:.3f} m / max {r['plan_error_m']['max']:.3f} m; "
        f"probabilities p50 {r['prob_error']['p50']:.4f} / max {r['prob_error']['max']:.4f} ({r['frames']} frames)")
  return 0


def quantize(args: argparse.Namespace) -> int:
  from runtime.lib.model_contract import ContractError
  from tools.lib.cache import default_drive
  from tools.lib.quantize import quantize as quantize_model
  if not args.src.is_file():
    print(f"quantize: {args.src}: no such model file", file=sys.stderr)
    return 1
  try:
    contract = quantize_model(args.src, args.out, args.drive or default_drive(), args.frames)
  except ContractError as e:
    print(f"quantize: {e}", file=sys.stderr)
    return 1
  print(f"{args.out}: int8 {contract.name} ({args.out.stat().st_size / 1e6:.1f} MB), calibrated on {args.frames} frames;"
        f" compare: dualpilot models check {args.out} --against {args.src}")
  return 0
