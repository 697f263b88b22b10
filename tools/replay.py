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
import shutil
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.frames import DriveError
from common.paths import DONGLE_ID, route_segments
from common.waiting import wait_until
from msgs.logreader import log_files, read_log
from msgs.messaging import NAMESPACE_ENV, drain_sock, poller, sub_sock
from msgs.visionipc import remove_namespace
from runtime import graph
from runtime.graph import Ports
from runtime.lib.daemon import ready_path
from runtime.process_config import PROCS, RunConfig
from tools.lib.argtypes import run_folder
from tools.lib.logdiff import diff_events

REPO = Path(__file__).resolve().parents[1]
TAIL_S = 2.0  # how long the other outputs of the last step may trail its answer
REFERENCE_ROUTE = f"{DONGLE_ID}|2000-01-01--00-00-00"  # a fixed name: re-recording a reference keeps its path
MODEL_TOL = 1e-4  # onnxruntime's kernels round differently on other CPUs (vector widths): not a change


@dataclass(frozen=True)
class Replayed:
  ports: Ports  # the process's own, in lockstep (runtime/graph.py)
  answered_by: str  # the output each `step` input is answered with (its last), when the process has taken it
  step: str
  model: str | None = None  # a model daemon: its RunConfig model field; it reads the drive's frames
  tol: float = 0.0  # floats this close are equal

  @property
  def inputs(self) -> tuple[str, ...]:
    return self.ports.inputs

  @property
  def outputs(self) -> tuple[str, ...]:
    return self.ports.outputs


PROCESSES = {
  "controlsd": Replayed(graph.controlsd(lockstep=True), answered_by="sendcan", step="can"),
  "planmerger": Replayed(graph.planmerger(), answered_by="planProvenance", step="modelV2Supercombo"),
  # the frames themselves are not in a log: the replay decodes the drive's video into the frame
  # ring as camerad did, frame by frame before each announcement
  "modeld_supercombo": Replayed(graph.modeld_supercombo(), answered_by="cameraOdometry", step="roadCameraBuffer",
                                model="supercombo", tol=MODEL_TOL),
  "modeld_deepdive": Replayed(graph.modeld_deepdive(), answered_by="deepdivePlan", step="roadCameraBuffer",
                              model="deepdive", tol=MODEL_TOL),
}


def add_arguments(p: argparse.ArgumentParser) -> None:
  p.add_argument("process", choices=sorted(PROCESSES))
  p.add_argument("log", type=run_folder, help="a lockstep run's folder (or its route's segment folder), or a reference log")
  p.add_argument("--drive", type=Path, default=None, help="model daemons: the drive whose video gives the frames "
                 "(default: the run's)")
  p.add_argument("--model", type=Path, default=None, help="model daemons: the ONNX file (default: the run's)")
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
  cfg.lockstep = True
  return next(p for p in PROCS if p.name == process).args(cfg)


class FrameFeed:
  """The drive's frames into a frame ring of the replay's own, in the order they are announced:
  each recorded announcement is re-sent naming the buffer the frame is in now."""

  def __init__(self, drive: Path):
    from msgs.visionipc import VisionIpcServer
    from runtime.camerad import STREAM
    from runtime.lib.camera import FULL_H, FULL_W
    from runtime.lib.route import open_drive
    self.server = VisionIpcServer(STREAM, FULL_W, FULL_H)
    self.frames = open_drive(drive).frames()
    self.drive = drive

  def announce(self, ev: Any) -> Any:
    b = ev.roadCameraBuffer
    frame = next(self.frames, None)
    while frame is not None and frame.index < b.frameId:
      frame = next(self.frames, None)
    if frame is None or frame.index != b.frameId or frame.y is None:
      raise RuntimeError(f"{self.drive}: no frame {b.frameId} in its video: is it the drive the log was run on?")
    msg = ev.as_builder()
    idx, seq, _ = self.server.send(frame.y, frame.uv, b.frameId, b.timestampEof, b.timestampEof)
    msg.roadCameraBuffer.bufferIndex, msg.roadCameraBuffer.bufferSequence = idx, seq
    return msg

  def close(self) -> None:
    self.server.close()


def run_process(process: str, cfg: dict[str, Any], inputs: list[Any], timeout: float = 30.0) -> dict[str, list[Any]]:
  """The real process fed `inputs` (recorded events, in order); its outputs by service."""
  spec = PROCESSES[process]
  ns = f"replay{uuid.uuid4().hex[:8]}"
  env = {**os.environ, NAMESPACE_ENV: ns}
  previous = os.environ.get(NAMESPACE_ENV)
  os.environ[NAMESPACE_ENV] = ns  # our sockets live in its namespace too, until the replay ends
  try:
    return _run_in(process, spec, cfg, inputs, timeout, env)
  finally:
    if previous is None:
      os.environ.pop(NAMESPACE_ENV, None)
    else:
      os.environ[NAMESPACE_ENV] = previous
    remove_namespace(ns)


def _run_in(process: str, spec: Any, cfg: dict[str, Any], inputs: list[Any], timeout: float, env: dict[str, str]) -> dict[str, list[Any]]:
  from msgs.messaging import PubMaster
  outs = {s: sub_sock(s) for s in spec.outputs}
  pm = PubMaster(spec.inputs)
  frames = FrameFeed(Path(cfg["drive"])) if spec.model else None
  proc = subprocess.Popen([sys.executable, "-m", f"runtime.{process}", *process_args(process, cfg)], cwd=REPO, env=env,
                          stderr=subprocess.PIPE, text=True)
  got: dict[str, list[Any]] = {s: [] for s in spec.outputs}
  arrived = poller(outs.values())
  try:
    up = wait_until(lambda: proc.poll() is not None or (ready_path(process).exists()
                                                        and all(pm.has_subscriber(s) for s in spec.inputs)), timeout, 0.02)
    if proc.poll() is not None or not up:
      raise RuntimeError(f"{process} did not start: {proc.stderr.read().strip()[-300:] if proc.poll() is not None else 'timeout'}")
    steps = 0
    for k, ev in enumerate(inputs):  # what happened at one time goes together, then its steps are awaited
      pm.send(ev.which(), frames.announce(ev) if frames and ev.which() == "roadCameraBuffer" else ev.as_builder())
      steps += ev.which() == spec.step
      if k + 1 == len(inputs) or inputs[k + 1].logMonoTime != ev.logMonoTime:
        wait_for(outs, arrived, got, spec.answered_by, steps, proc, timeout)
    for service in spec.outputs:  # each output comes once a step, on its own socket: the last ones may trail
      wait_for(outs, arrived, got, service, steps, proc, TAIL_S)
  finally:
    proc.terminate()
    proc.wait(10)
    pm.close()
    if frames:
      frames.close()
    for sock in outs.values():
      sock.close()
  return got


def wait_for(outs: dict, arrived: Any, got: dict[str, list[Any]], service: str, count: int, proc: subprocess.Popen,
             timeout: float) -> None:
  """Collect outputs (`arrived`: a poller over them) until `service` has `count` events, or the time is up."""
  deadline = time.monotonic() + timeout
  while True:
    for s, sock in outs.items():
      got[s] += drain_sock(sock, s)[0]
    if len(got[service]) >= count or time.monotonic() > deadline:
      return
    if proc.poll() is not None:
      raise RuntimeError(f"the replayed process exited ({proc.returncode}): {proc.stderr.read().strip()[-300:]}")
    arrived.poll(10)


def replay(process: str, log: Path, ref: Path | None = None, drive: Path | None = None,
           model: Path | None = None) -> tuple[list[str], dict[str, list[Any]], list[Any]]:
  """(differences, replayed outputs, the inputs fed)."""
  spec = PROCESSES[process]
  cfg = settings(log)
  if cfg.get("lockstep") is False:  # a reference's replay.json does not say: it is always lockstep
    raise DriveError(f"{log}: a realtime run, which replay cannot reproduce: its daemons stepped on the wall clock, not "
                     f"on their inputs. Record the drive with `dualpilot run --lockstep` and replay that run")
  if spec.model:  # a reference keeps neither: they are named on the command line
    cfg |= {k: str(v) for k, v in (("drive", drive), (spec.model, model)) if v is not None}
    missing = [f"--{k}" for k, flag in (("drive", "drive"), ("model", spec.model)) if not cfg.get(flag)]
    if missing:
      raise FileNotFoundError(f"{log}: replaying {process} needs {' and '.join(missing)} (a reference keeps no paths)")
  events = list(read_log(log))
  inputs = [e for e in events if e.which() in spec.inputs]
  inputs.sort(key=lambda e: e.logMonoTime)  # stable: the log's order among equal times
  got = run_process(process, cfg, inputs)
  expected = [e for e in (read_log(ref) if ref is not None else events) if e.which() in spec.outputs]
  return diff_events(expected, [e for s in spec.outputs for e in got[s]], tol=spec.tol), got, inputs


def write_reference(ref: Path, cfg: dict[str, Any], inputs: list[Any], got: dict[str, list[Any]]) -> None:
  from runtime.loggerd import Logger
  if ref.exists():
    for p in log_files(ref):
      p.unlink()
    for folder in route_segments(ref):
      shutil.rmtree(folder)
  logger = Logger(ref, 3600.0, route=REFERENCE_ROUTE)
  for ev in sorted(inputs + [e for evs in got.values() for e in evs], key=lambda e: e.logMonoTime):
    logger.write(ev.which(), ev.as_builder().to_bytes())
  logger.close()
  keep = ("car", "engage", "mode", "model_latency", "wait_budget", "lockstep_timeout")
  (ref / "replay.json").write_text(json.dumps({k: cfg[k] for k in keep if k in cfg}, indent=1))


def run(args: argparse.Namespace) -> int:
  old = args.update_ref if args.update_ref is not None and args.update_ref.exists() else None
  problems, got, inputs = replay(args.process, args.log, args.ref if args.update_ref is None else old, args.drive,
                                 args.model)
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
