"""A run's report as types: what `dualpilot report` finds in a run's log (tools/report.py) and
writes to report.json. `to_json` gives that file's layout, key for key; `from_json` reads it
back, an older file's missing keys as their defaults."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, is_dataclass
from typing import Any


@dataclass(frozen=True)
class Pct:
  """Percentiles of a figure over its `n` values (tools/lib/latency.py's pct)."""
  n: int
  p50: float
  p90: float
  p99: float
  max: float

  @staticmethod
  def read(d: dict | None) -> Pct | None:
    return Pct(**d) if d else None


@dataclass(frozen=True)
class ServiceRate:
  """A service's messages over the drive, against the services table's rate."""
  count: int
  outside_drive: int
  rate_hz: float
  expected_hz: float
  rate_ratio: float | None


@dataclass(frozen=True)
class ModelStats:
  frames_in: int
  processed: int
  dropped: int
  dropped_pct: float
  budget_ms: float | None
  weights: str | None
  execution_ms: Pct | None
  preprocess_ms: Pct | None
  stand_in: bool = False  # it ran stand-in weights

  @staticmethod
  def read(d: dict) -> ModelStats:
    return ModelStats(**{**d, "execution_ms": Pct.read(d.get("execution_ms")), "preprocess_ms": Pct.read(d.get("preprocess_ms"))})


@dataclass(frozen=True)
class MergeStats:
  count: int
  sources: dict[str, int]
  same_frame_fraction: float | None  # None: one model, nothing paired
  plan_age_ms: Pct | None

  @staticmethod
  def read(d: dict) -> MergeStats:
    return MergeStats(**{**d, "plan_age_ms": Pct.read(d.get("plan_age_ms"))})


@dataclass(frozen=True)
class ProcessStats:
  """A process's exit code (from managerState) and, with processStats, its CPU share of one core
  while the drive played, restarts and hangs. What the log did not hold is None, and left out
  of report.json."""
  exit_code: int | None = None
  cpu_percent: float | None = None
  restarts: int | None = None
  hangs: int | None = None

  def to_json(self) -> dict[str, Any]:
    return {k: v for k, v in asdict(self).items() if v is not None}


@dataclass(frozen=True)
class LoggedModel:
  """Our Supercombo's plan against the route's own logged modelV2, per frame (m)."""
  frames: int
  lateral_m: Pct | None
  distance_m: Pct | None

  @staticmethod
  def read(d: dict | None) -> LoggedModel | None:
    return LoggedModel(d["frames"], Pct.read(d.get("lateral_m")), Pct.read(d.get("distance_m"))) if d else None


@dataclass
class Timeline:
  """Per frame, for the plots only (not in report.json): each frame's EOF, which frames each
  model ran, the merged plans' sources, and each hop's latencies (ms)."""
  eof: dict[int, int]
  supercombo: list[int]
  deepdive: list[int]
  merged: list[tuple[int, str]]
  latency: dict[str, list[float]]


@dataclass
class Report:
  run: str
  duration_s: float
  frames: int
  stand_in_weights: bool
  log_damage: list[str] = field(default_factory=list)
  mode: str | None = None
  lockstep: bool | None = None
  schedule: str | None = None
  device: str | None = None
  alerts: dict[str, int] = field(default_factory=dict)  # over the drive, per alert: controlsd's steps with it
  alerts_outside_drive: dict[str, dict[str, int]] = field(default_factory=dict)  # "before" and "after"
  engaged_fraction: float | None = None
  frames_skipped_undecodable: int | None = None
  services: dict[str, ServiceRate] = field(default_factory=dict)
  models: dict[str, ModelStats] = field(default_factory=dict)
  merge: MergeStats = field(default_factory=lambda: MergeStats(0, {}, None, None))
  logged_model: LoggedModel | None = None
  latency_ms: dict[str, Pct | None] = field(default_factory=dict)  # per hop, ms after the frame's EOF
  latency_missing: dict[str, dict[str, int]] = field(default_factory=dict)  # per hop: why frames missed it
  stack_overhead_ms: Pct | None = None
  stack_overhead_stages_ms: dict[str, Pct | None] = field(default_factory=dict)
  processes: dict[str, ProcessStats] = field(default_factory=dict)
  stack_cpu_pct: float | None = None
  timeline: Timeline | None = None  # the log's, when the report was made from it
  plots: list[str] = field(default_factory=list)  # the pictures written beside it

  def to_json(self) -> dict[str, Any]:
    """report.json's layout."""
    return {f.name: _plain(getattr(self, f.name)) for f in fields(self) if f.name not in ("timeline", "plots")}

  @staticmethod
  def from_json(d: dict[str, Any]) -> Report:
    known = {f.name for f in fields(Report)} - {"timeline", "plots"}
    r = Report(**{k: v for k, v in d.items() if k in known})
    r.services = {k: ServiceRate(**v) for k, v in d.get("services", {}).items()}
    r.models = {k: ModelStats.read(v) for k, v in d.get("models", {}).items()}
    r.merge = MergeStats.read(d["merge"]) if d.get("merge") else r.merge
    r.logged_model = LoggedModel.read(d.get("logged_model"))
    r.latency_ms = {k: Pct.read(v) for k, v in d.get("latency_ms", {}).items()}
    r.stack_overhead_ms = Pct.read(d.get("stack_overhead_ms"))
    r.stack_overhead_stages_ms = {k: Pct.read(v) for k, v in d.get("stack_overhead_stages_ms", {}).items()}
    r.processes = {k: ProcessStats(**v) for k, v in d.get("processes", {}).items()}
    return r


def _plain(value: Any) -> Any:
  """A report's part as JSON's types."""
  if isinstance(value, ProcessStats):
    return value.to_json()
  if isinstance(value, dict):
    return {k: _plain(v) for k, v in value.items()}
  return asdict(value) if is_dataclass(value) else value
