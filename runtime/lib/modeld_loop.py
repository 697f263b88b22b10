"""The frame step both model daemons share: take the newest announced frame, count the ones
skipped, check the buffer survived preprocessing, time everything (as openpilot's modeld)."""
from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.constants import LOCKSTEP_TIMEOUT
from common.paths import stand_in_model_path
from msgs.messaging import PubMaster, new_message
from msgs.visionipc import VisionBuf, VisionIpcClient
from runtime.graph import Ports
from runtime.lib.camera import camera_frame_from_model_frame
from runtime.lib.cpu_budget import BudgetError, limit_cpu
from runtime.lib.daemon import fatal, mark_ready
from runtime.lib.frame_drops import FrameDrops
from runtime.lib.model_contract import Contract, ContractError
from runtime.lib.model_runner import ModelRunner
from runtime.lib.step import Inputs, Message, drive


def warp_rpy(rpy: tuple[float, float, float]) -> tuple[float, float, float]:
  """The calibration the warp uses: openpilot 0.8.10's calibrationd publishes its extrinsic matrix
  with roll 0 (`get_view_frame_from_road_frame(0, pitch, yaw, height)`) and modeld warps with it,
  so the roll in rpyCalib never reaches the model."""
  return 0.0, rpy[1], rpy[2]


def add_model_arguments(p: argparse.ArgumentParser, name: str) -> None:
  p.add_argument("--model", default=str(stand_in_model_path(name)),
                 help="ONNX file matching the model's contract (default: the cached full stand-in)")
  p.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads")
  p.add_argument("--lockstep-latency", type=float, default=None, metavar="S",
                 help="lockstep: stamp each output at its frame's EOF + S (the declared model latency), not by the clock")
  p.add_argument("--model-ms", type=float, default=0.0, metavar="MS",
                 help="a device's model time, realtime only: each run takes about MS (see --budget-by)")
  p.add_argument("--oracle", action="store_true",
                 help="no model file: outputs in the contract whose plan is the simulator's true lane centre (`dualpilot sim`)")
  p.add_argument("--budget-by", choices=BUDGET_BY, default="quota",
                 help="quota: the kernel caps this process's CPU (cgroup CFS quota) to its measured time / MS, a "
                      "slower CPU; wait: each run waits out the rest of MS, as on an accelerator, the CPU left free")


BUDGET_BY = ("quota", "wait")


def load_model(daemon: str, path: str, contract: Contract, threads: int, oracle: bool = False) -> ModelRunner:
  """The model, checked against its contract before the daemon touches the bus."""
  if oracle:
    from runtime.lib.oracle import OracleModel
    return OracleModel(contract)  # type: ignore[return-value]  # it answers as a ModelRunner does
  try:
    model = ModelRunner(path, contract, threads)
  except ContractError as e:
    fatal(daemon, str(e))
  model.warm_up()
  return model


def apply_budget(daemon: str, model: ModelRunner, args: argparse.Namespace) -> float:
  """The device budget (--model-ms, realtime): by quota, this process's CPU capped so that the
  model's time here stretches to it; returns the s each run is padded to (by wait), else 0."""
  if not args.model_ms:
    return 0.0
  if args.budget_by == "wait":
    accelerator_priority(daemon, model.median_ms(), args.model_ms)
    return args.model_ms / 1e3
  native = model.median_ms()
  if native >= args.model_ms:
    print(f"{daemon}: the model already takes {native:.1f} ms here, over the {args.model_ms:g} ms budget: not capped",
          file=sys.stderr)
    return 0.0
  try:
    limit_cpu(daemon, native / args.model_ms)
  except BudgetError as e:
    fatal(daemon, str(e))
  return 0.0


ACCELERATED_SHARE = 0.25  # a run whose CPU work is under this share of its budget stands for an accelerator's
MODELD_PRIORITY = 55      # openpilot's modeld: SCHED_FIFO 55 (Priority, common/realtime.py)


def accelerated(native_ms: float, budget_ms: float) -> bool:
  return native_ms < ACCELERATED_SHARE * budget_ms


def accelerator_priority(daemon: str, native_ms: float, budget_ms: float) -> None:
  """A budget waited out stands for an accelerator: when the CPU work of a run is small beside it
  (the tiny stand-ins of --device), the daemon runs SCHED_FIFO as openpilot's modeld, whose work
  is on the GPU; CPU-bound models realtime on two cores would starve the stack, and stay as they
  are. Without root, nothing changes."""
  if not accelerated(native_ms, budget_ms):
    return
  try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(MODELD_PRIORITY))
  except PermissionError:
    print(f"{daemon}: not root: the model daemon runs without openpilot's realtime priority", file=sys.stderr)


def finite_or_zeros(raw: np.ndarray) -> tuple[np.ndarray, bool]:
  """A model output with NaN or inf (a broken model file, overflowing weights) becomes zeros, and
  the daemon publishes it as invalid: downstream sees an invalid plan, never a NaN."""
  if np.isfinite(raw).all():
    return raw, True
  return np.zeros_like(raw), False


@dataclass
class Frame:
  buf: VisionBuf
  frame_id: int
  timestamp_eof: int
  dropped: int         # frames announced since the previous one we took, that we never ran
  camera_valid: bool


class FrameStep:
  """A model daemon's step (runtime/lib/step.py): on the frames announced, the newest is read out
  of the ring, prepared, run and answered, as openpilot's modeld. Skipped frames are counted.
  A daemon says how a frame becomes its model's feed (`prepare`, `answer`) and takes its other
  inputs (`take`). With a declared model latency (lockstep runs declare one) the outputs are
  stamped at the frame's EOF plus it; without, they are left for the driver to stamp as they go
  out, so that the model's run is in their time."""

  def __init__(self, daemon: str, ports: Ports, model: ModelRunner, args: argparse.Namespace):
    self.daemon, self.ports, self.model = daemon, ports, model
    declared = args.lockstep_latency
    self.latency_ns = None if declared is None else int(round(declared * 1e9))
    self.pad_s = apply_budget(daemon, model, args)  # each run takes at least this (a budget by wait)
    self.budget_s = args.model_ms / 1e3  # the device budget, however applied (reported)
    self.vipc = VisionIpcClient("road")
    self.drops = FrameDrops()
    self.overwritten = self.malformed = 0  # malformed: the inputs' (the driver's count)
    self.newest = -1  # the newest frame announced
    self.announced: Any = None  # the newest announcement not yet run
    self._calib: tuple[float, ...] | None = None
    self.cam_from_model = camera_frame_from_model_frame()

  def deadline_ns(self) -> int | None:
    return None

  def take(self, ev: Any) -> None:
    """An input other than the frames and the calibration."""

  def prepare(self, frame: Frame, y: np.ndarray, uv: np.ndarray, cam_from_model: np.ndarray) -> Any:
    raise NotImplementedError

  def answer(self, frame: Frame, imgs: Any, preprocess_s: float) -> list[Message]:
    raise NotImplementedError

  def step(self, events: list[Any], now_ns: int) -> list[Message]:
    for ev in events:
      which = ev.which()
      if which == "roadCameraBuffer":
        self.announced = ev  # the newest: an older one not yet run is skipped
      elif which == "liveCalibration":
        self._calibrate(tuple(ev.liveCalibration.rpyCalib))
      elif which == "simState":
        self.model.take_truth(ev.simState)
      else:
        self.take(ev)
    if self.announced is None or not self.model.ready(self.announced.roadCameraBuffer.frameId):
      return []  # a frame the oracle has no truth for yet waits for it; a newer frame replaces it
    announced, self.announced = self.announced, None
    if (frame := self.read(announced)) is None:
      return []
    t0 = time.perf_counter()
    imgs = self.prepare(frame, frame.buf.y, frame.buf.uv, self.cam_from_model)
    if self.lost_while_reading(frame):
      return []
    out = self.answer(frame, imgs, time.perf_counter() - t0)
    if self.latency_ns is not None:  # a declared latency: at the frame's EOF plus it, the same on any machine
      for _, msg in out:
        msg.logMonoTime = frame.timestamp_eof + self.latency_ns
    return out

  def _calibrate(self, rpy: tuple[float, ...]) -> None:
    if len(rpy) == 3 and rpy != self._calib:
      self._calib = rpy
      self.cam_from_model = camera_frame_from_model_frame(warp_rpy(rpy))

  def read(self, ev: Any) -> Frame | None:
    """The announced frame out of the ring, or None when camerad already overwrote it."""
    f = ev.roadCameraBuffer
    self.newest = max(self.newest, f.frameId)
    buf = self.vipc.get(f.bufferIndex, f.frameId, f.bufferSequence)
    dropped = self.drops.skipped(f.frameId)
    if buf is None:  # overwritten before we could look: this frame is lost too
      self.overwritten += 1
      self.drops.count(dropped + 1)
      return None
    self.drops.count(dropped)
    return Frame(buf, f.frameId, f.timestampEof, dropped, ev.valid)

  def execute(self, feed: dict[str, np.ndarray], frame: Frame, preprocess_s: float) -> tuple[dict[str, np.ndarray], float]:
    """The model's outputs on `feed` (of `frame`) and its execution time as openpilot's modeld
    measures it, around model_eval_frame: the frame's preparation (`preprocess_s`, done before)
    and the run; at least the budget (the rest waited out, as the device's accelerator would)."""
    t0 = time.perf_counter() - preprocess_s
    out = self.model.run(feed, frame.frame_id)
    if (left := t0 + self.pad_s - time.perf_counter()) > 0:
      time.sleep(left)  # the device's model time, not a synchronisation
    return out, time.perf_counter() - t0

  def message(self, service: str, valid: bool) -> Any:
    """An output, unstamped: the driver stamps it."""
    msg = new_message(service, valid=valid)
    msg.logMonoTime = 0
    return msg

  def fill_header(self, out, frame: Frame, execution_s: float) -> None:
    """The header fields modelV2 and deepdivePlan share, filled as openpilot's modeld does."""
    out.frameId, out.frameAge, out.frameDropPerc = frame.frame_id, max(0, self.newest - frame.frame_id), self.drops.percent
    out.timestampEof, out.modelExecutionTime = frame.timestamp_eof, execution_s

  def lost_while_reading(self, frame: Frame) -> bool:
    """True when camerad overwrote the buffer while we preprocessed it: the input is garbage."""
    if frame.buf.intact():
      return False
    self.overwritten += 1
    self.drops.count(1)
    print(f"{self.daemon}: frame {frame.frame_id} overwritten while reading it (model slower than the ring)",
          file=sys.stderr)
    return True

  def valid(self, frame: Frame) -> bool:
    """As openpilot 0.8.10's modeld: frame drops do not invalidate the outputs (frameDropPerc
    reports them and controlsd raises modeldLagging); only the camera's own validity does. (0.8.10
    also waits for a liveCalibration; dualpilot runs no calibrationd, so the default calibration
    counts as seen.)"""
    return frame.camera_valid


def run_model_daemon(step: FrameStep, args: argparse.Namespace) -> int:
  """Subscribe, say ready (in lockstep once each output has a reader), then drive the step."""
  inputs = Inputs(step.ports)
  pm = PubMaster(step.ports.outputs)
  lockstep = args.lockstep_latency is not None
  mark_ready(step.daemon, pm, lockstep)
  drive(step, inputs, pm, lockstep, LOCKSTEP_TIMEOUT)
  return 0
