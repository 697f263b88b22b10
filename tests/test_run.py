"""The whole stack: manager, every daemon as its own process, loggerd, the report."""
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from common.comma2k19 import Segment
from common.paths import route_name, route_segments
from msgs.logreader import read_log, segments
from msgs.messaging import PubMaster, new_message
from msgs.services import SERVICES
from runtime.manager import Manager
from runtime.process_config import RunConfig
from tests.conftest import REPO, wait_for_frame
from tests.test_cereal_wire import cereal, cereal_name
from tests.test_graph import NO_CALIBRATION, assert_the_log_holds_the_graph
from tools.lib.run_report import Report
from tools.report import analyse, write_report
from tools.run import choose_can
from tools.synth_drive import DEFAULT_DRIVE


def make_config(drive, out, models, **kw):
  seg = Segment(drive)
  cfg = RunConfig(drive=drive, out=out, supercombo=models["supercombo"], deepdive=models["deepdive"], car="TOYOTA_RAV4",
                  drive_t0=float(seg.frame_times[0]), **kw)
  return cfg


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory, synth_drive_10s, tiny_models) -> RunConfig:
  """A 10 s lockstep run of the whole stack, shared by the tests that read it."""
  cfg = make_config(synth_drive_10s, tmp_path_factory.mktemp("lockstep") / "run", tiny_models, lockstep=True)
  choose_can(cfg, "auto", True)
  assert cfg.can_mode == "log"
  assert Manager(cfg, quiet=True).run() == 0
  return cfg


def test_lockstep_run_drops_nothing_and_pairs_every_frame(lockstep_run, synth_drive_10s):
  cfg = lockstep_run
  events = list(read_log(cfg.out))
  by = Counter(e.which() for e in events)
  merged = [e.modelV2 for e in events if e.which() == "modelV2"]
  provenance = [e.planProvenance for e in events if e.which() == "planProvenance"]
  frames = [e.roadCameraState.frameId for e in events if e.which() == "roadCameraState"]
  assert frames == list(range(201))
  assert sorted(m.frameId for m in merged) == sorted(p.frameId for p in provenance) == list(range(201))
  for p in provenance:  # every merged plan is OP-Deepdive's plan of its own frame
    assert p.source == "deepdiveSameFrame" and p.deepdiveFrameId == p.frameId
  # the run is an openpilot route: openpilot's Route finds its segment with the replayed video,
  # and openpilot's LogReader reads every event there, in order, each shared service as itself
  found = cereal("find", str(cfg.out), cfg.route)[0]
  assert found["logs"] == [str(p) for p in segments(cfg.out)] and len(found["logs"]) == 1
  assert found["cameras"] == [str(cfg.out / f"{cfg.route}--0" / "fcamera.hevc")]
  assert Path(found["cameras"][0]).read_bytes() == (synth_drive_10s / "video.hevc").read_bytes()
  theirs = [which for which, _, _ in cereal("read", *found["logs"])]
  assert theirs == [cereal_name(e.which()) for e in events]
  report = write_report(cfg.out)
  assert (cfg.out / "report.json").exists() and (cfg.out / "latency.png").exists() and (cfg.out / "timeline.png").exists()
  written = json.loads((cfg.out / "report.json").read_text())  # the typed report is the file, and reads back as it
  assert written == report.to_json() and Report.from_json(written).to_json() == written
  assert written["models"]["deepdive"]["execution_ms"]["n"] == 201 and "exit_code" in written["processes"]["controlsd"]
  # every service the stack publishes was logged, and the report counts them: no panda with the
  # log's CAN, no calibrationd (the models warp with the default calibration), no simulator
  assert {name for name in SERVICES if by.get(name, 0) == 0} == {"pandaStates", "pandaDebug", "pandaStep", "canRecvTimes",
                                                                 "liveCalibration", "simState"}
  cam_times = [e.logMonoTime for e in events if e.which() == "roadCameraState"]
  for name in SERVICES:  # over the drive, and apart what came before its first frame and after its last
    s = report.services[name]
    assert s.count + s.outside_drive == by.get(name, 0), name
    assert s.count == sum(e.which() == name and cam_times[0] <= e.logMonoTime <= max(cam_times) for e in events), name
  for model, service in (("supercombo", "modelV2Supercombo"), ("deepdive", "deepdivePlan")):
    assert report.models[model].frames_in == 201
    assert report.models[model].processed == by[service] == 201
    assert report.models[model].dropped == 0
  assert report.merge.sources == {"deepdiveSameFrame": 201} and report.merge.same_frame_fraction == 1.0
  # controlsd acted on the plans; in lockstep frames can come faster than its 100 Hz, it takes the newest
  assert report.latency_ms["carControl"].n > 100



def test_view_writes_every_frame_plan_and_latency_into_a_recording_rerun_reads(lockstep_run, tmp_path):
  """`dualpilot view`: rerun-sdk's own reader finds one NV12 image per logged frame, each plan on
  the frames and in the bird's-eye view, every hop's latency as the report computes it, and each
  service's fields on the log's clock."""
  import rerun.chunk

  from tools.lib.latency import pct
  from tools.view import view
  cfg, out = lockstep_run, tmp_path / "run.rrd"
  assert "201 of 201 camera frames" in view(cfg.out, out)
  store = rerun.chunk.RrdReader(out).store().stream().collect()

  def column(entity: str, component: str, index: str = "frameId") -> tuple[list, list]:
    t = store.reader(index=index, contents=entity).to_arrow_table()
    return t.column(index).cast("int64").to_pylist(), t.column(f"{entity}:{component}").to_pylist()  # ns, or frameIds

  frames, images = column("/roadCamera", "Image:buffer")
  assert frames == list(range(201)) and all(len(b[0]) == 1164 * 874 * 3 // 2 for b in images)  # one NV12 picture a row
  for plan in ("supercombo", "deepdive", "merged"):
    for entity in (f"/roadCamera/{plan}", f"/birdseye/{plan}"):
      frames, strips = column(entity, "LineStrips2D:strips")
      assert frames == list(range(201)) and all(s is not None for s in strips), entity
  report = analyse(cfg.out)
  for hop, figures in report.latency_ms.items():
    if figures is None:
      continue
    _, values = column(f"/latency/{hop}", "Scalars:scalars")
    assert pct(v[0] for v in values) == pytest.approx(vars(figures)), hop
  _, dropped = column("/dropped/deepdive", "Scalars:scalars")
  assert [v[0] for v in dropped] == [0.0] * 201
  events = [e for e in read_log(cfg.out) if e.which() == "carState"]
  times, speeds = column("/carState/vEgo", "Scalars:scalars", index="logMonoTime")
  assert [v[0] for v in speeds] == pytest.approx([e.carState.vEgo for e in events])
  assert times == [e.logMonoTime for e in events]

def test_realtime_run_keeps_the_services_table_rates(tmp_path, synth_drive_10s, tiny_models):
  cfg = make_config(synth_drive_10s, tmp_path / "run", tiny_models)
  ns_wanted, _ = choose_can(cfg, "auto", True)
  from tools.lib import netns
  with netns.private(bool(ns_wanted)) as ns:
    assert Manager(cfg, netns=ns, quiet=True).run() == 0
  assert_the_log_holds_the_graph(cfg, list(read_log(cfg.out)), quiet=NO_CALIBRATION)
  r = analyse(cfg.out)
  checked = []
  for name, s in r.services.items():
    if name in ("pandaStates", "pandaDebug", "canRecvTimes") and cfg.can_mode != "bus":
      continue
    if name in ("liveCalibration", "simState", "pandaStep"):
      assert s.count == 0  # no calibrationd in a run (the default calibration), no simulator, not lockstep
      continue
    if name in ("cameraReplayState", "managerState", "processStats"):
      continue  # 1-2 Hz over 10 s: a single message is already 5-10%; checked below with a wider margin
    assert abs(s.rate_ratio - 1.0) <= 0.05, (name, s)
    checked.append(name)
  assert {"roadCameraState", "modelV2", "carState", "sendcan", "can"} <= set(checked)
  for name in ("cameraReplayState", "managerState", "processStats"):
    assert abs(r.services[name].rate_ratio - 1.0) <= 0.25, (name, r.services[name])
  if cfg.can_mode == "bus":
    assert r.latency_ms["canBus"].n > 100  # commands reached the CAN bus
    # the drive's CAN played on the bus at the drive's clock, in step with its frames
    events = list(read_log(cfg.out, services={"roadCameraState", "roadCameraBuffer", "can", "canRecvTimes"}))
    first = next(e.roadCameraState for e in events if e.which() == "roadCameraState")
    drive_t0 = next(e.roadCameraBuffer.driveTime for e in events if e.which() == "roadCameraBuffer")
    times = {e.logMonoTime: e.canRecvTimes.recvMonoTime for e in events if e.which() == "canRecvTimes"}
    can = [e for e in events if e.which() == "can" and len(e.can)]
    assert sum(e.logMonoTime not in times for e in can) <= 1  # the last one's times may miss the end of the log
    got = np.array([t for e in can if e.logMonoTime in times
                    for f, t in zip(e.can, times[e.logMonoTime], strict=True) if f.src < 128])
    raw = Segment(synth_drive_10s).raw_can()
    logged = np.sort(raw.t[(raw.src < 128) & (raw.t >= drive_t0)])
    assert len(got) == len(logged)  # every frame, none of pandad's own sent frames among them
    offset = (got - first.timestampSof) / 1e9 - (logged - drive_t0)
    assert abs(np.median(offset)) < 0.010 and np.percentile(np.abs(offset), 95) < 0.020


def test_killed_model_falls_back_restarts_and_the_run_finishes(tmp_path, synth_drive_10s, tiny_models):
  cfg = make_config(synth_drive_10s, tmp_path / "run", tiny_models, can_mode="log")
  manager = Manager(cfg, quiet=True)

  priorities = {}

  def kill_later():
    wait_for_frame(manager.namespace, 60, time.monotonic() + 60)  # 3 s into the drive
    for name in ("controlsd", "planmerger", "camerad", "modeld_deepdive"):
      pid = manager.process(name).proc.pid  # a process's id is its main thread's
      priorities[name] = (os.sched_getscheduler(pid), os.sched_getparam(pid).sched_priority)
    manager.process("modeld_deepdive").proc.send_signal(signal.SIGKILL)

  rc = manager.run(on_ready=lambda m: threading.Thread(target=kill_later, daemon=True).start())
  assert rc == 0
  if os.geteuid() == 0:  # openpilot's realtime priorities for the control loop, the plan, the camera (root only)
    assert priorities == {"controlsd": (os.SCHED_FIFO, 53), "planmerger": (os.SCHED_FIFO, 51),
                          "camerad": (os.SCHED_FIFO, 53), "modeld_deepdive": (os.SCHED_OTHER, 0)}
  events = list(read_log(cfg.out))
  sources = Counter(str(e.planProvenance.source) for e in events if e.which() == "planProvenance")
  assert sources["supercomboFallback"] + sources["deepdiveNewest"] >= 5  # the gap was bridged
  assert sources["deepdiveSameFrame"] > 50  # before the kill and after the restart
  states = [e.managerState for e in events if e.which() == "managerState"]
  dd = [p for p in states[-1].processes if p.name == "modeld_deepdive"][0]
  restarts = [p.restarts for p in [e for e in events if e.which() == "processStats"][-1].processStats.processes
              if p.name == "modeld_deepdive"]
  assert restarts == [1] and dd.exitCode == -9 and dd.running  # killed, logged, restarted once, running again
  assert any(not p.running for s in states for p in s.processes if p.name == "modeld_deepdive")  # the gap was logged
  frames = [e.roadCameraState.frameId for e in events if e.which() == "roadCameraState"]
  assert frames[-1] == 200  # the drive played to its end
  assert analyse(cfg.out).models["deepdive"].dropped > 5


def test_sigkilled_loggerd_leaves_a_log_readable_to_its_last_second(tmp_path):
  out = tmp_path / "log"
  p = subprocess.Popen([sys.executable, "-m", "runtime.loggerd", "--out", str(out)], cwd=REPO)
  pm = PubMaster(["carState"])
  assert pm.wait_for_subscriber("carState", 30)  # loggerd's subscription is up: nothing sent now is lost
  sent = []
  t0 = time.monotonic()
  while time.monotonic() - t0 < 3.5:
    m = new_message("carState")
    m.carState.vEgo = float(len(sent))
    pm.send("carState", m)
    sent.append(time.monotonic())
    time.sleep(0.01)
  t_kill = time.monotonic()
  p.send_signal(signal.SIGKILL)
  p.wait()
  got = [e.carState.vEgo for e in read_log(out)]
  assert got == [float(i) for i in range(len(got))]  # in order, none missing, nothing garbled
  flushed_by = sum(1 for t in sent if t < t_kill - 1.1)
  assert len(got) >= flushed_by  # everything older than the last second survived


def test_run_command_refuses_a_drive_without_video_in_one_line(tmp_path, synth_drive_10s):
  import shutil
  seg = tmp_path / "seg"
  shutil.copytree(synth_drive_10s, seg)
  (seg / "video.hevc").unlink()
  r = subprocess.run([sys.executable, "-m", "tools.cli", "run", "--drive", str(seg), "--out", str(tmp_path / "o")],
                     cwd=REPO, capture_output=True, text=True, timeout=120)
  assert r.returncode == 1 and len(r.stderr.strip().splitlines()) == 1 and "video.hevc: missing" in r.stderr


@pytest.mark.parametrize("spec", ["log"])
def test_can_choice_is_explicit(tmp_path, synth_drive_10s, tiny_models, spec):
  cfg = make_config(synth_drive_10s, tmp_path, tiny_models)
  assert choose_can(cfg, spec, True) == (None, "CAN from the log, delivered by camerad") and cfg.can_mode == "log"
  assert choose_can(cfg, "auto", False)[0] is None and cfg.can_mode == "none"


def test_a_run_takes_its_paths_from_where_the_user_is(tmp_path, monkeypatch, tiny_models):
  """The daemons run in the repository: relative paths given by a user elsewhere are made absolute
  first (the log once went to REPO/OUT while the report looked in ./OUT)."""
  monkeypatch.chdir(tmp_path)
  cfg = RunConfig(drive=Path("drive"), out=Path("runs/dual"), supercombo=tiny_models["supercombo"],
                  deepdive=Path("dd.onnx"))
  Manager(cfg, quiet=True)
  assert cfg.out == tmp_path / "runs/dual"
  assert cfg.drive == tmp_path / "drive" and cfg.deepdive == tmp_path / "dd.onnx" and cfg.sync_file is None


def test_a_run_into_a_folder_with_a_log_keeps_that_log_aside(tmp_path, tiny_models):
  """loggerd continues a route's segments (its own restarts): a new run must not append to the
  last run's log, nor leave two routes in one folder. An older run's log/ moves aside too."""
  cfg = make_config(DEFAULT_DRIVE, tmp_path / "run", tiny_models)
  earlier = cfg.out / f"{route_name(when=0)}--0"
  earlier.mkdir(parents=True)
  (earlier / "rlog.zst").write_bytes(b"an earlier run")
  (cfg.out / "log").mkdir()
  (cfg.out / "log" / "rlog.000.zst").write_bytes(b"an older run")
  (cfg.out / "report.json").write_text("{}")
  Manager(cfg, quiet=True).keep_previous_log()
  assert route_segments(cfg.out) == [] and not (cfg.out / "log").exists() and (cfg.out / "report.json").exists()
  assert (cfg.out / "previous" / earlier.name / "rlog.zst").read_bytes() == b"an earlier run"
  assert (cfg.out / "previous" / "log" / "rlog.000.zst").read_bytes() == b"an older run"
