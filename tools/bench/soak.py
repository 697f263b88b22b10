"""A soak: the realtime stack on a looping drive for a long while, figured window by window, and
whether any figure trends upward (a leak, a slow-down, a pile-up).

  python -m tools.bench.soak [--minutes 30] [--window 60] [--warmup 60] [--mode dual] [--drive D] [--out DIR]

The drive plays lap after lap (`dualpilot run --laps`), as one long drive. loggerd starts a new
segment each window (`--segment-seconds`): sealing a finished segment is a burst of its CPU, and
one seal in every window adds the same to each. Per window: frames,
each model's drops, the stack overhead p50/p99 (from the log), each process's resident memory,
open files and CPU (the manager's processStats), the frame-ring segments in shared memory, the
log written, and the machine's CPU steal and load (sampled here). A slower machine raises every
process's CPU for the same work, so each process's CPU is fitted against the other light
processes' in the same window. A least-squares line through each figure after the warm-up,
with its slope's 95% interval, says whether it rises, and its later half whether it still does;
exit status 1 when one does.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from msgs.visionipc import SHM_DIR
from runtime.manager import proc_usage
from runtime.process_config import MODEL_PROCS
from tools.bench.common import machine
from tools.bench.repeat import cpu_times, cpu_use
from tools.lib.argtypes import non_negative_float, positive_float
from tools.lib.trend import judge

SAMPLE_S = 5.0
# how much growth over the fitted windows matters, per kind of figure (in its unit)
TOLERANCE = {"dropped_pct": 1.0, "overhead_p50_ms": 1.0, "overhead_p99_ms": 2.0, "rss_mb": 2.0, "open_files": 0.5,
             "shm_segments": 0.5, "cpu_pct": 2.0, "steal_pct": 1.0}
LOG_TOLERANCE = 0.1  # the log written per window: a tenth of its median


class Sampler:
  """What the log cannot hold, sampled every SAMPLE_S on the run's (monotonic) clock: the frame
  ring's segments in shared memory, the log's bytes on disk, and this process's own memory and
  files (it runs the manager)."""

  def __init__(self, out: Path):
    self.out, self.samples = out, []
    self.stop = threading.Event()
    self.thread = threading.Thread(target=self.loop, daemon=True)

  def take(self) -> dict[str, Any]:
    log_bytes = 0
    for p in self.out.rglob("rlog*.zst"):  # not a seal's temporary file
      with contextlib.suppress(FileNotFoundError):  # a flush renamed it meanwhile
        log_bytes += p.stat().st_size
    _, memory, files = proc_usage(os.getpid())
    return {"t_ns": time.monotonic_ns(), "shm_segments": len(list(SHM_DIR.glob("dualpilot-*"))), "log_bytes": log_bytes,
            "manager_rss_mb": memory / 2**20, "manager_open_files": files, "cpu": cpu_times()}

  def loop(self) -> None:
    while not self.stop.wait(SAMPLE_S):
      self.samples.append(self.take())

  def __enter__(self) -> Sampler:
    self.thread.start()
    return self

  def __exit__(self, *exc: object) -> None:
    self.stop.set()
    self.thread.join()


def add_samples(windows: list[dict], samples: list[dict], width_ns: int) -> None:
  """Each window's share of the samples: the most segments seen, the log written in it, the
  manager's median memory and most files."""
  last_bytes = 0
  for w in windows:
    mine = [s for s in samples if w["start_ns"] <= s["t_ns"] < w["start_ns"] + width_ns]
    if not mine:
      continue
    w["shm_segments"] = max(s["shm_segments"] for s in mine)
    w["log_mb"] = (mine[-1]["log_bytes"] - last_bytes) / 2**20 if last_bytes else None
    last_bytes = mine[-1]["log_bytes"]
    w["rss_mb"]["manager"] = sorted(s["manager_rss_mb"] for s in mine)[len(mine) // 2]
    w["open_files"]["manager"] = max(s["manager_open_files"] for s in mine)
    if len(mine) > 1:  # the machine: CPU stolen by the hypervisor, and busy, over the window
      w.update(cpu_use(mine[0]["cpu"], mine[-1]["cpu"]))


def cpu_at_steady_speed(windows: list[dict]) -> dict[str, list[float]]:
  """Each process's CPU per window, as it would be at the machine's usual speed. A slower host
  raises every process's CPU for the same work, and the largest crosses a fixed tolerance first.
  So each window's figure is scaled by how much the other light processes took in it against
  their median over the windows. Their work is the same in every window; the models' is not
  (a model starved of CPU drops frames and takes less). A process whose own work grows still
  rises against the others. A process missing from a window is not fitted."""
  cpu = [w.get("cpu_pct", {}) for w in windows]
  out: dict[str, list[float]] = {}
  for name in dict.fromkeys(n for c in cpu for n in c):
    others = [sum(v for n, v in c.items() if n != name and n not in MODEL_PROCS) for c in cpu]
    if all(name in c for c in cpu) and min(others) > 0:
      usual = float(np.median(others))
      out[name] = [c[name] * usual / o for c, o in zip(cpu, others, strict=True)]
  return out


def series(windows: list[dict]) -> dict[str, tuple[list[float], float]]:
  """Every figure as one value per window, with the growth that matters for it."""
  out: dict[str, tuple[list[float], float]] = {}

  def add(name: str, values: list, tolerance: float) -> None:
    if values and all(v is not None for v in values):
      out[name] = (values, tolerance)

  for key in ("overhead_p50_ms", "overhead_p99_ms", "shm_segments", "steal_pct"):
    add(key, [w.get(key) for w in windows], TOLERANCE[key])
  for key in ("dropped_pct", "rss_mb", "open_files"):
    for name in dict.fromkeys(n for w in windows for n in w.get(key, {})):
      add(f"{key} {name}", [w.get(key, {}).get(name) for w in windows], TOLERANCE[key])
  for name, values in cpu_at_steady_speed(windows).items():
    add(f"cpu_pct {name}", values, TOLERANCE["cpu_pct"])
  logs = [w.get("log_mb") for w in windows]
  if logs and all(v is not None for v in logs):
    add("log_mb", logs, LOG_TOLERANCE * sorted(logs)[len(logs) // 2])
  return out


def trends(windows: list[dict], warmup_windows: int) -> dict[str, dict | None]:
  """Each figure's trend over the windows after the warm-up (tools/lib/trend.py's judge)."""
  fitted = windows[warmup_windows:]
  return {name: judge(values, tolerance) for name, (values, tolerance) in series(fitted).items()}


def soak(minutes: float, window_s: float, warmup_s: float, out: Path, mode: str = "dual", drive: Path | None = None,
         quiet: bool = False, run_args: tuple[str, ...] = ()) -> dict[str, Any]:
  """Run the soak (`run_args` go to `dualpilot run`) and figure it; the result as soak.json holds it."""
  from runtime.lib.drive_laps import lap_seconds, span
  from runtime.lib.route import open_drive
  from tools.lib.cache import default_drive
  from tools.lib.soak_windows import MARGIN_NS, windows
  from tools.run import add_arguments, run
  drive = drive or default_drive()
  times = open_drive(drive).frame_times
  lap_s = lap_seconds(times, *span(times, 0.0, None))
  laps = math.ceil((minutes * 60 + 2 * MARGIN_NS / 1e9) / lap_s)  # the last window needs its margin after it
  p = argparse.ArgumentParser()
  add_arguments(p)
  run_dir = out / "run"
  with Sampler(run_dir) as sampler:
    rc = run(p.parse_args(["--drive", str(drive), "--out", str(run_dir), "--mode", mode, "--laps", str(laps),
                           "--segment-seconds", str(window_s), "--no-report", *(["--quiet"] if quiet else []), *run_args]))
  found = list(windows(run_dir, window_s))
  add_samples(found, sampler.samples, int(window_s * 1e9))
  fitted = trends(found, math.ceil(warmup_s / window_s))
  rising = sorted(name for name, t in fitted.items() if t is not None and t["status"] == "rises")
  levelled = sorted(name for name, t in fitted.items() if t is not None and t["status"] == "levelled")
  return {"machine": machine(), "drive": str(drive), "mode": mode, "minutes": minutes, "window_s": window_s,
          "warmup_s": warmup_s, "laps": laps, "lap_s": lap_s, "run_rc": rc, "windows": found,
          "trends": fitted, "rising": rising, "levelled": levelled}


def describe(t: dict) -> str:
  late = f"; later half {t['late_slope']:+.3g} ({t['late_low']:+.3g} to {t['late_high']:+.3g})" if t["late_slope"] is not None else ""
  return f"{t['slope']:+.3g}/window (95% {t['low']:+.3g} to {t['high']:+.3g}){late}: {t['status']}"


def table(result: dict[str, Any]) -> str:
  w0 = result["windows"]
  names = list(dict.fromkeys(n for w in w0 for n in w["rss_mb"]))
  head = ["win", "frames", *(f"drop% {m}" for m in (w0[0]["dropped_pct"] if w0 else {})), "ovh p50", "ovh p99", "shm",
          "log MB", "steal%", "busy%", *(f"{n} MB/fd/cpu%" for n in names)]
  rows = [head]
  for i, w in enumerate(w0):
    cells = [str(i), str(w["frames"]), *(f"{v:.2f}" for v in w["dropped_pct"].values()),
             *(f"{w[k]:.1f}" if w[k] is not None else "-" for k in ("overhead_p50_ms", "overhead_p99_ms")),
             str(w.get("shm_segments", "-")), f"{w['log_mb']:.1f}" if w.get("log_mb") is not None else "-",
             *(f"{w[k]:.1f}" if k in w else "-" for k in ("steal_pct", "load_pct")),
             *(f"{w['rss_mb'].get(n, 0):.0f}/{w['open_files'].get(n, 0)}/{w['cpu_pct'].get(n, 0):.0f}" for n in names)]
    rows.append(cells)
  widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
  lines = ["  ".join(c.rjust(n) for c, n in zip(r, widths, strict=True)) for r in rows]
  lines.append("")
  for name, t in result["trends"].items():
    lines.append(f"{name:28s} " + (describe(t) if t else "too few windows to fit"))
  lines.append("verdict: " + ("rising: " + ", ".join(result["rising"]) if result["rising"] else "no figure trends upward"))
  if result["levelled"]:
    lines.append("rose, then levelled off (a high-water mark, not a leak): " + ", ".join(result["levelled"]))
  return "\n".join(lines)


def main() -> int:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--minutes", type=positive_float, default=30.0)
  ap.add_argument("--window", type=positive_float, default=60.0, help="s per window (one row, one point of each fit)")
  ap.add_argument("--warmup", type=non_negative_float, default=60.0, help="s of the start left out of the fits")
  ap.add_argument("--mode", default="dual")
  ap.add_argument("--drive", type=Path, default=None, help="the drive to loop (default: the bundled one)")
  ap.add_argument("--out", type=Path, default=Path("/tmp/dualpilot-soak"))
  args = ap.parse_args()
  result = soak(args.minutes, args.window, args.warmup, args.out, args.mode, args.drive)
  (args.out / "soak.json").write_text(json.dumps(result, indent=1))
  print(f"machine: {result['machine']}\ndrive: {result['drive']}, {result['laps']} laps of {result['lap_s']:.2f} s, "
        f"mode {result['mode']}")
  print(table(result))
  print(f"soak: figures in {args.out / 'soak.json'}", file=sys.stderr)
  return 1 if result["rising"] or result["run_rc"] else 0


if __name__ == "__main__":
  sys.exit(main())
