"""VisionIPC-like frame transport: a ring of NV12 buffers in one shared-memory segment.

Frames never travel over ZeroMQ. The server writes a frame into the next buffer of its ring and
the publisher announces (bufferIndex, bufferSequence, frameId, timestamps) in `roadCameraBuffer`;
clients map the segment once and get zero-copy numpy views.

Each buffer has a seqlock: the writer makes its sequence odd before writing and even after. A
reader keeps the sequence it was announced and calls `VisionBuf.intact()` after it has read the
pixels: a changed sequence means the server overwrote the buffer while it was being read (the
reader was slower than the ring), and the result must be thrown away.

Segment: /dev/shm/dualpilot-<namespace>-<stream>. A server unlinks it on exit; a server that
was killed leaves it behind, and the next server of the same name replaces it, so none pile up.
"""
from __future__ import annotations

import atexit
import mmap
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.waiting import wait_until
from msgs.messaging import ipc_dir, namespace

SHM_DIR = Path(os.environ.get("DUALPILOT_SHM_DIR", "/dev/shm"))
MAGIC = 0x3130435049565044  # "DPVIPC01"
HEADER_SIZE = 4096
META_OFFSET = 64
META_FIELDS = 4  # sequence, frameId, timestampSof, timestampEof
PAGE = 4096


def remove_namespace(ns: str) -> None:
  """What a stack of namespace `ns` leaves: its frame segments and its folder of sockets and marks."""
  for p in SHM_DIR.glob(f"dualpilot-{ns}-*"):
    p.unlink(missing_ok=True)
  d = ipc_dir(ns)
  if d.exists():
    for p in sorted(d.rglob("*"), reverse=True):
      p.unlink(missing_ok=True) if not p.is_dir() else p.rmdir()
    d.rmdir()


def segment_path(stream: str, ns: str | None = None) -> Path:
  return SHM_DIR / f"dualpilot-{ns or namespace()}-{stream}"


def nv12_size(width: int, height: int) -> tuple[int, int]:
  """(offset of the UV plane, bytes of one buffer rounded up to a page)."""
  uv_offset = width * height
  size = uv_offset + width * ((height + 1) // 2)
  return uv_offset, (size + PAGE - 1) // PAGE * PAGE


class _Segment:
  def __init__(self, mm: mmap.mmap):
    self.mm = mm
    hdr = np.ndarray((8,), np.uint64, buffer=mm, offset=0)
    if int(hdr[0]) != MAGIC:
      raise ValueError("not a dualpilot frame segment")
    self.num_buffers, self.width, self.height, self.uv_offset, self.buf_size = (int(v) for v in hdr[1:6])
    self.meta = np.ndarray((self.num_buffers, META_FIELDS), np.uint64, buffer=mm, offset=META_OFFSET)
    self.y, self.uv = [], []
    for i in range(self.num_buffers):
      base = HEADER_SIZE + i * self.buf_size
      self.y.append(np.ndarray((self.height, self.width), np.uint8, buffer=mm, offset=base))
      self.uv.append(np.ndarray(((self.height + 1) // 2, self.width), np.uint8, buffer=mm,
                                offset=base + self.uv_offset))


class VisionIpcServer:
  def __init__(self, stream: str, width: int, height: int, num_buffers: int = 8):
    self.path = segment_path(stream)
    uv_offset, buf_size = nv12_size(width, height)
    total = HEADER_SIZE + num_buffers * buf_size
    self.path.unlink(missing_ok=True)  # a killed server's segment: replace it, never pile up
    fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    try:
      os.ftruncate(fd, total)
      # reserve the pages now: on a full /dev/shm a sparse segment would SIGBUS at the first frame
      os.posix_fallocate(fd, 0, total)
      mm = mmap.mmap(fd, total)
    except OSError:
      self.path.unlink(missing_ok=True)
      raise
    finally:
      os.close(fd)
    np.ndarray((8,), np.uint64, buffer=mm)[:6] = [MAGIC, num_buffers, width, height, uv_offset, buf_size]
    self.seg = _Segment(mm)
    self.next_index = 0
    atexit.register(self.close)

  def send(self, y: np.ndarray, uv: np.ndarray, frame_id: int, timestamp_sof: int,
           timestamp_eof: int | None = None) -> tuple[int, int, int]:
    """Write one NV12 frame into the next buffer; returns (bufferIndex, bufferSequence,
    timestampEof). Without a given EOF, the frame's end is the moment its copy completed."""
    i = self.next_index
    self.next_index = (i + 1) % self.seg.num_buffers
    meta = self.seg.meta[i]
    meta[0] += 1  # odd: being written
    self.seg.y[i][...] = y
    self.seg.uv[i][...] = uv
    eof = time.monotonic_ns() if timestamp_eof is None else timestamp_eof
    meta[1:] = (frame_id, timestamp_sof, eof)
    meta[0] += 1  # even: complete
    return i, int(meta[0]), eof

  def close(self) -> None:
    self.path.unlink(missing_ok=True)


@dataclass
class VisionBuf:
  """Zero-copy views of one frame; valid only while `intact()` says so."""
  y: np.ndarray
  uv: np.ndarray
  frame_id: int
  index: int
  sequence: int
  timestamp_sof: int
  timestamp_eof: int
  _meta: np.ndarray

  @property
  def u(self) -> np.ndarray:
    return self.uv[:, 0::2]

  @property
  def v(self) -> np.ndarray:
    return self.uv[:, 1::2]

  def intact(self) -> bool:
    return int(self._meta[0]) == self.sequence


class VisionIpcClient:
  def __init__(self, stream: str):
    self.path = segment_path(stream)
    self.seg: _Segment | None = None
    self._inode = -1

  def connect(self, timeout: float = 5.0) -> bool:
    return wait_until(self._open, timeout)

  def _open(self) -> bool:
    """Map the server's segment once it exists and has its header."""
    try:
      fd = os.open(self.path, os.O_RDONLY)
      try:
        st = os.fstat(fd)
        if st.st_size >= HEADER_SIZE:
          self.seg = _Segment(mmap.mmap(fd, st.st_size, prot=mmap.PROT_READ))
          self._inode = st.st_ino
          return True
      finally:
        os.close(fd)
    except (FileNotFoundError, ValueError):
      pass
    return False

  @property
  def width(self) -> int:
    return self.seg.width if self.seg else 0

  @property
  def height(self) -> int:
    return self.seg.height if self.seg else 0

  def _server_restarted(self) -> bool:
    try:
      return os.stat(self.path).st_ino != self._inode
    except FileNotFoundError:
      return False

  def get(self, index: int, frame_id: int, sequence: int) -> VisionBuf | None:
    """The announced frame, or None if its buffer already holds another frame."""
    if (self.seg is None or self._server_restarted()) and not self.connect(timeout=0):
      return None  # no server yet; a restarted server is mapped afresh (a stat: ~2 us a frame)
    if index >= self.seg.num_buffers:
      return None
    meta = self.seg.meta[index]
    if int(meta[0]) != sequence or int(meta[1]) != frame_id:
      return None
    return VisionBuf(self.seg.y[index], self.seg.uv[index], frame_id, index, sequence,
                     int(meta[2]), int(meta[3]), meta)
