"""modeld_supercombo: openpilot 0.8.x Supercombo on every frame it can keep up with.

Publishes `modelV2Supercombo` (the plan and everything else) and `cameraOdometry` (pose).
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

from msgs.messaging import PubMaster, SubMaster, new_message
from runtime import graph
from runtime.lib.daemon import daemon_setup, mark_ready
from runtime.lib.model_contract import SUPERCOMBO
from runtime.lib.modeld_loop import add_model_arguments, finite_or_zeros, frame_loop, load_model
from runtime.lib.parse_supercombo import HardBrakePredictor, fill_model, fill_odometry, parse
from runtime.lib.preprocess import SupercomboInput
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


def main(argv: list[str] | None = None) -> int:
  daemon_setup(DAEMON)
  p = argparse.ArgumentParser(prog=DAEMON, description=__doc__)
  add_model_arguments(p, "supercombo")
  p.add_argument("--left-hand-traffic", action="store_true", help="the car drives on the left (RHD countries)")
  args = p.parse_args(argv)

  model = load_model(DAEMON, args.model, SUPERCOMBO, args.threads, args.oracle)
  loop = frame_loop(DAEMON, model, args)
  controls = SubMaster(["controlsTrace"], conflate=True)
  pm = PubMaster(graph.modeld_supercombo(args.oracle).outputs)
  inputs = SupercomboInput()
  desire = DesireInput()
  state = np.zeros((1, 512), np.float32)
  traffic = traffic_convention(args.left_hand_traffic)
  hard_brake = HardBrakePredictor()
  mark_ready(DAEMON, pm, args.lockstep_latency is not None)  # lockstep: every output has a reader first

  for frame, imgs, t_pre in loop.inputs(lambda f, y, uv, m: inputs.update(y, uv, m)):
    controls.update(0)
    feed = {"input_imgs": imgs, "desire": desire.update(controls["controlsTrace"].desire),
            "traffic_convention": traffic, "initial_state": state}
    out, t_exec = loop.execute(model, feed, frame, t_pre)
    out = out["outputs"]
    out, finite = finite_or_zeros(out)  # zeros also reset the recurrent state
    parsed = parse(out)
    state = parsed.state[None].astype(np.float32)  # the recurrent state feeds the next frame

    valid = loop.valid(frame) and finite and parsed.finite()
    msg = new_message("modelV2Supercombo", valid=valid)
    loop.stamp(msg, frame)
    md = msg.modelV2Supercombo
    loop.fill_header(md, frame, t_exec)
    brake = parsed.disengage
    fill_model(md, parsed, hard_brake.update(float(brake["brake3MetersPerSecondSquaredProbs"][0]),
                                             float(brake["brake5MetersPerSecondSquaredProbs"][0])))
    pm.send("modelV2Supercombo", msg)
    run = new_message("supercomboRun", valid=valid)
    run.logMonoTime = msg.logMonoTime
    r = run.supercomboRun
    r.frameId, r.preprocessTime, r.standIn, r.planProb = frame.frame_id, t_pre, model.stand_in, parsed.plan_prob
    r.executionBudget = loop.budget_s
    pm.send("supercomboRun", run)

    odo = new_message("cameraOdometry", valid=valid and frame.dropped < 1)
    loop.stamp(odo, frame)
    odo.cameraOdometry.frameId, odo.cameraOdometry.timestampEof = frame.frame_id, frame.timestamp_eof
    fill_odometry(odo.cameraOdometry, parsed)
    pm.send("cameraOdometry", odo)
  return 0


if __name__ == "__main__":
  sys.exit(main())
