"""`dualpilot replay PROCESS LOG [--ref REF] [--update-ref REF]`: openpilot's process replay for one
dualpilot process. The real process runs alone in a bus namespace of its own, in lockstep; the
log's recorded inputs of that process are fed to it in their order, each answered before the
next goes (a handshake, not a pace); its outputs are compared, event by event and field by field,
with the log's own (or with a reference log's), apart from the fields that measure wall-clock
cost (msgs/services.py `timing`). Exit 1 on any difference, printing the first ones.

LOG is a lockstep run's folder (its run.json gives the car, mode and model latency) or a
reference log written by --update-ref.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zmq

from msgs.logreader import log_files, read_log
from msgs.messaging import NAMESPACE_ENV, drain_sock, sub_sock
from runtime.lib.daemon import ready_path
from runtime.process_config import PROCS, RunConfig
from tools.lib.logdiff import diff_events

REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Replayed:
  inputs: tuple[str, ...]
  outputs: tuple[str, ...]
  answered_by: str  # the output each `step` input is answered with, when the process has taken it
  step: str


PROCESSES = {
  "controlsd": Replayed(("roadCameraState", "modelV2", "can"),
                        ("carState", "carControl", "controlsState", "selfdriveState", "controlsTrace", "sendcan"),
                        answered_by="sendcan", step="can"),
  "planmerger": Replayed(("deepdivePlan", "modelV2Supercombo"), ("modelV2", "planProvenance"),
                         answered_by="planProvenance", step="modelV2Supercombo"),
}


def add_arguments(p: argparse.ArgumentParser) -> None:
  p.add_argument("process", choices=sorted(PROCESSES))
  p.add_argument("log", type=Path, help="a lockstep run's folder, or a reference log")
  p.add_argument("--ref", type=Path, default=None, help="compare with this reference log instead of LOG's own outputs")
  p.add_argument("--update-ref", type=Path, default=None, metavar="REF", help="write LOG's inputs and the replayed "
                 "outputs as the reference REF (and say what changed against the old one)")


def settings(log: Path) -> dict[str, Any]:
  """The run's configuration (run.json beside the log, or the one a reference keeps)."""
  for p in (log / "run.json", log.parent / "run.json", log / "replay.json"):
    if p.is_file():
      return json.loads(p.read_text())
  raise FileNotFoundError(f"{log}: no run.json or replay.json: replay needs a dualpilot run folder or a reference")


def process_args(process: str, settings: dict[str, Any]) -> list[str]:
  """The arguments the run gave the process (the process table's), in lockstep."""
  cfg = RunConfig.from_dict(settings)
  cfg.lockstep, cfg.wait_budget = True, cfg.wait_budget or 10.0
  return next(p for p in PROCS if p.name == process).args(cfg)


def run_process(process: str, cfg: dict[str, Any], inputs: list[Any], timeout: float = 30.0) -> dict[str, list[Any]]:
  """The real process fed `inputs` (recorded events, in order); its outputs by service."""
  spec = PROCESSES[process]
  ns = f"replay{uuid.uuid4().hex[:8]}"
  env = {**os.environ, NAMESPACE_ENV: ns}
  os.environ[NAMESPACE_ENV] = ns  # our sockets live in its namespace too
  from msgs.messaging import PubMaster
  outs = {s: sub_sock(s) for s in spec.outputs}
  pm = PubMaster(spec.inputs)
  proc = subprocess.Popen([sys.executable, "-m", f"runtime.{process}", *process_args(process, cfg)], cwd=REPO, env=env,
                          stderr=subprocess.PIPE, text=True)
  got: dict[str, list[Any]] = {s: [] for s in spec.outputs}
  try:
    deadline = time.monotonic() + timeout
    while not ready_path(process).exists() or not all(pm.has_subscriber(s) for s in spec.inputs):
      if proc.poll() is not None or time.monotonic() > deadline:
        raise RuntimeError(f"{process} did not start: {proc.stderr.read().strip()[-300:] if proc.poll() is not None else 'timeout'}")
      time.sleep(0.02)
    steps = 0
    for k, ev in enumerate(inputs):  # what happened at one time goes together, then its steps are awaited
      pm.send(ev.which(), ev.as_builder())
      steps += ev.which() == spec.step
      if k + 1 == len(inputs) or inputs[k + 1].logMonoTime != ev.logMonoTime:
        wait_for(outs, got, spec.answered_by, steps, proc, timeout)
    wait_for(outs, got, spec.answered_by, 0, proc, 0.0)  # one more drain: what was sent before the last answer
  finally:
    proc.terminate()
    proc.wait(10)
    pm.close()
    for sock in outs.values():
      sock.close()
  return got


def wait_for(outs: dict, got: dict[str, list[Any]], service: str, count: int, proc: subprocess.Popen, timeout: float) -> None:
  """Collect outputs until `service` has `count` events (or the time is up)."""
  deadline = time.monotonic() + timeout
  poller = zmq.Poller()
  for sock in outs.values():
    poller.register(sock, zmq.POLLIN)
  while True:
    for s, sock in outs.items():
      got[s] += drain_sock(sock, s)[0]
    if len(got[service]) >= count or time.monotonic() > deadline:
      return
    if proc.poll() is not None:
      raise RuntimeError(f"the replayed process exited ({proc.returncode}): {proc.stderr.read().strip()[-300:]}")
    poller.poll(10)


def replay(process: str, log: Path, ref: Path | None = None) -> tuple[list[str], dict[str, list[Any]], list[Any]]:
  """(differences, replayed outputs, the inputs fed)."""
  spec = PROCESSES[process]
  cfg = settings(log)
  events = list(read_log(log))
  inputs = [e for e in events if e.which() in spec.inputs]
  inputs.sort(key=lambda e: e.logMonoTime)  # stable: the log's order among equal times
  got = run_process(process, cfg, inputs)
  expected = [e for e in (read_log(ref) if ref is not None else events) if e.which() in spec.outputs]
  return diff_events(expected, [e for s in spec.outputs for e in got[s]]), got, inputs


def write_reference(ref: Path, cfg: dict[str, Any], inputs: list[Any], got: dict[str, list[Any]]) -> None:
  from runtime.loggerd import Logger
  if ref.exists():
    for p in log_files(ref):
      p.unlink()
  logger = Logger(ref, 3600.0)
  for ev in sorted(inputs + [e for evs in got.values() for e in evs], key=lambda e: e.logMonoTime):
    logger.write(ev.which(), ev.as_builder().to_bytes())
  logger.close()
  keep = ("car", "engage", "mode", "model_latency", "wait_budget", "lockstep_timeout")
  (ref / "replay.json").write_text(json.dumps({k: cfg[k] for k in keep if k in cfg}, indent=1))


def run(args: argparse.Namespace) -> int:
  old = args.update_ref if args.update_ref is not None and args.update_ref.exists() else None
  problems, got, inputs = replay(args.process, args.log, args.ref if args.update_ref is None else old)
  steps = sum(1 for e in inputs if e.which() == PROCESSES[args.process].step)
  if args.update_ref is not None:
    write_reference(args.update_ref, settings(args.log), inputs, got)
    changed = "" if old is None else "; changed against the old one:\n  " + "\n  ".join(problems) if problems else ", unchanged"
    print(f"replay {args.process}: {steps} steps written as the reference {args.update_ref}{changed}")
    return 0
  against = args.ref or args.log
  if problems:
    print(f"replay {args.process}: {steps} steps; the outputs differ from {against}:\n  " + "\n  ".join(problems))
    return 1
  print(f"replay {args.process}: {steps} steps, every output identical to {against}")
  return 0
