"""A long run's log, figured window by window (a soak, tools/bench/soak.py): frames, the car's CAN
frames received, each model's drops, the stack overhead, and each process's memory and open files.

The log is read once, in order, keeping only the window being figured and a margin either side:
a frame's answers come after it, and loggerd writes events nearly, not exactly, in time order.
Memory stays that of one window, whatever the run's length.
"""
from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from common.can import ECHO_BUS
from msgs.logreader import read_log
from runtime.process_config import MODEL_PROCS, PROCS
from tools.lib.latency import DROPPED, frame_latencies

MARGIN_NS = 2_000_000_000  # a frame's answers and the echo of its command come well within this
# each model (RunConfig's name for it) by the output its daemon publishes, from the process table
MODEL_OUTPUTS = {pc.name.removeprefix("modeld_"): pc.publishes for pc in PROCS if pc.name in MODEL_PROCS}
SERVICES = ("roadCameraState", "modelV2Supercombo", "deepdivePlan", "modelV2", "controlsTrace", "sendcan", "can",
            "canRecvTimes", "processStats")


def figures(events: dict[str, list], start: int, end: int) -> dict[str, Any]:
  """The figures of the frames whose EOF falls in [start, end), from events that reach a margin
  past both ends."""
  eof = {e.roadCameraState.frameId: e.roadCameraState.timestampEof for e in events["roadCameraState"]
         if start <= e.roadCameraState.timestampEof < end}
  latency = frame_latencies(events, eof)
  overhead = np.asarray(latency.overhead) if latency.overhead else None
  stats = [(e.logMonoTime, e.processStats) for e in events["processStats"] if start <= e.logMonoTime < end]
  memory: dict[str, list[int]] = defaultdict(list)
  files: dict[str, list[int]] = defaultdict(list)
  for _, s in stats:
    for p in s.processes:
      memory[p.name].append(p.memoryBytes)
      files[p.name].append(p.openFiles)
  cpu = {}
  if len(stats) > 1:  # each process's share of a core over the window, from its CPU seconds
    (t0, first), (t1, last) = stats[0], stats[-1]
    before = {p.name: p.cpuSeconds for p in first.processes}
    cpu = {p.name: 100.0 * (p.cpuSeconds - before[p.name]) / ((t1 - t0) / 1e9) for p in last.processes if p.name in before}
  car_can = sum(1 for e in events["can"] if start <= e.logMonoTime < end for f in e.can if f.src < ECHO_BUS)
  return {
    "frames": len(eof),
    "can_frames": car_can,
    "dropped_pct": {model: 100.0 * latency.missing[hop][DROPPED] / len(eof) if eof else None
                    for model, hop in MODEL_OUTPUTS.items() if events[hop]},
    "overhead_p50_ms": float(np.percentile(overhead, 50)) if overhead is not None else None,
    "overhead_p99_ms": float(np.percentile(overhead, 99)) if overhead is not None else None,
    "rss_mb": {name: float(np.median(v)) / 2**20 for name, v in memory.items()},
    "open_files": {name: max(v) for name, v in files.items()},
    "cpu_pct": cpu,
  }


def windows(run_dir: Path, window_s: float) -> Iterator[dict[str, Any]]:
  """The figures of each whole window of the drive, from its first frame on (a last part window
  is left out), with its start in ns on the run's clock."""
  width = int(window_s * 1e9)
  events: dict[str, list] = defaultdict(list)
  start = None
  for ev in read_log(run_dir, services=SERVICES):
    t = ev.logMonoTime
    if start is None and ev.which() == "roadCameraState":
      start = ev.roadCameraState.timestampEof
    events[ev.which()].append(ev)
    while start is not None and t > start + width + MARGIN_NS:
      yield {"start_ns": start, **figures(events, start, start + width)}
      start += width
      for name, evs in events.items():  # what no later window needs
        events[name] = [e for e in evs if e.logMonoTime >= start - MARGIN_NS]
