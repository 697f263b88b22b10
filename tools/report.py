"""`dualpilot report DIR [--json]` and `dualpilot compare DIR_A DIR_B`: frame loss and latency of a
run, rebuilt from its log alone.

Hops, per camera frame: its EOF -> modelV2Supercombo, -> deepdivePlan, -> merged modelV2 ->
the carControl that acted on it -> the sendcan of that same controlsd step -> that step's first
frame on the CAN bus (pandad's TX echo). Times are logMonoTime (CLOCK_MONOTONIC, ns) of each
message, and the echo's recvMonoTime.
"""
from __future__ import annotations

import argparse
import json
import sys
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from msgs.logreader import read_log
from msgs.services import SERVICES
from runtime.graph import MODEL_SERVICES
from runtime.process_config import MODEL_PROCS, MODELS
from tools.lib.argtypes import run_folder
from tools.lib.latency import HOPS, STAGES, frame_latencies, pct
from tools.lib.run_report import LoggedModel, MergeStats, ModelStats, Pct, ProcessStats, Report, ServiceRate, Timeline

HOP_LABELS = {"modelV2Supercombo": "EOF -> modelV2Supercombo", "deepdivePlan": "EOF -> deepdivePlan",
              "modelV2": "EOF -> merged modelV2", "carControl": "EOF -> carControl", "sendcan": "EOF -> sendcan",
              "canBus": "EOF -> on the CAN bus"}


def add_arguments(p: argparse.ArgumentParser) -> None:
  p.add_argument("dir", type=run_folder, help="a run's output folder, or one of its route's segment folders")
  p.add_argument("--json", action="store_true", help="print the report as JSON")


def add_compare_arguments(p: argparse.ArgumentParser) -> None:
  p.add_argument("a", type=Path)
  p.add_argument("b", type=Path)
  p.add_argument("--json", action="store_true")


def service_rates(events: dict[str, list], t_first: int, t_last: int, duration: float) -> dict[str, ServiceRate]:
  """Each service's count and rate over the drive (first frame to last), against the services
  table's; what came before and after the drive apart."""
  services = {}
  for name, svc in SERVICES.items():
    evs = [e for e in events[name] if t_first <= e.logMonoTime <= t_last]
    rate = (len(evs) - 1) / duration if len(evs) > 1 else 0.0
    services[name] = ServiceRate(len(evs), len(events[name]) - len(evs), rate, svc.frequency,
                                 rate / svc.frequency if svc.frequency else None)
  return services


def model_stats(events: dict[str, list], eof: dict[int, int]) -> tuple[dict[str, ModelStats], bool]:
  """Per model: frames processed and dropped, execution and preprocessing times; and whether any
  ran stand-in weights."""
  models = {}
  stand_in = False
  for name, services in MODEL_SERVICES.items():  # Supercombo's cost and weights travel in supercomboRun
    field, run_field = services.output, services.record
    outs, runs = [getattr(e, field) for e in events[field]], [getattr(e, run_field) for e in events[run_field]]
    if not outs:
      continue
    done = {o.frameId for o in outs}
    its_stand_in = any(r.standIn for r in runs)
    stand_in |= its_stand_in
    budget = max((r.executionBudget for r in runs), default=0.0)
    models[name] = ModelStats(frames_in=len(eof), processed=len(done & set(eof)), dropped=len(set(eof) - done),
                              dropped_pct=100.0 * len(set(eof) - done) / len(eof),
                              budget_ms=budget * 1e3 if budget else None,
                              weights=next((str(r.weights) for r in runs if getattr(r, "weights", "")), None),
                              execution_ms=Pct.read(pct(o.modelExecutionTime * 1e3 for o in outs)),
                              preprocess_ms=Pct.read(pct(r.preprocessTime * 1e3 for r in runs)), stand_in=its_stand_in)
  return models, stand_in


def alert_counts(events: dict[str, list], t_first: int, t_last: int) -> dict[str, dict[str, int]]:
  """Each alert controlsd raised: in how many of its steps (all of them, not only the top one),
  over the drive (first frame to last), and before and after it apart: controlsd runs before
  the first frame and after the last, when no plan or CAN can come yet."""
  out: dict[str, Counter] = {"drive": Counter(), "before": Counter(), "after": Counter()}
  for e in events["controlsTrace"]:
    when = "before" if e.logMonoTime < t_first else "after" if e.logMonoTime > t_last else "drive"
    out[when].update(e.controlsTrace.alerts)
  return {k: dict(v) for k, v in out.items()}


def engaged_share(events: dict[str, list], t_first: int, t_last: int) -> float | None:
  """The share of selfdriveState over the drive that was engaged."""
  states = [e.selfdriveState.enabled for e in events["selfdriveState"] if t_first <= e.logMonoTime <= t_last]
  return sum(states) / len(states) if states else None


def merge_stats(events: dict[str, list]) -> MergeStats:
  provenance = [e.planProvenance for e in events["planProvenance"]]
  sources = Counter(str(p.source) for p in provenance)
  paired = provenance and str(provenance[-1].mode) != "supercombo"  # one model: nothing to pair
  return MergeStats(len(events["modelV2"]), dict(sources),
                    sources.get("deepdiveSameFrame", 0) / len(provenance) if paired else None,
                    Pct.read(pct(p.planAgeNs / 1e6 for p in provenance)))


def process_stats(events: dict[str, list], t_first: int, t_last: int) -> dict[str, ProcessStats]:
  """Each process's exit code, CPU share of one core, restarts and hangs. The share is taken
  between two processStats: the first and the last sampled while the drive played, so that loading
  (imports, models, a video decoded ahead) does not count. Without two of those (a lockstep drive
  is on its own clock, a realtime one may be shorter than two samples) it is the first and last of
  the run, loading included; with a single sample, that sample over the drive's length."""
  processes: dict[str, dict[str, Any]] = {}
  if events["managerState"]:
    for p in events["managerState"][-1].managerState.processes:
      processes[p.name] = {"exit_code": p.exitCode}
  stats = events["processStats"]
  if stats:
    during = [e for e in stats if t_first <= e.logMonoTime <= t_last]
    first, last = (during[0], during[-1]) if len(during) >= 2 else (stats[0], stats[-1])
    if first is last:
      before, seconds = {}, max((t_last - t_first) / 1e9, 1e-9)
    else:
      before, seconds = {p.name: p.cpuSeconds for p in first.processStats.processes}, (last.logMonoTime - first.logMonoTime) / 1e9
    for p in last.processStats.processes:
      processes.setdefault(p.name, {}).update(cpu_percent=100.0 * (p.cpuSeconds - before.get(p.name, 0.0)) / seconds,
                                              restarts=p.restarts, hangs=p.hangs)
  return {name: ProcessStats(**p) for name, p in processes.items()}


def stack_cpu(processes: dict[str, ProcessStats]) -> float | None:
  """% of one core the processes other than the models took together (None without processStats)."""
  shares = [p.cpu_percent for name, p in processes.items() if name not in MODEL_PROCS and p.cpu_percent is not None]
  return sum(shares) if shares else None


def analyse(run_dir: Path) -> Report:
  events = defaultdict(list)
  damaged: list[str] = []
  for ev in read_log(run_dir, damaged=damaged):  # a run's log, or an openpilot route's segment folder
    events[ev.which()].append(ev)
  cam = events["roadCameraState"]
  if not cam:
    raise ValueError(f"{run_dir}: the log has no roadCameraState: the drive never played")
  t_first, t_last = cam[0].logMonoTime, cam[-1].logMonoTime
  duration = max((t_last - t_first) / 1e9, 1e-9)
  eof = {e.roadCameraState.frameId: e.roadCameraState.timestampEof for e in cam}

  services = service_rates(events, t_first, t_last, duration)
  models, stand_in = model_stats(events, eof)
  merge = merge_stats(events)
  latency = frame_latencies(events, eof)
  settings = run_settings(run_dir)
  logged = logged_model(settings.get("drive"), events["modelV2Supercombo"])
  processes = process_stats(events, t_first, t_last)
  provenance = [e.planProvenance for e in events["planProvenance"]]
  replay = events["cameraReplayState"][-1].cameraReplayState if events["cameraReplayState"] else None
  alerts = alert_counts(events, t_first, t_last)
  return Report(
    run=str(run_dir), duration_s=duration, frames=len(eof), stand_in_weights=stand_in, log_damage=damaged,
    mode=str(provenance[-1].mode) if provenance else None,
    lockstep=bool(replay.lockstep) if replay else None,
    schedule=str(replay.schedule) if replay and not replay.lockstep else None,
    device=settings.get("device") or None,
    alerts=alerts["drive"], alerts_outside_drive={"before": alerts["before"], "after": alerts["after"]},
    engaged_fraction=engaged_share(events, t_first, t_last),
    frames_skipped_undecodable=int(replay.framesSkipped) if replay else None,
    services=services, models=models, merge=merge, logged_model=logged,
    latency_ms={h: Pct.read(pct(v)) for h, v in latency.hops.items()},
    latency_missing={h: {why: n for why, n in m.items() if n} for h, m in latency.missing.items()},
    stack_overhead_ms=Pct.read(pct(latency.overhead)),
    stack_overhead_stages_ms={stage: Pct.read(pct(v)) for stage, v in latency.stages.items()},
    processes=processes, stack_cpu_pct=stack_cpu(processes),
    timeline=Timeline(eof, sorted({e.modelV2Supercombo.frameId for e in events["modelV2Supercombo"]}),
                      sorted({e.deepdivePlan.frameId for e in events["deepdivePlan"]}),
                      [(p.frameId, str(p.source)) for p in provenance], latency.hops))


def run_settings(run_dir: Path) -> dict:
  """The run's run.json (empty without one, e.g. for an openpilot route)."""
  try:
    settings = json.loads((run_dir / "run.json").read_text())
  except (OSError, ValueError):
    return {}
  return settings if isinstance(settings, dict) else {}


def logged_model(path: str | None, ours: list) -> LoggedModel | None:
  """When the run's drive (`path`) is an openpilot route that logged openpilot's own modelV2: per
  frame, how far our Supercombo's plan is from it (mean over the 33 points; lateral alone, and in
  3-D) — a process-replay check for whoever runs the route's own model file."""
  if path is None:
    return None
  from common.comma2k19 import DriveError
  from runtime.lib.route import open_drive
  try:
    drive = open_drive(path)
  except (DriveError, OSError, TypeError):  # the drive moved or is unreadable now: the report goes on
    return None
  if not drive.logged_plans:
    return None
  lateral, distance = [], []
  for e in ours:
    md = e.modelV2Supercombo
    k = md.frameId
    theirs = drive.logged_plans.get(int(drive.camera_frame_ids[k])) if k < len(drive.camera_frame_ids) else None
    if theirs is None or len(md.position.x) != 33:
      continue
    mine = np.stack([md.position.x, md.position.y, md.position.z], 1)
    lateral.append(float(np.abs(mine[:, 1] - theirs[:, 1]).mean()))
    distance.append(float(np.linalg.norm(mine - theirs, axis=1).mean()))
  return LoggedModel(len(distance), Pct.read(pct(lateral)), Pct.read(pct(distance)))


def _fmt_pct(p: Pct | None, unit: str = "ms") -> str:
  if not p:
    return "—"
  return f"p50 {p.p50:.1f} / p90 {p.p90:.1f} / p99 {p.p99:.1f} / max {p.max:.1f} {unit}"


def stand_in_note(r: Report) -> str:
  names = [name for name, m in r.models.items() if m.stand_in]
  if not names:  # a report from before the models said so one by one
    return "NOTE: stand-in weights (no trained model here): compute and timing are real, plans are not"
  whose = "its" if len(names) == 1 else "their"
  return (f"NOTE: stand-in weights for {' and '.join(names)} (untrained): compute and timing are real, "
          f"{whose} plans are not")


def summary_text(r: Report) -> str:
  lines = [f"run {r.run}: {r.frames} frames in {r.duration_s:.1f} s, mode {r.mode}, "
           f"{'lockstep' if r.lockstep else 'realtime'}" + (f", {r.schedule} schedule" if r.schedule else "")
           + (f", device {r.device}" if r.device else "")]
  if r.stand_in_weights:
    lines.append(stand_in_note(r))
  lines += [f"{name} weights: {m.weights}" for name, m in r.models.items() if m.weights]
  lines += [f"NOTE: log damaged, figures are of what was left: {line}" for line in r.log_damage]
  lines.append("")
  lines.append(f"{'model':<12}{'in':>7}{'processed':>11}{'dropped':>9}{'drop %':>8}   execution time")
  for name, m in r.models.items():
    lines.append(f"{name:<12}{m.frames_in:>7}{m.processed:>11}{m.dropped:>9}{m.dropped_pct:>8.2f}   "
                 f"{_fmt_pct(m.execution_ms)}" + (f"  (budget {m.budget_ms:.0f} ms)" if m.budget_ms else ""))
  mg = r.merge
  if mg.count:
    src = ", ".join(f"{k} {v}" for k, v in sorted(mg.sources.items()))
    if not mg.sources:  # an openpilot log: modelV2 without dualpilot's planProvenance
      lines.append(f"\nmodelV2: {mg.count} (no planProvenance: not merged by dualpilot)")
    elif mg.same_frame_fraction is None:
      lines.append(f"\nmerged plans: {mg.count} ({src}): one model, nothing paired")
    else:
      lines.append(f"\nmerged plans: {mg.count} ({src}); same frame as Supercombo: {100 * mg.same_frame_fraction:.1f}%")
  if r.engaged_fraction is not None:
    lines.append(f"\nengaged: {100 * r.engaged_fraction:.1f}% of the drive")
  lines.append("\nalerts over the drive (controlsd steps): " + (", ".join(f"{k} {v}" for k, v in sorted(r.alerts.items()))
                                                               or "none"))
  for when, label in (("before", "before the first frame"), ("after", "after the last frame")):
    if counts := r.alerts_outside_drive.get(when):
      lines.append(f"  {label}: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
  lg = r.logged_model
  if lg and lg.frames:
    lines.append(f"\nSupercombo vs the route's logged modelV2 ({lg.frames} frames): mean distance "
                 f"{_fmt_pct(lg.distance_m, 'm')}; lateral {_fmt_pct(lg.lateral_m, 'm')}")
  lines.append(f"\nlatency per hop (frames reaching it, of {r.frames}; why the others did not)")
  for h in HOPS:
    p = r.latency_ms.get(h)
    lines.append(f"  {HOP_LABELS[h]:<28}{p.n if p else 0:>5}  {_fmt_pct(p)}")
    for why, n in r.latency_missing.get(h, {}).items():
      lines.append(f"  {'':<28}{n:>5}  missing: {why}")
  lines.append(f"  {'stack overhead':<28}{_fmt_pct(r.stack_overhead_ms)}  (EOF -> CAN bus minus the frame's slower "
               "model execution)")
  for stage, p in r.stack_overhead_stages_ms.items():
    if p:
      lines.append(f"    {stage:<26}{_fmt_pct(p)}  ({STAGES[stage]})")
  lines.append("\nservices over the drive (count, rate / table; count outside it)")
  for name, sv in r.services.items():
    if sv.count:
      ratio = f"{100 * sv.rate_ratio:.0f}%" if sv.rate_ratio is not None else ""
      outside = f"  (+{sv.outside_drive} outside)" if sv.outside_drive else ""
      lines.append(f"  {name:<20}{sv.count:>7}{sv.rate_hz:>9.1f} Hz / {sv.expected_hz:g} Hz  {ratio}{outside}")
  if r.processes:
    lines.append("\nprocesses (CPU % of one core, restarts)")
    for name, pr in r.processes.items():
      if pr.cpu_percent is not None:  # an openpilot log has managerState without dualpilot's processStats
        lines.append(f"  {name:<20}{pr.cpu_percent:>6.1f}%  {pr.restarts}")
    if r.stack_cpu_pct is not None:
      lines.append(f"  {'the stack':<20}{r.stack_cpu_pct:>6.1f}%     (every process but the models)")
  return "\n".join(lines)


def plot(r: Report, out: Path) -> list[Path]:
  """latency.png and timeline.png, from the report's timeline (a report made from the log)."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  tl = r.timeline
  if tl is None:
    return []
  paths = []
  fig, ax = plt.subplots(figsize=(9, 4.5))
  for h in HOPS:
    v = np.sort(tl.latency[h])
    if len(v):
      ax.plot(v, np.linspace(0, 1, len(v)), label=f"{HOP_LABELS[h]} (p50 {np.median(v):.1f} ms)")
  ax.set_xlabel("ms after the camera frame's EOF")
  ax.set_ylabel("fraction of frames")
  ax.set_title("latency per hop (CDF)" + ("  [stand-in weights]" if r.stand_in_weights else ""))
  ax.grid(alpha=0.3)
  if ax.lines:
    ax.legend(fontsize=8, loc="lower right")
  fig.tight_layout()
  paths.append(out / "latency.png")
  fig.savefig(paths[-1], dpi=100)
  plt.close(fig)

  fig, ax = plt.subplots(figsize=(11, 3.2))
  frames = sorted(tl.eof)
  ax.scatter(frames, [3] * len(frames), s=4, c="gray", label="camera frame")
  ax.scatter(tl.supercombo, [2] * len(tl.supercombo), s=4, c="tab:blue", label="Supercombo ran")
  ax.scatter(tl.deepdive, [1] * len(tl.deepdive), s=4, c="tab:orange", label="OP-Deepdive ran")
  colors = {"deepdiveSameFrame": "tab:green", "deepdiveNewest": "gold", "supercomboFallback": "tab:red",
            "supercombo": "tab:blue", "noPlan": "black"}
  for src, color in colors.items():
    xs = [f for f, s in tl.merged if s == src]
    if xs:
      ax.scatter(xs, [0] * len(xs), s=4, c=color, label=f"merged: {src}")
  ax.set_yticks([0, 1, 2, 3], ["merged plan", "OP-Deepdive", "Supercombo", "camera"])
  ax.set_xlabel("frameId")
  ax.set_title("per-frame timeline")
  ax.legend(fontsize=7, ncol=4, loc="upper center", bbox_to_anchor=(0.5, -0.25))
  fig.tight_layout()
  paths.append(out / "timeline.png")
  fig.savefig(paths[-1], dpi=100)
  plt.close(fig)
  return paths


def write_report(run_dir: Path) -> Report | None:
  try:
    r = analyse(run_dir)
  except (ValueError, FileNotFoundError) as e:
    print(f"report: {e}", file=sys.stderr)
    return None
  (run_dir / "report.json").write_text(json.dumps(r.to_json(), indent=1))
  (run_dir / "report.txt").write_text(summary_text(r) + "\n")
  r.plots = [str(p) for p in plot(r, run_dir)]
  return r


def print_summary(r: Report | None) -> None:
  if r is not None:
    print(summary_text(r))


def run(args: argparse.Namespace) -> int:
  r = write_report(args.dir)
  if r is None:
    return 1
  print(json.dumps(r.to_json(), indent=1) if args.json else summary_text(r))
  return 0


def load(run_dir: Path) -> Report:
  """A run's report: its report.json, else made from its log."""
  p = run_dir / "report.json"
  return Report.from_json(json.loads(p.read_text())) if p.exists() else analyse(run_dir)


def compare_rows(a: Report, b: Report) -> list[tuple[str, str, str]]:
  def model(r: Report, name: str, key: str) -> str:
    m = r.models.get(name)
    if m is None:
      return "—"
    return f"{m.dropped_pct:.2f}%" if key == "drop" else _fmt_pct(m.execution_ms).split(" / max")[0]
  rows = [("mode", str(a.mode), str(b.mode)), ("schedule", str(a.schedule), str(b.schedule)),
          ("device", a.device or "—", b.device or "—"), ("frames", str(a.frames), str(b.frames))]
  for name in MODELS:
    rows.append((f"{name} frames dropped", model(a, name, "drop"), model(b, name, "drop")))
    rows.append((f"{name} execution", model(a, name, "exec"), model(b, name, "exec")))
  same = [f"{100 * r.merge.same_frame_fraction:.1f}%" if r.merge.same_frame_fraction is not None else "—" for r in (a, b)]
  rows.append(("merged from the same frame", *same))
  rows.append(("merged plan age", *(_fmt_pct(r.merge.plan_age_ms).split(" / max")[0] for r in (a, b))))
  for h in HOPS:
    rows.append((HOP_LABELS[h], *(_fmt_pct(r.latency_ms.get(h)).split(" / max")[0] for r in (a, b))))
  rows.append(("stack overhead", *(_fmt_pct(r.stack_overhead_ms).split(" / max")[0] for r in (a, b))))
  for name in sorted(set(a.processes) | set(b.processes)):
    cpu = [r.processes[name].cpu_percent if name in r.processes else None for r in (a, b)]
    rows.append((f"CPU {name}", *(f"{c:.0f}%" if c is not None else "—" for c in cpu)))
  return rows


def compare_text(a: Report, b: Report) -> str:
  rows = compare_rows(a, b)
  w = max(len(r[0]) for r in rows) + 2
  wa = max(len(r[1]) for r in rows) + 3
  head = f"{'':<{w}}{'A: ' + Path(a.run).name:<{wa}}B: {Path(b.run).name}"
  note = "\n(stand-in weights)" if a.stand_in_weights or b.stand_in_weights else ""
  return head + "\n" + "\n".join(f"{k:<{w}}{x:<{wa}}{y}" for k, x, y in rows) + note


def run_compare(args: argparse.Namespace) -> int:
  try:
    a, b = load(args.a), load(args.b)
  except (ValueError, FileNotFoundError) as e:
    print(f"compare: {e}", file=sys.stderr)
    return 1
  print(json.dumps({"a": a.to_json(), "b": b.to_json()}, indent=1) if args.json else compare_text(a, b))
  return 0
