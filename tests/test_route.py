"""openpilot routes as drives: a route segment folder as a device records it (its rlog written
with cereal's own schema by tests/cereal_client.py: initData, carParams, CAN, roadCameraState,
roadEncodeIdx, liveCalibration and openpilot's modelV2 interleaved in time; a real HEVC
fcamera.hevc) runs through `dualpilot run --lockstep` like any drive."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import av
import cv2
import numpy as np
import pytest
import zstandard

from car.interface import CarInterface
from common.comma2k19 import Segment
from msgs.can_logs import read_can_log
from msgs.logreader import read_log
from tests.conftest import REPO

RPY = [0.0, 0.03, -0.02]
PLAN_Y = 0.75  # m: openpilot's logged plan runs this far to the side


def make_route(folder: Path, drive: Path, fingerprint: str | None = "TOYOTA RAV4 2017", video: str | None = "fcamera") -> Path:
  folder.mkdir(parents=True)
  car = CarInterface("TOYOTA_RAV4")
  seg = Segment(drive)
  can = [(r.t_ns / 1e9, r.address, r.dat.hex(), r.bus) for r in read_can_log(drive, pad=car.pad)]
  spec = {"frame_times": seg.frame_times.tolist(), "can": can, "fingerprint": fingerprint, "rpy": RPY, "plan_y": PLAN_Y,
          "qcamera": video == "qcamera"}
  (folder / "spec.json").write_text(json.dumps(spec))
  subprocess.run([sys.executable, "-m", "tests.cereal_client", "route", str(folder / "rlog"), str(folder / "spec.json")],
                 cwd=REPO, check=True)
  (folder / "spec.json").unlink()
  raw = folder / "rlog"
  (folder / "rlog.zst").write_bytes(zstandard.ZstdCompressor(level=10).compress(raw.read_bytes()))  # as openpilot stores it
  raw.unlink()
  if video == "fcamera":
    shutil.copy(seg.video_path, folder / "fcamera.hevc")
  elif video == "qcamera":
    write_qcamera(seg, folder / "qcamera.ts")
  return folder


def write_qcamera(seg: Segment, out: Path) -> None:
  """The drive's video as a device uploads it with its qlog: H.264 in MPEG-TS at 526x330."""
  with av.open(str(out), mode="w", format="mpegts") as container:
    stream = container.add_stream("libx264", rate=20)
    stream.width, stream.height, stream.pix_fmt = 526, 330, "yuv420p"
    for f in seg.frames():
      small = cv2.resize(f.y, (526, 330), interpolation=cv2.INTER_AREA)
      yuv = np.concatenate([small, np.full((330 // 2 * 2 // 2, 526), 128, np.uint8)])  # gray chroma
      for packet in stream.encode(av.VideoFrame.from_ndarray(yuv, format="yuv420p")):
        container.mux(packet)
    for packet in stream.encode():
      container.mux(packet)


@pytest.fixture(scope="module")
def route(tmp_path_factory, synth_drive_10s) -> Path:
  return make_route(tmp_path_factory.mktemp("route") / "2024-01-01--12-00-00--0", synth_drive_10s)


def cli(*args: str) -> subprocess.CompletedProcess:
  return subprocess.run([sys.executable, "-m", "tools.cli", *args], cwd=REPO, capture_output=True, text=True, timeout=600)


def test_a_route_runs_in_lockstep_with_its_frames_can_car_and_calibration(route, tmp_path, tiny_models, synth_drive_10s):
  out = tmp_path / "run"
  r = cli("run", "--drive", str(route), "--lockstep", "--out", str(out), "--supercombo", str(tiny_models["supercombo"]),
          "--deepdive", str(tiny_models["deepdive"]))
  assert r.returncode == 0, r.stderr
  assert "car TOYOTA_RAV4" in r.stderr  # from the logged carParams, the old name migrated
  events = list(read_log(out))
  frames = [e.roadCameraState.frameId for e in events if e.which() == "roadCameraState"]
  assert frames == list(range(201))  # every frame of fcamera.hevc, once, in order
  assert sorted(e.modelV2Supercombo.frameId for e in events if e.which() == "modelV2Supercombo") == frames
  # the route's CAN parsed into carState: its speed is the drive's own (comma2k19's decoded speed)
  t_speed, speed = Segment(synth_drive_10s).decoded_can("speed")
  v = np.array([e.carState.vEgo for e in events if e.which() == "carState"])
  # (the car speeds up from 8 to 20 m/s; how many steps a lockstep run takes is issue 14's)
  assert len(v) > 100 and abs(v[-1] - speed[-1]) < 0.3 and abs(v[v > 0].min() - speed[0]) < 0.3
  assert (v >= 0).all()  # controlsd's own carState, none of the route's
  # the route's calibration reached the models: every liveCalibration logged before the last frame
  # (41 in the route, one a millisecond after every 5th frame), as logged
  cals = [e.liveCalibration for e in events if e.which() == "liveCalibration"]
  assert len(cals) == 40 and all(list(c.rpyCalib) == pytest.approx(RPY) and str(c.calStatus) == "calibrated" for c in cals)
  # the report sets our Supercombo beside the modelV2 openpilot logged for the same camera frame
  report = json.loads((out / "report.json").read_text())
  logged = report["logged_model"]
  ours = [e.modelV2Supercombo.position for e in events if e.which() == "modelV2Supercombo"]
  lateral = [np.mean(np.abs(np.array(p.y) - PLAN_Y)) for p in ours]  # the logged plan: y = PLAN_Y, x = 0..32
  assert logged["frames"] == 201 and logged["lateral_m"]["p50"] == pytest.approx(np.median(lateral), rel=1e-4)
  distance = [np.mean(np.linalg.norm(np.stack([p.x, p.y, p.z], 1) - np.stack([np.arange(33), [PLAN_Y] * 33, [0] * 33], 1),
                                     axis=1)) for p in ours]
  assert logged["distance_m"]["max"] == pytest.approx(max(distance), rel=1e-4)


@pytest.mark.parametrize("case, expected", [
  ("no camera", "no fcamera.hevc"),
  ("no carParams", "no carParams in the route's log"),
  ("unknown car", "carFingerprint 'MYSTERY CAR 2031' is no opendbc platform"),
])
def test_a_bad_route_gets_one_line(tmp_path, synth_drive_10s, case, expected):
  folder = make_route(tmp_path / "2024-01-01--12-00-00--1", synth_drive_10s, video=None if case == "no camera" else "fcamera",
                      fingerprint={"no carParams": None, "unknown car": "MYSTERY CAR 2031"}.get(case, "TOYOTA_RAV4"))
  r = cli("run", "--drive", str(folder), "--lockstep", "--out", str(tmp_path / "run"), "--quiet")
  lines = r.stderr.strip().splitlines()
  assert r.returncode == 1 and len(lines) == 1 and expected in lines[0] and "Traceback" not in r.stderr, r.stderr


def test_a_qcamera_route_plays_its_small_video_scaled_up(tmp_path, synth_drive_10s, tiny_models):
  folder = make_route(tmp_path / "2024-01-01--12-00-00--2", synth_drive_10s, video="qcamera")
  from runtime.lib.route import Route
  scaled, full = next(Route(folder).frames(10)), next(Segment(synth_drive_10s).frames(10))
  assert scaled.index == 10 and scaled.y.shape == full.y.shape and scaled.uv.shape == full.uv.shape
  assert np.abs(scaled.y.astype(float) - full.y).mean() < 8  # the same picture, blurred by the round trip
  out = tmp_path / "run"
  r = cli("run", "--drive", str(folder), "--lockstep", "--seconds", "3", "--out", str(out), "--supercombo",
          str(tiny_models["supercombo"]), "--deepdive", str(tiny_models["deepdive"]))
  assert r.returncode == 0, r.stderr
  report = json.loads((out / "report.json").read_text())
  assert report["frames"] == 60 and report["models"]["supercombo"]["processed"] == 60  # 3 s at 20 Hz
  assert report["frames_skipped_undecodable"] == 0


def test_a_runs_segment_folder_stands_for_the_run_and_names_its_dongle(tmp_path):
  """The commands take a run's segment folder (what openpilot's tools list) as the run; an
  openpilot route's own segment folder stays itself. The dongle id comes from the drive's route."""
  from common.paths import DONGLE_ID, route_name
  from tools.lib.argtypes import run_folder
  run = tmp_path / "run"
  seg = run / f"{route_name(when=0)}--0"
  seg.mkdir(parents=True)
  assert run_folder(str(seg)) == seg  # no run.json beside it: an openpilot route's segment
  (run / "run.json").write_text("{}")
  assert run_folder(str(seg)) == run.absolute() and run_folder(str(run)) == run
  assert route_name(Path("/d/b0c9d2329ad1606b|2018-07-27--06-03-57/10")).startswith("b0c9d2329ad1606b|")
  assert route_name(Path("/d/drive-0001")).startswith(f"{DONGLE_ID}|") and len(route_name()) == 37
