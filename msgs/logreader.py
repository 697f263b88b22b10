"""Reader of dualpilot logs (loggerd's segments) and openpilot's (rlog / qlog, raw, .zst or .bz2):
Events in the order they were recorded. Both are cereal on the wire (msgs/log.capnp).

A segment is one or more zstd frames (common/zstd_frames.py), each holding whole Events and carrying a
checksum. The reader is tolerant of what a crash or a bad disk leaves. A damaged frame is
skipped and reading resynchronises at the next intact one. A file cut inside a frame (a sealed
segment is one frame) gives every whole event of the frame's complete blocks. Events that fail
validation are skipped. Each is reported on stderr in one line per segment, with what was lost.
"""
from __future__ import annotations

import bz2
import sys
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import capnp

from common.paths import log_segment_index, route_segments
from common.zstd_frames import ZSTD_MAGIC, Damage, decompress_frames
from msgs.messaging import MalformedMessage, decode_event, message_length

ROUTE_LOGS = ("rlog", "rlog.zst", "rlog.bz2", "qlog", "qlog.zst", "qlog.bz2")


def route_log(folder: Path) -> Path | None:
  """An openpilot segment folder's log: the rlog, else the qlog."""
  return next((folder / n for n in ROUTE_LOGS if (folder / n).is_file()), None)


def log_files(path: str | Path) -> list[Path]:
  """The files of a log, in order: a run folder (its route's segments, or an older run's log/),
  a folder of route segments, a dualpilot log folder (rlog.NNN.zst), an openpilot segment folder
  (its rlog, else its qlog), or one log file."""
  p = Path(path)
  if p.is_file():
    return [p]
  if p.is_dir() and not (p / "log").is_dir() and (found := route_log(p)) is not None:
    return [found]
  try:
    return segments(p)
  except FileNotFoundError:
    raise FileNotFoundError(f"{path}: no log here: neither a dualpilot run, a route's segment folders or a log folder "
                            f"(rlog.NNN.zst) nor an openpilot segment folder or rlog/qlog file") from None


def segments(log_dir: str | Path) -> list[Path]:
  """A run's log files in order: its route's segments (each folder's rlog, else its qlog), else
  the numbered segments of an older run's log/ or of a log folder."""
  d = Path(log_dir)
  if found := [log for folder in route_segments(d) if (log := route_log(folder)) is not None]:
    return found
  if (d / "log").is_dir():
    d = d / "log"
  numbered = sorted((i, p) for p in d.iterdir() if (i := log_segment_index(p.name)) is not None) if d.is_dir() else []
  found = [p for _, p in numbered]  # by number: segment 1000 after 999
  if not found:
    raise FileNotFoundError(f"{log_dir}: no log segments (route segment folders, or rlog.NNN.zst)")
  return found


def split_events(raw: bytes, damage: Damage) -> Iterator[Any]:
  """The Events of one decompressed frame, each validated as a bus message is."""
  pos, view = 0, memoryview(raw)
  while pos < len(raw):
    n = message_length(view, pos)
    if n is None:
      if damage.cut:  # the cut frame's last event: the cut took its end, as the line on the cut says
        return
      damage.events_skipped += 1
      damage.notes.append(f"{len(raw) - pos} bytes at the end of a frame are not a whole event")
      return
    try:
      yield decode_event(bytes(view[pos:pos + n]))
    except MalformedMessage as e:
      damage.events_skipped += 1
      damage.notes.append(f"malformed event skipped ({e})")
    pos += n


def read_segment(path: Path, damage: Damage | None = None, damaged: list[str] | None = None) -> Iterator[Any]:
  """One log file's Events: zstd frames (dualpilot's segments, openpilot's rlog.zst), bzip2
  (older openpilot routes) or raw (openpilot's uncompressed rlog). What was lost is said in one
  line: added to `damaged` when given (the caller shows it), else on stderr."""
  damage = Damage() if damage is None else damage
  data = path.read_bytes()
  if data.startswith(b"BZh"):
    try:
      data = bz2.decompress(data)
    except (OSError, ValueError) as e:
      damage.bytes_skipped, damage.notes = len(data), [f"not readable bzip2 ({e})"]
      data = b""
  read = 0
  frames = decompress_frames(data, damage) if data.startswith(ZSTD_MAGIC) else iter([data])
  for raw in frames:
    for ev in split_events(raw, damage):
      read += 1
      yield ev
  if damage:
    line = f"{path.name}: {damage_line(damage, read)}"
    if damaged is not None:
      damaged.append(line)
    else:
      print(f"logreader: {line}", file=sys.stderr)


def damage_line(damage: Damage, read: int) -> str:
  """One line on what reading a segment lost: the cut, the damaged stretches, the bad events."""
  parts = [f"the log was cut ({damage.cut})"] if damage.cut else []
  if damage.bytes_skipped:
    parts.append(f"skipped {damage.bytes_skipped} damaged bytes ({damage.frames_skipped} frames)")
  if damage.events_skipped:
    parts.append(f"skipped {damage.events_skipped} events ({damage.notes[0] if damage.notes else ''})")
  other = "the other " if damage.bytes_skipped or damage.events_skipped else ""
  return "; ".join(parts) + f"; read {other}{read} events" + (", up to the cut" if damage.cut else "")


def read_log(log_dir: str | Path, services: Iterable[str] | None = None, damaged: list[str] | None = None) -> Iterator[Any]:
  """Every Event of a log (see log_files for what `log_dir` may be), of `services` when given;
  a line per damaged or cut segment into `damaged` when given."""
  wanted = set(services) if services is not None else None
  for seg in log_files(log_dir):
    for ev in read_segment(seg, damaged=damaged):
      if wanted is None or ev.which() in wanted:
        yield ev


def as_data(payload: Any) -> Any:
  """A payload (struct or list of structs) as plain dicts and lists, without the AnyPointer slots
  dualpilot declares only to keep cereal's layout (a reader of nothing, equal to nothing)."""
  if hasattr(payload, "to_dict"):
    return _plain(payload.to_dict())
  return [_plain(p.to_dict()) for p in payload]


def _plain(value: Any) -> Any:
  if isinstance(value, dict):
    return {k: _plain(v) for k, v in value.items() if not isinstance(v, capnp.lib.capnp._DynamicObjectReader)}
  if isinstance(value, list):
    return [_plain(v) for v in value]
  return value
