"""`dualpilot eval DIR --drive SEG [--json]`: the paper's imitation and comfort metrics for each plan
source of a run (Supercombo's own plan, OP-Deepdive's, the merged one) against the human
trajectory of the drive (global_pose). Formulas: tools/lib/metrics.py."""
from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from common.comma2k19 import DriveError, Segment, paper_future_trajectory
from msgs.logreader import read_log
from runtime.graph import MODEL_SERVICES
from tools.lib.argtypes import run_folder
from tools.lib.metrics import (
  AP_THRESHOLDS,
  RANGES,
  comfort,
  imitation,
  imitation_paper,
  mean_displacement,
  plan_distance,
  range_name,
  straight_ahead,
)

SOURCES = {**{name: m.output for name, m in MODEL_SERVICES.items()}, "merged": "modelV2"}
WEIGHTS_SAID_ON = {m.record: name for name, m in MODEL_SERVICES.items()}  # the service with each one's standIn flag


def add_arguments(p: argparse.ArgumentParser) -> None:
  p.add_argument("dir", type=run_folder, help="a run's output folder, or one of its route's segment folders")
  p.add_argument("--drive", type=Path, required=True, help="the segment the run replayed")
  p.add_argument("--paper", action="store_true", help="also compute imitation as the OP-Deepdive repo does (per-frame "
                 "means, then over frames; its label times; AP strictly below d), next to the exact default")
  p.add_argument("--json", action="store_true")


def plan_points(ev) -> np.ndarray | None:
  which = ev.which()
  if which == "deepdivePlan":
    dp = ev.deepdivePlan
    if len(dp.trajectories) <= dp.bestIndex:
      return None
    best = dp.trajectories[dp.bestIndex]
    pts = np.stack([best.x, best.y, best.z], axis=1)
  else:
    md = getattr(ev, which)
    if len(md.position.x) != 33:
      return None
    pts = np.stack([md.position.x, md.position.y, md.position.z], axis=1)
  return pts if pts.shape == (33, 3) and np.isfinite(pts).all() else None


def collect(run_dir: Path) -> tuple[dict[str, dict[int, np.ndarray]], set[str], str]:
  """Plans by source and frameId, the models that ran stand-in weights, and where OP-Deepdive's
  weights came from (as its model file says)."""
  plans: dict[str, dict[int, np.ndarray]] = defaultdict(dict)
  wanted = {v: k for k, v in SOURCES.items()}
  stand_in: set[str] = set()
  weights = ""
  for ev in read_log(run_dir, services=set(wanted) | set(WEIGHTS_SAID_ON)):
    msg = getattr(ev, ev.which())
    if ev.which() in WEIGHTS_SAID_ON and msg.standIn:
      stand_in.add(WEIGHTS_SAID_ON[ev.which()])
    if ev.which() == "deepdivePlan":
      weights = weights or str(msg.weights)
    if ev.which() not in wanted:
      continue
    pts = plan_points(ev)
    if pts is not None:
      plans[wanted[ev.which()]][msg.frameId] = pts
  return plans, stand_in, weights


METHODS = {
  "imitation": "exact: points pooled over every frame; labels at the drive's true timestamps; AP within d",
  "imitation_paper": "the OP-Deepdive repo's: per-frame means, then the mean over frames; labels on its "
                     "linspace(0, 10, 200) time axis (200 frames ahead); AP strictly below d",
}


def evaluate(run_dir: Path, drive: Path, paper: bool = False) -> dict:
  seg = Segment(drive)
  plans, stand_in, weights = collect(run_dir)
  frame_ids = {fid for fids in plans.values() for fid in fids if fid < seg.num_pose_frames}
  truth = {}
  for fid in frame_ids:
    gt, valid = seg.ground_truth(fid)
    if valid:
      truth[fid] = gt
  paper_truth = {}
  if paper:
    for fid in frame_ids:
      if (gt := paper_future_trajectory(seg.positions, seg.orientations, fid)) is not None:
        paper_truth[fid] = gt
  out = {"run": str(run_dir), "drive": str(drive), "frames_with_truth": len(truth), "stand_in_weights": bool(stand_in),
         "stand_in_models": sorted(stand_in),
         "deepdive_weights": weights or None, "methods": {k: v for k, v in METHODS.items() if paper or k == "imitation"}, "sources": {}}
  for name in SOURCES:
    fids = sorted(f for f in plans.get(name, {}) if f in truth)
    p = np.array([plans[name][f] for f in fids]).reshape(-1, 33, 3)
    t = np.array([truth[f] for f in fids]).reshape(-1, 33, 3)
    out["sources"][name] = {"frames": len(fids), "de_mean": mean_displacement(p, t),
                            "straight_de_mean": mean_displacement(straight_ahead(t), t),
                            "imitation": imitation(p, t) if len(fids) else None, "comfort": comfort(p)}
    if paper:
      pf = sorted(f for f in plans.get(name, {}) if f in paper_truth)
      out["sources"][name]["imitation_paper"] = imitation_paper(
        np.array([plans[name][f] for f in pf]), np.array([paper_truth[f] for f in pf])) if pf else None
  out["human_comfort"] = comfort(np.array(list(truth.values())).reshape(-1, 33, 3))
  common = sorted(set(plans.get("supercombo", {})) & set(plans.get("deepdive", {})))
  out["supercombo_vs_deepdive"] = {"frames": len(common), **plan_distance(
    np.array([plans["supercombo"][f] for f in common]).reshape(-1, 33, 3),
    np.array([plans["deepdive"][f] for f in common]).reshape(-1, 33, 3))}
  return out


def _f(v: float | None, fmt: str = "{:.2f}") -> str:
  return "—" if v is None else fmt.format(v)


def tables(r: dict) -> str:
  ranges = [range_name(lo, hi) for lo, hi in RANGES]
  lines = [f"eval {r['run']} against {r['drive']} ({r['frames_with_truth']} frames with 10 s of human trajectory)"]
  if r["stand_in_weights"]:
    names = " and ".join(r.get("stand_in_models") or ["some models"])
    lines.append(f"NOTE: stand-in weights for {names}: those plans come from untrained models; their metrics show the pipeline works")
  if r.get("deepdive_weights"):
    lines.append(f"OP-Deepdive weights: {r['deepdive_weights']}")
  lines.append("")
  for method, about in r["methods"].items():
    lines.append(f"{method}: {about}")
    for metric, label in [("de", "D.E. (m)"), ("de_x", "D.E.x (m)"), ("de_y", "D.E.y (m)"),
                          *[(f"ap@{d:g}", f"AP@{d:g}m") for d in AP_THRESHOLDS]]:
      lines.append(f"{label:<12}" + "".join(f"{rg + ' m':>10}" for rg in ranges))
      for name, s in r["sources"].items():
        im = s.get(method) or {}
        lines.append(f"  {name:<10}" + "".join(f"{_f(im.get(rg, {}).get(metric)):>10}" for rg in ranges))
      lines.append("")
  lines.append(f"{'comfort':<12}{'jerk mean':>11}{'jerk max':>10}{'lat.acc mean':>14}{'lat.acc max':>13}   (m/s^3, m/s^2)")
  rows = [(n, s["comfort"]) for n, s in r["sources"].items()] + [("human", r["human_comfort"])]
  for name, c in rows:
    lines.append(f"  {name:<10}{_f(c['jerk_mean']):>11}{_f(c['jerk_max']):>10}{_f(c['lat_accel_mean']):>14}"
                 f"{_f(c['lat_accel_max']):>13}")
  lines.append("\nmean D.E. over every point, against a straight-ahead constant-speed path of the same frames:")
  for name, s in r["sources"].items():
    lines.append(f"  {name:<10}{_f(s.get('de_mean')):>8} m   straight ahead {_f(s.get('straight_de_mean'))} m")
  d = r["supercombo_vs_deepdive"]
  lines.append(f"\nSupercombo vs OP-Deepdive plan distance over {d['frames']} frames: mean {_f(d.get('mean'))} m"
               + "".join(f", {k.removeprefix('at_')} {_f(v)}" for k, v in d.items() if k.startswith("at_")))
  return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
  try:
    r = evaluate(args.dir, args.drive, args.paper)
  except (DriveError, FileNotFoundError) as e:
    print(f"eval: {e}", file=sys.stderr)
    return 1
  (args.dir / "eval.json").write_text(json.dumps(r, indent=1))
  print(json.dumps(r, indent=1) if args.json else tables(r))
  return 0
