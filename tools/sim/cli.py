"""`dualpilot sim`: the whole stack drives a simulated car on a rendered road, in lockstep or in
realtime (tools/sim/realtime.py):
frames -> both models -> merger -> controlsd -> the panda's safety -> CAN bus -> the car -> the
next frame (tools/sim/bridge.py). --oracle puts models in the exact contracts whose plans are the
road's true centre line in the models' place, to check the loop without trained weights;
`--oracle supercombo` gives only Supercombo the truth (perception, as the paper kept the real
Supercombo), so OP-Deepdive's own plan drives. Without a file, OP-Deepdive is the model dualpilot
ships (tools/lib/shipped.py), or the stand-in, whose untrained plan drifts, in a clone without it.
Writes OUT/sim.json and the run's report."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from runtime import graph
from runtime.graph import Ports
from runtime.lib.frame_schedule import SCHEDULES
from runtime.lib.merge import MODES
from runtime.process_config import PROCS, ProcessConfig, RunConfig, drive_readers, model_outputs
from tools.lib.argtypes import non_negative_float, positive_float
from tools.sim.road import Road, curvy, from_file, from_points, straight

DEFAULT_CAR = "TOYOTA_RAV4"  # the bundled drive's car: its CAN is the simulator's template
ORACLES = {"both": ("supercombo", "deepdive"), "supercombo": ("supercombo",)}


def add_arguments(p: argparse.ArgumentParser) -> None:
  road = p.add_mutually_exclusive_group()
  road.add_argument("--road", type=Path, default=None, help='a JSON road: {"x": [...], "y": [...]} or {"curvature": [...]}')
  road.add_argument("--from", dest="from_segment", type=Path, default=None, help="the driven path of a comma2k19 segment")
  road.add_argument("--curvy", action="store_true", help="generated curves and S-bends, radius down to --min-radius")
  p.add_argument("--min-radius", type=positive_float, default=300.0, help="m, --curvy's tightest radius")
  p.add_argument("--seed", type=int, default=0, help="--curvy's road")
  p.add_argument("--seconds", type=positive_float, default=20.0)
  p.add_argument("--speed-kph", type=positive_float, default=90.0)
  p.add_argument("--offset", type=float, default=0.0, help="m left of the lane centre at the start")
  p.add_argument("--oracle", nargs="?", const="both", default=None, choices=ORACLES,
                 help="models that answer with the road's true centre line: both (the flag alone), or supercombo only")
  clock = p.add_mutually_exclusive_group()
  clock.add_argument("--lockstep", dest="realtime", action="store_false",
                     help="on the simulation's clock: every frame waits for both models (default; deterministic)")
  clock.add_argument("--realtime", dest="realtime", action="store_true",
                     help="on the wall clock: the car drives on while the models think; frame loss and latency as `dualpilot run`")
  p.set_defaults(realtime=False)  # (the store_false flag alone would make realtime the default)
  p.add_argument("--schedule", choices=SCHEDULES, default="paired", help="realtime: which frames the models are offered")
  p.add_argument("--inject-steer", default=None, metavar="T:TORQUE[:SECONDS]",
                 help="a faulty controller: from T s on, steering commands asking TORQUE raw (the panda should stop them)")
  p.add_argument("--mode", choices=MODES, default="dual")
  p.add_argument("--supercombo", type=Path, default=None)
  p.add_argument("--deepdive", type=Path, default=None)
  p.add_argument("--out", type=Path, required=True)
  p.add_argument("--slow", type=positive_float, default=1.0)
  p.add_argument("--deadline", type=non_negative_float, default=None)
  p.add_argument("--quiet", action="store_true")
  p.add_argument("--json", action="store_true")


def make_road(args: argparse.Namespace) -> Road:
  length = args.speed_kph / 3.6 * args.seconds + 400.0
  if args.road is not None:
    return from_file(args.road)
  if args.from_segment is not None:
    from common.comma2k19 import Segment
    from common.poses import local_plane
    pos = Segment(args.from_segment).positions
    east, north = local_plane(pos)
    return from_points(east, north)
  return curvy(length, args.min_radius, args.seed) if args.curvy else straight(length)


def simulator(config: Path, realtime: bool) -> ProcessConfig:
  """The bridge as the run's drive process, in camerad's place."""
  def ports(c: RunConfig) -> Ports:
    return graph.simulator(not realtime, model_outputs(c))

  def args(c: RunConfig) -> list[str]:
    return ["--config", str(config), "--can", c.can, "--sync-file", str(c.sync_file),
            "--readers", drive_readers(c, ports(c).outputs), "--model-outputs", ",".join(model_outputs(c)),
            "--lockstep-timeout", repr(c.lockstep_timeout), "--schedule", c.schedule]
  module = "tools.sim.realtime" if realtime else "tools.sim.bridge"
  return ProcessConfig("simulator", module, args, drive=True, netns=True, nice=-10, ports=ports,
                       publishes="roadCameraState", may_wait=lambda c: 0.0 if realtime else c.lockstep_timeout,
                       ends_drive=True)


def sim_table(config: Path, realtime: bool) -> list[ProcessConfig]:
  """The run's process table: the simulator in the drive processes' place."""
  return [pc for pc in PROCS if not pc.drive] + [simulator(config, realtime)]


def configure(args: argparse.Namespace, road_file: Path) -> tuple[RunConfig, Path]:
  from tools.lib.cache import stand_in_models
  from tools.lib.shipped import SHIPPED_DEEPDIVE
  from tools.run import UDP_GROUP
  from tools.synth_drive import DEFAULT_DRIVE
  oracle = list(ORACLES[args.oracle]) if args.oracle else []
  models = {"supercombo": args.supercombo, "deepdive": args.deepdive}
  for name in ("supercombo", "deepdive"):
    if name not in oracle and models[name] is None:
      trained = name == "deepdive" and SHIPPED_DEEPDIVE.is_file()  # the shipped model, once there is one
      models[name] = SHIPPED_DEEPDIVE if trained else stand_in_models("full")[name]
  sim = {"road": str(road_file), "speed": args.speed_kph / 3.6, "seconds": args.seconds, "car": DEFAULT_CAR,
         "offset": args.offset, "template_drive": str(DEFAULT_DRIVE)}
  config = args.out / "sim.config.json"
  config.write_text(json.dumps(sim, indent=1))
  # lockstep: the car's CAN goes to the stack as `can` and pandad's verdicts onto the bus; realtime:
  # the car's CAN goes onto the bus too and pandad reads it, as boardd does
  cfg = RunConfig(drive=DEFAULT_DRIVE, out=args.out, mode=args.mode, lockstep=not args.realtime,
                  can_mode="bus" if args.realtime else "log_tx", can=UDP_GROUP, car=DEFAULT_CAR,
                  supercombo=models["supercombo"] or Path("oracle"), deepdive=models["deepdive"] or Path("oracle"),
                  seconds=args.seconds, oracle=oracle, drive_seconds=args.seconds, deadline=args.deadline,
                  inject_steer=args.inject_steer, schedule=args.schedule)
  if args.slow != 1.0:
    cfg.slowed(args.slow)
  return cfg, config


def model_weights(cfg: RunConfig) -> dict[str, str]:
  """Per model of the run: an oracle, or what its file says of its weights."""
  import onnxruntime as ort

  from runtime.lib.model_contract import weights_note
  from runtime.process_config import MODELS
  out = {}
  for name in MODELS:
    if name == "deepdive" and cfg.mode == "supercombo":
      continue
    if name in cfg.oracle:
      out[name] = "oracle (the road's true centre line)"
    else:
      opts = ort.SessionOptions()
      opts.log_severity_level = 3
      sess = ort.InferenceSession(str(getattr(cfg, name)), opts, providers=["CPUExecutionProvider"])
      out[name] = weights_note(sess.get_modelmeta().custom_metadata_map)
  return out


def run(args: argparse.Namespace) -> int:
  from car.faults import SteerFault
  from common.comma2k19 import DriveError
  from runtime.manager import Manager
  from tools.lib import netns
  from tools.report import write_report
  from tools.sim.metrics import metrics_text, sim_metrics
  try:
    if args.inject_steer is not None:
      SteerFault.parse(args.inject_steer)
    road = make_road(args)
  except (ValueError, DriveError) as e:
    print(f"sim: {e}", file=sys.stderr)
    return 1
  args.out.mkdir(parents=True, exist_ok=True)
  road_file = args.out / "road.json"
  road_file.write_text(road.to_json())
  cfg, config = configure(args, road_file)
  table = sim_table(config, args.realtime)
  with netns.private() as ns:
    if ns is None:
      print("sim: cannot create a network namespace for the CAN bus (needs root and `ip`)", file=sys.stderr)
      return 1
    manager = Manager(cfg, netns=ns, quiet=args.quiet, table=table)
    rc = manager.run()
  if manager.failure:
    print(f"sim: {manager.failure} (what was recorded is in {cfg.out})", file=sys.stderr)
    return rc or 1
  try:
    m = sim_metrics(cfg.out)
  except ValueError as e:
    print(f"sim: {e}", file=sys.stderr)
    return rc or 1
  m["models"] = model_weights(cfg)
  report = write_report(cfg.out)
  if report is not None:
    m["frames_dropped_pct"] = {k: v.dropped_pct for k, v in report.models.items()}
    m["latency_ms"] = report.to_json()["latency_ms"]
  (args.out / "sim.json").write_text(json.dumps(m, indent=1))
  print(json.dumps(m, indent=1) if args.json else metrics_text(m))
  return rc
