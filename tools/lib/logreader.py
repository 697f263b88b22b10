"""Reader of dualpilot logs (loggerd's segments): Events in the order they were recorded.

Tolerant of what a crash leaves: a segment cut mid-flush is read up to its last whole zstd
frame, malformed events are skipped, and both are reported once on stderr.
"""
from __future__ import annotations

import sys
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import zstandard as zstd


def segments(log_dir: str | Path) -> list[Path]:
  d = Path(log_dir)
  if (d / "log").is_dir():
    d = d / "log"
  found = sorted(d.glob("rlog.*.zst"))
  if not found:
    raise FileNotFoundError(f"{log_dir}: no dualpilot log segments (rlog.NNN.zst)")
  return found


def _decompress_frames(data: bytes, name: str) -> bytes:
  """Every whole zstd frame of `data`; a cut-off last frame is dropped (and said)."""
  out, pos = [], 0
  while pos < len(data):
    try:
      dobj = zstd.ZstdDecompressor().decompressobj()
      chunk = dobj.decompress(data[pos:])
      if not dobj.eof:
        raise zstd.ZstdError("frame cut off")
      out.append(chunk)
      used = len(data) - pos - len(dobj.unused_data)
      pos += used
    except zstd.ZstdError:
      print(f"logreader: {name}: last {len(data) - pos} bytes are not a whole zstd frame (cut off by a crash?); "
            f"read up to them", file=sys.stderr)
      break
  return b"".join(out)


def _split_events(raw: bytes, name: str) -> Iterator[Any]:
  from msgs.schema import log
  try:
    for msg in log.Event.read_multiple_bytes(raw, traversal_limit_in_words=2**63):
      try:
        getattr(msg, msg.which())
      except Exception:  # an event of a schema this reader does not know: skip it
        continue
      yield msg
  except Exception as e:  # capnp raises KjException on a cut-off message at the end
    print(f"logreader: {name}: stops at a malformed event ({str(e).splitlines()[0][:120]})", file=sys.stderr)


def read_log(log_dir: str | Path, services: Iterable[str] | None = None) -> Iterator[Any]:
  wanted = set(services) if services is not None else None
  for seg in segments(log_dir):
    raw = _decompress_frames(seg.read_bytes(), seg.name)
    for ev in _split_events(raw, seg.name):
      if wanted is None or ev.which() in wanted:
        yield ev
