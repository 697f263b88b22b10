"""A batch's results pooled: the paper's per-range imitation table per plan source over every
point of every segment (each segment's means weighted by its point counts, which is exactly the
pooled mean), comfort weighted by frames, and the distributions of frame loss and latency."""
from __future__ import annotations

from typing import Any

import numpy as np

from tools.lib.metrics import AP_THRESHOLDS, RANGES, range_name

IMITATION_KEYS = ("de", "de_x", "de_y", *(f"ap@{d:g}" for d in AP_THRESHOLDS))


def pooled_imitation(entries: list[dict], source: str) -> dict[str, dict[str, float | None]]:
  out = {}
  for lo, hi in RANGES:
    rg = range_name(lo, hi)
    cells = [e["eval"]["sources"][source]["imitation"][rg] for e in entries
             if (e["eval"]["sources"].get(source) or {}).get("imitation") and e["eval"]["sources"][source]["imitation"][rg]["n"]]
    n = sum(c["n"] for c in cells)
    out[rg] = {"n": n, **{k: (sum(c[k] * c["n"] for c in cells) / n if n else None) for k in IMITATION_KEYS}}
  return out


def pooled_comfort(entries: list[dict], source: str) -> dict[str, float | None]:
  rows = [(e["eval"]["sources"][source]["frames"], e["eval"]["sources"][source]["comfort"]) for e in entries
          if source in e["eval"]["sources"] and e["eval"]["sources"][source]["comfort"]["jerk_mean"] is not None]
  frames = sum(f for f, _ in rows)
  if not frames:
    return {"jerk_mean": None, "jerk_max": None, "lat_accel_mean": None, "lat_accel_max": None}
  return {"jerk_mean": sum(f * c["jerk_mean"] for f, c in rows) / frames, "jerk_max": max(c["jerk_max"] for _, c in rows),
          "lat_accel_mean": sum(f * c["lat_accel_mean"] for f, c in rows) / frames,
          "lat_accel_max": max(c["lat_accel_max"] for _, c in rows)}


def distribution(values: list[float]) -> dict[str, float] | None:
  if not values:
    return None
  a = np.asarray(values, np.float64)
  return {"n": int(a.size), "median": float(np.median(a)), "min": float(a.min()), "max": float(a.max())}


def summarise(results: list[dict]) -> dict[str, Any]:
  ok = [r for r in results if r["status"] == "ok"]
  sources = sorted({s for r in ok for s in r["eval"]["sources"]})
  models = sorted({m for r in ok for m in r["models"]})
  hop_p99 = {h: distribution([r["latency_ms"][h]["p99"] for r in ok if r["latency_ms"].get(h)])
             for h in sorted({h for r in ok for h in r["latency_ms"]})}
  return {
    "segments": len(results), "ok": len(ok), "failed": len(results) - len(ok),
    "imitation": {s: pooled_imitation(ok, s) for s in sources},
    "comfort": {s: pooled_comfort(ok, s) for s in sources},
    "frame_loss_pct": {m: distribution([r["models"][m]["dropped_pct"] for r in ok if m in r["models"]]) for m in models},
    "execution_ms_p50": {m: distribution([r["models"][m]["execution_ms"]["p50"] for r in ok
                                          if m in r["models"] and r["models"][m]["execution_ms"]]) for m in models},
    "latency_p99_ms": hop_p99,
  }


def _f(v: float | None) -> str:
  return "—" if v is None else f"{v:.2f}"


def summary_text(results: list[dict], summary: dict) -> str:
  ranges = [range_name(lo, hi) for lo, hi in RANGES]
  lines = [f"batch: {summary['segments']} runs, {summary['ok']} ok, {summary['failed']} failed"]
  lines += [f"  failed: {r['segment']} ({r['mode']}): {r['reason']}" for r in results if r["status"] != "ok"]
  for key in IMITATION_KEYS:
    lines.append(f"{key:<12}" + "".join(f"{rg + ' m':>10}" for rg in ranges))
    for source, table in summary["imitation"].items():
      lines.append(f"  {source:<10}" + "".join(f"{_f(table[rg][key]):>10}" for rg in ranges))
  for m, d in summary["frame_loss_pct"].items():
    if d:
      lines.append(f"frame loss {m}: median {d['median']:.2f}% (min {d['min']:.2f}, max {d['max']:.2f}) over {d['n']} runs")
  return "\n".join(lines)
