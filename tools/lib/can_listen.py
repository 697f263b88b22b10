"""An independent CAN listener for tests and benchmarks: records every frame seen on a
udp_multicast bus as JSON lines [address, data hex, channel, monotonic ns] for N seconds.

  python -m tools.lib.can_listen SECONDS OUT.jsonl [--group 239.74.163.2]
"""
from __future__ import annotations

import argparse
import json
import time

import can


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("seconds", type=float)
  ap.add_argument("out")
  ap.add_argument("--group", default="239.74.163.2")
  args = ap.parse_args()
  bus = can.Bus(interface="udp_multicast", channel=args.group)
  t_end = time.monotonic() + args.seconds
  try:
    with open(args.out, "w") as out:
      while time.monotonic() < t_end:
        m = bus.recv(0.05)
        if m is not None:
          out.write(json.dumps([m.arbitration_id, m.data.hex(), m.channel, time.monotonic_ns()]) + "\n")
          out.flush()
  finally:
    bus.shutdown()


if __name__ == "__main__":
  main()
