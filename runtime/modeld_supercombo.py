"""modeld_supercombo: openpilot 0.8.x Supercombo on every frame it can keep up with.

Publishes `modelV2Supercombo` (the plan and everything else) and `cameraOdometry` (pose).
"""
from __future__ import annotations

import argparse
import sys
from typing import Any

import numpy as np

from runtime import graph
from runtime.lib.daemon import daemon_setup
from runtime.lib.model_contract import SUPERCOMBO
from runtime.lib.modeld_loop import Frame, FrameStep, add_model_arguments, finite_or_zeros, load_model, run_model_daemon
from runtime.lib.parse_supercombo import HardBrakePredictor, fill_model, fill_odometry, parse
from runtime.lib.preprocess import SupercomboInput
from runtime.lib.step import Message
from runtime.lib.supercombo_layout import DESIRE_LEN

DAEMON = "modeld_supercombo"


class DesireInput:
  """One-hot desire from controlsState, pulsed on its rising edge as 0.8.x modeld does."""

  def __init__(self):
    self.prev = np.zeros(DESIRE_LEN, np.float32)

  def update(self, desire: int) -> np.ndarray:
    cur = np.zeros(DESIRE_LEN, np.float32)
    if 0 < desire < DESIRE_LEN:
      cur[desire] = 1.0
    pulse = np.where(cur - self.prev > 0.99, cur, 0.0).astype(np.float32)
    self.prev = cur
    return pulse[None]


def traffic_convention(left_hand: bool) -> np.ndarray:
  return np.array([[0.0, 1.0]] if left_hand else [[1.0, 0.0]], np.float32)


class Supercombo(FrameStep):
  def __init__(self, args: argparse.Namespace):
    model = load_model(DAEMON, args.model, SUPERCOMBO, args.threads, args.oracle)
    super().__init__(DAEMON, graph.modeld_supercombo(args.oracle), model, args)
    self.inputs = SupercomboInput()
    self.desire = DesireInput()
    self.controls_desire = 0  # the newest controlsTrace's desire
    self.state = np.zeros((1, 512), np.float32)
    self.traffic = traffic_convention(args.left_hand_traffic)
    self.hard_brake = HardBrakePredictor()

  def take(self, ev: Any) -> None:
    if ev.which() == "controlsTrace":
      self.controls_desire = ev.controlsTrace.desire

  def prepare(self, frame: Frame, y: np.ndarray, uv: np.ndarray, cam_from_model: np.ndarray) -> Any:
    return self.inputs.update(y, uv, cam_from_model)

  def answer(self, frame: Frame, imgs: Any, preprocess_s: float) -> list[Message]:
    feed = {"input_imgs": imgs, "desire": self.desire.update(self.controls_desire),
            "traffic_convention": self.traffic, "initial_state": self.state}
    out, t_exec = self.execute(feed, frame, preprocess_s)
    out, finite = finite_or_zeros(out["outputs"])  # zeros also reset the recurrent state
    parsed = parse(out)
    self.state = parsed.state[None].astype(np.float32)  # the recurrent state feeds the next frame

    valid = self.valid(frame) and finite and parsed.finite()
    msg = self.message("modelV2Supercombo", valid=valid)
    md = msg.modelV2Supercombo
    self.fill_header(md, frame, t_exec)
    brake = parsed.disengage
    fill_model(md, parsed, self.hard_brake.update(float(brake["brake3MetersPerSecondSquaredProbs"][0]),
                                                  float(brake["brake5MetersPerSecondSquaredProbs"][0])))
    run = self.message("supercomboRun", valid=valid)
    r = run.supercomboRun
    r.frameId, r.preprocessTime, r.standIn, r.planProb = frame.frame_id, preprocess_s, self.model.stand_in, parsed.plan_prob
    r.executionBudget = self.budget_s
    odo = self.message("cameraOdometry", valid=valid and frame.dropped < 1)
    odo.cameraOdometry.frameId, odo.cameraOdometry.timestampEof = frame.frame_id, frame.timestamp_eof
    fill_odometry(odo.cameraOdometry, parsed)
    return [("modelV2Supercombo", msg), ("supercomboRun", run), ("cameraOdometry", odo)]


def main(argv: list[str] | None = None) -> int:
  daemon_setup(DAEMON)
  p = argparse.ArgumentParser(prog=DAEMON, description=__doc__)
  add_model_arguments(p, "supercombo")
  p.add_argument("--left-hand-traffic", action="store_true", help="the car drives on the left (RHD countries)")
  args = p.parse_args(argv)
  return run_model_daemon(Supercombo(args), args)


if __name__ == "__main__":
  sys.exit(main())
