"""CPU per frame of pandad's bus drain: car/bus.py's bulk read of python-can's socket against
python-can's own recv(0), on a udp_multicast bus inside a network namespace it creates (root).

  python -m tools.bench.can_drain [--frames 200] [--rounds 20] [--repeat 5]

Each round a sender puts `frames` frames on the bus, then each reader drains them all; the CPU
(process time) of each drain is summed over the rounds. Median [min, max] over the repeats.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from tools.bench.common import machine

REPO = Path(__file__).resolve().parents[2]

INSIDE = """
import json, sys, time
from car.bus import open_bus
from common.can import CanFrame
frames, rounds = int(sys.argv[1]), int(sys.argv[2])
group = "udp_multicast:239.74.163.2"
sender, bulk, plain = open_bus(group), open_bus(group), open_bus(group)
plain.readers[0].close()
plain.readers = [None]  # python-can's recv(0), as the drain read before the bulk reader
time.sleep(0.2)
cpu, n = {"bulk": 0.0, "recv": 0.0}, {"bulk": 0, "recv": 0}
for _ in range(rounds):
  for i in range(frames):
    sender.send(CanFrame(0x100 + i % 50, bytes(8), i % 3))
  time.sleep(0.02)
  for name, bus in (("bulk", bulk), ("recv", plain)):
    t0 = time.process_time()
    got = bus.drain(4 * frames)
    cpu[name] += time.process_time() - t0
    n[name] += len(got)
print(json.dumps({k: cpu[k] / max(n[k], 1) * 1e6 for k in cpu} | {"frames": n}))
for bus in (sender, bulk, plain):
  bus.close()
"""


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--frames", type=int, default=200, help="frames per round (the socket buffer holds ~250)")
  ap.add_argument("--rounds", type=int, default=20)
  ap.add_argument("--repeat", type=int, default=5)
  args = ap.parse_args()
  from tools.lib import netns
  with netns.private() as ns:
    if ns is None:
      sys.exit("bench: cannot create a network namespace for the udp_multicast bus (root and iproute2 needed)")
    runs = []
    for _ in range(args.repeat):
      r = subprocess.run(["ip", "netns", "exec", ns, sys.executable, "-c", INSIDE, str(args.frames), str(args.rounds)],
                         cwd=REPO, capture_output=True, text=True, timeout=300)
      if r.returncode != 0:
        sys.exit(f"bench: the drain run failed: {r.stderr.strip()[-500:]}")
      runs.append(json.loads(r.stdout.splitlines()[-1]))
  print(f"machine: {machine()}; {args.frames} frames x {args.rounds} rounds, {args.repeat} runs")
  for name, label in (("bulk", "bulk drain (car/bus_sockets.py)"), ("recv", "python-can recv(0)")):
    values = sorted(run[name] for run in runs)
    print(f"{label:34s} {values[len(values) // 2]:.2f} us/frame [{values[0]:.2f}, {values[-1]:.2f}]")


if __name__ == "__main__":
  main()
