"""controlsd benchmark: its loop time and its period jitter at 100 Hz, fed the example drive's
real RAV4 CAN at 100 Hz and a plan at 20 Hz.

  python -m tools.bench.controlsd [--seconds 20] [--segment PATH]
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np

from tools.bench.common import fmt, machine, percentiles

REPO = Path(__file__).resolve().parents[2]


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--seconds", type=float, default=20.0)
  ap.add_argument("--segment", type=Path, default=REPO / "tools/data/default_drive")
  args = ap.parse_args()
  os.environ["DUALPILOT_NAMESPACE"] = f"bench{uuid.uuid4().hex[:8]}"
  from car.interface import CarInterface
  from common.can import batches as can_batches
  from common.comma2k19 import Segment
  from common.constants import T_IDXS
  from msgs.messaging import PubMaster, drain_sock, new_message, sub_sock
  from runtime.lib.frame_out import can_event
  from runtime.lib.merge import plan_from_points
  from runtime.lib.parse_supercombo import fill_plan
  from runtime.manager import proc_usage

  seg, car = Segment(args.segment), CarInterface("TOYOTA_RAV4")
  batches = [b for _, b in can_batches(seg.can_frames(car.pad))]
  plan = plan_from_points(np.stack([20 * T_IDXS, 0 * T_IDXS, 0 * T_IDXS], 1))
  controls, selfdrive = sub_sock("controlsTrace"), sub_sock("selfdriveState")
  pm = PubMaster(["can", "modelV2"])
  proc = subprocess.Popen([sys.executable, "-m", "runtime.controlsd", "--car", "TOYOTA_RAV4", "--engage"], cwd=REPO)
  stop = threading.Event()

  def feed() -> None:
    t0, k = time.monotonic(), 0
    while not stop.is_set():
      frames = batches[k % len(batches)]
      pm.send("can", can_event(frames))
      if k % 5 == 0:
        md = new_message("modelV2")
        md.modelV2.frameId = k // 5
        fill_plan(md.modelV2, plan)
        md.modelV2.init("leadsV3", 3)
        pm.send("modelV2", md)
      k += 1
      time.sleep(max(0.0, t0 + k * 0.01 - time.monotonic()))

  pm.wait_for_subscriber("can", 30)
  feeder = threading.Thread(target=feed, daemon=True)
  feeder.start()
  msgs, states = [], []
  t_end = time.monotonic() + args.seconds
  cpu_from: tuple[float, float] | None = None  # (monotonic s, controlsd's CPU s) once past start-up
  while time.monotonic() < t_end:  # drain as we go: a SUB queue holds 1000 messages
    time.sleep(0.5)
    msgs += drain_sock(controls, "controlsTrace")[0]
    states += drain_sock(selfdrive, "selfdriveState")[0]
    if cpu_from is None and len(msgs) > 200 and (usage := proc_usage(proc.pid)) is not None:
      cpu_from = (time.monotonic(), usage[0])
  usage = proc_usage(proc.pid)
  cpu_pct = 100 * (usage[0] - cpu_from[1]) / (time.monotonic() - cpu_from[0]) if cpu_from and usage else float("nan")
  stop.set()
  feeder.join()
  msgs = msgs[200:]  # past start-up
  proc.terminate()
  proc.wait(10)
  states = states[200:]
  loop = [m.controlsTrace.loopTimeMs for m in msgs]
  period = np.diff([m.logMonoTime for m in msgs]) / 1e6
  print(f"machine: {machine()}")
  print(f"controlsd loop time: {fmt(percentiles(loop))}")
  print(f"controlsd period (target 10 ms): {fmt(percentiles(period))}; jitter |period - 10 ms|: "
        f"{fmt(percentiles(np.abs(period - 10.0)))}")
  print(f"controlsd CPU, past start-up: {cpu_pct:.1f}% of a core")
  print(f"engaged in {np.mean([m.selfdriveState.enabled for m in states]) * 100:.1f}% of steps")


if __name__ == "__main__":
  main()
