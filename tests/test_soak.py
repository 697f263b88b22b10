"""Long runs: a drive played lap after lap (`--laps`), and the soak that watches such a run for
figures that rise (tools/bench/soak.py, tools/lib/trend.py)."""
import argparse
import os
import threading
from pathlib import Path

import numpy as np
import pytest

from common.paths import route_segments
from msgs.logreader import read_log
from msgs.visionipc import SHM_DIR
from runtime.process_config import MODEL_PROCS
from tools.bench.soak import TOLERANCE, soak, trends
from tools.lib.trend import fit, judge
from tools.run import add_arguments, run


def test_a_trend_rises_only_when_it_is_sure_and_the_growth_matters():
  rng = np.random.default_rng(0)
  noise = rng.normal(0, 1, 30)
  assert not fit(100 + noise, tolerance=2).rises                    # noise around a level
  assert fit(100 + 0.5 * np.arange(30) + noise, tolerance=2).rises  # 14.5 over the run
  assert not fit(100 + 0.05 * np.arange(30), tolerance=2).rises     # sure, but 1.45 over the run
  assert not fit(100 - 0.5 * np.arange(30) + noise, tolerance=2).rises
  steps = fit([1, 1, 2, 2, 3, 3], tolerance=0.5)  # one more segment every other window: a leak
  assert steps.rises and steps.low > 0
  assert fit([5, 5, 5, 5], tolerance=0.5).slope == 0 and not fit([5, 5, 5, 5], tolerance=0.5).rises
  assert fit([1, 2], tolerance=0) is None


def test_a_figure_that_rose_and_stopped_is_told_from_one_still_rising():
  rng = np.random.default_rng(1)
  leak = 50 + 0.4 * np.arange(28) + rng.normal(0, 0.3, 28)
  high_water = np.minimum(50 + 0.8 * np.arange(28), 56) + rng.normal(0, 0.3, 28)  # rose 6, then flat
  assert judge(leak, tolerance=2)["status"] == "rises"
  assert judge(high_water, tolerance=2)["status"] == "levelled"
  assert judge(50 + rng.normal(0, 0.3, 28), tolerance=2)["status"] == "flat"
  assert judge([1, 1, 2, 2, 3, 3], tolerance=0.5)["status"] == "rises"  # too short to halve: the whole line decides


def test_a_slower_machine_is_not_a_process_taking_more_cpu():
  """The CI run that failed: the host slowed by a tenth over the fitted windows, and controlsd,
  the largest light process, rose past the fixed 2 points with every process beside it."""
  rng = np.random.default_rng(2)
  usual = {"controlsd": 21.0, "pandad": 13.0, "camerad": 3.0, "modeld_deepdive": 40.0, "modeld_supercombo": 38.0}
  slowing = 1 + np.linspace(0, 0.12, 6)

  def windows(leak: float) -> list[dict]:
    return [{"cpu_pct": {n: v * k * (1 + rng.normal(0, 0.003)) + (leak * i if n == "pandad" else 0.0)
                         for n, v in usual.items()}} for i, k in enumerate(slowing)]

  assert fit([w["cpu_pct"]["controlsd"] for w in windows(0.0)], TOLERANCE["cpu_pct"]).rises  # as the raw figure did
  assert not [n for n, t in trends(windows(0.0), 0).items() if t["status"] == "rises"]
  rising = [n for n, t in trends(windows(1.0), 0).items() if t["status"] == "rises"]
  assert rising == ["cpu_pct pandad"]  # 5 points of its own over the windows: found, and nothing else
  # a saturated machine: the light processes slow alike, and the models, starved, take less
  starved = [{"cpu_pct": {n: v * (k if n not in MODEL_PROCS else 2 - k) for n, v in usual.items()}} for k in slowing]
  assert not [n for n, t in trends(starved, 0).items() if t["status"] == "rises"]


def events_of(run_dir: Path) -> dict[str, list]:
  out: dict[str, list] = {"roadCameraState": [], "can": []}
  for ev in read_log(run_dir, services=out):
    out[ev.which()].append(ev)
  return out


@pytest.mark.process
def test_laps_play_the_drive_again_with_frame_ids_and_times_going_on(tmp_path, synth_drive_10s, tiny_models):
  p = argparse.ArgumentParser()
  add_arguments(p)
  args = ["--drive", str(synth_drive_10s), "--supercombo", str(tiny_models["supercombo"]), "--deepdive",
          str(tiny_models["deepdive"]), "--lockstep", "--seconds", "3", "--quiet"]
  assert run(p.parse_args([*args, "--out", str(tmp_path / "one")])) == 0
  assert run(p.parse_args([*args, "--out", str(tmp_path / "three"), "--laps", "3"])) == 0
  one, three = events_of(tmp_path / "one"), events_of(tmp_path / "three")

  ids = [e.roadCameraState.frameId for e in three["roadCameraState"]]
  n = len(one["roadCameraState"])
  assert n == 60 and ids == list(range(3 * n))  # ids go on counting across laps
  sof = np.array([e.roadCameraState.timestampSof for e in three["roadCameraState"]], np.int64)
  step = np.diff(sof)
  assert step.min() > 0.04e9 and step.max() < 0.06e9  # no jump back, no gap at a lap's end
  first = np.array([e.roadCameraState.timestampSof for e in one["roadCameraState"]], np.int64)
  lap = sof[n] - sof[0]
  assert np.array_equal(sof[n:2 * n] - lap, first) and np.array_equal(sof[2 * n:] - 2 * lap, first)

  def car_frames(evs, t0, t1):
    return [(f.address, bytes(f.dat), f.src) for e in evs if t0 <= e.logMonoTime < t1 for f in e.can if f.src < 128]

  can_times = np.array([e.logMonoTime for e in three["can"]], np.int64)
  assert np.diff(can_times).max() < 0.011e9  # a `can` every 10 ms, across the lap ends too
  # each lap carries the first lap's CAN again, one lap later (a batch is stamped at its end,
  # on a 10 ms grid from the first frame: the windows sit between two ends)
  half = 5_000_000
  lap0 = car_frames(three["can"], sof[0] + half, sof[0] + lap + half)
  assert lap0 and car_frames(three["can"], sof[0] + lap + half, sof[0] + 2 * lap + half) == lap0


@pytest.mark.process
def test_a_short_soak_finds_the_leak_it_is_shown_and_no_other(tmp_path, synth_drive_10s, tiny_models):
  """Two minutes of the realtime dual stack on a 10 s drive looping, in 15 s windows. Beside it,
  this test leaks a shared-memory segment every 4 s (as a frame ring never unlinked would):
  the soak must find that figure rising and nothing of the stack's. loggerd starts a segment
  each window, so each window holds one seal. The first minute is its warm-up: loggerd's memory
  steps up once, when it seals its first segment."""
  leaked: list[Path] = []
  stop = threading.Event()

  def leak() -> None:
    while not stop.wait(4.0):
      path = SHM_DIR / f"dualpilot-soaktest{os.getpid()}-{len(leaked)}"
      path.write_bytes(bytes(4096))
      leaked.append(path)

  thread = threading.Thread(target=leak, daemon=True)
  thread.start()
  try:
    result = soak(2.0, 15.0, 60.0, tmp_path, drive=synth_drive_10s, quiet=True,
                  run_args=("--supercombo", str(tiny_models["supercombo"]), "--deepdive", str(tiny_models["deepdive"])))
  finally:
    stop.set()
    thread.join()
    for path in leaked:
      path.unlink(missing_ok=True)
  assert result["run_rc"] == 0
  assert len(route_segments(tmp_path / "run")) >= 8  # a segment per window, and the last part one
  windows = result["windows"]
  # 15 s of 20 Hz frames each, laps and all (the drive's frame times jitter by a millisecond)
  assert len(windows) == 8 and all(abs(w["frames"] - 300) <= 1 for w in windows), [w["frames"] for w in windows]
  can = [w["can_frames"] for w in windows]
  assert min(can) > 0.95 * max(can)  # the CAN replay keeps to the laps too
  fitted = result["trends"]
  assert {"rss_mb loggerd", "open_files camerad", "dropped_pct deepdive", "overhead_p99_ms", "log_mb"} <= set(fitted)
  assert result["rising"] == ["shm_segments"], {k: fitted[k] for k in result["rising"]}
