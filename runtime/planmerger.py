"""planmerger: pairs modelV2Supercombo and deepdivePlan by frameId and publishes the merged
`modelV2` (see runtime/lib/merge.py), in the order Supercombo's outputs came.

Every Supercombo output waits at most --wait-budget for the OP-Deepdive plan of its frame, on the
step's clock: the monotonic clock live, the drive's in lockstep (runtime/lib/step.py).
"""
from __future__ import annotations

import argparse
import sys
from collections import deque
from typing import Any

from msgs.messaging import PubMaster, new_message
from runtime import graph
from runtime.lib.daemon import daemon_setup, mark_ready
from runtime.lib.merge import MODES, MergePolicy, build_merged
from runtime.lib.step import Inputs, Message, add_driver_arguments, drive

DAEMON = "planmerger"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
  p = argparse.ArgumentParser(prog=DAEMON, description=__doc__)
  p.add_argument("--mode", choices=MODES, default="dual")
  p.add_argument("--wait-budget", type=float, default=0.030, help="s to wait for the same frame's OP-Deepdive plan")
  p.add_argument("--max-age", type=float, default=0.200, help="s: the oldest OP-Deepdive plan still usable")
  add_driver_arguments(p, "on the drive's clock, each input at its logMonoTime", "input before a wait for a plan ends")
  return p.parse_args(argv)


class PlanMerger:
  """The merge as a step: Supercombo's outputs queue until their frame's OP-Deepdive plan came or
  their wait is over, then go out merged, in order."""
  ports = graph.planmerger()

  def __init__(self, mode: str, wait_budget_s: float, max_age_s: float):
    self.policy = MergePolicy(mode=mode, max_age_ns=int(max_age_s * 1e9))
    self.wait_ns = int(wait_budget_s * 1e9)
    self.pending: deque = deque()  # (supercombo event, when it came)
    self.malformed = 0  # the inputs' (the driver's count)

  def deadline_ns(self) -> int | None:
    return self.pending[0][1] + self.wait_ns if self.pending else None

  def step(self, events: list[Any], now_ns: int) -> list[Message]:
    for ev in events:  # the plans first: one that came with its frame's output pairs with it
      if ev.which() == "deepdivePlan":
        self.policy.add_deepdive(ev)
    self.pending.extend((ev, now_ns) for ev in events if ev.which() == "modelV2Supercombo")
    return self.merged(now_ns, expired=not events)

  def merged(self, now_ns: int, expired: bool) -> list[Message]:
    """The outputs whose plan came, in order; with `expired`, also those whose wait is over."""
    out: list[Message] = []
    while self.pending:
      ev, arrival = self.pending[0]
      sc = ev.modelV2Supercombo
      waited = now_ns - arrival
      over = expired and waited >= self.wait_ns
      if self.policy.mode != "supercombo" and self.policy.same_frame(sc.frameId) is None and not over:
        break  # keep waiting (and keep the order)
      self.pending.popleft()
      decision = self.policy.decide(sc.frameId, now_ns)
      # valid only when both inputs that went into it were, and it carries a plan
      valid = ev.valid and decision.source != "noPlan" and (decision.deepdive is None or decision.deepdive.valid)
      msg, prov = new_message("modelV2", valid=valid), new_message("planProvenance", valid=valid)
      msg.logMonoTime = prov.logMonoTime = now_ns
      build_merged(msg.modelV2, prov.planProvenance, ev, decision, self.policy, now_ns, waited)
      out += [("modelV2", msg), ("planProvenance", prov)]
    return out


def main(argv: list[str] | None = None) -> int:
  daemon_setup(DAEMON, realtime=True)
  args = parse_args(argv)
  merger = PlanMerger(args.mode, args.wait_budget, args.max_age)
  inputs, pm = Inputs(merger.ports), PubMaster(merger.ports.outputs)
  mark_ready(DAEMON, pm, args.lockstep)
  drive(merger, inputs, pm, args.lockstep, args.lockstep_timeout)
  return 0


if __name__ == "__main__":
  sys.exit(main())
