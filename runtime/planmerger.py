"""planmerger: pairs modelV2Supercombo and deepdivePlan by frameId and publishes the merged
`modelV2` (see runtime/lib/merge.py), in the order Supercombo's outputs came.

Every Supercombo output waits at most --wait-budget for the OP-Deepdive plan of its frame.
"""
from __future__ import annotations

import argparse
import sys
import time
from collections import deque

from msgs.messaging import PubMaster, drain_sock, new_message, poller, sub_sock
from runtime import graph
from runtime.lib.daemon import daemon_setup, mark_ready
from runtime.lib.merge import MODES, MergePolicy, build_merged

DAEMON = "planmerger"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
  p = argparse.ArgumentParser(prog=DAEMON, description=__doc__)
  p.add_argument("--mode", choices=MODES, default="dual")
  p.add_argument("--wait-budget", type=float, default=0.030, help="s to wait for the same frame's OP-Deepdive plan")
  p.add_argument("--max-age", type=float, default=0.200, help="s: the oldest OP-Deepdive plan still usable")
  p.add_argument("--lockstep", action="store_true",
                 help="judge plans' ages and stamp modelV2 by the drive's clock (Supercombo's output time), not this one's")
  return p.parse_args(argv)


class PlanMerger:
  def __init__(self, mode: str, wait_budget_s: float, max_age_s: float, lockstep: bool = False):
    self.lockstep = lockstep
    self.policy = MergePolicy(mode=mode, max_age_ns=int(max_age_s * 1e9))
    self.wait_ns = int(wait_budget_s * 1e9)
    self.sc_sock = sub_sock("modelV2Supercombo")
    self.dd_sock = sub_sock("deepdivePlan")
    self.pm = PubMaster(graph.planmerger().outputs)
    self.pending: deque = deque()  # (supercombo event, arrival ns)
    self.malformed = 0
    self.poller = poller([self.sc_sock, self.dd_sock])

  def step(self, timeout_ms: int = 100) -> int:
    """Receive, then publish every pending output whose plan is known or whose wait is over."""
    if self.pending:
      left = (self.pending[0][1] + self.wait_ns - time.monotonic_ns()) / 1e6
      timeout_ms = max(0, min(timeout_ms, int(left) + 1))
    self.poller.poll(timeout_ms)
    dds, bad_dd = drain_sock(self.dd_sock, "deepdivePlan")
    scs, bad_sc = drain_sock(self.sc_sock, "modelV2Supercombo")
    self.malformed += bad_dd + bad_sc
    for ev in dds:
      self.policy.add_deepdive(ev)
    now = time.monotonic_ns()
    for ev in scs:
      self.pending.append((ev, now))
    return self.publish_ready()

  def publish_ready(self) -> int:
    sent = 0
    while self.pending:
      ev, arrival = self.pending[0]
      sc = ev.modelV2Supercombo
      now = time.monotonic_ns()
      waited = now - arrival
      if self.policy.mode != "supercombo" and self.policy.same_frame(sc.frameId) is None and waited < self.wait_ns:
        break  # keep waiting (and keep the order)
      self.pending.popleft()
      if self.lockstep:  # the drive's clock: Supercombo's output is stamped at its frame's EOF + the model latency
        now = ev.logMonoTime
      decision = self.policy.decide(sc.frameId, now)
      # valid only when both inputs that went into it were, and it carries a plan
      valid = ev.valid and decision.source != "noPlan" and (decision.deepdive is None or decision.deepdive.valid)
      msg, prov = new_message("modelV2", valid=valid), new_message("planProvenance", valid=valid)
      if self.lockstep:
        msg.logMonoTime = now
      prov.logMonoTime = msg.logMonoTime
      build_merged(msg.modelV2, prov.planProvenance, ev, decision, self.policy, now, waited)
      self.pm.send("modelV2", msg)
      self.pm.send("planProvenance", prov)
      sent += 1
    return sent


def main(argv: list[str] | None = None) -> int:
  daemon_setup(DAEMON, realtime=True)
  args = parse_args(argv)
  merger = PlanMerger(args.mode, args.wait_budget, args.max_age, args.lockstep)
  mark_ready(DAEMON, merger.pm, args.lockstep)
  while True:
    merger.step()


if __name__ == "__main__":
  sys.exit(main())
