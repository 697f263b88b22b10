"""`dualpilot bench [--drive D] --repeat N [--mode dual,supercombo]`: the same realtime run N times
per mode, the modes alternating (so a slow spell of a shared machine hits both alike), each run's
CPU steal and load read from /proc/stat; then median / min / max across runs of frame loss,
same-frame merges, per-hop latency and stack overhead. A run whose steal exceeds --max-steal is
flagged and left out of the figures (all of them, if every run is flagged). BENCHMARKS.md's
whole-stack figures come from here.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from runtime.lib.merge import MODES
from tools.lib.argtypes import non_negative_float, positive_float, positive_int
from tools.lib.latency import HOPS
from tools.lib.run_report import Report

CPU_FIELDS = ("user", "nice", "system", "idle", "iowait", "irq", "softirq", "steal")


def add_arguments(p: argparse.ArgumentParser) -> None:
  p.add_argument("--drive", type=Path, default=None, help="the drive (default: the bundled one)")
  p.add_argument("--repeat", type=positive_int, default=5, help="runs per mode")
  p.add_argument("--mode", default="dual,supercombo", help="comma-separated modes, alternated run by run")
  p.add_argument("--seconds", type=positive_float, default=30.0, help="of the drive, per run")
  p.add_argument("--out", type=Path, default=Path("bench-runs"), help="folder for each run and bench.json")
  p.add_argument("--max-steal", type=non_negative_float, default=5.0, help="%% CPU steal above which a run is flagged")
  p.add_argument("--json", action="store_true")
  run_options = p.add_argument_group("passed to every `dualpilot run`")
  for flag in ("--supercombo", "--deepdive", "--schedule", "--model-ms", "--device", "--budget-by", "--can", "--car"):
    run_options.add_argument(flag, default=None)
  run_options.add_argument("--engage", action="store_true")


def cpu_times() -> dict[str, int]:
  """The machine's CPU time so far (/proc/stat's `cpu` line, in ticks)."""
  fields = Path("/proc/stat").read_text().splitlines()[0].split()[1:1 + len(CPU_FIELDS)]
  return dict(zip(CPU_FIELDS, map(int, fields), strict=True))


def cpu_use(before: dict[str, int], after: dict[str, int]) -> dict[str, float]:
  """Over an interval: % of CPU time stolen by the hypervisor, and % busy (neither idle nor stolen)."""
  d = {k: after[k] - before[k] for k in CPU_FIELDS}
  total = sum(d.values()) or 1
  return {"steal_pct": 100.0 * d["steal"] / total,
          "load_pct": 100.0 * (total - d["idle"] - d["iowait"] - d["steal"]) / total}


def schedule(modes: list[str], repeat: int) -> list[tuple[str, int]]:
  """(mode, repetition) in the order run: the modes alternate."""
  return [(mode, k) for k in range(repeat) for mode in modes]


def figures(report: Report, cpu: dict[str, float]) -> dict[str, Any]:
  """What one run contributes: the numbers compared across runs."""
  out: dict[str, Any] = {**cpu, "same_frame_pct": None, "stack_cpu_pct": report.stack_cpu_pct}
  if report.merge.same_frame_fraction is not None:
    out["same_frame_pct"] = 100.0 * report.merge.same_frame_fraction
  for name, p in report.processes.items():  # each process's share of a core while the drive played
    if p.cpu_percent is not None:
      out[f"cpu_{name}_pct"] = p.cpu_percent
  for name, m in report.models.items():
    out[f"{name}_dropped_pct"] = m.dropped_pct
    out[f"{name}_execution_p50_ms"] = m.execution_ms.p50 if m.execution_ms else None
  latencies = {**{h: report.latency_ms.get(h) for h in HOPS}, "stack_overhead": report.stack_overhead_ms,
               **{f"overhead_{s}": p for s, p in report.stack_overhead_stages_ms.items()}}
  for name, pc in latencies.items():
    out[f"{name}_p50_ms"], out[f"{name}_p99_ms"] = (pc.p50, pc.p99) if pc else (None, None)
  return out


def summarise(runs: list[dict], max_steal: float) -> dict[str, dict]:
  """Per mode, per figure: median, min, max over the runs not flagged for steal (over all of
  them when every run is flagged), with how many runs that is."""
  out = {}
  for mode in dict.fromkeys(r["mode"] for r in runs):
    mine = [r for r in runs if r["mode"] == mode]
    kept = [r for r in mine if r["figures"]["steal_pct"] <= max_steal] or mine
    keys = dict.fromkeys(k for r in kept for k in r["figures"])
    stats = {}
    for k in keys:
      v = np.array([r["figures"][k] for r in kept if r["figures"].get(k) is not None], np.float64)
      stats[k] = {"median": float(np.median(v)), "min": float(v.min()), "max": float(v.max())} if v.size else None
    out[mode] = {"runs": len(mine), "counted": len(kept), "flagged": [r["run"] for r in mine if r["flagged"]],
                 "figures": stats}
  return out


def summary_text(summary: dict, meta: dict) -> str:
  lines = [f"bench: {meta['drive']}, {meta['seconds']:g} s {meta.get('clock', 'realtime')} per run, {meta['machine']}"]
  for mode, s in summary.items():
    flagged = f"; flagged for steal > {meta['max_steal']:g}%: {', '.join(s['flagged'])}" if s["flagged"] else ""
    lines.append(f"\n{mode}: {s['counted']} of {s['runs']} runs counted{flagged}")
    lines.append(f"  {'':<34}{'median':>9}{'min':>9}{'max':>9}")
    for k, v in s["figures"].items():
      if v is not None:
        lines.append(f"  {k:<34}{v['median']:>9.2f}{v['min']:>9.2f}{v['max']:>9.2f}")
  return "\n".join(lines)


def run_args(args: argparse.Namespace, drive: Path | None, mode: str, out: Path) -> list[str]:
  a = ["--out", str(out), "--mode", mode, "--seconds", str(args.seconds), "--quiet"]
  if drive is not None:
    a += ["--drive", str(drive)]
  for name in ("supercombo", "deepdive", "schedule", "model_ms", "device", "budget_by", "can", "car"):
    if getattr(args, name) is not None:
      a += [f"--{name.replace('_', '-')}", str(getattr(args, name))]
  return a + (["--engage"] if args.engage else [])


def run(args: argparse.Namespace) -> int:
  from tools.bench.common import machine
  from tools.report import load
  from tools.run import add_arguments as run_arguments
  from tools.run import run as run_once
  modes = args.mode.split(",")
  if bad := [m for m in modes if m not in MODES]:
    print(f"bench: unknown mode {', '.join(bad)} (choose from {', '.join(MODES)})", file=sys.stderr)
    return 1
  runs = []
  for mode, k in schedule(modes, args.repeat):
    out = args.out / f"{mode}-{k}"
    p = argparse.ArgumentParser(prog="dualpilot run")
    run_arguments(p)
    before = cpu_times()
    rc = run_once(p.parse_args(run_args(args, args.drive, mode, out)))
    cpu = cpu_use(before, cpu_times())
    if rc:
      print(f"bench: run {out} failed (exit {rc}); its log and stderr are kept there", file=sys.stderr)
      return rc
    f = figures(load(out), cpu)
    runs.append({"mode": mode, "run": out.name, "flagged": cpu["steal_pct"] > args.max_steal, "figures": f})
    if not args.json:
      print(f"bench: {out.name}: steal {cpu['steal_pct']:.1f}%, load {cpu['load_pct']:.0f}%", file=sys.stderr)
  meta = {"drive": str(args.drive or "the bundled drive"), "seconds": args.seconds, "machine": machine(),
          "max_steal": args.max_steal, "repeat": args.repeat, "modes": modes}
  summary = summarise(runs, args.max_steal)
  args.out.mkdir(parents=True, exist_ok=True)
  (args.out / "bench.json").write_text(json.dumps({"meta": meta, "runs": runs, "summary": summary}, indent=1))
  print(json.dumps({"meta": meta, "summary": summary}, indent=1) if args.json else summary_text(summary, meta))
  return 0
