"""The zstd frames of a log segment: loggerd appends one whole frame per flush (a crash loses at
most the last second), then seals the finished segment into a single frame. Reading is tolerant
of what a crash or a bad disk leaves. A damaged frame is skipped and reading resynchronises at
the next intact one. A frame cut off by the end of the file (a copy that stopped, a full disk)
gives what its complete blocks hold: zstd decodes a frame block by block, so only the block the
cut went through is lost."""
from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import zstandard as zstd

ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"


@dataclass
class Damage:
  """What reading a segment had to skip."""
  bytes_skipped: int = 0
  frames_skipped: int = 0
  events_skipped: int = 0
  cut: bool = False       # the file ends inside a frame: what its complete blocks held was read
  bytes_lost: int = 0     # decompressed bytes the cut took, when the frame says its size
  notes: list[str] = field(default_factory=list)

  def __bool__(self) -> bool:
    return bool(self.bytes_skipped or self.events_skipped or self.cut)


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


def _cut_frame(data: bytes, pos: int) -> bytes | None:
  """What the complete blocks of a frame that the end of `data` cut off hold; None when the frame
  is damaged (a decoding error) rather than cut."""
  try:
    dobj = zstd.ZstdDecompressor().decompressobj()
    out = dobj.decompress(data[pos:])
  except zstd.ZstdError:
    return None
  return None if dobj.eof else out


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
    got = _one_frame(data, pos) if data.startswith(ZSTD_MAGIC, pos) else None
    if got is not None:
      yield got[0]
      pos = got[1]
      continue
    nxt = data.find(ZSTD_MAGIC, pos + 1)
    while nxt != -1 and _one_frame(data, nxt) is None:  # a magic inside damaged bytes is no frame
      nxt = data.find(ZSTD_MAGIC, nxt + 1)
    if nxt == -1 and data.startswith(ZSTD_MAGIC, pos) and (part := _cut_frame(data, pos)) is not None:
      size = _content_size(data, pos)
      damage.cut = True
      damage.notes.append(f"cut at byte {len(data)}, inside the zstd frame from byte {pos}: its complete blocks gave "
                          f"{len(part)}" + (f" of its {size}" if size >= 0 else "") + " bytes")
      damage.bytes_lost += max(size - len(part), 0)
      yield part
      return
    end = len(data) if nxt == -1 else nxt
    damage.frames_skipped += 1
    damage.bytes_skipped += end - pos
    damage.notes.append(f"bytes {pos}-{end} damaged or cut off" + ("" if nxt == -1 else "; resumed at the next intact frame"))
    pos = end
