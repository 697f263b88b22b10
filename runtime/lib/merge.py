"""The merge policy of the dual-model scheme: OP-Deepdive's plan replaces Supercombo's plan in
modelV2; everything else (lane lines, road edges, leads, meta, pose) stays Supercombo's.

Plans are paired by frameId. When the OP-Deepdive plan of a frame is late past the wait budget,
the newest OP-Deepdive plan within the maximum age is used; failing that, Supercombo's own plan.
"""
from __future__ import annotations

import functools
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common.constants import T_IDXS
from msgs.schema import custom, enumerants
from runtime.lib.parse_supercombo import fill_plan

MODES = enumerants(custom.PlanProvenance.Mode)
SOURCES = enumerants(custom.PlanProvenance.PlanSource)


STILL_SPEED = 0.1  # m/s: slower than this the velocity's direction is noise; the heading is held


def heading(vx: np.ndarray, vy: np.ndarray) -> np.ndarray:
  """The direction of travel at each point (any angle: a plan may turn past 90 degrees), held
  from the last moving point while (nearly) stopped, 0 before the first."""
  out = np.arctan2(vy, vx)
  still = np.hypot(vx, vy) < STILL_SPEED
  last = 0.0
  for k in range(len(out)):
    if still[k]:
      out[k] = last
    last = out[k]
  return out


NEAR_FIT_S = 2.0     # s: the plan's first points fitted by one polynomial ...
NEAR_FIT_DEGREE = 3  # ... of this degree, each point weighed by the time it stands for, ...
NEAR_USE_S = 1.2     # ... whose derivatives stand for the points up to here


@dataclass(frozen=True)
class _NearFit:
  """What near_derivatives computes from the times alone, once per set of times (a plan's times
  are T_IDXS): the masks, the weights, and per axis its design matrix and the rows that turn the
  coefficients into velocity and acceleration."""
  fit: np.ndarray
  use: np.ndarray
  weight: np.ndarray
  axes: tuple[tuple[int, np.ndarray, np.ndarray, np.ndarray], ...]  # (axis, design, d1, d2)


@functools.lru_cache(maxsize=8)
def _near_fit(t_bytes: bytes) -> _NearFit:
  t = np.frombuffer(t_bytes, np.float64)
  fit = t <= NEAR_FIT_S
  use = t <= NEAR_USE_S
  weight = np.sqrt(np.gradient(t[fit]))[:, None]
  tu = t[use, None]
  axes = []
  for axis, powers in ((0, np.arange(NEAR_FIT_DEGREE + 1)), (1, np.arange(2, NEAR_FIT_DEGREE + 1)),
                       (2, np.arange(NEAR_FIT_DEGREE + 1))):
    d1 = np.where(powers >= 1, powers * tu ** np.maximum(powers - 1, 0), 0.0)
    d2 = np.where(powers >= 2, powers * (powers - 1) * tu ** np.maximum(powers - 2, 0), 0.0)
    axes.append((axis, t[fit, None] ** powers * weight, d1, d2))
  return _NearFit(fit, use, weight, tuple(axes))


def near_derivatives(xyz: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Velocity and acceleration of the plan's first NEAR_USE_S, from one weighted least-squares
  cubic over its first NEAR_FIT_S: (mask of those points, velocity, acceleration). The first
  points are 10-40 ms apart, so differencing them turns a learnt plan's centimetres of noise into
  metres per second, and controlsd's curvature (the heading 0.3 s ahead and the yaw rate now) into
  nonsense. Each point weighs the time it stands for, so the six in the first 0.25 s do not pull
  the fit to their noise. The lateral cubic starts at the car along its heading (no constant or
  linear term): a path in the car's own frame does, and a learnt plan's few centimetres of wiggle
  in its first half second would otherwise set the heading controlsd steers by. An exact plan
  keeps its derivatives (tests). `t` is float64. What depends on the times alone is computed
  once (_near_fit), with the same expressions, so the result is the same to the bit."""
  near = _near_fit(np.ascontiguousarray(t, np.float64).tobytes())
  n = int(near.use.sum())
  vel, acc = np.zeros((n, 3)), np.zeros((n, 3))
  for axis, design, d1, d2 in near.axes:
    coef, *_ = np.linalg.lstsq(design, xyz[near.fit, axis:axis + 1] * near.weight, rcond=None)
    vel[:, axis], acc[:, axis] = (d1 @ coef)[:, 0], (d2 @ coef)[:, 0]
  return near.use, vel, acc


def plan_from_points(xyz: np.ndarray, t: np.ndarray = T_IDXS) -> np.ndarray:
  """A (33, 15) modelV2 plan from trajectory points alone: velocity and acceleration are the
  derivatives of the points over t (the first points' from a polynomial fit, near_derivatives);
  yaw is the heading of the velocity (held while stopped), yaw rate the velocity's turning,
  (vx ay - vy ax) / |v|^2 (device frame: x forward, y right, z down, so positive yaw turns right)."""
  xyz, t = np.asarray(xyz, np.float64), np.asarray(t, np.float64)
  vel = np.gradient(xyz, t, axis=0, edge_order=2)
  acc = np.gradient(vel, t, axis=0, edge_order=2)
  use, vel[use], acc[use] = near_derivatives(xyz, t)
  yaw = np.unwrap(heading(vel[:, 0], vel[:, 1]))
  speed2 = vel[:, 0] ** 2 + vel[:, 1] ** 2
  moving = speed2 >= STILL_SPEED**2
  yaw_rate = np.where(moving, (vel[:, 0] * acc[:, 1] - vel[:, 1] * acc[:, 0]) / np.maximum(speed2, STILL_SPEED**2), 0.0)
  plan = np.zeros((len(t), 15), np.float32)
  plan[:, 0:3], plan[:, 3:6], plan[:, 6:9] = xyz, vel, acc
  plan[:, 11], plan[:, 14] = yaw, yaw_rate
  return plan


def deepdive_points(dp: Any) -> np.ndarray:
  best = dp.trajectories[dp.bestIndex]
  return np.stack([np.asarray(best.x), np.asarray(best.y), np.asarray(best.z)], axis=1)


@dataclass
class Decision:
  source: str
  deepdive: Any | None  # the deepdivePlan event used, if any

  @property
  def plan(self) -> Any | None:
    return self.deepdive.deepdivePlan if self.deepdive is not None else None


@dataclass
class MergePolicy:
  mode: str = "dual"
  max_age_ns: int = 200_000_000  # an OP-Deepdive plan older than this (from its frame's EOF) is not used
  keep: int = 64                 # plans remembered, by frameId
  plans: OrderedDict = field(default_factory=OrderedDict)
  counts: dict = field(default_factory=lambda: dict.fromkeys(SOURCES, 0))

  def add_deepdive(self, ev: Any) -> None:
    """Remember a deepdivePlan event by its frameId."""
    fid = ev.deepdivePlan.frameId
    self.plans[fid] = ev
    self.plans.move_to_end(fid)
    while len(self.plans) > self.keep:
      self.plans.popitem(last=False)

  def same_frame(self, frame_id: int) -> Any | None:
    return self.plans.get(frame_id)

  def decide(self, frame_id: int, now_ns: int) -> Decision:
    """What to merge into the Supercombo output of `frame_id`, once the wait is over."""
    if self.mode == "supercombo":
      d = Decision("supercombo", None)
    elif (dp := self.same_frame(frame_id)) is not None:
      d = Decision("deepdiveSameFrame", dp)
    else:
      newest = next(reversed(self.plans.values()), None)
      fresh = newest is not None and now_ns - newest.deepdivePlan.timestampEof <= self.max_age_ns
      if fresh:
        d = Decision("deepdiveNewest", newest)
      else:  # deepdive mode has no fallback: the message goes out without a plan, invalid
        d = Decision("supercomboFallback" if self.mode == "dual" else "noPlan", None)
    self.counts[d.source] += 1
    return d


def build_merged(msg_md: Any, prov: Any, sc_event: Any, decision: Decision, policy: MergePolicy, now_ns: int,
                 wait_ns: int) -> None:
  """Fill modelV2 (`msg_md`) from the modelV2Supercombo event and the decision's plan, and its
  planProvenance (`prov`) with how it was made."""
  sc = sc_event.modelV2Supercombo
  msg_md.frameId, msg_md.frameAge, msg_md.frameDropPerc = sc.frameId, sc.frameAge, sc.frameDropPerc
  msg_md.timestampEof, msg_md.modelExecutionTime = sc.timestampEof, sc.modelExecutionTime
  msg_md.laneLines, msg_md.laneLineProbs, msg_md.laneLineStds = sc.laneLines, sc.laneLineProbs, sc.laneLineStds
  msg_md.roadEdges, msg_md.roadEdgeStds, msg_md.leadsV3, msg_md.meta = sc.roadEdges, sc.roadEdgeStds, sc.leadsV3, sc.meta
  dp = decision.plan
  if decision.source == "noPlan":
    pass
  elif dp is None:
    msg_md.position, msg_md.velocity, msg_md.acceleration = sc.position, sc.velocity, sc.acceleration
    msg_md.orientation, msg_md.orientationRate = sc.orientation, sc.orientationRate
  else:
    fill_plan(msg_md, plan_from_points(deepdive_points(dp)))
  prov.frameId = sc.frameId
  prov.source = decision.source
  prov.mode = policy.mode
  prov.supercomboFrameId = sc.frameId
  prov.deepdiveFrameId = dp.frameId if dp is not None else 0
  plan_eof = dp.timestampEof if dp is not None else sc.timestampEof
  prov.planAgeNs = max(0, now_ns - plan_eof)
  prov.waitNs = wait_ns
  prov.supercomboLogMonoTime = sc_event.logMonoTime
  prov.deepdiveLogMonoTime = decision.deepdive.logMonoTime if decision.deepdive is not None else 0
  c = policy.counts
  prov.countSameFrame, prov.countNewest = c["deepdiveSameFrame"], c["deepdiveNewest"]
  prov.countFallback, prov.countSupercomboOnly, prov.countNoPlan = c["supercomboFallback"], c["supercombo"], c["noPlan"]
