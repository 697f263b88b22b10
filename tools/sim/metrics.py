"""What a closed-loop run did, from its log alone: how far the car kept from the lane centre, how
often it left its lane or disengaged, and how smooth the driven path was."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from msgs.logreader import read_log
from runtime.lib.controls import ALERTS
from tools.lib.latency import pct

CAR_WIDTH = 1.85  # m: a wheel is on the line when the centre is this / 2 from it
CONVERGED_M = 0.1  # m from the lane centre that counts as back on it
INITIALIZING = ALERTS["controlsInitializing"].name


def sim_metrics(log_dir: Path) -> dict:
  states, sim_times, engaged = [], [], []
  for ev in read_log(log_dir, services={"simState", "selfdriveState"}):
    if ev.which() == "simState":
      states.append(ev.simState)
      sim_times.append(ev.logMonoTime)
    else:
      engaged.append((ev.logMonoTime, ev.selfdriveState.enabled, ev.selfdriveState.alertType == INITIALIZING))
  if not states:
    raise ValueError(f"{log_dir}: no simState: not a simulator run")
  # while the car was simulated and controlsd had initialised (openpilot's controlsInitializing:
  # nothing engages until the CAN is valid and a plan came), not its last steps after the CAN stopped
  simulated = [(t, on, init) for t, on, init in engaged if sim_times[0] <= t <= sim_times[-1]]
  enabled = [on for _, on, init in simulated if not init]
  initializing = [t for t, _, init in simulated if init]
  t = np.array([s.t for s in states])
  offset = np.array([s.laneOffset for s in states])
  lat = np.array([s.latAccel for s in states])
  acc = np.array([s.accel for s in states])
  width = states[0].laneWidth
  out_of_lane = np.abs(offset) > (width - CAR_WIDTH) / 2
  departures = int(out_of_lane[0]) + int(np.sum(out_of_lane[1:] & ~out_of_lane[:-1]))
  near = np.nonzero(np.abs(offset) < CONVERGED_M)[0]
  far = np.nonzero(np.abs(offset) >= CONVERGED_M)[0]
  converged = 0.0 if len(far) == 0 else (float(t[far[-1] + 1]) - float(t[0]) if far[-1] + 1 < len(t) else None)
  dt = np.diff(t) if len(t) > 1 else np.array([0.01])
  lat_jerk = np.abs(np.diff(lat)) / np.maximum(dt, 1e-3) if len(t) > 1 else np.zeros(1)
  jerk = np.abs(np.diff(acc)) / np.maximum(dt, 1e-3) if len(t) > 1 else np.zeros(1)
  en = np.array(enabled, bool)
  return {
    "seconds": float(t[-1] - t[0]), "distance_m": float(states[-1].distance - states[0].distance),
    "lane_center_deviation_p95_m": float(np.percentile(np.abs(offset), 95)),
    "lane_center_deviation_max_m": float(np.abs(offset).max()),
    "lane_center_deviation_final_m": float(abs(offset[-1])),
    "reached_center_s": float(t[near[0]] - t[0]) if len(near) else None,  # first within CONVERGED_M
    "converged_s": converged,  # from the start until it stayed within CONVERGED_M (None: never)
    "lane_departures": departures,
    "disengagements": int(np.sum(en[:-1] & ~en[1:])) if len(en) > 1 else 0,
    "engaged_fraction": float(en.mean()) if len(en) else 0.0,  # of the steps after controlsd initialised
    "initializing_s": (initializing[-1] - sim_times[0]) / 1e9 if initializing else 0.0,
    "commands_missing": int(states[-1].commandsMissing),
    "lateral_accel_ms2": pct(np.abs(lat)), "lateral_jerk_ms3": pct(lat_jerk), "jerk_ms3": pct(jerk),
    "max_road_curvature": float(max(abs(s.roadCurvature) for s in states)),
  }


def metrics_text(m: dict) -> str:
  conv = "never" if m["reached_center_s"] is None else f"{m['reached_center_s']:.2f} s"
  return "\n".join([
    f"closed loop: {m['seconds']:.1f} s, {m['distance_m']:.0f} m, tightest curve radius "
    f"{1 / m['max_road_curvature']:.0f} m" if m["max_road_curvature"] > 1e-6 else
    f"closed loop: {m['seconds']:.1f} s, {m['distance_m']:.0f} m, a straight road",
    f"  lane centre deviation: p95 {m['lane_center_deviation_p95_m']:.3f} m, max {m['lane_center_deviation_max_m']:.3f} m, "
    f"final {m['lane_center_deviation_final_m']:.3f} m; first within {CONVERGED_M} m at {conv}",
    f"  lane departures {m['lane_departures']}, disengagements {m['disengagements']}, engaged "
    f"{100 * m['engaged_fraction']:.0f}% of steps after {m['initializing_s']:.2f} s of initialising, "
    f"steering commands the car never got {m['commands_missing']}",
    f"  |lateral accel| p90 {m['lateral_accel_ms2']['p90']:.2f} / max {m['lateral_accel_ms2']['max']:.2f} m/s², "
    f"lateral jerk p90 {m['lateral_jerk_ms3']['p90']:.2f} m/s³",
  ] + [f"  {name}: {what}" for name, what in m.get("models", {}).items()])
