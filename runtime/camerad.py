"""camerad: replays a logged drive's video as the EON road camera.

Frames go into the VisionIPC-like ring (stream "road"); `roadCameraBuffer` tells the models where
each one is, `roadCameraState` (cereal's FrameData) logs its timing.
realtime: frames are paced by the drive's own frame times / --speed, whatever the consumers do;
which of them the models are offered (`roadCameraBuffer`) is the --schedule's (runtime/lib/
frame_schedule.py): `paired` (both models skip to the same frames) or `paper` (every frame).
lockstep: frame N+1 is published only once every model has published its output of frame N
(`--lockstep-wait`; the merger and controlsd go on with frame N meanwhile) (or a
timeout passed, which is counted); every time camerad publishes is the drive's own (its frame
times, in ns), so a lockstep run does not depend on how fast the machine is. At the end, `cameraReplayState.done` says so, and camerad
exits 0. Undecodable frames are skipped and reported; their frameIds stay unused downstream.
`--laps N` plays the drive N times over (runtime/lib/drive_laps.py): frame ids and times go on.
An openpilot route is replayed with the frame times it logged, and its logged liveCalibration
is published as the drive reaches it (the models warp with it).
"""
from __future__ import annotations

import argparse
import contextlib
import os
import queue
import sys
import threading
import time
from collections.abc import Iterator
from typing import TypeVar

from common.comma2k19 import DriveError, Segment, VideoFrame
from common.constants import LOCKSTEP_TIMEOUT, MODEL_FREQ
from msgs.messaging import PubMaster, new_message
from msgs.visionipc import SHM_DIR, VisionIpcServer
from runtime import graph
from runtime.graph import readers_arg
from runtime.lib.camera import FULL_H, FULL_W
from runtime.lib.daemon import daemon_setup, fatal, wait_for_readers, wait_for_start
from runtime.lib.drive_laps import lap_seconds, span
from runtime.lib.frame_out import ModelAnswers, can_event, frame_buffer, frame_state
from runtime.lib.frame_schedule import SCHEDULES, PairedOffer
from runtime.lib.log_can import LogCan
from runtime.lib.route import Route, open_drive

DAEMON = "camerad"
STREAM = "road"
DRAIN_TIMEOUT_S = 5.0  # the decoder thread's last frame, when the replay stops early
AHEAD_SHARE = 0.25  # realtime decodes the drive ahead when its frames take at most this share of the memory available

LapFrame = tuple[int, float, VideoFrame]  # (frame id, drive time, the frame)
Item = TypeVar("Item")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
  p = argparse.ArgumentParser(prog="camerad", description=__doc__)
  p.add_argument("--drive", required=True, help="comma2k19-layout segment folder, or an openpilot route's segment folder")
  p.add_argument("--speed", type=float, default=1.0, help="replay speed in realtime mode")
  p.add_argument("--lockstep", action="store_true", help="wait for every model's output of each frame")
  p.add_argument("--model-outputs", default="modelV2", help="the models' output services (comma-separated; the "
                 "process table's): lockstep lets frame N+1 go once each has answered frame N; `paired` offers a "
                 "frame once each has answered the last one offered")
  p.add_argument("--schedule", choices=SCHEDULES, default="paper",
                 help="realtime: which frames the models are offered (default: every frame; runs pass theirs)")
  p.add_argument("--lockstep-timeout", type=float, default=LOCKSTEP_TIMEOUT, help="s to wait for them in lockstep")
  p.add_argument("--start", type=float, default=0.0, help="s into the drive to start at")
  p.add_argument("--seconds", type=float, default=None, help="s of drive to replay")
  p.add_argument("--laps", type=int, default=1, help="play it this many times over, frame ids and times going on")
  p.add_argument("--first-frame", type=int, default=0, help="resume here (a restart after a crash or hang): frames "
                 "before it were published by the previous camerad; realtime skips what the restart made late")
  p.add_argument("--decode-ahead-mb", type=float, default=None,
                 help="realtime: decode the drive before it starts when its frames take at most this many MB "
                 "(default: a quarter of the memory available; 0: never, decode as it plays)")
  p.add_argument("--wait-subscriber", type=float, default=10.0, help="s to wait for the readers of its outputs")
  p.add_argument("--readers", type=readers_arg, default="roadCameraBuffer=1,can=1", metavar="SERVICE=N,...",
                 help="how many readers of each output to wait for before the first frame (the process table's)")
  p.add_argument("--sync-file", default=None, help="start handshake with the manager: say ready, then play the first "
                 "frame at the monotonic ns written into this file (shared with the CAN replay)")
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
  def __init__(self, seg: Segment | Route, args: argparse.Namespace):
    self.seg, self.args = seg, args
    times = seg.frame_times
    self.origin, self.last = span(times, args.start, args.seconds)
    self.lap_s = lap_seconds(times, self.origin, self.last)
    self.frames_per_lap = self.last - self.origin
    self.first = max(self.origin, args.first_frame)  # the drive's schedule still starts at `origin`
    self.late = 0  # realtime frames a restart made too late to show
    self.truncated = False  # the video has frames beyond the drive's frame times: the replay stopped there
    self.server = VisionIpcServer(STREAM, FULL_W, FULL_H)
    answered = args.lockstep or args.schedule == "paired"  # it waits for the models' answers
    self.ports = graph.camerad(args.lockstep, args.can_from_log is not None,
                               tuple(args.model_outputs.split(",")) if answered else ())
    self.pm = PubMaster([s for s in self.ports.outputs if s != "can"])  # the CAN has a socket of its own
    self.calibrations = list(seg.calibrations)
    self.paired = PairedOffer(list(self.ports.inputs)) if args.schedule == "paired" and not args.lockstep else None
    self.answers = ModelAnswers(list(self.ports.inputs)) if self.ports.inputs else None
    self.sent = self.skipped = self.timeouts = 0
    self.errors: list[str] = []
    self.last_frame_id, self.last_time = 0, 0.0
    self.log_can = None
    if args.can_from_log and seg.has_can():
      self.log_can = LogCan(seg, args.can_from_log, float(times[self.origin]), self.lap_s, args.laps)
    self.can_thread: threading.Thread | None = None
    self.stop = threading.Event()
    self.t0_mono, self.t0_drive = 0, 0.0

  def stamp(self, t_drive: float) -> int:
    """The monotonic ns of drive time t: in lockstep the drive's clock itself; in realtime where
    the replay's start put it, at its speed."""
    if self.args.lockstep:
      return int(round(t_drive * 1e9))
    return self.t0_mono + int((t_drive - self.t0_drive) / self.args.speed * 1e9)

  def publish_can(self, pm: PubMaster, t_drive: float) -> None:
    """Logged CAN up to drive time t, stamped on the drive's clock (its parsers judge timing by it),
    one `can` every 10 ms of drive time (empty when nothing was logged): controlsd's steps in lockstep."""
    for t_end, frames in self.log_can.batches_until(t_drive):
      pm.send("can", can_event(frames, self.stamp(t_end)))

  def publish_calibration(self, t_drive: float) -> None:
    """The route's logged calibration up to drive time t, stamped on the drive's clock."""
    while self.calibrations and self.calibrations[0].t <= t_drive:
      c = self.calibrations.pop(0)
      msg = new_message("liveCalibration")
      msg.logMonoTime = self.stamp(max(c.t, self.t0_drive))
      cal = msg.liveCalibration
      cal.rpyCalib, cal.calStatus = list(c.rpy), "calibrated" if c.calibrated else "uncalibrated"
      self.pm.send("liveCalibration", msg)

  def can_realtime(self) -> None:
    pm = PubMaster(["can"])  # its own socket: ZeroMQ sockets stay in one thread
    while not self.stop.is_set():
      t_drive = self.t0_drive + (time.monotonic_ns() - self.t0_mono) / 1e9 * self.args.speed
      self.publish_can(pm, t_drive)
      time.sleep(0.005)  # pacing: the logged CAN at its drive time, in 10 ms batches

  def publish_state(self, done: bool, mono: int | None = None) -> None:
    msg = new_message("cameraReplayState")
    if mono is not None:
      msg.logMonoTime = mono
    st = msg.cameraReplayState
    st.framesSent, st.framesSkipped, st.lockstepTimeouts = self.sent, self.skipped, self.timeouts
    st.decodeErrors = self.errors[-20:]
    st.done, st.lastFrameId, st.lockstep, st.speed = done, self.last_frame_id, self.args.lockstep, self.args.speed
    st.schedule = self.args.schedule
    self.pm.send("cameraReplayState", msg)

  def announce(self, fid: int, sof: int, drive_time: float, idx: int, seq: int, eof: int) -> None:
    """A frame captured (roadCameraState), offered to the models now or, paired, once they are free."""
    buffer = (fid, eof, drive_time, idx, seq)
    if self.paired is None:
      self.offer(*buffer)
    self.pm.send("roadCameraState", frame_state(fid, sof, eof, eof if self.args.lockstep else None))
    if self.paired is not None and (due := self.paired.captured(fid, buffer, time.monotonic_ns())) is not None:
      self.offer(*due)

  def offer(self, fid: int, eof: int, drive_time: float, idx: int, seq: int) -> None:
    """Tell the models where frame `fid` is in the ring (roadCameraBuffer)."""
    self.pm.send("roadCameraBuffer", frame_buffer(fid, eof, drive_time, idx, seq, eof if self.args.lockstep else None))

  def wait_paired(self, until_ns: int) -> None:
    """Realtime, paired: until the next frame is due, offer the pending one as soon as every model
    answered the last (each answer is a model's output, carrying its frameId)."""
    while (left_ms := (until_ns - time.monotonic_ns()) / 1e6) > 0:
      if left_ms < 1:
        time.sleep(left_ms / 1e3)  # pacing: the sub-millisecond rest (poll waits whole ms)
        break
      if (due := self.paired.answers(self.answers.update(int(left_ms)), time.monotonic_ns())) is not None:
        self.offer(*due)

  def wait_for_model(self, frame_id: int) -> None:
    if not (late := self.answers.wait_for(frame_id, self.args.lockstep_timeout)):
      return
    self.timeouts += 1
    print(f"camerad: lockstep: no {', '.join(late)} for frame {frame_id} within {self.args.lockstep_timeout} s",
          file=sys.stderr)

  def run(self) -> None:
    times = self.seg.frame_times
    can_pm = PubMaster(["can"]) if self.log_can is not None and self.args.lockstep else None
    wait_for_readers(DAEMON, [self.pm, *([can_pm] if can_pm else [])], self.args.readers, self.args.wait_subscriber)
    self.t0_drive = float(times[self.origin])
    next_state = time.monotonic() + 1.0
    if self.log_can is not None:
      self.log_can.seek(self.drive_time(self.first))
    held = self.decode_ahead()
    frames = self.lap_frames(held) if held is not None else prefetched(self.lap_frames(None))
    for fid, t_frame, frame in frames:
      if not self.t0_mono:  # the clock starts once the decoder has produced its first frame (or at the agreed time)
        self.t0_mono = wait_for_start(self.args.sync_file, "camerad")
        if self.log_can is not None and not self.args.lockstep:
          self.can_thread = threading.Thread(target=self.can_realtime, daemon=True)
          self.can_thread.start()
      if not self.play(frame, fid, t_frame, can_pm):
        continue
      if self.args.lockstep and (fid - self.first) % MODEL_FREQ == MODEL_FREQ - 1:  # 1 Hz of drive time
        self.publish_state(False, self.stamp(t_frame))
      elif not self.args.lockstep and time.monotonic() >= next_state:  # 1 Hz, on a fixed schedule
        self.publish_state(False)
        next_state += 1.0
      if self.args.lockstep:
        self.wait_for_model(fid)
    self.finish()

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
    """Realtime: the whole span decoded before the drive starts, when it fits in AHEAD_SHARE of the
    memory available. The video's decoding stands for the camera's sensor, not the device's CPU:
    done ahead, it no longer competes with the stack, and every lap reuses it. None (decoded as it
    plays) in lockstep, on a restart, or when it does not fit."""
    if self.args.lockstep or self.args.first_frame:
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

  def play(self, frame: VideoFrame, fid: int, t_frame: float, can_pm: PubMaster | None) -> bool:
    """Frame `fid` at its drive time: paced (realtime) or after its CAN (lockstep), into the ring
    and announced. False when it was not shown (undecodable, or too late after a restart)."""
    if frame.y is None:
      self.skipped += 1
      self.errors.append(frame.error)
      print(f"camerad: skipping undecodable {frame.error}", file=sys.stderr)
      return False
    sof = self.stamp(t_frame)
    if not self.args.lockstep:
      delay = (sof - time.monotonic_ns()) / 1e9
      if self.args.first_frame and delay < -1.0 / MODEL_FREQ:  # resumed: the camera did not wait for us
        self.late += 1
        return False
      if self.paired is not None:
        self.wait_paired(sof)
      elif delay > 0:
        time.sleep(delay)  # pacing: the frame at its drive time
    elif can_pm is not None:  # lockstep: the CAN logged up to this frame goes first
      self.publish_can(can_pm, t_frame)
    self.publish_calibration(t_frame)
    # lockstep: the frame ends as it starts (a fixed readout would only shift every time alike)
    eof = sof if self.args.lockstep else None
    self.announce(fid, sof, t_frame, *self.server.send(frame.y, frame.uv, fid, sof, eof))
    self.sent += 1
    self.last_frame_id, self.last_time = fid, t_frame
    return True

  def finish(self) -> None:
    """What was lost, said once; then the one `done`."""
    if self.late:
      print(f"{DAEMON}: resumed at frame {self.first}: {self.late} frames were lost while camerad was down", file=sys.stderr)
    due = self.origin + self.args.laps * self.frames_per_lap - self.first
    if self.sent + self.late < due:
      print(f"{DAEMON}: {self.seg.video_path}: replayed {self.sent} of {due} frames "
            f"({self.skipped} undecodable; the video may be truncated)", file=sys.stderr)
    self.stop.set()
    end = self.stamp(self.last_time if self.sent else self.drive_time(self.first))
    self.publish_state(True, end + 1 if self.args.lockstep else None)  # its readers have been reading all along


def main(argv: list[str] | None = None) -> int:
  daemon_setup(DAEMON)
  args = parse_args(argv)
  try:
    seg = open_drive(args.drive)
    if not seg.has_video():
      raise DriveError(f"{seg.video_path}: missing; render one with `dualpilot synth-drive OUT --from {args.drive}`")
    replay = Replay(seg, args)
  except DriveError as e:
    fatal(DAEMON, str(e))
  except OSError as e:  # /dev/shm full or not ours: the frame ring cannot be made
    fatal(DAEMON, f"cannot create the frame ring in {SHM_DIR} ({e.strerror or e}); free space there or set DUALPILOT_SHM_DIR")
  try:
    replay.run()
  except DriveError as e:  # the video turned out unreadable
    fatal(DAEMON, str(e))
  return 0


if __name__ == "__main__":
  sys.exit(main())
