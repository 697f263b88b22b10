"""Logged CAN from any of the formats users have, as one stream of CanFrames on the log's clock.

- a comma2k19 segment folder (processed_log/CAN/raw_can)
- an openpilot rlog / qlog (`.bz2`, `.zst` or raw), or a route's segment folder holding one,
  read with opendbc's LogReader (events other than `can` skipped)
- a dualpilot log folder (loggerd's segments) or one segment file, its `can` service
- `candump -L` logs (.log) and python-can's asc / blf, read with python-can's LogReader
Buses >= 128 are the panda's echoes of frames it sent (192+ rejected ones): kept as they are,
so the caller decides.
"""
from __future__ import annotations

import bz2
import re
import struct
import tempfile
from collections.abc import Iterator
from pathlib import Path

from common.can import CanFrame, seconds_ns
from common.comma2k19 import DriveError, Segment
from common.paths import log_segment_index, run_of_segment
from msgs.cereal_can import can_frames
from msgs.logreader import read_log, read_segment, route_log, segments


def detect_format(path: Path) -> str:
  if path.is_dir():
    if (path / "processed_log/CAN/raw_can/t").exists():
      return "comma2k19"
    try:
      segments(path)
      return "dualpilot"
    except FileNotFoundError:
      pass
    if route_log(path) is not None:
      return "openpilot-route"
    raise DriveError(f"{path}: a folder with no comma2k19 raw_can, no dualpilot log (rlog.NNN.zst) and no "
                     f"openpilot rlog/qlog")
  name = path.name.lower()
  if name.endswith((".asc", ".blf")):
    return "python-can"
  if name.endswith(".log"):
    return "candump"
  if log_segment_index(path.name) is not None or run_of_segment(path) is not None:
    return "dualpilot-segment"  # a flushed segment has several zstd frames: openpilot's reader reads the first
  if "rlog" in name or "qlog" in name or name.endswith((".bz2", ".zst")):
    return "openpilot"
  raise DriveError(f"{path}: unknown CAN log format (comma2k19 folder, rlog/qlog(.bz2|.zst), .log, .asc, .blf)")


def read_can_log(path: str | Path, pad=None) -> Iterator[CanFrame]:
  """Every frame of the log in time order. `pad(address, data, bus)` restores frame lengths where
  the log lost them (comma2k19 strips trailing zero bytes)."""
  path = Path(path)
  if not path.exists():
    raise DriveError(f"{path}: no such CAN log")
  fmt = detect_format(path)
  if fmt == "comma2k19":
    yield from _comma2k19(path, pad)
  elif fmt == "openpilot":
    yield from _openpilot(path)
  elif fmt == "openpilot-route":
    yield from _openpilot(route_log(path))
  elif fmt in ("dualpilot", "dualpilot-segment"):
    events = read_log(path, services={"can"}) if fmt == "dualpilot" else read_segment(path)
    for ev in events:
      if ev.which() != "can":
        continue
      yield from can_frames(ev.can, ev.logMonoTime)
  else:
    yield from _python_can(path)


def _comma2k19(path: Path, pad) -> Iterator[CanFrame]:
  yield from Segment(path).can_frames(pad)


def _openpilot(path: Path) -> Iterator[CanFrame]:
  from opendbc.car.logreader import LogReader

  def can_events(fn: str) -> list[CanFrame]:
    # only_union_types: skip the events outside opendbc's 5-member union (every real rlog has them)
    return [CanFrame(c.address, bytes(c.dat), c.src, e.logMonoTime)
            for e in LogReader(fn, only_union_types=True) if e.which() == "can" for c in e.can]

  try:
    if path.name.endswith(".bz2"):  # opendbc reads zstd and raw logs; bz2 (older routes) is unpacked first
      with tempfile.NamedTemporaryFile(suffix=".rlog") as tmp:
        tmp.write(bz2.decompress(path.read_bytes()))
        tmp.flush()
        events = can_events(tmp.name)
    else:
      events = can_events(str(path))
  except Exception as e:  # bz2's OSError, zstd's ZstdError, capnp's KjException: all mean "not an rlog"
    raise DriveError(f"{path}: not a readable openpilot rlog/qlog ({type(e).__name__}: "
                     f"{str(e).splitlines()[0][:120] if str(e) else 'no detail'})") from None
  yield from sorted(events, key=lambda f: f.t_ns)  # stable: an event's frames keep their order


def _python_can(path: Path) -> Iterator[CanFrame]:
  import can
  from can.io.blf import BLFParseError
  if path.suffix.lower() == ".log":
    _check_candump(path)
  channels: dict[object, int] = {}
  try:
    for msg in can.LogReader(str(path)):
      if msg.is_error_frame or msg.is_remote_frame:
        continue
      yield CanFrame(msg.arbitration_id, bytes(msg.data), _bus_number(msg.channel, channels), seconds_ns(msg.timestamp))
  except (ValueError, OSError, struct.error, can.CanError, BLFParseError) as e:
    detail = str(e).splitlines()[0][:120] if str(e) else type(e).__name__
    raise DriveError(f"{path}: not a readable {path.suffix} CAN log ({detail})") from None


CANDUMP_LINE = re.compile(r"\(\d+(\.\d+)?\)\s+\S+\s+[0-9A-Fa-f]{1,8}(#[0-9A-Fa-f]*|##[0-9A-Fa-f]+|#R\d*)(\s+[RT])?")


def _check_candump(path: Path) -> None:
  """candump -L lines are `(time) channel id#data`; say which line is not, before replaying any."""
  try:
    with open(path, errors="replace") as f:
      for number, line in enumerate(f, 1):
        if line.strip() and not CANDUMP_LINE.fullmatch(line.strip()):
          raise DriveError(f"{path}:{number}: not a candump -L line ({line.strip()[:60]!r}); expected `(1.000000) can0 123#1122`")
  except UnicodeDecodeError:
    raise DriveError(f"{path}: not a text candump -L log") from None


def _bus_number(channel: object, seen: dict[object, int]) -> int:
  """can0 / vcan1 / 2 -> the trailing number; names without one are numbered as they appear."""
  if isinstance(channel, int):
    return channel
  m = re.search(r"(\d+)$", str(channel or ""))
  if m:
    return int(m.group(1))
  return seen.setdefault(channel, len(seen))
