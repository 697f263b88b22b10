"""modeld_deepdive: the OP-Deepdive SequencePlanningNetwork on every frame it can keep up with.

Publishes `deepdivePlan`: all five trajectories with their confidences, the best one's index,
and the same header fields as modelV2 (frameId, frameAge, frameDropPerc, timestampEof, timing).
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

from msgs.messaging import PubMaster, new_message
from runtime.lib.daemon import exit_on_sigterm, mark_ready
from runtime.lib.model_contract import DEEPDIVE
from runtime.lib.modeld_loop import FrameLoop, Timer, add_model_arguments, load_model
from runtime.lib.parse_deepdive import fill_plan, parse
from runtime.lib.preprocess import DeepdiveInput

DAEMON = "modeld_deepdive"


def main(argv: list[str] | None = None) -> int:
  exit_on_sigterm()
  p = argparse.ArgumentParser(prog=DAEMON, description=__doc__)
  add_model_arguments(p, "models/deepdive.onnx")
  args = p.parse_args(argv)

  model = load_model(DAEMON, args.model, DEEPDIVE, args.threads)
  loop = FrameLoop(DAEMON)
  pm = PubMaster(["deepdivePlan"])
  inputs = DeepdiveInput()
  hidden = np.zeros((2, 1, 512), np.float32)  # GRU state: zeros at start, carried across frames
  mark_ready(DAEMON)

  while True:
    frame = loop.next_frame()
    if frame is None:
      continue
    timer = Timer()
    imgs = inputs.update(frame.buf.y, frame.buf.uv, loop.cam_from_model)
    if loop.lost_while_reading(frame):
      continue
    t_pre = timer.lap()
    out = model.run({"input_imgs": imgs, "hidden_state": hidden})
    t_exec = timer.lap()
    hidden = out["hidden_state_out"].astype(np.float32)

    msg = new_message("deepdivePlan", valid=loop.valid(frame))
    dp = msg.deepdivePlan
    dp.frameId, dp.frameAge, dp.frameDropPerc = frame.frame_id, loop.frame_age(frame), loop.frame_drop_ratio * 100
    dp.timestampEof, dp.modelExecutionTime, dp.preprocessTime = frame.timestamp_eof, t_exec, t_pre
    dp.standIn = model.stand_in
    fill_plan(dp, parse(out["plan"]))
    pm.send("deepdivePlan", msg)


if __name__ == "__main__":
  sys.exit(main())
