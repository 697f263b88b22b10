"""modeld_deepdive: the OP-Deepdive SequencePlanningNetwork on every frame it can keep up with.

Publishes `deepdivePlan`: all five trajectories with their confidences, the best one's index,
and the same header fields as modelV2 (frameId, frameAge, frameDropPerc, timestampEof, timing).
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

from msgs.messaging import PubMaster, new_message
from runtime import graph
from runtime.lib.daemon import daemon_setup, mark_ready
from runtime.lib.model_contract import DEEPDIVE
from runtime.lib.modeld_loop import add_model_arguments, finite_or_zeros, frame_loop, load_model
from runtime.lib.parse_deepdive import fill_plan, parse
from runtime.lib.preprocess import DeepdiveInput

DAEMON = "modeld_deepdive"


def main(argv: list[str] | None = None) -> int:
  daemon_setup(DAEMON)
  p = argparse.ArgumentParser(prog=DAEMON, description=__doc__)
  add_model_arguments(p, "deepdive")
  args = p.parse_args(argv)

  model = load_model(DAEMON, args.model, DEEPDIVE, args.threads, args.oracle)
  loop = frame_loop(DAEMON, model, args)
  pm = PubMaster(graph.modeld_deepdive(args.oracle).outputs)
  inputs = DeepdiveInput()
  hidden = np.zeros((2, 1, 512), np.float32)  # GRU state: zeros at start, carried across frames
  mark_ready(DAEMON, pm, args.lockstep_latency is not None)  # lockstep: every output has a reader first

  for frame, (imgs, new_sequence), t_pre in loop.inputs(lambda f, y, uv, m: inputs.update(f.frame_id, y, uv, m)):
    if new_sequence:
      hidden = np.zeros((2, 1, 512), np.float32)  # as the repo starts every sequence
    feed = {"input_imgs": imgs, "hidden_state": hidden}
    out, t_exec = loop.execute(model, feed, frame, t_pre)
    hidden, hidden_ok = finite_or_zeros(out["hidden_state_out"].astype(np.float32))  # zeros: a fresh GRU state
    raw, raw_ok = finite_or_zeros(out["plan"])
    parsed = parse(raw)

    msg = new_message("deepdivePlan", valid=loop.valid(frame) and hidden_ok and raw_ok and parsed.finite())
    loop.stamp(msg, frame)
    dp = msg.deepdivePlan
    loop.fill_header(dp, frame, t_exec)
    dp.preprocessTime, dp.standIn, dp.executionBudget = t_pre, model.stand_in, loop.budget_s
    if model.weights:  # stand-ins say so in standIn alone
      dp.weights = model.weights
    fill_plan(dp, parsed)
    pm.send("deepdivePlan", msg)
  return 0


if __name__ == "__main__":
  sys.exit(main())
