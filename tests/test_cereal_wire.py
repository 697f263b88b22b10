"""Both directions of the wire, with openpilot's own reader and writer (openpilot-logging's
LogReader and cereal's schema, in processes of their own: tests/cereal_client.py).

A dualpilot log, as loggerd writes it, read by openpilot's LogReader: every event, in order, each
shared service as itself with the same values in every field we set; ours in cereal's custom slots.
A log written with cereal's schema (raw, .zst and .bz2, as openpilot routes hold them) read by
dualpilot's reader, `dualpilot logcat --log` and `dualpilot report`: the same values back.
"""
from __future__ import annotations

import bz2
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import zstandard

from common.paths import route_name, route_segments
from msgs.logreader import as_data, read_log
from msgs.messaging import LIST_SERVICES, new_message
from msgs.schema import log
from msgs.services import SERVICES
from runtime.loggerd import Logger
from tests.conftest import REPO
from tests.schema_fill import fill

CUSTOM = {f.proto.name: int(f.proto.ordinal.explicit) for f in log.Event.schema.fields.values()
          if 107 <= f.proto.ordinal.explicit <= 116 or 136 <= f.proto.ordinal.explicit <= 145}
SHARED = [s for s in SERVICES if s not in CUSTOM]
# what an openpilot route holds besides the services dualpilot publishes
ROUTE_ONLY = ["initData", "carParams", "roadEncodeIdx"]
RENAMED = {"torque": "steer"}  # CarControl.Actuators: opendbc's name, cereal 0.1.5's


def cereal_name(service: str) -> str:
  """What cereal calls the Event member: ours in custom slots are its customReservedN."""
  if service not in CUSTOM:
    return service
  ordinal = CUSTOM[service]
  return f"customReserved{ordinal - 107 if ordinal <= 116 else ordinal - 126}"


def cereal(*args: str) -> list[list]:
  out = subprocess.run([sys.executable, "-m", "tests.cereal_client", *args], cwd=REPO, capture_output=True, text=True)
  assert out.returncode == 0, out.stderr
  return [json.loads(line) for line in out.stdout.splitlines()]


def _owned(value: Any) -> Any:
  """Plain data without the fields dualpilot never sets (cereal's placeholders here), bytes as hex."""
  if isinstance(value, dict):
    return {k: _owned(v) for k, v in value.items() if not k.endswith(("Unused", "DEPRECATED"))}
  if isinstance(value, list):
    return [_owned(v) for v in value]
  return value.hex() if isinstance(value, bytes) else value


def ours(event: Any) -> list:
  which = event.which()
  return [which, event.valid, _owned(as_data(getattr(event, which)))]


def differences(mine: Any, theirs: Any, path: str = "") -> list[str]:
  """Every field of `mine` must be in `theirs`, equal; `theirs` may hold more (fields we do not declare)."""
  if isinstance(mine, dict):
    if not isinstance(theirs, dict):
      return [f"{path}: {theirs!r} where we have a struct"]
    return [d for k, v in mine.items() for d in
            (differences(v, theirs[RENAMED.get(k, k)], f"{path}.{k}") if RENAMED.get(k, k) in theirs
             else [f"{path}.{k}: not in cereal's"])]
  if isinstance(mine, list) and isinstance(theirs, list) and len(mine) == len(theirs):
    return [d for i, (a, b) in enumerate(zip(mine, theirs, strict=True)) for d in differences(a, b, f"{path}[{i}]")]
  return [] if mine == theirs else [f"{path}: ours {mine!r}, cereal's {theirs!r}"]


def _filled(service: str, k: int) -> Any:
  m = new_message(service, 2 if service in LIST_SERVICES else None, valid=k % 3 != 1)
  m.logMonoTime = 1_000_000_000 + k
  payload = getattr(m, service)
  for item in payload if service in LIST_SERVICES else [payload]:
    fill(item)
  return m


def test_openpilots_logreader_reads_a_dualpilot_log(tmp_path):
  log_dir = tmp_path / "run"
  sent = []
  route = route_name()
  for seg in range(2):  # two segments, as loggerd rotates them
    logger = Logger(log_dir, segment_seconds=60, route=route)
    for k, service in enumerate(SERVICES):
      m = _filled(service, 100 * seg + k)
      logger.write(service, m.to_bytes())
      sent.append(m)
      if k % 5 == 4:
        logger.flush()  # a frame per flush while recording; closing seals them into one
    logger.close()
  files = [str(folder / "rlog.zst") for folder in route_segments(log_dir)]
  assert [Path(f).parent.name for f in files] == [f"{route}--0", f"{route}--1"]
  got = cereal("read", *files)
  assert [g[0] for g in got] == [cereal_name(m.which()) for m in sent]  # every event, in order; ours in the custom slots
  for m, (which, valid, body) in zip(sent, got, strict=True):
    assert valid == m.valid, which
    if m.which() in SHARED:
      assert differences(ours(m)[2], body, which) == []
  # and opendbc's reader (its own minimal rlog schema) finds the same CAN
  from opendbc.car.logreader import LogReader
  theirs = [[(c.address, bytes(c.dat), c.src) for c in e.can] for f in files
            for e in LogReader(f, only_union_types=True) if e.which() == "can"]
  assert theirs == [[(c.address, bytes(c.dat), c.src) for c in m.can] for m in sent if m.which() == "can"] != []


def test_dualpilot_reads_a_log_written_with_cerealS_schema(tmp_path, capsys):
  route = tmp_path / "a2a0ccea32023010--2024-01-01--00-00-00--0"
  route.mkdir()
  written = cereal("filled", str(route / "rlog"), json.dumps(SHARED + ROUTE_ONLY))
  raw = (route / "rlog").read_bytes()
  for name, data in (("rlog.zst", zstandard.ZstdCompressor(level=10).compress(raw)), ("rlog.bz2", bz2.compress(raw))):
    (tmp_path / name).write_bytes(data)
  for path in (route, tmp_path / "rlog.zst", tmp_path / "rlog.bz2"):  # a route's segment folder, its files
    got = [ours(e) for e in read_log(path)]
    assert [g[0] for g in got] == [w[0] for w in written] and [g[1] for g in got] == [w[1] for w in written]
    for (which, _, mine), (_, _, theirs) in zip(got, written, strict=True):
      assert differences(mine, theirs, which) == []
  assert "skipped" not in capsys.readouterr().err  # nothing taken for damage
  # the command-line readers: logcat prints a route's events, report counts its services
  cli = [sys.executable, "-m", "tools.cli"]
  out = subprocess.run([*cli, "logcat", "--log", str(route), "carParams", "--json"], cwd=REPO, capture_output=True, text=True)
  assert out.returncode == 0 and [json.loads(line)["carParams"]["carFingerprint"] for line in out.stdout.splitlines()] == [
    next(w[2]["carFingerprint"] for w in written if w[0] == "carParams")]
  out = subprocess.run([*cli, "report", str(route), "--json"], cwd=REPO, capture_output=True, text=True)
  assert out.returncode == 0, out.stderr
  got = {s: v["count"] + v["outside_drive"] for s, v in json.loads(out.stdout)["services"].items()}
  assert {s: n for s, n in got.items() if n} == dict.fromkeys(SHARED, 1)
