"""A fuzz campaign over what reads outside input: hypothesis drives each target with random and
mutated inputs, and a target fails when anything but its one-line error escapes.

  python -m tools.bench.fuzz [--examples 2000] [--seed 0] [--targets bus_message,log_segment,...]

Targets: `bus_message` (decode_event, with and without the expected service, then capnp's walk of every field), `log_segment` (the
log reader on a real segment cut, bit-flipped and spliced), `can_logs` (candump, .asc, .blf and
rlog files of random content), `hevc_headers` (the slice-header reader on random and damaged
access units of a real video), `route` (an openpilot route segment with a random rlog). Prints
per target the inputs tried, the time per input and the failures. docs/reliability.md records a
campaign; tests/test_fuzz.py runs a short seeded one.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import seed as hypothesis_seed
from hypothesis import strategies as st

from common.frames import DriveError
from msgs.messaging import MalformedMessage, decode_event, new_message

_work: list[Path] = []  # the campaign's scratch folder, removed when it ends


def work() -> Path:
  return _work[-1]


@dataclass
class Outcome:
  inputs: int = 0
  seconds: float = 0.0
  failures: list[str] = field(default_factory=list)


# --- real inputs to mutate ---

@cache
def sample_events() -> tuple[bytes, ...]:
  out = []
  for k in range(8):
    m = new_message("carState")
    m.carState.vEgo = float(k)
    out.append(m.to_bytes())
  m = new_message("can", 3)
  for k, c in enumerate(m.can):
    c.address, c.dat, c.src = 0x200 + k, bytes(range(8)), 0
  out.append(m.to_bytes())
  m = new_message("modelV2")  # nested structs, lists of structs and lists of values
  for name in ("position", "velocity"):
    xyz = getattr(m.modelV2, name)
    xyz.x, xyz.y, xyz.t = [1.0] * 4, [2.0] * 4, [0.5] * 4
  m.modelV2.init("laneLines", 2)[1].y = [3.0] * 4
  m.modelV2.init("leadsV3", 1)[0].prob = 0.5
  m.modelV2.meta.desireState = [0.1] * 8
  out.append(m.to_bytes())
  return tuple(out)


@cache
def sample_segment() -> bytes:
  """A flushed segment of three zstd frames: 300 carState events."""
  from runtime.loggerd import Logger
  out = work() / "segment"
  logger = Logger(out, 3600.0)
  for k in range(300):
    m = new_message("carState")
    m.carState.vEgo = float(k)
    logger.write("carState", m.to_bytes())
    if k % 100 == 99:
      logger.flush()
  os.close(logger.fd)  # left as flushed, as a crash leaves it
  return logger.path.read_bytes()


@cache
def sample_access_units() -> tuple[bytes, ...]:
  import av
  import numpy as np
  path = work() / "video.hevc"
  with av.open(str(path), mode="w", format="hevc") as c:
    s = c.add_stream("libx265", rate=20)
    s.width, s.height, s.pix_fmt = 64, 64, "yuv420p"
    s.options = {"preset": "ultrafast", "x265-params": "log-level=error:keyint=8:bframes=2"}
    for k in range(16):
      for packet in s.encode(av.VideoFrame.from_ndarray(np.full((96, 64), 8 * k, np.uint8), format="yuv420p")):
        c.mux(packet)
    for packet in s.encode():
      c.mux(packet)
  with av.open(str(path), format="hevc") as c:
    return tuple(bytes(p) for p in c.demux(c.streams.video[0]) if p.size)


# --- mutations ---

def mutate(data: bytes, ops: list[tuple[int, int, int]]) -> bytes:
  """Each op (kind, where, what): 0 flips a byte, 1 cuts the tail there, 2 splices a copy of a
  stretch back in, 3 inserts a byte."""
  b = bytearray(data)
  for kind, where, what in ops:
    if not b:
      break
    i = where % len(b)
    if kind == 0:
      b[i] ^= (what % 255) + 1
    elif kind == 1:
      del b[i:]
    elif kind == 2:
      j = (i + what) % len(b)
      b[j:j] = b[min(i, j):max(i, j)][:4096]
    else:
      b[i:i] = bytes([what % 256])
  return bytes(b)


OPS = st.lists(st.tuples(st.integers(0, 3), st.integers(0, 1 << 24), st.integers(0, 1 << 16)), min_size=1, max_size=4)


# --- targets: each takes one input and raises only for a failure ---

def check_bus_message(case: tuple[bytes, str | None]) -> None:
  dat, service = case
  try:
    ev = decode_event(dat, service)
  except MalformedMessage:
    return
  ev.which()
  str(ev)  # capnp's own walk of every field: none may raise once the validator took the message


BUS = st.tuples(st.one_of(st.binary(max_size=512), st.builds(mutate, st.sampled_from(sample_events()), OPS)),
                st.sampled_from([None, "carState", "can", "modelV2"]))


def check_log_segment(ops: list[tuple[int, int, int]]) -> None:
  from common.zstd_frames import Damage
  from msgs.logreader import read_segment
  data = sample_segment()
  path = work() / "fuzzed.zst"
  path.write_bytes(mutate(data, ops))
  got = [e.carState.vEgo for e in read_segment(path, Damage(), damaged=[])]
  if all(kind == 1 for kind, _, _ in ops) and got != [float(k) for k in range(len(got))]:
    raise AssertionError(f"a cut segment gave events out of order or invented: {got[:5]}...")
  if any(v not in range(300) for v in got):
    raise AssertionError("an event that was never written")


def check_can_log(case: tuple[str, bytes]) -> None:
  from msgs.can_logs import read_can_log
  suffix, data = case
  path = work() / f"fuzzed{suffix}"
  path.write_bytes(data)
  try:
    for _ in read_can_log(path):
      pass
  except DriveError as e:
    if "\n" in str(e).strip():
      raise AssertionError(f"an error of more than one line: {e!r}") from None


CANDUMP = st.lists(st.from_regex(r"\(\d{1,10}\.\d{1,6}\) (can|vcan)\d [0-9A-F]{1,8}#[0-9A-F]{0,16}", fullmatch=True),
                   max_size=5).map(lambda lines: "\n".join(lines).encode())
CAN_LOG = st.one_of(
  st.tuples(st.just(".log"), st.one_of(st.binary(max_size=256), st.builds(lambda t, ops: mutate(t or b"x", ops), CANDUMP, OPS))),
  st.tuples(st.sampled_from([".asc", ".blf", ".rlog.zst", ".rlog.bz2", "rlog"]), st.binary(max_size=512)))


def check_hevc_headers(units: list[bytes]) -> None:
  from common.hevc import display_order
  order = display_order(units)
  if len(order) != len(units) or any(n is not None and n < 0 for n in order):
    raise AssertionError(f"display order {order} for {len(units)} units")


HEVC = st.one_of(st.lists(st.binary(max_size=64), max_size=6),
                 st.deferred(lambda: st.lists(st.builds(mutate, st.sampled_from(sample_access_units()), OPS), max_size=8)),
                 st.builds(lambda ops: [mutate(u, ops) if k % 3 == 0 else u for k, u in enumerate(sample_access_units())], OPS))


def check_route(data: bytes) -> None:
  from runtime.lib.route import open_drive
  seg = work() / "route--0"
  seg.mkdir(exist_ok=True)
  (seg / "rlog").write_bytes(data)
  (seg / "fcamera.hevc").write_bytes(b"")
  try:
    open_drive(seg)
  except DriveError as e:
    if "\n" in str(e).strip():
      raise AssertionError(f"an error of more than one line: {e!r}") from None


ROUTE = st.one_of(st.binary(max_size=512), st.builds(lambda ops: mutate(b"".join(sample_events()), ops), OPS))

TARGETS: dict[str, tuple[st.SearchStrategy, Callable]] = {
  "bus_message": (BUS, check_bus_message),
  "log_segment": (OPS, check_log_segment),
  "can_logs": (CAN_LOG, check_can_log),
  "hevc_headers": (HEVC, check_hevc_headers),
  "route": (ROUTE, check_route),
}


def campaign(target: str, examples: int, seed: int = 0) -> Outcome:
  """`examples` inputs into one target; every failure's input and error (hypothesis shrinks each)."""
  strategy, check = TARGETS[target]
  out = Outcome()

  def one(case) -> None:
    out.inputs += 1
    check(case)

  run = hypothesis_seed(seed)(settings(max_examples=examples, deadline=None, database=None,
                                       suppress_health_check=list(HealthCheck))(given(strategy)(one)))
  with tempfile.TemporaryDirectory(prefix="fuzz-") as tmp:
    _work.append(Path(tmp))
    t0 = time.perf_counter()
    try:
      run()
    except Exception as e:  # anything but the target's one-line error is a finding (hypothesis shrank it)
      out.failures.append(f"{type(e).__name__}: {str(e).strip().splitlines()[0][:300] if str(e).strip() else ''}")
    finally:
      out.seconds = time.perf_counter() - t0
      _work.pop()
      for f in (sample_segment, sample_access_units):
        f.cache_clear()  # their files were in the folder just removed
  return out


def main(argv: list[str] | None = None) -> int:
  ap = argparse.ArgumentParser(prog="bench.fuzz", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--examples", type=int, default=2000, help="inputs per target")
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--targets", default=",".join(TARGETS))
  args = ap.parse_args(argv)
  from tools.bench.common import machine
  print(f"machine: {machine()}; seed {args.seed}")
  print("| target | inputs | time per input | failures |")
  print("|---|---:|---:|---:|")
  failed = 0
  for target in args.targets.split(","):
    o = campaign(target, args.examples, args.seed)
    failed += len(o.failures)
    print(f"| {target} | {o.inputs} | {1000 * o.seconds / max(o.inputs, 1):.2f} ms | {len(o.failures)} |", flush=True)
    for f in o.failures[:3]:
      print(f"  {f}")
  return 1 if failed else 0


if __name__ == "__main__":
  sys.exit(main())
