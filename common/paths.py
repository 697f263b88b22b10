"""Where things built from code are kept between runs (outside the repository)."""
from __future__ import annotations

import os
import re
import time
from pathlib import Path

LOG_SEGMENT = re.compile(r"rlog\.(\d+)\.zst")  # loggerd's segment files; an openpilot route's log is rlog(.zst|.bz2)


def log_segment_name(index: int) -> str:
  return f"rlog.{index:03d}.zst"


def log_segment_index(name: str) -> int | None:
  """The segment's number, or None when `name` is not a dualpilot log segment."""
  m = LOG_SEGMENT.fullmatch(name)
  return int(m.group(1)) if m else None


# A run's log as an openpilot route: segment folders `<dongle>|<YYYY-MM-DD--HH-MM-SS>--<n>`, each
# with its rlog.zst (and the replayed video as fcamera.hevc in the first), as openpilot's loggerd
# lays them out. openpilot's Route(name, data_dir=RUN) and cabana's --data_dir find them.
ROUTE_LOG, ROUTE_CAMERA = "rlog.zst", "fcamera.hevc"
SEGMENT_SECONDS = 60.0  # loggerd starts a new segment this often, as openpilot's does
DONGLE_ID = "0000000000000000"  # a run's dongle when its drive's route name has none
DONGLE = re.compile(r"([a-f0-9]{16})[|_]")
ROUTE_NAME = re.compile(r"[a-f0-9]{16}\|\d{4}-\d\d-\d\d--\d\d-\d\d-\d\d")
ROUTE_SEGMENT = re.compile(rf"(?P<route>{ROUTE_NAME.pattern})--(?P<n>\d+)")


def route_name(drive: Path | None = None, when: float | None = None) -> str:
  """`<dongle>|<local time>`: the dongle id of the drive's own route name when it has one."""
  dongle = next((m.group(1) for part in reversed((drive or Path()).absolute().parts) if (m := DONGLE.match(part))), DONGLE_ID)
  return f"{dongle}|{time.strftime('%Y-%m-%d--%H-%M-%S', time.localtime(when))}"


def route_segment_name(route: str, index: int) -> str:
  return f"{route}--{index}"


def route_segments(folder: Path) -> list[Path]:
  """The route segment folders in `folder`, by route then number (segment 10 after 9)."""
  found = [(m.group("route"), int(m.group("n")), p) for p in folder.iterdir()
           if (m := ROUTE_SEGMENT.fullmatch(p.name)) and p.is_dir()] if folder.is_dir() else []
  return [p for *_, p in sorted(found)]


def run_of_segment(path: Path) -> Path | None:
  """The dualpilot run folder holding `path`, a route segment folder (or its log file), if any."""
  folder = path.absolute() if path.is_dir() else path.absolute().parent
  if ROUTE_SEGMENT.fullmatch(folder.name) and (folder.parent / "run.json").is_file():
    return folder.parent
  return None


def cache_dir() -> Path:
  """$DUALPILOT_CACHE, else ~/.cache/dualpilot."""
  d = Path(os.environ.get("DUALPILOT_CACHE", Path.home() / ".cache" / "dualpilot"))
  d.mkdir(parents=True, exist_ok=True)
  return d


STAND_IN_GENERATION = 2  # bumped when a stand-in's architecture changes: caches of the old one are not reused


def stand_in_model_path(name: str, size: str = "full") -> Path:
  """What `dualpilot models build` / `dualpilot demo` cache; the model daemons' default --model."""
  return cache_dir() / "models" / f"{size}-g{STAND_IN_GENERATION}" / f"{name}.onnx"
