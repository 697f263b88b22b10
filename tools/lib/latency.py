"""The report's statistics: percentiles, and the per-frame latency of each hop from the camera
frame's EOF to the CAN bus, matched through the log's own links (frameId, modelMonoTime, the
controlsd step's sendcan, pandad's TX echo)."""
from __future__ import annotations

import bisect
from typing import Any

import numpy as np

HOPS = ("modelV2Supercombo", "deepdivePlan", "modelV2", "carControl", "sendcan", "canBus")


def pct(values) -> dict[str, float] | None:
  a = np.asarray(list(values), dtype=np.float64)
  if a.size == 0:
    return None
  return {"n": int(a.size), "p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)),
          "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def hop_latencies(events: dict[str, list], eof: dict[int, int]) -> dict[str, list[float]]:
  lat: dict[str, list[float]] = {h: [] for h in HOPS}
  for field in ("modelV2Supercombo", "deepdivePlan", "modelV2"):
    for e in events[field]:
      f = getattr(e, field)
      if f.frameId in eof:
        lat[field].append((e.logMonoTime - eof[f.frameId]) / 1e6)
  # controlsd acts on a modelV2 at its next 100 Hz step: the first carControl naming that modelV2
  merged_frame = {e.logMonoTime: e.modelV2.frameId for e in events["modelV2"]}
  first_cc: dict[int, Any] = {}
  for e in events["carControl"]:
    m = e.carControl.modelMonoTime
    if m in merged_frame and m not in first_cc:
      first_cc[m] = e
  sendcan_t = [e.logMonoTime for e in events["sendcan"]]
  echo_t = sorted(f.recvMonoTime for e in events["can"] for f in e.can if f.src >= 128)
  for m, cc in first_cc.items():
    fid = merged_frame[m]
    if fid not in eof:
      continue
    lat["carControl"].append((cc.logMonoTime - eof[fid]) / 1e6)
    i = bisect.bisect_left(sendcan_t, cc.logMonoTime)  # published right after carControl, same step
    if i < len(sendcan_t) and sendcan_t[i] - cc.logMonoTime < 5e6:
      lat["sendcan"].append((sendcan_t[i] - eof[fid]) / 1e6)
      j = bisect.bisect_left(echo_t, sendcan_t[i])
      if j < len(echo_t) and echo_t[j] - sendcan_t[i] < 20e6:
        lat["canBus"].append((echo_t[j] - eof[fid]) / 1e6)
  return lat


