"""camerad: replays a logged drive's video as the EON road camera.

Frames go into the VisionIPC-like ring (stream "road"); `roadCameraBuffer` tells the models where
each one is, `roadCameraState` (cereal's FrameData) logs its timing.
camerad is a drive's source step (runtime/lib/step.py, CameraStep). Realtime, frames and logged
CAN are paced by the drive's own times / --speed, whatever the consumers do; which frames the
models are offered (`roadCameraBuffer`) is the --schedule's (runtime/lib/frame_schedule.py):
`paired` (both models skip to the same frames) or `paper` (every frame). In lockstep frame N+1
is published only once every model has published its output of frame N (or a timeout passed,
which is counted); every time camerad publishes is the drive's own, so a lockstep run does not
depend on how fast the machine is. At the end, `cameraReplayState.done` says so, and camerad
exits 0. Undecodable frames are skipped and reported; their frameIds stay unused downstream.
`--laps N` plays the drive N times over (runtime/lib/drive_laps.py): frame ids and times go on.
An openpilot route is replayed with the frame times it logged, and its logged liveCalibration
is published as the drive reaches it (the models warp with it).
"""
from __future__ import annotations

import argparse
import contextlib
import itertools
import os
import queue
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any, TypeVar

from common.comma2k19 import DriveError, Segment, VideoFrame
from common.constants import MODEL_FREQ
from msgs.messaging import PubMaster, new_message
from msgs.visionipc import SHM_DIR, VisionIpcServer
from runtime import graph
from runtime.graph import Ports
from runtime.lib.camera import FULL_H, FULL_W
from runtime.lib.daemon import daemon_setup, fatal, wait_for_readers, wait_for_start
from runtime.lib.drive_laps import lap_seconds, span
from runtime.lib.frame_out import can_event, frame_buffer, frame_state
from runtime.lib.frame_schedule import PairedOffer
from runtime.lib.log_can import LogCan
from runtime.lib.route import Route, open_drive
from runtime.lib.step import DriveClock, Inputs, Message, add_driver_arguments, add_source_arguments, drive_source

DAEMON = "camerad"
STREAM = "road"
DRAIN_TIMEOUT_S = 5.0  # the decoder thread's last frame, when the replay stops early
STATE_NS = 1_000_000_000  # cameraReplayState at 1 Hz
AHEAD_SHARE = 0.25  # realtime decodes the drive ahead when its frames take at most this share of the memory available

LapFrame = tuple[int, float, VideoFrame]  # (frame id, drive time, the frame)
Item = TypeVar("Item")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
  p = argparse.ArgumentParser(prog="camerad", description=__doc__)
  p.add_argument("--drive", required=True, help="comma2k19-layout segment folder, or an openpilot route's segment folder")
  p.add_argument("--speed", type=float, default=1.0, help="replay speed in realtime mode")
  add_driver_arguments(p, "frame N+1 goes once every model has answered frame N", "the models' answers")
  add_source_arguments(p, "paper")  # runs pass theirs
  p.add_argument("--start", type=float, default=0.0, help="s into the drive to start at")
  p.add_argument("--seconds", type=float, default=None, help="s of drive to replay")
  p.add_argument("--laps", type=int, default=1, help="play it this many times over, frame ids and times going on")
  p.add_argument("--first-frame", type=int, default=0, help="resume here (a restart after a crash or hang): frames "
                 "before it were published by the previous camerad; realtime skips what the restart made late")
  p.add_argument("--decode-ahead-mb", type=float, default=None,
                 help="decode the drive before it starts when its frames take at most this many MB "
                 "(default: a quarter of the memory available; 0: never, decode as it plays)")
  p.add_argument("--can-from-log", metavar="CAR", default=None,
                 help="also publish the drive's logged CAN as `can` (no CAN bus: lockstep, or none on this machine)")
  return p.parse_args(argv)


def prefetched(frames: Iterator[Item], depth: int = 2) -> Iterator[Item]:
  """The frames decoded ahead in a thread (PyAV decodes without the GIL): in lockstep frame N+1 is
  ready when the models finish N, instead of being decoded after. The decoder stands for the
  camera's sensor, not for camerad: it gives up camerad's realtime priority (for itself and the
  codec threads it starts), so that decoding ahead never preempts the models or controlsd. `depth`
  0: no bound (the whole drive, before it plays)."""
  ready: queue.Queue = queue.Queue(maxsize=depth)
  end, stop = object(), threading.Event()

  def decode() -> None:
    with contextlib.suppress(PermissionError):  # this thread only (Linux: pid 0 is the calling thread)
      os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    try:
      for f in frames:
        ready.put(f)
        if stop.is_set():
          break
    except Exception as e:  # raised again in the reading thread, as the plain iterator would
      ready.put(e)
    ready.put(end)

  threading.Thread(target=decode, daemon=True).start()
  try:
    while (item := ready.get()) is not end:
      if isinstance(item, Exception):
        raise item
      yield item
  finally:  # the reader stopped early: drain, so that the decoder sees `stop` and closes its video
    stop.set()
    with contextlib.suppress(queue.Empty):
      while item is not end:
        item = ready.get(timeout=DRAIN_TIMEOUT_S)


def memory_available() -> int:
  """Bytes of memory the kernel says are available without swapping (0 when it cannot say)."""
  try:
    with open("/proc/meminfo") as f:
      for line in f:
        if line.startswith("MemAvailable:"):
          return int(line.split()[1]) * 1024
  except (OSError, ValueError, IndexError):
    pass
  return 0


class Replay:
  """The drive's frames to play: the span, its laps, from `first` on (a restart resumes there)."""

  def __init__(self, seg: Segment | Route, args: argparse.Namespace):
    self.seg, self.args = seg, args
    times = seg.frame_times
    self.origin, self.last = span(times, args.start, args.seconds)
    self.lap_s = lap_seconds(times, self.origin, self.last)
    self.frames_per_lap = self.last - self.origin
    self.first = max(self.origin, args.first_frame)  # the drive's schedule still starts at `origin`
    self.t0 = float(times[self.origin])
    self.due = self.origin + args.laps * self.frames_per_lap - self.first
    self.truncated = False  # the video has frames beyond the drive's frame times: the replay stopped there
    self.errors: list[str] = []

  def drive_time(self, fid: int) -> float:
    """When frame `fid` plays on the drive's clock: its lap's copy of a frame of the span."""
    lap, k = divmod(fid - self.origin, self.frames_per_lap)
    return float(self.seg.frame_times[self.origin + k]) + lap * self.lap_s

  def span_frames(self, skip: int = 0) -> Iterator[VideoFrame]:
    """The played span's frames from `skip` frames into it, decoded from the video."""
    times = self.seg.frame_times
    for frame in self.seg.frames(start=self.origin + skip):
      if frame.index >= self.last:
        return
      if frame.index >= len(times):
        self.errors.append(f"frame {frame.index}: beyond global_pose/frame_times ({len(times)} frames); stopping")
        self.truncated = True
        return
      yield frame

  def decode_ahead(self) -> list[VideoFrame] | None:
    """The whole span decoded before the drive starts, when it fits in AHEAD_SHARE of the
    memory available. The video's decoding stands for the camera's sensor, not the device's CPU:
    done ahead, it no longer competes with the stack, and every lap reuses it. None (decoded as it
    plays) on a restart, or when it does not fit."""
    if self.args.first_frame:
      return None
    need = self.frames_per_lap * FULL_W * FULL_H * 3 // 2
    limit = AHEAD_SHARE * memory_available() if self.args.decode_ahead_mb is None else self.args.decode_ahead_mb * 2**20
    if need > limit:
      if self.args.decode_ahead_mb != 0:
        print(f"{DAEMON}: the drive's {self.frames_per_lap} frames are decoded as they play: {need >> 20} MB "
              f"is more than the {int(limit) >> 20} MB allowed (--decode-ahead-mb)", file=sys.stderr)
      return None
    t0 = time.monotonic()
    held = list(prefetched(self.span_frames(), depth=0))  # in the decoder's thread, off realtime
    print(f"{DAEMON}: decoded {len(held)} frames ahead in {time.monotonic() - t0:.1f} s ({need >> 20} MB at most)",
          file=sys.stderr)
    return held

  def lap_frames(self, held: list[VideoFrame] | None) -> Iterator[LapFrame]:
    """Every frame to play from `first` on, lap after lap, with its frame id and drive time: the
    frames decoded ahead (`held`), or else decoded lap by lap."""
    times = self.seg.frame_times
    first_lap, skip = divmod(self.first - self.origin, self.frames_per_lap)
    for lap in range(first_lap, self.args.laps):
      start = skip if lap == first_lap else 0
      frames = self.span_frames(start) if held is None else (f for f in held if f.index >= self.origin + start)
      for frame in frames:
        yield frame.index + lap * self.frames_per_lap, float(times[frame.index]) + lap * self.lap_s, frame
      if self.truncated:
        return


class CameraStep:
  """camerad as a drive's source step: at its clock's now, the logged CAN and the frames due by
  then go out, each frame into the ring and announced. Its inputs are the models' answers (each
  names its frame): lockstep waits for them (`waiting_for`), the paired schedule offers by them."""

  def __init__(self, replay: Replay, frames: Iterator[LapFrame], ports: Ports, clock: DriveClock,
               server: VisionIpcServer, log_can: LogCan | None, args: argparse.Namespace):
    self.replay, self.frames, self.ports, self.clock, self.server, self.log_can = replay, frames, ports, clock, server, log_can
    self.args = args
    self.models = list(ports.inputs)
    self.answered = dict.fromkeys(self.models, -1)  # the newest frame each model answered
    self.waived = -1  # the newest frame whose answers were given up on
    self.paired = PairedOffer(self.models) if args.schedule == "paired" else None
    self.calibrations = list(replay.seg.calibrations)
    self.next: LapFrame | None = next(frames, None)
    self.sent = self.skipped = self.timeouts = self.late = self.malformed = 0
    self.last_frame_id, self.last_time = 0, 0.0
    self.next_state_ns: int | None = None
    self.finished = False

  def due_ns(self) -> int:
    """When the next frame plays; after the last, when the drive ends (at its last frame's time)."""
    if self.next is not None:
      return self.clock.ns(self.next[1])
    return self.clock.ns(self.last_time if self.sent else self.replay.drive_time(self.replay.first))

  def deadline_ns(self) -> int | None:
    if self.finished:
      return None
    due = self.due_ns()
    batch = self.log_can.peek() if self.log_can is not None else None
    return due if batch is None else min(due, self.clock.at_ns(batch[0]))

  def waiting_for(self) -> list[str]:
    if not self.sent or self.last_frame_id <= self.waived:
      return []
    return [f"{s} for frame {self.last_frame_id}" for s, fid in self.answered.items() if fid < self.last_frame_id]

  def give_up(self) -> None:
    self.timeouts += 1
    self.waived = self.last_frame_id

  def step(self, events: list[Any], now_ns: int) -> list[Message]:
    out: list[Message] = []
    for ev in events:
      service = ev.which()
      fid = getattr(ev, service).frameId
      self.answered[service] = max(self.answered[service], fid)
      if self.paired is not None and (due := self.paired.answer(service, fid, now_ns)) is not None:
        out.append(self.offer(*due))
    if events:  # its deadlines pass only in a step given no input (runtime/lib/step.py)
      return out
    while not self.finished:
      due = self.due_ns()
      out += self.logged_can(min(now_ns, due))
      if due > now_ns:
        break
      if self.next is None:
        out += self.finish(now_ns)
      else:
        out += self.play(*self.next, now_ns)
        self.next = next(self.frames, None)
    return out

  def logged_can(self, until_ns: int) -> list[Message]:
    """Logged CAN up to `until_ns`, one `can` every 10 ms of drive time (empty when nothing was
    logged), stamped on the drive's clock: its parsers judge timing by it."""
    out: list[Message] = []
    while self.log_can is not None and (batch := self.log_can.peek()) is not None and (t := self.clock.at_ns(batch[0])) <= until_ns:
      out.append(("can", can_event(batch[1], t)))
      self.log_can.pop()
    return out

  def calibration(self, t_drive: float) -> list[Message]:
    """The route's logged calibration up to drive time t, stamped on the drive's clock."""
    out: list[Message] = []
    while self.calibrations and self.calibrations[0].t <= t_drive:
      c = self.calibrations.pop(0)
      msg = new_message("liveCalibration")
      msg.logMonoTime = self.clock.ns(max(c.t, self.replay.t0))
      cal = msg.liveCalibration
      cal.rpyCalib, cal.calStatus = list(c.rpy), "calibrated" if c.calibrated else "uncalibrated"
      out.append(("liveCalibration", msg))
    return out

  def play(self, fid: int, t_frame: float, frame: VideoFrame, now_ns: int) -> list[Message]:
    """Frame `fid`, due by now: into the ring and announced; nothing when it cannot be shown
    (undecodable, or too late after a restart: the camera did not wait for us)."""
    if frame.y is None:
      self.skipped += 1
      self.replay.errors.append(frame.error)
      print(f"{DAEMON}: skipping undecodable {frame.error}", file=sys.stderr)
      return []
    sof = self.clock.ns(t_frame)
    if self.args.first_frame and now_ns - sof > 1e9 / MODEL_FREQ:
      self.late += 1
      return []
    out = self.calibration(t_frame)
    idx, seq, eof = self.server.send(frame.y, frame.uv, fid, sof, self.clock.readout_ns(sof))
    buffer = (fid, eof, t_frame, idx, seq)
    if self.paired is None:
      out.append(self.offer(*buffer))
    out.append(("roadCameraState", frame_state(fid, sof, eof, 0)))
    if self.paired is not None and (due := self.paired.captured(fid, buffer, now_ns)) is not None:
      out.append(self.offer(*due))
    self.sent += 1
    self.last_frame_id, self.last_time = fid, t_frame
    if self.next_state_ns is None:
      self.next_state_ns = now_ns + STATE_NS
    elif now_ns >= self.next_state_ns:  # 1 Hz on the step's clock, on a fixed schedule
      out.append(self.state(False, 0))
      self.next_state_ns += STATE_NS
    return out

  def offer(self, fid: int, eof: int, drive_time: float, idx: int, seq: int) -> Message:
    """Tell the models where frame `fid` is in the ring (roadCameraBuffer)."""
    return ("roadCameraBuffer", frame_buffer(fid, eof, drive_time, idx, seq, 0))

  def state(self, done: bool, stamp: int) -> Message:
    msg = new_message("cameraReplayState")
    msg.logMonoTime = stamp
    st = msg.cameraReplayState
    st.framesSent, st.framesSkipped, st.lockstepTimeouts = self.sent, self.skipped, self.timeouts
    st.decodeErrors = self.replay.errors[-20:]
    st.done, st.lastFrameId, st.lockstep, st.speed = done, self.last_frame_id, self.args.lockstep, self.args.speed
    st.schedule = self.args.schedule
    return ("cameraReplayState", msg)

  def finish(self, now_ns: int) -> list[Message]:
    """What was lost, said once; then the one `done`, after everything else."""
    first = self.replay.first
    if self.late:
      print(f"{DAEMON}: resumed at frame {first}: {self.late} frames were lost while camerad was down", file=sys.stderr)
    if self.sent + self.late < self.replay.due:
      print(f"{DAEMON}: {self.replay.seg.video_path}: replayed {self.sent} of {self.replay.due} frames "
            f"({self.skipped} undecodable; the video may be truncated)", file=sys.stderr)
    self.finished = True
    return [self.state(True, now_ns + 1)]


def camerad(seg: Segment | Route, args: argparse.Namespace) -> None:
  """Set the drive up, wait for its readers and the start, and drive the step to the drive's end."""
  replay = Replay(seg, args)
  server = VisionIpcServer(STREAM, FULL_W, FULL_H)
  ports = graph.camerad(args.can_from_log is not None, tuple(s for s in args.model_outputs.split(",") if s))
  inputs, pm = Inputs(ports), PubMaster(ports.outputs)
  log_can = None
  if args.can_from_log and seg.has_can():
    log_can = LogCan(seg, args.can_from_log, replay.t0, replay.lap_s, args.laps)
    log_can.seek(replay.drive_time(replay.first))
  wait_for_readers(DAEMON, [pm], args.readers, args.wait_subscriber)
  held = replay.decode_ahead()
  frames = replay.lap_frames(held) if held is not None else prefetched(replay.lap_frames(None))
  first = next(frames, None)  # the clock starts once the decoder has produced its first frame
  start_ns = wait_for_start(args.sync_file, DAEMON)
  clock = DriveClock(replay.t0, start_ns, args.speed, live=not args.lockstep)
  step = CameraStep(replay, itertools.chain([first] if first else [], frames), ports, clock, server, log_can, args)
  drive_source(DAEMON, step, inputs, pm, args.lockstep, args.lockstep_timeout)


def main(argv: list[str] | None = None) -> int:
  daemon_setup(DAEMON)
  args = parse_args(argv)
  try:
    seg = open_drive(args.drive)
    if not seg.has_video():
      raise DriveError(f"{seg.video_path}: missing; render one with `dualpilot synth-drive OUT --from {args.drive}`")
    camerad(seg, args)
  except DriveError as e:  # the drive, or its video turned out unreadable
    fatal(DAEMON, str(e))
  except OSError as e:  # /dev/shm full or not ours: the frame ring cannot be made
    fatal(DAEMON, f"cannot create the frame ring in {SHM_DIR} ({e.strerror or e}); free space there or set DUALPILOT_SHM_DIR")
  return 0


if __name__ == "__main__":
  sys.exit(main())
