"""modeld_deepdive: the OP-Deepdive SequencePlanningNetwork on every frame it can keep up with.

Publishes `deepdivePlan`: all five trajectories with their confidences, the best one's index,
and the same header fields as modelV2 (frameId, frameAge, frameDropPerc, timestampEof, timing).
"""
from __future__ import annotations

import argparse
import sys
from typing import Any

import numpy as np

from runtime import graph
from runtime.lib.daemon import daemon_setup
from runtime.lib.model_contract import DEEPDIVE
from runtime.lib.modeld_loop import Frame, FrameStep, add_model_arguments, finite_or_zeros, load_model, run_model_daemon
from runtime.lib.parse_deepdive import fill_plan, parse
from runtime.lib.preprocess import DeepdiveInput
from runtime.lib.step import Message

DAEMON = "modeld_deepdive"


class Deepdive(FrameStep):
  def __init__(self, args: argparse.Namespace):
    model = load_model(DAEMON, args.model, DEEPDIVE, args.threads, args.oracle)
    super().__init__(DAEMON, graph.modeld_deepdive(args.oracle), model, args)
    self.inputs = DeepdiveInput()
    self.hidden = np.zeros((2, 1, 512), np.float32)  # GRU state: zeros at start, carried across frames

  def prepare(self, frame: Frame, y: np.ndarray, uv: np.ndarray, cam_from_model: np.ndarray) -> Any:
    return self.inputs.update(frame.frame_id, y, uv, cam_from_model)

  def answer(self, frame: Frame, prepared: Any, preprocess_s: float) -> list[Message]:
    imgs, new_sequence = prepared
    if new_sequence:
      self.hidden = np.zeros((2, 1, 512), np.float32)  # as the repo starts every sequence
    out, t_exec = self.execute({"input_imgs": imgs, "hidden_state": self.hidden}, frame, preprocess_s)
    self.hidden, hidden_ok = finite_or_zeros(out["hidden_state_out"].astype(np.float32))  # zeros: a fresh GRU state
    raw, raw_ok = finite_or_zeros(out["plan"])
    parsed = parse(raw)

    msg = self.message("deepdivePlan", valid=self.valid(frame) and hidden_ok and raw_ok and parsed.finite())
    dp = msg.deepdivePlan
    self.fill_header(dp, frame, t_exec)
    dp.preprocessTime, dp.standIn, dp.executionBudget = preprocess_s, self.model.stand_in, self.budget_s
    if self.model.weights:  # stand-ins say so in standIn alone
      dp.weights = self.model.weights
    fill_plan(dp, parsed)
    return [("deepdivePlan", msg)]


def main(argv: list[str] | None = None) -> int:
  daemon_setup(DAEMON)
  p = argparse.ArgumentParser(prog=DAEMON, description=__doc__)
  add_model_arguments(p, "deepdive")
  args = p.parse_args(argv)
  return run_model_daemon(Deepdive(args), args)


if __name__ == "__main__":
  sys.exit(main())
