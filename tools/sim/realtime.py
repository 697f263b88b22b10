"""`dualpilot sim --realtime`: the simulator on the wall clock, as a car and a camera are.

Every 10 ms the car moves with the commands that came off the bus since the last step, and its
CAN for the new state goes onto the bus (pandad reads it as a car's and publishes `can`, as
boardd does; controlsd steps on its own 100 Hz clock). Every 50 ms the camera's frame of that
moment is rendered in another process (~13 ms here, and it would hold the GIL the 10 ms loop
needs: its end of frame is when the picture is done, as a sensor's readout) and offered to the
models as camerad does (--schedule); a frame whose time comes while the last is still being drawn
is lost, and counted. The oracle models answer from the frame's own simState, sent when its
picture is taken.
"""
from __future__ import annotations

import multiprocessing
import sys
import time
from collections import deque
from concurrent.futures import Future, ProcessPoolExecutor

import numpy as np

from common.can import CanFrame
from msgs.messaging import SubMaster
from runtime.lib.daemon import daemon_setup
from runtime.lib.frame_out import frame_buffer, frame_state
from runtime.lib.frame_schedule import PairedOffer
from tools.lib.synth import Look, RoadRenderer
from tools.sim.bridge import DAEMON, STEP_NS, Simulator, parse_args
from tools.sim.view import camera_frame

FRAME_STEPS = 5      # 20 Hz of 100 Hz
IN_FLIGHT = 2        # pictures being drawn at once (one after the other: a sensor's pipelined readout)
WAIT_S = 0.001       # the longest the loop sleeps on the bus before it looks at the models again


_renderer: RoadRenderer | None = None  # the camera process's own


def _start_camera(lane_width: float) -> None:
  global _renderer
  _renderer = RoadRenderer(look=Look(lane_width=lane_width))


def _draw(ahead: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray]:
  return camera_frame(_renderer, ahead, s)


class ModelAnswers:
  """The models' answers as they come: each model's output names the frame it ran."""

  def __init__(self, services: list[str]):
    self.services = services
    self.sm = SubMaster(services)

  def update(self, timeout_ms: int) -> list[tuple[str, int]]:
    """Wait up to timeout_ms; the (model's service, frameId) answers that came."""
    self.sm.update(timeout_ms)
    return [(s, self.sm[s].frameId) for s in self.services if self.sm.updated[s]]


class Realtime:
  def __init__(self, sim: Simulator):
    self.sim = sim
    self.answers = ModelAnswers(sim.models)
    self.paired = PairedOffer(sim.models) if sim.args.schedule == "paired" else None
    # spawned, not forked: the camera process must not inherit this one's ZeroMQ sockets
    self.pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"), initializer=_start_camera,
                                    initargs=(sim.road.lane_width,))
    self.pool.submit(int).result()  # started before the drive
    self.drawing: deque[tuple[int, int, float, Future]] = deque()  # frameId, SOF, sim time, the picture
    self.received: list[CanFrame] = []
    self.sent = self.lost = 0

  def offer(self, fid: int, eof: int, drive_time: float, idx: int, seq: int) -> None:
    self.sim.pm.send("roadCameraBuffer", frame_buffer(fid, eof, drive_time, idx, seq))

  def frame_done(self) -> None:
    """A finished picture into the ring, announced; offered now or, paired, once the models are free."""
    if not self.drawing or not self.drawing[0][3].done():
      return
    fid, sof, t, picture = self.drawing.popleft()
    y, uv = picture.result()
    idx, seq, eof = self.sim.server.send(y, uv, fid, sof)
    self.sent += 1
    buffer = (fid, eof, t, idx, seq)
    if self.paired is None:
      self.offer(*buffer)
    self.sim.pm.send("roadCameraState", frame_state(fid, sof, eof))
    if self.paired is not None and (due := self.paired.captured(fid, buffer, time.monotonic_ns())) is not None:
      self.offer(*due)

  def serve_until(self, due_ns: int) -> None:
    """Until the next step: the bus's frames for the car, finished pictures, the models' answers."""
    while (left := due_ns - time.monotonic_ns()) > 0:
      self.frame_done()
      got = self.sim.bus.recv(min(left / 1e9, WAIT_S))
      if got is not None:
        self.received.append(got)
      came = self.answers.update(0)
      if self.paired is not None and (due := self.paired.answers(came, time.monotonic_ns())) is not None:
        self.offer(*due)

  def take_picture(self, k: int, sof: int) -> None:
    sim = self.sim
    sim.frame_id = k // FRAME_STEPS
    msg, ahead = sim.state(k, sof)
    sim.pm.send("simState", msg)  # the oracle's truth of this frame, before its picture
    self.drawing.append((sim.frame_id, sof, k * STEP_NS / 1e9, self.pool.submit(_draw, ahead, msg.simState.distance)))

  def run(self) -> None:
    sim = self.sim
    start_ns = sim.start()
    next_state = start_ns + 100 * STEP_NS
    for k in range(sim.steps):
      self.serve_until(start_ns + k * STEP_NS)
      now = time.monotonic_ns()
      if k > 0:
        sim.act(now, self.received)
        self.received = []
      for frame in sim.can_out.frames(k, sim.vehicle):
        sim.bus.send(frame)
      if k % FRAME_STEPS == 0 and len(self.drawing) < IN_FLIGHT:
        self.take_picture(k, now)
      else:
        self.lost += k % FRAME_STEPS == 0  # the camera is still drawing the last ones: this one is lost
        sim.pm.send("simState", sim.state(k, now)[0])
      if now >= next_state:  # 1 Hz, on a fixed schedule
        sim.pm.send(*sim.replay_state(False, self.sent, skipped=self.lost))
        next_state += 100 * STEP_NS
    self.serve_until(time.monotonic_ns() + 200_000_000)  # the last pictures out
    sim.pm.send(*sim.replay_state(True, self.sent, skipped=self.lost))
    self.pool.shutdown()
    sim.bus.close()


def main(argv: list[str] | None = None) -> int:
  daemon_setup(DAEMON)
  Realtime(Simulator(parse_args(argv), realtime=True)).run()
  return 0


if __name__ == "__main__":
  sys.exit(main())
