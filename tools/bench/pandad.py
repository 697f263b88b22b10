"""pandad benchmark, inside a network namespace it creates (udp_multicast bus): sendcan -> frame
on the bus latency (an independent python-can listener), and sustained frames/s through pandad.

  python -m tools.bench.pandad [--seconds 10]    (needs root for `ip netns`)
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

from tools.bench.common import fmt, machine, percentiles

REPO = Path(__file__).resolve().parents[2]



def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--seconds", type=float, default=10.0)
  args = ap.parse_args()
  os.environ["DUALPILOT_NAMESPACE"] = f"bench{uuid.uuid4().hex[:8]}"
  from msgs.messaging import PubMaster, new_message
  ns = f"dpbench{uuid.uuid4().hex[:6]}"
  subprocess.run(["ip", "netns", "add", ns], check=True)
  procs = []
  try:
    subprocess.run(["ip", "netns", "exec", ns, "ip", "link", "set", "lo", "up"], check=True)
    subprocess.run(["ip", "netns", "exec", ns, "ip", "route", "add", "224.0.0.0/4", "dev", "lo"], check=True)
    tmp = Path(tempfile.mkdtemp())
    total = 2 * args.seconds + 6
    procs.append(subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m", "tools.lib.can_listen", str(total),
                                   str(tmp / "bus.jsonl")], cwd=REPO))
    procs.append(subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m", "runtime.pandad", "--can",
                                   "udp_multicast:239.74.163.2", "--car", "TOYOTA_RAV4"], cwd=REPO))
    pm = PubMaster(["sendcan", "carControl"])
    pm.wait_for_subscriber("sendcan", 30)
    time.sleep(2.0)
    # latency: one allowed frame (PCM cancel 0x1D2 is always allowed) every 10 ms, its send time in the data
    t_end = time.monotonic() + args.seconds
    k = 0
    while time.monotonic() < t_end:
      pm.send("carControl", new_message("carControl"))
      m = new_message("sendcan", 1)
      m.sendcan[0].address, m.sendcan[0].src = 0x1D2, 0
      m.sendcan[0].dat = k.to_bytes(8, "big")
      m.logMonoTime = time.monotonic_ns()
      sent = m.logMonoTime
      pm.send("sendcan", m)
      (tmp / "sent.txt").open("a").write(f"{k} {sent}\n")
      k += 1
      time.sleep(0.01)
    # throughput: as many frames as pandad takes, 50 a message
    t_start = time.monotonic_ns()
    t_end = time.monotonic() + args.seconds
    while time.monotonic() < t_end:
      pm.send("carControl", new_message("carControl"))
      m = new_message("sendcan", 50)
      for f in m.sendcan:
        f.address, f.src, f.dat = 0x412, 0, b"\xff" * 8
      pm.send("sendcan", m)
      time.sleep(0.002)
    t_stop = time.monotonic_ns()
    procs[0].wait(total + 10)
    rows = [json.loads(line) for line in (tmp / "bus.jsonl").read_text().splitlines()]
    sent = dict(tuple(map(int, line.split())) for line in (tmp / "sent.txt").read_text().splitlines())
    lat = [(t - sent[int(d, 16)]) / 1e6 for a, d, _, t in rows if a == 0x1D2 and int(d, 16) in sent]
    burst = [t for a, _, _, t in rows if a == 0x412 and t_start <= t <= t_stop + 1e9]
    rate = len(burst) / ((max(burst) - min(burst)) / 1e9) if len(burst) > 1 else 0.0
    print(f"machine: {machine()}")
    print(f"sendcan -> on the bus (udp_multicast): {fmt(percentiles(lat))}")
    print(f"sustained through pandad: {rate:.0f} frames/s ({len(burst)} frames)")
    print(f"latency samples received: {len(lat)} of {len(sent)}")
  finally:
    for p in procs:
      p.terminate()
    subprocess.run(["ip", "netns", "del", ns])


if __name__ == "__main__":
  main()
