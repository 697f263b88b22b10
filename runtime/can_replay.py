"""can_replay: logged CAN onto a bus with its original timing, the drive process a run starts
beside camerad (`python -m runtime.can_replay`; for users `dualpilot can-replay SOURCE --can
CHANNEL [--speed X] [--loop]`, tools/can_replay.py). Frames the recording panda sent (bus >= 128)
are skipped unless --include-echoes; --bus-map renumbers buses (e.g. 0:0,1:1,2:2)."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from car.bus import DEFAULT_CAN, BusError, CanBus, Encoded, open_bus
from common.can import ECHO_BUS, REJECTED_BUS, CanFrame, is_echo, seconds_ns
from common.comma2k19 import DriveError
from msgs.can_logs import read_can_log
from runtime.lib.daemon import daemon_setup, wait_for_start

LATE_S = 0.05  # --skip-late: a frame this far behind its time is dropped


def add_arguments(p: argparse.ArgumentParser) -> None:
  p.add_argument("source", type=Path, help="comma2k19 segment, rlog/qlog, dualpilot log, candump -L .log, .asc, .blf")
  p.add_argument("--can", default=DEFAULT_CAN, help="socketcan:vcan0 | udp_multicast:GROUP | virtual:NAME")
  p.add_argument("--speed", type=float, default=1.0)
  p.add_argument("--loop", action="store_true", help="start again at the end, until interrupted")
  p.add_argument("--laps", type=int, default=1, help="with --lap-seconds: play the log this many times, each lap "
                 "that much later than the last (a run's --laps, on camerad's schedule)")
  p.add_argument("--lap-seconds", type=float, default=None, help="s from one lap's start to the next's")
  p.add_argument("--start", type=float, default=0.0, help="s into the log to start at")
  p.add_argument("--seconds", type=float, default=None, help="s of log to replay")
  p.add_argument("--bus-map", default="", help="source:target bus pairs, e.g. 0:0,1:1 (unlisted buses are dropped)")
  p.add_argument("--include-echoes", action="store_true", help="also replay frames the recording panda sent")
  p.add_argument("--car", default="TOYOTA_RAV4", help="car whose DBC restores frame lengths comma2k19 lost")
  p.add_argument("--t0", type=float, default=None, help="log time that plays first (with a drive: its first frame's)")
  p.add_argument("--sync-file", default=None, help="start handshake with the manager (see camerad): log time --t0 plays "
                 "at the monotonic ns written into this file")
  p.add_argument("--skip-late", action="store_true", help="with --sync-file: drop frames whose time has passed (a "
                 "restart mid-drive goes on where the drive is, instead of bursting what it missed)")
  p.add_argument("--quiet", action="store_true")


def parse_bus_map(spec: str) -> dict[int, int] | None:
  if not spec:
    return None
  try:
    return {int(a): int(b) for a, b in (pair.split(":") for pair in spec.split(","))}
  except ValueError:
    raise ValueError(f"--bus-map {spec!r}: expected pairs like 0:0,1:1") from None


def load_frames(source: Path, args: argparse.Namespace) -> list[CanFrame]:
  from car.interface import CarInterface
  car = CarInterface(args.car)
  bus_map = parse_bus_map(args.bus_map)
  frames = []
  t0 = None if args.t0 is None else seconds_ns(args.t0)
  start = seconds_ns(args.start)
  end = None if args.seconds is None else start + seconds_ns(args.seconds)
  for r in read_can_log(source, pad=lambda a, d, b: car.pad(a, d, b)):
    t0 = r.t_ns if t0 is None else t0
    if r.t_ns - t0 < start or (end is not None and r.t_ns - t0 >= end):
      continue
    bus = r.bus
    if is_echo(bus):
      if not args.include_echoes or bus >= REJECTED_BUS:  # frames the panda refused never reached the bus
        continue
      bus -= ECHO_BUS
    if bus_map is not None:
      if bus not in bus_map:
        continue
      bus = bus_map[bus]
    frames.append(r._replace(bus=bus))
  return frames


def fit_channels(frames: list[CanFrame], channels: int | None, args: argparse.Namespace) -> list[CanFrame]:
  """The stated default when the log has more buses than --can has channels: only the buses that
  have a channel are replayed (bus 0 alone onto one channel; mixing buses onto one channel
  would put e.g. the camera's and the car's copies of one address on the same wire)."""
  if channels is None:
    return frames
  kept = [f for f in frames if f.bus < channels]
  if len(kept) < len(frames) and not args.quiet:
    left = sorted({f.bus for f in frames if f.bus >= channels})
    print(f"can-replay: {args.can} has {channels} channel(s): {len(frames) - len(kept)} frames of bus "
          f"{', '.join(map(str, left))} left out; name a channel per bus (socketcan:vcan0,vcan1,...) or map them "
          f"with --bus-map (e.g. 0:0,1:0)", file=sys.stderr)
  return kept


def encode(bus: CanBus, frames: list[CanFrame]) -> list[Encoded]:
  """Every frame made ready for the wire before the drive (on udp_multicast, python-can's record
  packed once), so that during it a frame costs one send."""
  return [bus.encode(f) for f in frames]


def replay(bus: CanBus, frames: list[Encoded], speed: float, progress: bool,
           t_log0_ns: int | None = None, sync_start_ns: int = 0, skip_late: bool = False) -> int:
  """Send every frame at its logged time / speed, against absolute deadlines (no drift);
  returns how many were sent."""
  t_log0_ns = frames[0][0].t_ns if t_log0_ns is None else t_log0_ns
  t_wall0 = sync_start_ns / 1e9 if sync_start_ns else time.monotonic()  # monotonic_ns()/1e9 == monotonic()
  last_report = t_wall0
  sent = 0
  for i, frame in enumerate(frames):
    t = (frame[0].t_ns - t_log0_ns) / 1e9  # s into the log
    delay = t_wall0 + t / speed - time.monotonic()
    if skip_late and delay < -LATE_S:
      continue
    if delay > 0.0005:
      time.sleep(delay)
    bus.send_encoded(frame)
    sent += 1
    if progress and time.monotonic() - last_report > 5.0:
      last_report = time.monotonic()
      print(f"can-replay: {i + 1}/{len(frames)} frames, {t:.1f} s of log", file=sys.stderr)
  return sent


def replay_laps(bus: CanBus, frames: list[Encoded], args: argparse.Namespace) -> int:
  """--laps of the first --lap-seconds of the log, each lap a lap later on one schedule: the CAN
  of a looping drive stays where camerad's frames are, lap after lap."""
  t_log0 = frames[0][0].t_ns if args.t0 is None else seconds_ns(args.t0)
  lap_ns = seconds_ns(args.lap_seconds)
  lap = [f for f in frames if f[0].t_ns < t_log0 + seconds_ns(args.start) + lap_ns]
  start = wait_for_start(args.sync_file, "can_replay")
  for k in range(args.laps):
    replay(bus, lap, args.speed, not args.quiet, t_log0 - k * lap_ns, start, args.skip_late)
  return 0


def run(args: argparse.Namespace) -> int:
  try:
    frames = load_frames(args.source, args)
  except (DriveError, ValueError) as e:
    print(f"can-replay: {e}", file=sys.stderr)
    return 1
  if not frames:
    print(f"can-replay: {args.source}: no frames to replay (check --start/--seconds/--bus-map)", file=sys.stderr)
    return 1
  try:
    bus = open_bus(args.can, reads=False)  # it only sends
  except BusError as e:
    print(f"can-replay: {e}", file=sys.stderr)
    return 1
  try:
    timed = encode(bus, fit_channels(frames, bus.channels, args))
    if args.lap_seconds:
      return replay_laps(bus, timed, args)
    while True:
      start = wait_for_start(args.sync_file, "can_replay")
      n = replay(bus, timed, args.speed, not args.quiet, None if args.t0 is None else seconds_ns(args.t0), start, args.skip_late)
      args.sync_file = None  # a --loop starts again from now
      if not args.quiet:
        print(f"can-replay: sent {n} frames ({(frames[-1].t_ns - frames[0].t_ns) / 1e9:.1f} s of log) on {args.can}", file=sys.stderr)
      if not args.loop:
        return 0
  except KeyboardInterrupt:
    return 0
  finally:
    bus.close()


def main(argv: list[str] | None = None) -> int:
  daemon_setup("can_replay")
  p = argparse.ArgumentParser(prog="can_replay", description=__doc__)
  add_arguments(p)
  return run(p.parse_args(argv))


if __name__ == "__main__":
  sys.exit(main())
