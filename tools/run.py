"""`dualpilot run --drive SEG --out DIR`: the whole stack against a logged drive (a comma2k19-layout
segment, or an openpilot route's segment folder with its rlog and fcamera.hevc), then its report."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from car.bus import vcan0_exists
from car.interface import DEFAULT_CAR, CarError, CarInterface
from common.comma2k19 import DriveError, Segment
from runtime.lib.drive_laps import lap_seconds, span
from runtime.lib.frame_schedule import SCHEDULES
from runtime.lib.merge import MODES
from runtime.lib.modeld_loop import BUDGET_BY
from runtime.lib.route import Route, open_drive
from runtime.process_config import RunConfig, one_budget
from tools.lib.argtypes import non_negative_float, positive_float, positive_int
from tools.lib.devices import PROFILES, describe

UDP_GROUP = "udp_multicast:239.74.163.2"


def add_arguments(p: argparse.ArgumentParser) -> None:
  p.add_argument("--drive", type=Path, default=None, help="comma2k19-layout segment with video, or an openpilot route's "
                 "segment folder (rlog + fcamera.hevc) (default: the bundled drive)")
  p.add_argument("--out", type=Path, required=True, help="folder for the log, the report and its plots")
  p.add_argument("--mode", choices=MODES, default="dual")
  timing = p.add_mutually_exclusive_group()
  timing.add_argument("--lockstep", action="store_true",
                      help="no frame lost, on the drive's clock: each frame waits until every model answered the last")
  timing.add_argument("--speed", type=positive_float, default=1.0, help="realtime replay speed")
  p.add_argument("--can", default="auto", help="auto | log | socketcan:vcan0 | udp_multicast:GROUP")
  p.add_argument("--car", default="auto", help="opendbc platform; auto: the drive's CAR file or a route's logged "
                 "carParams, else what its CAN fingerprints as (opendbc's CAN fingerprints)")
  p.add_argument("--supercombo", type=Path, default=None, help="supercombo.onnx (default: full stand-in)")
  p.add_argument("--deepdive", type=Path, default=None, help="deepdive.onnx (default: full stand-in)")
  p.add_argument("--seconds", type=positive_float, default=None)
  p.add_argument("--laps", type=positive_int, default=1, help="play the drive this many times over, as one long drive "
                 "(frame ids and times go on; a soak)")
  p.add_argument("--deadline", type=positive_float, default=None,
                 help="s the drive may take before the run is stopped as stuck (default: from its length and speed)")
  p.add_argument("--engage", action="store_true", help="engaged whatever the car's cruise state")
  p.add_argument("--threads", type=positive_int, default=1, help="onnxruntime threads per model")
  p.add_argument("--wait-budget", type=non_negative_float, default=None, help="planmerger's wait for the same frame's plan (s)")
  p.add_argument("--schedule", choices=SCHEDULES, default="paired",
                 help="which frames the models run when they cannot keep up: paired (both skip to the same frames) or "
                      "paper (each its own newest, the newest OP-Deepdive plan merged without waiting, as the paper's "
                      "deployment)")
  budget = p.add_mutually_exclusive_group()
  budget.add_argument("--model-ms", type=non_negative_float, default=0.0, metavar="MS",
                      help="a device's model time: each model run takes about MS; see the frame loss that follows")
  budget.add_argument("--device", choices=sorted(PROFILES), default=None,
                      help="each model's time on a device's accelerator, as published (tools/lib/devices.py), waited "
                           "out; the default models are then the tiny stand-ins, so that the CPU is left to the stack as "
                           "on the device: " + describe().replace("%", "%%"))
  p.add_argument("--budget-by", choices=BUDGET_BY, default=None,
                 help="quota: the kernel caps each model's CPU so that it computes MS (a slower CPU; needs root); "
                      "wait: each run waits out the rest of MS (an accelerator; the CPU left free); default: quota, "
                      "a --device's own")
  p.add_argument("--model-latency", type=non_negative_float, default=RunConfig.model_latency,
                 help="lockstep: s after a frame's EOF that its plan is stamped and used (default: %(default)s, "
                      "the dual stack's realtime EOF -> modelV2 p50 here)")
  p.add_argument("--slow", type=positive_float, default=1.0, help="this machine is N times slower than a desktop "
                 "(an emulator, a small board): startup, hang and lockstep timeouts and the deadline N times longer")
  p.add_argument("--segment-seconds", type=positive_float, default=RunConfig.segment_seconds,
                 help="the log's segment length, s (default: %(default)s, as openpilot's)")
  p.add_argument("--no-report", dest="report", action="store_false",
                 help="write no report at the end (a long run: `dualpilot report OUT` when wanted)")
  p.add_argument("--quiet", action="store_true")


def resolve(args: argparse.Namespace) -> RunConfig:
  from tools.lib.cache import default_drive, stand_in_models
  drive = args.drive or default_drive()
  seg = open_drive(drive)
  if not seg.has_video():
    raise DriveError(f"{seg.video_path}: missing; render one with `dualpilot synth-drive OUT --from {drive}`")
  seg.probe()
  car = auto_car(seg, drive) if args.car == "auto" else args.car
  CarInterface(car)  # an unknown car fails here, in one line
  cfg = RunConfig(drive=drive, out=args.out, mode=args.mode, lockstep=args.lockstep, speed=args.speed, car=car,
                  seconds=args.seconds, engage=args.engage, threads=args.threads, drive_t0=float(seg.frame_times[0]))
  set_budget(cfg, args.model_ms, args.device, args.budget_by)
  if args.supercombo is None or args.deepdive is None:
    # a device's accelerator computes the models and leaves the CPU to the stack: then the stand-ins
    # that cost nearly nothing here, their device time waited out
    models = stand_in_models("tiny" if cfg.device and cfg.budget_by == "wait" else "full")
  cfg.supercombo, cfg.deepdive = args.supercombo or models["supercombo"], args.deepdive or models["deepdive"]
  cfg.wait_budget = args.wait_budget
  times = seg.frame_times
  cfg.drive_seconds = float(times[-1] - times[0]) if args.seconds is None else min(args.seconds, float(times[-1] - times[0]))
  if args.laps > 1:
    cfg.laps, cfg.lap_seconds = args.laps, lap_seconds(times, *span(times, 0.0, args.seconds))
    cfg.drive_seconds += (args.laps - 1) * cfg.lap_seconds
  cfg.deadline = args.deadline
  cfg.schedule = args.schedule
  cfg.model_latency = args.model_latency
  cfg.segment_seconds = args.segment_seconds
  if args.slow != 1.0:
    cfg.slowed(args.slow)
  return cfg


def set_budget(cfg: RunConfig, model_ms: float, device: str | None, budget_by: str | None) -> None:
  """Each model's device time: one for both (--model-ms), or a device profile's own per model."""
  if device is not None:
    profile = PROFILES[device]
    cfg.device, cfg.model_ms, cfg.budget_by = device, dict(profile.model_ms), budget_by or profile.budget_by
  else:
    cfg.device, cfg.model_ms = "", one_budget(model_ms)
    cfg.budget_by = budget_by or "quota"


def auto_car(seg: Segment | Route, drive: Path) -> str:
  """The drive's CAR file or a route's logged carParams, else the platform its CAN fingerprints as
  (one line asking for --car when it cannot be told); a drive without CAN drives no car, and
  controlsd runs as DEFAULT_CAR."""
  from car.fingerprint import platform_of
  if isinstance(seg, Route):
    if seg.car is None:
      raise CarError(f"{seg.log_path}: no carParams in the route's log, so its car is unknown: pass --car PLATFORM")
    return platform_of(seg.car, str(seg.log_path))
  if seg.car:
    return seg.car
  if not seg.has_can():
    return DEFAULT_CAR
  from car.fingerprint import identify
  from msgs.can_logs import read_can_log
  return identify(read_can_log(drive), str(drive))


def choose_can(cfg: RunConfig, spec: str, seg_has_can: bool) -> tuple[str | None, str]:
  """Decide how the drive's CAN reaches the stack; returns (network namespace to create, why)."""
  from tools.lib import netns
  if not seg_has_can:
    cfg.can_mode = "none"
    return None, "the drive has no CAN: controls run without a car"
  if spec == "log" or (cfg.lockstep and spec == "auto"):
    cfg.can_mode = "log"
    return None, "CAN from the log, delivered by camerad" + (" before each frame (lockstep)" if cfg.lockstep else "")
  if spec != "auto":
    cfg.can, cfg.can_mode = spec, "log_tx" if cfg.lockstep else "bus"
    why = f"CAN from the log before each frame (lockstep), commands through pandad onto {spec}" if cfg.lockstep else \
      f"CAN bus {spec}"
    return ("create" if spec.startswith("udp_multicast") and netns.can_create() else None), why
  cfg.can_mode = "bus"
  if vcan0_exists():
    cfg.can = "socketcan:vcan0"
    return None, "CAN bus socketcan:vcan0"
  if netns.can_create():
    cfg.can = UDP_GROUP
    return "create", f"no SocketCAN here: CAN bus {UDP_GROUP} inside a private network namespace"
  cfg.can_mode = "log"
  return None, "no SocketCAN and no network namespace (not root): CAN from the log, delivered by camerad"


def run(args: argparse.Namespace) -> int:
  from runtime.manager import Manager
  from tools.lib import netns
  from tools.report import print_summary, write_report
  try:
    cfg = resolve(args)
    want_ns, why = choose_can(cfg, args.can, open_drive(cfg.drive).has_can())
  except (DriveError, CarError) as e:
    print(f"run: {e}", file=sys.stderr)
    return 1
  with netns.private(bool(want_ns)) as ns:
    if want_ns and ns is None:
      cfg.can_mode, why = "log", "could not create a network namespace: CAN from the log, delivered by camerad"
    if not args.quiet:
      timing = "lockstep" if cfg.lockstep else f"realtime x{cfg.speed:g}"
      print(f"run: {cfg.mode} mode, {timing}, car {cfg.car}; {why}", file=sys.stderr)
    manager = Manager(cfg, netns=ns, quiet=args.quiet)
    rc = manager.run()
  if manager.failure:  # a configuration error of one daemon: its reason, in one line
    print(f"run: {manager.failure} (what was recorded is in {cfg.out})", file=sys.stderr)
    return rc
  if not args.report:
    return rc
  report = write_report(cfg.out)
  if report is None:  # the reason is said: nothing to report is a failed run
    return rc or 1
  if not args.quiet:
    print_summary(report)
    print(f"run: log, report.json, report.txt and plots in {cfg.out}", file=sys.stderr)
  return rc
