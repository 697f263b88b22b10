"""`dualpilot sim --realtime`: the simulator on the wall clock, as a car and a camera are.

Every 10 ms the car moves with the commands that came off the bus since the last step, and its
CAN for the new state goes onto the bus (pandad reads it as a car's and publishes `can`, as
boardd does; controlsd steps on its own 100 Hz clock). Every 50 ms the camera's frame of that
moment is rendered in another process (~13 ms here, and it would hold the GIL the 10 ms loop
needs: its end of frame is when the picture is done, as a sensor's readout) and offered to the
models as camerad does (--schedule); a frame whose time comes while the last is still being drawn
is lost, and counted. The oracle models answer from the frame's own simState, sent when its
picture is taken. It is a drive's source step on the live driver (runtime/lib/step.py).
"""
from __future__ import annotations

import multiprocessing
import sys
from collections import deque
from collections.abc import Iterable
from concurrent.futures import Future, ProcessPoolExecutor
from typing import Any

import numpy as np

from common.can import CanFrame
from runtime.lib.daemon import daemon_setup
from runtime.lib.frame_out import frame_buffer, frame_state
from runtime.lib.frame_schedule import PairedOffer
from runtime.lib.step import Inputs, Message, drive_source
from tools.lib.synth import Look, RoadRenderer
from tools.sim.bridge import DAEMON, STEP_NS, Simulator, parse_args
from tools.sim.view import camera_frame

FRAME_STEPS = 5      # 20 Hz of 100 Hz
IN_FLIGHT = 2        # pictures being drawn at once (one after the other: a sensor's pipelined readout)
LOOK_NS = 1_000_000  # while a picture is drawn: how often the step looks whether it is done


_renderer: RoadRenderer | None = None  # the camera process's own


def _start_camera(lane_width: float) -> None:
  global _renderer
  _renderer = RoadRenderer(look=Look(lane_width=lane_width))


def camera(lane_width: float) -> ProcessPoolExecutor:
  """The camera's process, started (spawned, not forked: it must not inherit this one's ZeroMQ
  sockets). Before the drive: it takes a second."""
  pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"), initializer=_start_camera,
                             initargs=(lane_width,))
  pool.submit(int).result()
  return pool


def _draw(ahead: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray]:
  return camera_frame(_renderer, ahead, s)


class RealtimeSim:
  """The simulator on the wall clock as a drive's source step on the live driver. Step k is due
  at k * 10 ms from the start; while a picture is being drawn it also looks every millisecond for
  it to be done. The models' answers are its inputs (the paired schedule offers by them). The bus
  is its device, as pandad's: what came off it since the last step moves the car."""

  def __init__(self, sim: Simulator, pool: ProcessPoolExecutor, start_ns: int):
    self.sim, self.ports, self.pool, self.start_ns = sim, sim.ports, pool, start_ns
    self.malformed = 0  # the driver's count
    self.paired = PairedOffer(sim.models) if sim.args.schedule == "paired" else None
    self.drawing: deque[tuple[int, int, float, Future]] = deque()  # frameId, SOF, sim time, the picture
    self.received: list[CanFrame] = []
    self.k = 0  # the next step
    self.last_ns = self.end_ns = 0  # the last step given no input; when the last pictures are out
    self.next_state = start_ns + 100 * STEP_NS
    self.sent = self.lost = 0
    self.finished = False

  def deadline_ns(self) -> int | None:
    if self.finished:
      return None
    due = self.start_ns + self.k * STEP_NS if self.k < self.sim.steps else self.end_ns
    return min(due, self.last_ns + LOOK_NS) if self.drawing else due

  def step(self, events: list[Any], now_ns: int) -> Iterable[Message]:
    came = [(ev.which(), getattr(ev, ev.which()).frameId) for ev in events]
    out = self.offer_due(self.paired.answers(came, now_ns)) if self.paired is not None and came else []
    if events:
      return out
    self.last_ns = now_ns
    out += self.frame_done(now_ns)
    self.received += self.sim.bus.drain(1000)
    if self.k < self.sim.steps and now_ns >= self.start_ns + self.k * STEP_NS:
      out += self.car_step(self.k, now_ns)
      self.k += 1
      if self.k == self.sim.steps:
        self.end_ns = now_ns + 200_000_000  # the last pictures out
    elif self.k == self.sim.steps and now_ns >= self.end_ns:
      out.append(self.sim.replay_state(True, self.sent, skipped=self.lost))
      self.pool.shutdown()
      self.sim.bus.close()
      self.finished = True
    return out

  def car_step(self, k: int, now: int) -> list[Message]:
    """The car moved with what came off the bus, its CAN onto the bus, the camera's picture."""
    sim = self.sim
    if k > 0:
      sim.act(now, self.received)
      self.received = []
    for frame in sim.can_out.frames(k, sim.vehicle):
      sim.bus.send(frame)
    out: list[Message] = []
    if k % FRAME_STEPS == 0 and len(self.drawing) < IN_FLIGHT:
      out += self.take_picture(k, now)
    else:
      self.lost += k % FRAME_STEPS == 0  # the camera is still drawing the last ones: this one is lost
      out.append(("simState", sim.state(k, now)[0]))
    if now >= self.next_state:  # 1 Hz, on a fixed schedule
      out.append(sim.replay_state(False, self.sent, skipped=self.lost))
      self.next_state += 100 * STEP_NS
    return out

  def take_picture(self, k: int, sof: int) -> list[Message]:
    sim = self.sim
    sim.frame_id = k // FRAME_STEPS
    msg, ahead = sim.state(k, sof)
    self.drawing.append((sim.frame_id, sof, k * STEP_NS / 1e9, self.pool.submit(_draw, ahead, msg.simState.distance)))
    return [("simState", msg)]  # the oracle's truth of this frame, before its picture

  def frame_done(self, now_ns: int) -> list[Message]:
    """A finished picture into the ring, announced; offered now or, paired, once the models are free."""
    if not self.drawing or not self.drawing[0][3].done():
      return []
    fid, sof, t, picture = self.drawing.popleft()
    y, uv = picture.result()
    idx, seq, eof = self.sim.server.send(y, uv, fid, sof)
    self.sent += 1
    buffer = (fid, eof, t, idx, seq)
    if self.paired is None:
      return [*self.offer_due(buffer), ("roadCameraState", frame_state(fid, sof, eof))]
    return [("roadCameraState", frame_state(fid, sof, eof)), *self.offer_due(self.paired.captured(fid, buffer, now_ns))]

  @staticmethod
  def offer_due(buffer: tuple | None) -> list[Message]:
    return [] if buffer is None else [("roadCameraBuffer", frame_buffer(*buffer))]


def main(argv: list[str] | None = None) -> int:
  daemon_setup(DAEMON)
  sim = Simulator(parse_args(argv), realtime=True)
  inputs = Inputs(sim.ports)  # subscribed before the start: no answer is lost
  pool = camera(sim.road.lane_width)
  step = RealtimeSim(sim, pool, sim.start())
  drive_source(DAEMON, step, inputs, sim.pm, False, sim.args.lockstep_timeout)
  return 0


if __name__ == "__main__":
  sys.exit(main())
