"""`dualpilot batch DRIVE_OR_FOLDER... --out DIR`: every segment found, each a full stack run as a
Ray task (lockstep by default), then its report and eval; DIR/batch.json and batch.txt pool them.

Ray (the `batch` extra) runs the tasks: a local Ray started and stopped by the command, or a
cluster with --address. Tasks read drives and models by path, so on a cluster every node must see
the same paths (a shared filesystem). Each segment's run lives in DIR/segments/<name>/: its log,
report, eval.json and result.json; --resume skips segments whose result.json says ok.
"""
from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path

from common.comma2k19 import DriveError, Segment
from tools.lib.argtypes import positive_float, positive_int
from tools.lib.batch_summary import summarise, summary_text

RESULT = "result.json"
CANCEL_WAIT_S = 30.0  # for cancelled tasks to stop their stacks


def add_arguments(p: argparse.ArgumentParser) -> None:
  p.add_argument("drives", type=Path, nargs="+", help="segments, or folders holding them (comma2k19's Chunk_N/route/segment)")
  p.add_argument("--out", type=Path, required=True)
  p.add_argument("--mode", default="dual", help="comma-separated modes: dual,supercombo,deepdive")
  p.add_argument("--workers", type=positive_int, default=2, help="tasks at once (local Ray: CPUs it may use)")
  p.add_argument("--address", default=None, help="a Ray cluster (auto or HOST:PORT); default: a local Ray of this command")
  timing = p.add_mutually_exclusive_group()
  timing.add_argument("--lockstep", action="store_true", default=True, help="deterministic, no frame lost (default)")
  timing.add_argument("--realtime", action="store_true", help="the drive's own pace (one task per two CPUs)")
  p.add_argument("--supercombo", type=Path, default=None)
  p.add_argument("--deepdive", type=Path, default=None)
  p.add_argument("--seconds", type=positive_float, default=None, help="s of each segment")
  p.add_argument("--resume", action="store_true", help="skip segments whose results are complete")
  p.add_argument("--quiet", action="store_true")


def find_segments(paths: list[Path]) -> list[Path]:
  """Every folder with global_pose/frame_times under the given paths, in order, once."""
  found: list[Path] = []
  for p in paths:
    if not p.exists():
      raise DriveError(f"{p}: no such segment or folder")
    if (p / "global_pose" / "frame_times").exists():
      found.append(p)
      continue
    found += sorted(d.parent.parent for d in p.rglob("global_pose/frame_times"))
  unique = list(dict.fromkeys(found))
  if not unique:
    raise DriveError(f"{', '.join(map(str, paths))}: no segments (folders with global_pose/frame_times)")
  return unique


def segment_name(seg: Path) -> str:
  """route|segment style names stay readable and unique: the last three path parts."""
  return "__".join(seg.parts[-3:]).replace("|", "_")


def run_segment(seg: str, out: str, mode: str, lockstep: bool, supercombo: str | None, deepdive: str | None,
                seconds: float | None) -> dict:
  """One segment, one mode: the whole stack, its report and eval. Never raises: a failure is a
  result with its one-line reason."""
  from runtime.manager import Manager
  from tools.eval import evaluate
  from tools.report import write_report
  from tools.run import add_arguments as run_arguments
  from tools.run import choose_can, resolve
  out_dir = Path(out)
  entry = {"segment": seg, "mode": mode, "status": "failed", "reason": ""}
  try:
    p = argparse.ArgumentParser()
    run_arguments(p)
    argv = ["--drive", seg, "--out", out, "--mode", mode, "--quiet", *(["--lockstep"] if lockstep else [])]
    argv += ["--supercombo", supercombo] if supercombo else []
    argv += ["--deepdive", deepdive] if deepdive else []
    argv += ["--seconds", str(seconds)] if seconds else []
    cfg = resolve(p.parse_args(argv))
    choose_can(cfg, "log", Segment(seg).has_can())  # CAN from the log: a batch task joins no bus of its own
    manager = Manager(cfg, quiet=True)
    rc = manager.run()
    if rc != 0:
      raise RuntimeError(manager.failure or f"the run ended with exit code {rc}")
    report = write_report(out_dir)
    if report is None:
      raise RuntimeError("the run logged no frames")
    r = report.to_json()  # the results hold its figures as report.json has them
    ev = evaluate(out_dir, Path(seg))
    (out_dir / "eval.json").write_text(json.dumps(ev, indent=1))
    entry.update(status="ok", frames=r["frames"], models={m: {"dropped_pct": v["dropped_pct"],
                                                            "execution_ms": v["execution_ms"]}
                                                          for m, v in r["models"].items()},
                 latency_ms=r["latency_ms"], eval={"frames_with_truth": ev["frames_with_truth"], "sources": ev["sources"]})
  except Exception as e:  # one failing segment never stops the batch
    entry["reason"] = (str(e).strip().splitlines() or [type(e).__name__])[0][:300]
  out_dir.mkdir(parents=True, exist_ok=True)
  (out_dir / RESULT).write_text(json.dumps(entry, indent=1))
  return entry


def plan_jobs(args: argparse.Namespace, segments: list[Path], modes: list[str]) -> tuple[list[tuple[str, str, str]], list[dict]]:
  """(segment, out folder, mode) of each run to do, and the results --resume already has."""
  jobs, results = [], []
  for seg in segments:
    for mode in modes:
      out = args.out / "segments" / segment_name(seg) / mode
      done = out / RESULT
      if args.resume and done.exists() and json.loads(done.read_text()).get("status") == "ok":
        results.append(json.loads(done.read_text()))
        continue
      jobs.append((str(seg), str(out), mode))
  return jobs, results


def start_ray(args: argparse.Namespace, lockstep: bool) -> None:
  import ray
  quiet_ray = {"log_to_driver": False, "logging_level": logging.ERROR}
  if args.address:
    ray.init(address=args.address, **quiet_ray)
  else:
    ray.init(num_cpus=args.workers * (2 if not lockstep else 1), include_dashboard=False, object_store_memory=100 << 20,
             **quiet_ray)


def gather(pending: dict, results: list[dict], stop: dict, workers: int, say: Callable[[str], None]) -> None:
  """Each task's result as it ends, with progress; on a signal, the rest cancelled."""
  import ray
  t0, total = time.monotonic(), len(pending)
  while pending and not stop["signal"]:
    ready, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
    for ref in ready:
      pending.pop(ref)
      results.append(ray.get(ref))
      done = total - len(pending)
      failed = sum(r["status"] != "ok" for r in results)
      eta = (time.monotonic() - t0) / done * len(pending)
      say(f"{done}/{total} done ({failed} failed), {min(len(pending), workers)} running, ETA {eta:.0f} s")
  if stop["signal"]:
    say(f"{signal.Signals(stop['signal']).name}: stopping {len(pending)} tasks")
    for ref in pending:
      ray.cancel(ref)  # a KeyboardInterrupt in the task: its manager stops its stack and cleans up
    ray.wait(list(pending), num_returns=len(pending), timeout=CANCEL_WAIT_S)


def write_summary(args: argparse.Namespace, results: list[dict]) -> None:
  summary = summarise(results)
  args.out.mkdir(parents=True, exist_ok=True)
  (args.out / "batch.json").write_text(json.dumps({"segments": results, "summary": summary}, indent=1))
  text = summary_text(results, summary)
  (args.out / "batch.txt").write_text(text + "\n")
  plot(results, args.out / "batch.png")
  if not args.quiet:
    print(text)


def run(args: argparse.Namespace) -> int:
  try:
    import ray
  except ImportError:
    print("batch: needs Ray: pip install -e '.[batch]'", file=sys.stderr)
    return 1
  segments = find_segments(args.drives)
  modes = [m for m in args.mode.split(",") if m]
  lockstep = not args.realtime
  jobs, results = plan_jobs(args, segments, modes)
  say = (lambda *_: None) if args.quiet else (lambda msg: print(f"batch: {msg}", file=sys.stderr, flush=True))
  say(f"{len(segments)} segments x {len(modes)} modes: {len(jobs)} to run, {len(results)} already done")
  stop = {"signal": 0}
  start_ray(args, lockstep)
  # after ray.init, which installs handlers of its own: a signal stops the batch cleanly
  previous = {s: signal.signal(s, lambda n, _f: stop.update(signal=n)) for s in (signal.SIGINT, signal.SIGTERM)}
  try:
    task = ray.remote(num_cpus=1 if lockstep else 2, max_retries=0)(run_segment)
    pending = {task.remote(seg, out, mode, lockstep, _str(args.supercombo), _str(args.deepdive), args.seconds): seg
               for seg, out, mode in jobs}
    gather(pending, results, stop, args.workers, say)
  finally:
    ray.shutdown()  # ends the workers; a stack still alive gets the parent-death signal
    for s, h in previous.items():
      signal.signal(s, h)
  if stop["signal"]:
    return 128 + stop["signal"]
  write_summary(args, results)
  return 0 if all(r["status"] == "ok" for r in results) else 2


def plot(results: list[dict], path: Path) -> None:
  """Per-run distributions: each model's frame loss and median execution time, each hop's p99."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  ok = [r for r in results if r["status"] == "ok"]
  fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
  for m in sorted({m for r in ok for m in r["models"]}):
    axes[0].hist([r["models"][m]["dropped_pct"] for r in ok if m in r["models"]], bins=20, alpha=0.6, label=m)
    axes[1].hist([r["models"][m]["execution_ms"]["p50"] for r in ok if m in r["models"] and r["models"][m]["execution_ms"]],
                 bins=20, alpha=0.6, label=m)
  for hop in sorted({h for r in ok for h in r["latency_ms"]}):
    values = [r["latency_ms"][hop]["p99"] for r in ok if r["latency_ms"].get(hop)]
    if values:
      axes[2].hist(values, bins=20, alpha=0.5, label=hop)
  for ax, title in zip(axes, ("frames dropped per run (%)", "median execution per run (ms)", "p99 latency per run (ms)"),
                       strict=True):
    ax.set_title(title, fontsize=10)
    ax.set_ylabel("runs")
    if ax.get_legend_handles_labels()[0]:
      ax.legend(fontsize=7)
  fig.tight_layout()
  fig.savefig(path, dpi=90)
  plt.close(fig)


def _str(p: Path | None) -> str | None:
  return str(p) if p is not None else None
