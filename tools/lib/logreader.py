"""Reader of dualpilot logs (loggerd's segments): Events in the order they were recorded.

A segment is a series of independent zstd frames, each holding whole Events and carrying a
checksum. The reader is tolerant of what a crash or a bad disk leaves: a damaged frame is
skipped and reading resynchronises at the next intact one; a cut-off last frame is read up to
its last whole frame; events that fail validation are skipped. Each is reported on stderr, once
per segment, with what was skipped.
"""
from __future__ import annotations

import sys
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zstandard as zstd

from common.paths import log_segment_index
from msgs.messaging import MalformedMessage, decode_event, message_length

ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"


@dataclass
class Damage:
  """What reading a segment had to skip."""
  bytes_skipped: int = 0
  frames_skipped: int = 0
  events_skipped: int = 0
  notes: list[str] = field(default_factory=list)

  def __bool__(self) -> bool:
    return bool(self.bytes_skipped or self.events_skipped)


def segments(log_dir: str | Path) -> list[Path]:
  d = Path(log_dir)
  if (d / "log").is_dir():
    d = d / "log"
  numbered = sorted((i, p) for p in d.iterdir() if (i := log_segment_index(p.name)) is not None) if d.is_dir() else []
  found = [p for _, p in numbered]  # by number: segment 1000 after 999
  if not found:
    raise FileNotFoundError(f"{log_dir}: no dualpilot log segments (rlog.NNN.zst)")
  return found


def _one_frame(data: bytes, pos: int) -> tuple[bytes, int] | None:
  """The zstd frame at `pos` decompressed, and where it ends; None when it is damaged or cut off."""
  try:
    dobj = zstd.ZstdDecompressor().decompressobj()
    out = dobj.decompress(data[pos:])
  except zstd.ZstdError:
    return None
  if not dobj.eof:
    return None
  return out, len(data) - len(dobj.unused_data)


def decompress_frames(data: bytes, damage: Damage) -> Iterator[bytes]:
  """Every intact zstd frame of `data`; damaged stretches are skipped up to the next intact frame."""
  pos = 0
  while pos < len(data):
    got = _one_frame(data, pos) if data.startswith(ZSTD_MAGIC, pos) else None
    if got is not None:
      yield got[0]
      pos = got[1]
      continue
    nxt = data.find(ZSTD_MAGIC, pos + 1)
    while nxt != -1 and _one_frame(data, nxt) is None:  # a magic inside damaged bytes is no frame
      nxt = data.find(ZSTD_MAGIC, nxt + 1)
    end = len(data) if nxt == -1 else nxt
    damage.frames_skipped += 1
    damage.bytes_skipped += end - pos
    damage.notes.append(f"bytes {pos}-{end} damaged or cut off" + ("" if nxt == -1 else "; resumed at the next intact frame"))
    pos = end


def split_events(raw: bytes, damage: Damage) -> Iterator[Any]:
  """The Events of one decompressed frame, each validated as a bus message is."""
  pos, view = 0, memoryview(raw)
  while pos < len(raw):
    n = message_length(view, pos)
    if n is None:
      damage.events_skipped += 1
      damage.notes.append(f"{len(raw) - pos} bytes at the end of a frame are not a whole event")
      return
    try:
      yield decode_event(bytes(view[pos:pos + n]))
    except MalformedMessage as e:
      damage.events_skipped += 1
      damage.notes.append(f"malformed event skipped ({e})")
    pos += n


def read_segment(path: Path, damage: Damage | None = None) -> Iterator[Any]:
  damage = Damage() if damage is None else damage
  for raw in decompress_frames(path.read_bytes(), damage):
    yield from split_events(raw, damage)
  if damage:
    first = damage.notes[0] if damage.notes else ""
    print(f"logreader: {path.name}: skipped {damage.bytes_skipped} damaged bytes ({damage.frames_skipped} frames) and "
          f"{damage.events_skipped} events; read the rest (first: {first})", file=sys.stderr)


def read_log(log_dir: str | Path, services: Iterable[str] | None = None) -> Iterator[Any]:
  wanted = set(services) if services is not None else None
  for seg in segments(log_dir):
    for ev in read_segment(seg):
      if wanted is None or ev.which() in wanted:
        yield ev
