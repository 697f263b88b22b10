"""loggerd: records every logged service of the services table into segment files.

A segment is `rlog.NNN.zst` in the log folder: the Events as received (serialized bytes,
concatenated), compressed as a series of independent zstd frames, one per flush (at least every
second). A process killed mid-segment leaves a file readable up to its last flush.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import zmq
import zstandard as zstd

from msgs.messaging import MalformedMessage, decode_event, drain_sock_raw, sub_sock
from msgs.services import SERVICES
from runtime.lib.daemon import exit_on_sigterm, mark_ready

DAEMON = "loggerd"


def segment_name(index: int) -> str:
  return f"rlog.{index:03d}.zst"


class Logger:
  def __init__(self, out: Path, segment_seconds: float, flush_seconds: float = 1.0):
    self.out = out
    self.out.mkdir(parents=True, exist_ok=True)
    self.segment_seconds, self.flush_seconds = segment_seconds, flush_seconds
    self.compressor = zstd.ZstdCompressor(level=3)
    self.index = -1
    self.file = None
    self.buffer: list[bytes] = []
    self.counts: dict[str, int] = dict.fromkeys(SERVICES, 0)
    self.malformed = 0
    self.segment_start = self.last_flush = 0.0
    self.new_segment()

  def new_segment(self) -> None:
    self.close()
    self.index += 1
    self.file = open(self.out / segment_name(self.index), "wb")  # noqa: SIM115 (kept open across calls)
    self.segment_start = self.last_flush = time.monotonic()

  def write(self, service: str, dat: bytes) -> None:
    self.buffer.append(dat)
    self.counts[service] += 1

  def flush(self) -> None:
    if self.buffer and self.file is not None:
      self.file.write(self.compressor.compress(b"".join(self.buffer)))  # one whole zstd frame
      self.file.flush()
      os.fsync(self.file.fileno())
      self.buffer.clear()
    self.last_flush = time.monotonic()

  def tick(self) -> None:
    now = time.monotonic()
    if now - self.last_flush >= self.flush_seconds:
      self.flush()
    if now - self.segment_start >= self.segment_seconds:
      self.new_segment()

  def close(self) -> None:
    if self.file is not None:
      self.flush()
      self.file.close()
      self.file = None


def main(argv: list[str] | None = None) -> int:
  exit_on_sigterm()
  p = argparse.ArgumentParser(prog=DAEMON, description=__doc__)
  p.add_argument("--out", required=True, type=Path, help="log folder")
  p.add_argument("--segment-seconds", type=float, default=60.0)
  args = p.parse_args(argv)

  logged = [s for s, svc in SERVICES.items() if svc.logged]
  socks = {sub_sock(s): s for s in logged}
  poller = zmq.Poller()
  for sock in socks:
    poller.register(sock, zmq.POLLIN)
  logger = Logger(args.out, args.segment_seconds)
  time.sleep(0.3)  # let the subscriptions connect before saying we are ready
  mark_ready(DAEMON)
  try:
    while True:
      for sock, _ in poller.poll(100):
        service = socks[sock]
        for dat in drain_sock_raw(sock):
          try:
            decode_event(dat, service)
          except MalformedMessage:
            logger.malformed += 1  # never logged: one bad frame would desync the whole segment
            continue
          logger.write(service, dat)  # the bytes as received
      logger.tick()
  finally:
    logger.close()


if __name__ == "__main__":
  sys.exit(main())
