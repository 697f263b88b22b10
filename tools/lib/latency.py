"""The report's statistics: percentiles, and the per-frame latency of each hop from the camera
frame's EOF to the CAN bus, matched through the log's own links (frameId, the controlsd step's
controlsTrace.modelMonoTime and sendcanMonoTime, pandad's TX echo of that sendcan's own frames), with why
each frame that misses a hop misses it, and each frame's own overhead: EOF -> CAN bus minus the
slower of its models' execution, split into the stages it is spent in (STAGES)."""
from __future__ import annotations

import bisect
from collections import Counter, defaultdict
from dataclasses import dataclass, field

import numpy as np

from common.can import ECHO_BUS, REJECTED_BUS, CanFrame, is_echo
from msgs.cereal_can import can_frames

HOPS = ("modelV2Supercombo", "deepdivePlan", "modelV2", "carControl", "sendcan", "canBus")
# where a frame's overhead goes, in order; the four add up to it
STAGES = {"models": "EOF -> the later model output before the merge, minus the slower execution",
          "planmerger": "that output -> merged modelV2", "controlsd": "merged modelV2 -> its step's sendcan",
          "pandad": "sendcan -> on the CAN bus"}
ECHO_WINDOW_NS = 100_000_000  # a step's frames are echoed within this of its sendcan, or never

# why a frame misses a hop, per hop
DROPPED = "dropped by the model"
NOT_MERGED = "Supercombo did not run it (merged plans follow Supercombo)"
SUPERSEDED = "a newer plan came before controlsd stepped"
NO_SENDCAN = "its step published no sendcan"
SENT_NOTHING = "its step sent no frames"
BLOCKED = "the panda's safety refused all of its step's frames"
NOT_ECHOED = "none of its step's frames came back from the bus"
NO_BUS = "no bus in this run (no TX echoes)"


def pct(values) -> dict[str, float] | None:
  a = np.asarray(list(values), dtype=np.float64)
  if a.size == 0:
    return None
  return {"n": int(a.size), "p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)),
          "p99": float(np.percentile(a, 99)), "max": float(a.max())}


@dataclass
class FrameLatency:
  hops: dict[str, list[float]] = field(default_factory=lambda: {h: [] for h in HOPS})  # ms after EOF
  frame_ids: dict[str, list[int]] = field(default_factory=lambda: {h: [] for h in HOPS})  # each value's frame, in order
  missing: dict[str, Counter] = field(default_factory=lambda: defaultdict(Counter))   # hop -> reason -> frames
  overhead: list[float] = field(default_factory=list)  # ms: EOF -> CAN bus minus the slower model's execution
  stages: dict[str, list[float]] = field(default_factory=lambda: {s: [] for s in STAGES})  # the overhead's parts, ms

  def add(self, hop: str, fid: int, ms: float) -> None:
    self.hops[hop].append(ms)
    self.frame_ids[hop].append(fid)


Echoes = dict[CanFrame, list[int]]  # a frame as it was sent (no time) -> when it came back


def echoes(events: dict[str, list]) -> tuple[Echoes, Echoes]:
  """The panda's returns by (address, payload, the bus it was meant for), each with when pandad
  had it (its can event's canRecvTimes), in order: the frames it sent (128 + bus) and those its
  safety refused (192 + bus)."""
  recv = {e.logMonoTime: e.canRecvTimes.recvMonoTime for e in events["canRecvTimes"]}
  sent: Echoes = defaultdict(list)
  refused: Echoes = defaultdict(list)
  for e in events["can"]:
    for f, t in zip(can_frames(e.can), recv.get(e.logMonoTime, ()), strict=False):
      if f.bus >= REJECTED_BUS:
        refused[f._replace(bus=f.bus - REJECTED_BUS)].append(t)
      elif is_echo(f.bus):
        sent[f._replace(bus=f.bus - ECHO_BUS)].append(t)
  for times in (*sent.values(), *refused.values()):
    times.sort()
  return sent, refused


def first_return(sendcan, returns: Echoes) -> int | None:
  """When the first of this sendcan's own frames came back: the first return of the same address,
  payload (its counter and checksum included) and bus at or after it, within the window."""
  first = None
  for frame in can_frames(sendcan.sendcan):
    times = returns.get(frame, ())
    i = bisect.bisect_left(times, sendcan.logMonoTime)
    if i < len(times) and times[i] - sendcan.logMonoTime < ECHO_WINDOW_NS:
      first = times[i] if first is None else min(first, times[i])
  return first


def why_not_on_the_bus(sendcan, sent: Echoes, refused: Echoes) -> str:
  if not sent and not refused:
    return NO_BUS
  if not len(sendcan.sendcan):
    return SENT_NOTHING
  return BLOCKED if first_return(sendcan, refused) is not None else NOT_ECHOED


def frame_latencies(events: dict[str, list], eof: dict[int, int]) -> FrameLatency:
  out = FrameLatency()
  ms = lambda t, fid: (t - eof[fid]) / 1e6  # noqa: E731
  execution: dict[int, float] = defaultdict(float)  # frameId -> the slower model's execution, ms
  outputs: dict[int, list[int]] = defaultdict(list)  # frameId -> its model outputs' times
  for hop in ("modelV2Supercombo", "deepdivePlan"):
    ran = set()
    for e in events[hop]:
      f = getattr(e, hop)
      if f.frameId in eof:
        out.add(hop, f.frameId, ms(e.logMonoTime, f.frameId))
        execution[f.frameId] = max(execution[f.frameId], f.modelExecutionTime * 1e3)
        outputs[f.frameId].append(e.logMonoTime)
        ran.add(f.frameId)
    if events[hop]:  # a model this mode does not run misses nothing
      out.missing[hop][DROPPED] = len(set(eof) - ran)
  merged = {e.logMonoTime: e.modelV2.frameId for e in events["modelV2"] if e.modelV2.frameId in eof}
  for t, fid in merged.items():
    out.add("modelV2", fid, ms(t, fid))
  if events["modelV2"]:
    out.missing["modelV2"][NOT_MERGED] = len(set(eof) - set(merged.values()))

  # controlsd acts on a modelV2 at its first step whose trace names it (the trace carries its
  # step's carControl time, and names the step's sendcan)
  first_step: dict[int, tuple[int, int]] = {}  # modelV2 time -> (carControl time, sendcan time)
  for e in events["controlsTrace"]:
    m = e.controlsTrace.modelMonoTime
    if m in merged and m not in first_step:
      first_step[m] = e.logMonoTime, e.controlsTrace.sendcanMonoTime
  if events["controlsTrace"]:
    out.missing["carControl"][SUPERSEDED] = len(merged) - len(first_step)
  sendcans = {e.logMonoTime: e for e in events["sendcan"]}
  sent, refused = echoes(events)
  for m, (cc_t, sendcan_t) in first_step.items():
    fid = merged[m]
    out.add("carControl", fid, ms(cc_t, fid))
    if (sendcan := sendcans.get(sendcan_t)) is None:
      out.missing["sendcan"][NO_SENDCAN] += 1
      continue
    out.add("sendcan", fid, ms(sendcan.logMonoTime, fid))
    t_bus = first_return(sendcan, sent)
    if t_bus is not None:
      out.add("canBus", fid, ms(t_bus, fid))
      out.overhead.append(ms(t_bus, fid) - execution[fid])
      # the merge waited for the outputs that came before it (the paper schedule does not wait for all)
      t_in = max((t for t in outputs[fid] if t <= m), default=m)
      for stage, value in zip(STAGES, (ms(t_in, fid) - execution[fid], (m - t_in) / 1e6,
                                       (sendcan.logMonoTime - m) / 1e6, (t_bus - sendcan.logMonoTime) / 1e6), strict=True):
        out.stages[stage].append(value)
    else:
      out.missing["canBus"][why_not_on_the_bus(sendcan, sent, refused)] += 1
  return out
