"""The zstd frames of a log segment: loggerd appends one whole frame per flush (a crash loses at
most the last second), then seals the finished segment into a single frame. Reading is tolerant
of what a crash or a bad disk leaves. A damaged frame is skipped and reading resynchronises at
the next intact one. A frame cut off by the end of the file (a copy that stopped, a full disk)
gives what its complete blocks hold: zstd decodes a frame block by block, so only the block the
cut went through is lost."""
from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import zstandard as zstd

ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"
CHUNK = 1 << 17  # bytes of a frame fed to the decoder at a time


@dataclass
class Damage:
  """What reading a segment had to skip."""
  bytes_skipped: int = 0
  frames_skipped: int = 0
  events_skipped: int = 0
  cut: str = ""  # where the file ends inside a frame and how much of it was read; "" when it does not
  notes: list[str] = field(default_factory=list)

  def __bool__(self) -> bool:
    return bool(self.bytes_skipped or self.events_skipped or self.cut)


def _decode(data: bytes, pos: int) -> tuple[bytes, int | None] | None:
  """The zstd frame at `pos` decompressed, and where it ends (None when the end of `data` cut it:
  then what its complete blocks hold); None when it is damaged (a decoding error). The input goes
  in by chunks of a view, so finding where a frame ends copies no more than a chunk of the rest."""
  view, dobj, parts, at = memoryview(data), zstd.ZstdDecompressor().decompressobj(), [], pos
  try:
    while at < len(data) and not dobj.eof:
      end = min(at + CHUNK, len(data))
      parts.append(dobj.decompress(view[at:end]))
      at = end
  except zstd.ZstdError:
    return None
  return b"".join(parts), at - len(dobj.unused_data) if dobj.eof else None


def _whole(data: bytes, pos: int) -> bool:
  got = _decode(data, pos)
  return got is not None and got[1] is not None


def _content_size(data: bytes, pos: int) -> int:
  """The decompressed size a frame's header declares, or -1 when it declares none."""
  try:
    return zstd.frame_content_size(data[pos:pos + 18])
  except zstd.ZstdError:
    return -1


def decompress_frames(data: bytes, damage: Damage) -> Iterator[bytes]:
  """Every intact zstd frame of `data`; damaged stretches are skipped up to the next intact frame."""
  pos = 0
  while pos < len(data):
    got = _decode(data, pos) if data.startswith(ZSTD_MAGIC, pos) else None
    if got is not None and got[1] is not None:
      yield got[0]
      pos = got[1]
      continue
    nxt = data.find(ZSTD_MAGIC, pos + 1)
    while nxt != -1 and not _whole(data, nxt):  # a magic inside damaged bytes is no frame
      nxt = data.find(ZSTD_MAGIC, nxt + 1)
    if nxt == -1 and got is not None:  # the last frame, cut by the end of the file: its complete blocks
      size = _content_size(data, pos)
      damage.cut = (f"cut at byte {len(data)}, inside the zstd frame from byte {pos}: its complete blocks gave "
                    f"{len(got[0])}" + (f" of its {size}" if size >= 0 else "") + " bytes")
      yield got[0]
      return
    end = len(data) if nxt == -1 else nxt
    damage.frames_skipped += 1
    damage.bytes_skipped += end - pos
    damage.notes.append(f"bytes {pos}-{end} damaged or cut off" + ("" if nxt == -1 else "; resumed at the next intact frame"))
    pos = end


def stream_frames(path: Path, chunk: int) -> Iterator[bytes]:
  """A file's zstd frames decompressed one after another, `chunk` bytes of the file read at a
  time, so that memory holds no whole file. Strict, unlike decompress_frames: ZstdError when a
  frame is damaged or cut off by the end of the file."""
  with open(path, "rb") as f:
    dobj, pending = None, b""
    while data := pending or f.read(chunk):
      dobj = dobj or zstd.ZstdDecompressor().decompressobj()
      if out := dobj.decompress(data):
        yield out
      pending = b""
      if dobj.eof:  # a frame ended inside this chunk: what follows it starts the next one
        pending, dobj = dobj.unused_data, None
    if dobj is not None:
      raise zstd.ZstdError(f"{path}: its last frame is cut off")
