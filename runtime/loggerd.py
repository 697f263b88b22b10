"""loggerd: records every logged service of the services table into segment files.

The run folder is an openpilot route (common/paths.py): a segment is the folder
`<dongle>|<time>--<n>` with its `rlog.zst`, the Events as received (serialized bytes,
concatenated), compressed as a series of independent zstd frames with checksums, one per flush
(at least every second). A process killed mid-segment leaves a file readable up to its last
flush. A finished segment is sealed into one frame, the layout openpilot's own tools read. The
replayed video goes into the first segment as `fcamera.hevc`.
loggerd never destroys data: a restarted loggerd continues at the next free index
(folders and files are created exclusively), and a failed write (disk full) is undone, counted
and retried at the next flush with the events kept in memory.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import signal
import sys
import time
from pathlib import Path

import zstandard as zstd

from common.paths import ROUTE_CAMERA, ROUTE_LOG, ROUTE_NAME, ROUTE_SEGMENT, SEGMENT_SECONDS, route_name, route_segment_name, route_segments
from common.zstd_frames import stream_frames
from msgs.messaging import MalformedMessage, decode_event, drain_sock_raw, sub_sock_of
from msgs.services import SERVICES
from runtime import graph
from runtime.graph import services_arg
from runtime.lib.daemon import daemon_setup, heartbeat, mark_ready, signals_held

DAEMON = "loggerd"
BEAT_S = 0.5  # the loop tells the manager it turns this often (the manager's hang limit is seconds)
QUIET_MS = 100  # the final drain ends after this long without a message ...
FINAL_DRAIN_S = 2.0  # ... or after this long
NICE = 10  # loggerd is no part of the path from a frame to the car: it yields the CPU to the ones that are
MAX_BUFFER_BYTES = 512 << 20  # events kept in memory while the disk refuses them; beyond, the oldest go
COMPRESSION = {"level": 3, "write_checksum": True}
SEAL_CHUNK = 1 << 20  # bytes a seal decompresses at a time
BATCH_S = 0.1  # after a wake-up loggerd rests this long: the messages of 100 ms are taken together (it flushes each second)


def next_free_index(out: Path, route: str) -> int:
  used = [int(m.group("n")) for p in route_segments(out) if (m := ROUTE_SEGMENT.fullmatch(p.name)) and m.group("route") == route]
  return max(used, default=-1) + 1


def place_video(video: Path, segment: Path) -> None:
  """The replayed video beside the first segment's log: a hard link, else a copy."""
  target = segment / ROUTE_CAMERA
  try:
    os.link(video, target)
  except OSError:
    try:
      shutil.copyfile(video, target)
    except OSError as e:
      print(f"{DAEMON}: cannot place {video} as {target} ({e.strerror}); the log is kept without it", file=sys.stderr, flush=True)


class Logger:
  def __init__(self, out: Path, segment_seconds: float, flush_seconds: float = 1.0, route: str | None = None,
               video: Path | None = None):
    """`route`: the route's name (default: one of now, with dualpilot's dongle id)."""
    self.out, self.route, self.video = out, route or route_name(), video
    self.out.mkdir(parents=True, exist_ok=True)
    self.segment_seconds, self.flush_seconds = segment_seconds, flush_seconds
    self.compressor = zstd.ZstdCompressor(**COMPRESSION)
    self.index = next_free_index(out, route) - 1
    self.fd: int | None = None
    self.buffer: list[bytes] = []
    self.buffered = 0
    self.counts: dict[str, int] = dict.fromkeys(SERVICES, 0)
    self.malformed = self.write_errors = self.failing = self.dropped = 0
    self.segment_start = self.last_flush = 0.0
    self.new_segment()

  def new_segment(self) -> None:
    """Flush into the current segment, then continue in a new one (the current one stays open
    when the new one cannot be created)."""
    index = self.index
    while True:  # exclusive: never truncate what another (earlier) loggerd wrote, never follow a symlink
      index += 1
      folder = self.out / route_segment_name(self.route, index)
      try:
        os.mkdir(folder)
        fd = os.open(folder / ROUTE_LOG, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644)
        break
      except FileExistsError:
        continue
      except OSError as e:
        if self.fd is None:
          raise
        self.write_errors += 1
        print(f"{DAEMON}: cannot create {folder.name} ({e.strerror}); staying in {self.path.parent.name}",
              file=sys.stderr, flush=True)
        self.segment_start = time.monotonic()
        return
    self.close()
    self.fd, self.index = fd, index
    if index == 0 and self.video is not None:
      place_video(self.video, folder)
    self.segment_start = self.last_flush = time.monotonic()

  @property
  def path(self) -> Path:
    """The current segment's log file."""
    return self.out / route_segment_name(self.route, self.index) / ROUTE_LOG

  def write(self, service: str, dat: bytes) -> None:
    self.buffer.append(dat)
    self.buffered += len(dat)
    self.counts[service] += 1
    while self.buffered > MAX_BUFFER_BYTES and len(self.buffer) > 1:
      self.buffered -= len(self.buffer.pop(0))
      self.dropped += 1

  def flush(self) -> None:
    self.last_flush = time.monotonic()
    if not self.buffer or self.fd is None:
      return
    frame = self.compressor.compress(b"".join(self.buffer))  # one whole zstd frame
    with signals_held(signal.SIGTERM):  # a stop between the write and the clear would log these events twice
      self._write_frame(frame)

  def _write_frame(self, frame: bytes) -> None:
    """The frame of the buffered events onto the disk, and the buffer cleared; or, on a write
    error, the file as it was and the events kept for the next flush."""
    start = os.lseek(self.fd, 0, os.SEEK_CUR)
    try:
      write_all(self.fd, frame)
    except OSError as e:
      os.ftruncate(self.fd, start)  # a partial frame would only be skipped by readers: undo it
      os.lseek(self.fd, start, os.SEEK_SET)
      self.write_errors += 1
      self.failing += 1
      if self.failing == 1 or self.failing % 60 == 0:
        print(f"{DAEMON}: cannot write {self.path} ({e.strerror}); keeping "
              f"{len(self.buffer)} events in memory and retrying every {self.flush_seconds:g} s", file=sys.stderr, flush=True)
      return
    if self.failing:
      lost = f"{self.dropped} oldest events dropped (memory bound)" if self.dropped else "nothing lost"
      print(f"{DAEMON}: writing again after {self.failing} failed flushes; {lost}", file=sys.stderr, flush=True)
      self.failing = 0
    self.buffer.clear()
    self.buffered = 0

  def tick(self) -> None:
    now = time.monotonic()
    if now - self.last_flush >= self.flush_seconds:
      self.flush()
    if now - self.segment_start >= self.segment_seconds:
      self.new_segment()

  def close(self) -> None:
    if self.fd is not None:
      self.flush()
      if self.buffer:
        print(f"{DAEMON}: exiting with {len(self.buffer)} events the disk refused", file=sys.stderr, flush=True)
      os.close(self.fd)
      self.fd = None
      seal(self.path)


def write_all(fd: int, data: bytes) -> None:
  """All of `data`, on the disk (os.write may write less than asked)."""
  written = 0
  while written < len(data):
    written += os.write(fd, data[written:])
  os.fsync(fd)


def seal(path: Path) -> None:
  """Rewrite a finished segment as one zstd frame that states its size, as openpilot's rlog.zst:
  openpilot's LogReader (`zstd.decompress`) reads only a file's first frame, and only when its
  header holds the size. The flushed frames are streamed through in chunks, twice (to learn the
  size, then to compress), so loggerd never holds the segment in memory. Atomic (a new file
  renamed over the old): a crash meanwhile leaves the flushed frames, which dualpilot's reader
  reads. A damaged segment is left as it is. Its compressor is its own: the workspace zstd sizes
  for a whole segment is freed after, instead of staying with the flushes' compressor."""
  tmp = path.with_name(path.name + ".sealing")
  try:
    size = sum(len(chunk) for chunk in stream_frames(path, SEAL_CHUNK))
    with open(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW, 0o644), "wb") as f, \
         zstd.ZstdCompressor(**COMPRESSION).stream_writer(f, size=size, closefd=False) as out:
      for chunk in stream_frames(path, SEAL_CHUNK):
        out.write(chunk)
    os.replace(tmp, path)
  except zstd.ZstdError:  # damaged: left as it is, for the tolerant reader
    tmp.unlink(missing_ok=True)
  except OSError as e:  # a full disk: the unsealed segment stays, readable by dualpilot
    print(f"{DAEMON}: cannot seal {path} into one frame ({e.strerror}); left as flushed", file=sys.stderr, flush=True)
    with contextlib.suppress(OSError):
      tmp.unlink()


def main(argv: list[str] | None = None) -> int:
  daemon_setup(DAEMON)
  os.nice(NICE)  # as openpilot's loggerd, not realtime; raising one's own niceness needs no privilege
  p = argparse.ArgumentParser(prog=DAEMON, description=__doc__)
  p.add_argument("--out", required=True, type=Path, help="the run folder: the route's segment folders go in it")
  p.add_argument("--route", default=None, help="the route's name, <dongle>|<YYYY-MM-DD--HH-MM-SS> (default: now, "
                 "with dualpilot's dongle id)")
  p.add_argument("--video", type=Path, default=None, help="the replayed video, kept as the first segment's fcamera.hevc")
  p.add_argument("--segment-seconds", type=float, default=SEGMENT_SECONDS, help="a new segment this often")
  p.add_argument("--services", type=services_arg, default=(), metavar="SERVICE,...",
                 help="the logged services the run publishes (the process table's; default: every logged one)")
  args = p.parse_args(argv)
  if args.route is not None and not ROUTE_NAME.fullmatch(args.route):
    p.error(f"--route {args.route!r}: not a route name (16 hex digits, '|', then YYYY-MM-DD--HH-MM-SS)")

  logged = frozenset(graph.loggerd(args.services).inputs)
  inputs = sub_sock_of(sorted(logged))  # one socket for all: one poll and one drain a wake-up
  logger = Logger(args.out, args.segment_seconds, route=args.route, video=args.video)
  # ready now: a subscription completes when its publisher binds, and the publishers that must not
  # lose a message (camerad's frames; controlsd and planmerger in lockstep) wait for it themselves
  mark_ready(DAEMON)

  def record() -> None:
    for dat in drain_sock_raw(inputs):
      try:
        service = decode_event(dat).which()
      except MalformedMessage:
        service = None
      if service not in logged:  # never logged: one bad frame would desync the whole segment
        logger.malformed += 1
        continue
      logger.write(service, dat)  # the bytes as received

  beat = 0.0
  try:
    while True:
      ready = inputs.poll(100)
      woke = time.monotonic()
      if ready:
        record()
      logger.tick()
      if ready:  # one wake-up per batch, not per message: the socket queues what comes meanwhile
        time.sleep(max(0.0, woke + BATCH_S - time.monotonic()))
      if (now := time.monotonic()) - beat >= BEAT_S:
        heartbeat(DAEMON)
        beat = now
  finally:  # stopped (last, after the others): keep what reached us and what is still on its way
    deadline = time.monotonic() + FINAL_DRAIN_S
    while time.monotonic() < deadline and inputs.poll(QUIET_MS):
      record()
    logger.close()


if __name__ == "__main__":
  sys.exit(main())
