"""Process replay: each process fed the recorded inputs of its checked-in reference log
(tests/data/replay/PROCESS: 1 s of the bundled drive in lockstep, tiny models, engaged;
controlsd's is 2 s, as its first second is initialisation) gives the reference's outputs
exactly (the model daemons: within MODEL_TOL, from the frames of the drive rendered again); one
constant changed in a copy of the code, and the replay fails naming the field. Update a
reference with `dualpilot replay PROCESS RUN --update-ref tests/data/replay/PROCESS` (it prints
what changed)."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO

REFS = REPO / "tests" / "data" / "replay"


MODELS = {"modeld_supercombo": "supercombo", "modeld_deepdive": "deepdive"}


def replay(cwd: Path, process: str, request) -> subprocess.CompletedProcess:
  extra = []
  if process in MODELS:  # the frames come from the drive's video, rendered again (deterministically)
    models = request.getfixturevalue("tiny_models")
    extra = ["--drive", str(request.getfixturevalue("synth_drive_10s")), "--model", str(models[MODELS[process]])]
  return subprocess.run([sys.executable, "-m", "tools.cli", "replay", process, str(REFS / process), *extra], cwd=cwd,
                        capture_output=True, text=True, timeout=300)


def bus_leftovers() -> set[Path]:
  return set(Path("/tmp").glob("dualpilot-replay*")) | set(Path("/dev/shm").glob("dualpilot-replay*"))


@pytest.mark.parametrize("process", ["controlsd", "planmerger", "modeld_supercombo", "modeld_deepdive"])
def test_replay_matches_the_reference(process, request):
  before = bus_leftovers()
  r = replay(REPO, process, request)
  assert r.returncode == 0 and "every output identical" in r.stdout, r.stdout + r.stderr
  assert bus_leftovers() <= before  # the replay's bus namespace (sockets, marks, frames) is gone


def test_a_model_replay_without_its_drive_says_so_in_one_line():
  r = subprocess.run([sys.executable, "-m", "tools.cli", "replay", "modeld_deepdive", str(REFS / "modeld_deepdive")],
                     cwd=REPO, capture_output=True, text=True, timeout=120)
  assert r.returncode != 0 and "needs --drive and --model" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_replay_of_a_realtime_run_says_at_once_that_it_cannot(tmp_path):
  run = tmp_path / "run"
  shutil.copytree(REFS / "controlsd", run)
  settings = json.loads((REFS / "controlsd" / "replay.json").read_text())
  (run / "run.json").write_text(json.dumps({**settings, "lockstep": False}))  # as `dualpilot run` without --lockstep
  r = subprocess.run([sys.executable, "-m", "tools.cli", "replay", "controlsd", str(run)], cwd=REPO, capture_output=True,
                     text=True, timeout=60)
  assert r.returncode == 1 and "a realtime run" in r.stderr and "--lockstep" in r.stderr, r.stderr
  assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr


@pytest.mark.parametrize("process, module, old, new, field", [
  ("controlsd", "runtime/lib/controls.py", "LAT_SMOOTH_TIME = 0.2 ", "LAT_SMOOTH_TIME = 0.3 ", "carControl"),
  ("planmerger", "runtime/lib/merge.py", "STILL_SPEED = 0.1 ", "STILL_SPEED = 100.0 ", "modelV2"),
  ("modeld_deepdive", "runtime/lib/preprocess.py", "[0.3890, 0.3937", "[0.4890, 0.3937", "deepdivePlan"),
  ("modeld_supercombo", "runtime/lib/preprocess.py", "WARP_FLAGS = cv2.INTER_LINEAR |", "WARP_FLAGS = cv2.INTER_NEAREST |",
   "cameraOdometry"),
])
def test_replay_fails_naming_the_field_when_a_constant_changes(tmp_path, process, module, old, new, field, request):
  for package in ("common", "msgs", "car", "runtime", "tools"):
    shutil.copytree(REPO / package, tmp_path / package, ignore=shutil.ignore_patterns("__pycache__", "data"))
  source = (tmp_path / module).read_text()
  assert old in source
  (tmp_path / module).write_text(source.replace(old, new))
  r = replay(tmp_path, process, request)
  assert r.returncode == 1, r.stdout + r.stderr
  first = r.stdout.splitlines()[1].strip()
  assert first.startswith(f"{field} #") and "!=" in first, r.stdout  # e.g. controlsState #12.controlsState.desiredCurvature
