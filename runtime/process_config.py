"""The process table: every process of a run, once (as openpilot's process_config.py).

`drive` processes play the logged drive and start last, together, at an agreed moment, once the
others said they are ready; their exit 0 means the drive is over. `netns` processes touch the
CAN bus and run inside the run's network namespace when it has one.

Liveness: a process that `publishes` a service is hung when that service stays silent for
HANG_PERIODS of its rate in the services table (at least `hang_seconds`, plus the waits its own
logic may add) while its input `fed_by` keeps coming; one with a `heartbeat` is hung when its
loop stops touching its ready mark for that long (loggerd: it publishes nothing, and a quiet
stack gives it nothing to write, so what it wrote says nothing of whether it is alive); any
process stopped (SIGSTOP) that long is hung. The manager kills a hung process and restarts it;
one that `flushes` (loggerd) gets SIGTERM first, so that it writes what it holds.
"""
from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from common.constants import LOCKSTEP_MODEL_LATENCY, LOCKSTEP_TIMEOUT
from common.paths import SEGMENT_SECONDS
from msgs.services import SERVICES
from runtime import graph
from runtime.graph import FRAMES, Ports

MODELS = ("supercombo", "deepdive")  # the model daemons, by their RunConfig field


def one_budget(ms: float) -> dict[str, float]:
  """The same device time for every model (none when 0)."""
  return dict.fromkeys(MODELS, ms) if ms else {}


@dataclass
class RunConfig:
  drive: Path
  out: Path
  mode: str = "dual"                 # dual | supercombo | deepdive
  lockstep: bool = False
  speed: float = 1.0
  # bus: pandad + can replay | log: camerad publishes the logged `can` | log_tx: that, and pandad
  # puts the commands on the bus (lockstep with a bus) | none
  can_mode: str = "none"
  can: str = ""                      # python-can spec when pandad runs (bus, log_tx)
  car: str = "TOYOTA_RAV4"
  supercombo: Path = Path()
  deepdive: Path = Path()
  seconds: float | None = None
  laps: int = 1                      # the drive played this many times over (runtime/lib/drive_laps.py)
  lap_seconds: float = 0.0           # ... each lap this much later than the last (set with laps)
  engage: bool = False
  threads: int = 1
  sync_file: Path | None = None       # the drive processes' start handshake (see runtime/lib/daemon.py)
  drive_t0: float = 0.0
  wait_budget: float | None = None    # planmerger's wait for a same-frame plan (None: its default; paper: 0)
  schedule: str = "paired"            # which frames the models are offered (runtime/lib/frame_schedule.py)
  model_ms: dict[str, float] = field(default_factory=dict)  # a device's time per model (MODELS) ...
  budget_by: str = "quota"            # ... by a CPU quota, or by waiting (runtime/lib/modeld_loop.py)
  device: str = ""                    # the device profile those came from (tools/lib/devices.py), reported
  inject_steer: str | None = None     # controlsd's fault injection, T:TORQUE[:SECONDS] (car/faults.py)
  oracle: list[str] = field(default_factory=list)  # the models (MODELS) that answer with the simulator's truth (`sim --oracle`)
  drive_seconds: float = 0.0          # of the drive that plays (after --seconds, over every lap)
  deadline: float | None = None       # s the whole drive may take; None: derived (see drive_deadline)
  lockstep_timeout: float = LOCKSTEP_TIMEOUT  # camerad's wait for each frame's plan in lockstep
  model_latency: float = LOCKSTEP_MODEL_LATENCY  # s after a frame's EOF its plan is stamped in lockstep
  hang_seconds: float = 3.0           # the shortest silence (or stop) that counts as a hang
  ready_timeout: float = 90.0         # s a daemon may take to say it is ready
  startup_grace: float = 10.0         # s a (re)started daemon loads and connects before it is judged hung
  slow: float = 1.0                   # this machine runs N times slower (an emulator): see slowed()
  route: str = ""                     # the log's route name, <dongle>|<time> (common/paths.py); set when the run starts
  video: Path | None = None           # the video camerad replays, kept in the route; None when the frames are rendered
  segment_seconds: float = SEGMENT_SECONDS  # loggerd starts a new segment this often
  published: list[str] = field(default_factory=list)  # what the run's processes publish; set when it starts

  def to_json(self) -> str:
    """The run's configuration as the manager records it in OUT/run.json (what drive, which models)."""
    return json.dumps({k: str(v) if isinstance(v, Path) else v for k, v in dataclasses.asdict(self).items()}, indent=1)

  @classmethod
  def from_dict(cls, d: dict) -> RunConfig:
    """A run.json back (paths as paths; what it lacks keeps its default)."""
    paths = {f.name for f in dataclasses.fields(cls) if f.type in ("Path", "Path | None")}
    known = {f.name for f in dataclasses.fields(cls)}
    kw = {k: Path(v) if k in paths and v is not None else v for k, v in d.items() if k in known}
    if isinstance(kw.get("model_ms"), (int, float)):  # a run.json from before per-model budgets
      kw["model_ms"] = one_budget(kw["model_ms"])
    if isinstance(kw.get("oracle"), bool):  # a run.json from before per-model oracles: both or neither
      kw["oracle"] = list(MODELS) if kw["oracle"] else []
    return cls(**{"drive": Path(), "out": Path(), **kw})

  def make_absolute(self) -> None:
    """Every path as an absolute one: the daemons run in the repository, not where the user is."""
    for f in dataclasses.fields(self):
      value = getattr(self, f.name)
      if isinstance(value, Path) and value != Path():
        setattr(self, f.name, value.absolute())

  def slowed(self, factor: float) -> None:
    """A machine `factor` times slower than these (an emulator, a small board): every timeout, the
    drive's deadline and the hang periods stretch by it; what the stack computes does not change."""
    self.slow = factor
    self.hang_seconds *= factor
    self.ready_timeout *= factor
    self.startup_grace *= factor
    self.lockstep_timeout *= factor
    if self.deadline is None:
      self.deadline = self.drive_deadline() * factor

  def drained_by(self) -> str:
    """The service whose silence ends a drive's drain. In lockstep controlsd steps through the CAN
    after the last frame (and pandad sends); realtime controlsd runs on its own 100 Hz, so the
    merger's last plan gone quiet is the end."""
    return "carState" if self.lockstep else "modelV2"

  def drive_deadline(self) -> float:
    """How long the drive may take before the run is stopped as stuck: realtime, its length at
    the replay speed with a margin; lockstep, 4 frames a second at least (the real OP-Deepdive
    runs about 30 a second here), plus room for a few restarts."""
    if self.deadline is not None:
      return self.deadline
    if self.lockstep:
      return 60.0 + self.drive_seconds * 20 / 4
    return 30.0 + 1.5 * self.drive_seconds / self.speed


@dataclass(frozen=True)
class ProcessConfig:
  name: str
  module: str
  args: Callable[[RunConfig], list[str]]
  enabled: Callable[[RunConfig], bool] = lambda c: True
  drive: bool = False
  netns: bool = False
  nice: int = 0  # the latency-critical light daemons preempt the two CPU-bound models (negative needs root)
  realtime: int = 0  # SCHED_FIFO priority, openpilot's for the daemon (root; 0: none; the models choose their own)
  ports: Callable[[RunConfig], Ports] = lambda c: Ports()  # what it reads and publishes in this run (runtime/graph.py)
  outside: str = ""  # what it reads or writes other than services (the architecture doc says it)
  replays_video: bool = False  # its frames are the drive's video: the route keeps that video
  publishes: str | None = None  # the one of its outputs whose silence means it hangs
  fed_by: str | None = None     # ... judged only while this service keeps coming
  heartbeat: bool = False  # its loop touches its ready mark (runtime.lib.daemon.heartbeat): stillness means it hangs
  flushes: bool = False  # holds what it received until a flush: when hung it gets SIGTERM first, so it writes that
  may_wait: Callable[[RunConfig], float] = lambda c: 0.0  # s its logic may legitimately stay silent
  ends_drive: bool = False  # its exit 0 means the drive is over
  # extra arguments of a restart, given the last frame camerad published: the drive goes on
  # where it was instead of starting again
  resume: Callable[[int], list[str]] | None = None


def _seconds(c: RunConfig) -> list[str]:
  return ["--seconds", str(c.seconds)] if c.seconds else []


def _laps(c: RunConfig) -> list[str]:
  return ["--laps", str(c.laps)] if c.laps > 1 else []


def _loggerd(c: RunConfig) -> list[str]:
  return ["--out", str(c.out), "--route", c.route, "--segment-seconds", str(c.segment_seconds),
          *(["--video", str(c.video)] if c.video else []),
          *(["--services", ",".join(graph.loggerd(tuple(c.published)).inputs)] if c.published else [])]


def published(c: RunConfig, table: list[ProcessConfig]) -> list[str]:
  """Every service the enabled processes of `table` and the manager declare they publish, in the
  services table's order."""
  out = {s for pc in table if pc.enabled(c) for s in pc.ports(c).outputs} | set(graph.manager().outputs)
  return [s for s in SERVICES if s in out]


def stack_ports(c: RunConfig) -> dict[str, Ports]:
  """What each enabled process other than the drive processes reads and publishes in this run,
  the manager's liveness watch included: the readers a drive process waits for."""
  out = {pc.name: pc.ports(c) for pc in PROCS if pc.enabled(c) and not pc.drive}
  watched = tuple(dict.fromkeys(s for pc in PROCS if pc.enabled(c) for s in (pc.publishes, pc.fed_by) if s))
  out["manager"] = Ports(watched, graph.manager().outputs)
  return out


def drive_readers(c: RunConfig, outputs: tuple[str, ...]) -> str:
  """A drive process's `--readers`: how many processes read each of its outputs. Each must be
  connected before the drive starts, as a subscription made late loses the first messages."""
  return graph.format_readers(graph.readers(stack_ports(c)), outputs)


def model_outputs(c: RunConfig) -> tuple[str, ...]:
  """The services that answer a frame, one per model: lockstep waits for each of them."""
  return tuple(pc.publishes for pc in PROCS if pc.enabled(c) and not pc.drive and pc.publishes
               and FRAMES in pc.ports(c).inputs)


def _camerad_ports(c: RunConfig) -> Ports:
  return graph.camerad(c.can_mode in ("log", "log_tx"),
                       model_outputs(c) if c.lockstep or c.schedule == "paired" else ())


def _camerad(c: RunConfig) -> list[str]:
  a = ["--drive", str(c.drive), "--speed", str(c.speed), "--sync-file", str(c.sync_file),
       "--readers", drive_readers(c, _camerad_ports(c).outputs), *_driver(c), *_seconds(c), *_laps(c)]
  # in lockstep frame N+1 goes once every model has answered frame N: every frame is offered
  a += ["--schedule", "paper" if c.lockstep else c.schedule, "--model-outputs", ",".join(_camerad_ports(c).inputs)]
  if c.lockstep:  # nor is the drive decoded ahead: it plays as fast as the models answer
    a += ["--decode-ahead-mb", "0"]
  if c.can_mode in ("log", "log_tx"):
    a += ["--can-from-log", c.car]
  return a


def _can_replay(c: RunConfig) -> list[str]:
  return [str(c.drive), "--can", c.can, "--speed", str(c.speed), "--car", c.car, "--quiet",
          "--t0", repr(c.drive_t0), "--sync-file", str(c.sync_file), *_seconds(c),
          *(_laps(c) + ["--lap-seconds", repr(c.lap_seconds)] if c.laps > 1 else [])]


def _driver(c: RunConfig) -> list[str]:
  """The drivers' options (runtime/lib/step.py), for every daemon that takes them."""
  return ["--lockstep", "--lockstep-timeout", repr(c.lockstep_timeout)] if c.lockstep else []


def _pandad(c: RunConfig) -> list[str]:
  return ["--can", c.can, "--car", c.car, *_driver(c)]


def _merger(c: RunConfig) -> list[str]:
  a = ["--mode", c.mode, *_driver(c)]
  wait = 0.0 if c.schedule == "paper" and not c.lockstep else c.wait_budget  # the paper's: the newest plan, no wait
  if wait is not None:
    a += ["--wait-budget", str(wait)]
  return a


def _controlsd(c: RunConfig) -> list[str]:
  latency = ["--model-latency", repr(c.model_latency)] if c.lockstep else []
  inject = ["--inject-steer", c.inject_steer] if c.inject_steer else []
  return ["--car", c.car, *(["--engage"] if c.engage else []), *_driver(c), *latency, *inject]


def _model(name: str) -> Callable[[RunConfig], list[str]]:
  def args(c: RunConfig) -> list[str]:
    budget = 0.0 if c.lockstep else c.model_ms.get(name, 0.0)  # lockstep stamps by the drive's clock: no device budget
    return ["--model", str(getattr(c, name)), "--threads", str(c.threads), "--model-ms", repr(budget),
            "--budget-by", c.budget_by,
            *(["--lockstep-latency", repr(c.model_latency)] if c.lockstep else []), *(["--oracle"] if name in c.oracle else [])]
  return args


PROCS: list[ProcessConfig] = [
  ProcessConfig("loggerd", "runtime.loggerd", _loggerd, nice=5, ports=lambda c: graph.loggerd(tuple(c.published)), heartbeat=True,
                flushes=True, outside="writes `<route>--<n>/rlog.zst` (and `fcamera.hevc` in segment 0)"),
  ProcessConfig("pandad", "runtime.pandad", _pandad, enabled=lambda c: c.can_mode in ("bus", "log_tx"), netns=True,
                nice=-10, ports=lambda c: graph.pandad(c.lockstep), publishes="pandaStates", fed_by="sendcan",
                outside="the CAN bus, both ways (lockstep: writes only)"),
  ProcessConfig("controlsd", "runtime.controlsd", _controlsd, nice=-10, realtime=53,
                ports=lambda c: graph.controlsd(c.lockstep), publishes="carState"),
  ProcessConfig("planmerger", "runtime.planmerger", _merger, nice=-10, realtime=51, ports=lambda c: graph.planmerger(),
                publishes="modelV2", fed_by="modelV2Supercombo", may_wait=lambda c: c.wait_budget or 0.0),
  ProcessConfig("modeld_supercombo", "runtime.modeld_supercombo", _model("supercombo"),
                ports=lambda c: graph.modeld_supercombo("supercombo" in c.oracle),
                publishes="modelV2Supercombo", fed_by="roadCameraState"),
  ProcessConfig("modeld_deepdive", "runtime.modeld_deepdive", _model("deepdive"),
                enabled=lambda c: c.mode != "supercombo", ports=lambda c: graph.modeld_deepdive("deepdive" in c.oracle),
                publishes="deepdivePlan", fed_by="roadCameraState"),
  ProcessConfig("camerad", "runtime.camerad", _camerad, drive=True, replays_video=True, nice=-10, realtime=53,
                ports=_camerad_ports, publishes="roadCameraState", outside="reads the drive (video, poses, CAN)",
                may_wait=lambda c: c.lockstep_timeout if c.lockstep else 0.0, ends_drive=True,
                resume=lambda last_frame: ["--first-frame", str(last_frame + 1)]),
  ProcessConfig("can_replay", "runtime.can_replay", _can_replay, enabled=lambda c: c.can_mode == "bus", drive=True, netns=True,
                nice=-10, ports=lambda c: graph.can_replay(), outside="the drive's logged CAN onto the bus",
                resume=lambda last_frame: ["--skip-late"]),
]
# the model daemons: they read the frames and answer them; the stack is every other process
MODEL_PROCS = frozenset(pc.name for pc in PROCS if pc.publishes and FRAMES in pc.ports(RunConfig(Path(), Path())).inputs)


# the settings that change a process's ports, against a realtime dual run with a CAN bus
GRAPH_VARIANTS = {"lockstep": {"lockstep": True}, "--can log": {"can_mode": "log"}, "paired": {"schedule": "paired"},
                  "oracle": {"oracle": list(MODELS)}}


def _annotated(base: tuple[str, ...] | None, variants: dict[str, tuple[str, ...]]) -> str:
  """Services in every setting as they are; the others with the settings that add or drop them."""
  order = list(dict.fromkeys([*(base or ()), *(s for v in variants.values() for s in v)]))
  out = []
  for s in order:
    if base is not None and s in base:
      dropped = [k for k, v in variants.items() if s not in v]
      out.append(f"{s} (not {', '.join(dropped)})" if dropped else s)
    else:
      out.append(f"{s} ({', '.join(k for k, v in variants.items() if s in v)})")
  return ", ".join(out) or "—"


def graph_table() -> str:
  """The processes' table in docs/architecture.md, from each one's ports (`python -m runtime.process_config`)."""
  base = RunConfig(Path(), Path(), can_mode="bus", schedule="paper")
  configs = {k: dataclasses.replace(base, **kw) for k, kw in GRAPH_VARIANTS.items()}
  rows = ["| process | reads | publishes | outside the bus |", "|---|---|---|---|"]
  for pc in PROCS:
    ports = {k: pc.ports(c) for k, c in configs.items() if pc.enabled(c)}
    b = pc.ports(base) if pc.enabled(base) else None
    reads = "every logged service the run publishes" if b is not None and b.inputs == graph.LOGGED else _annotated(
      b and b.inputs, {k: p.inputs for k, p in ports.items()})
    rows.append(f"| {pc.name} | {reads} | {_annotated(b and b.outputs, {k: p.outputs for k, p in ports.items()})} "
                f"| {pc.outside or '—'} |")
  return "\n".join(rows)


if __name__ == "__main__":
  print(graph_table())
