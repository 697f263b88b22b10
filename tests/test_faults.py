"""Fault injection: every fault and bad input of docs/reliability.md, injected into real processes,
sockets, files, filesystems and videos, and what must survive it.

Filesystems that fill up are real tmpfs mounts the test makes (root, as in CI); the CAN bus is
python-can's udp_multicast inside a network namespace the test makes (this kernel has no
SocketCAN); models are real ONNX files.
"""
import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import av
import numpy as np
import pytest

from common.hevc import PocCounter, nal_units
from common.paths import route_name
from common.video import decode_nv12
from common.waiting import wait_until
from msgs.logreader import log_files, read_log
from msgs.messaging import PubMaster, SubMaster, decode_event, ipc_dir, new_message, sub_sock
from msgs.services import SERVICES
from msgs.visionipc import SHM_DIR
from runtime.loggerd import Logger
from runtime.manager import Manager
from tests.conftest import REPO, wait_for_frame, wait_ready
from tests.echo_models import deepdive_echo, deepdive_nan
from tests.test_models import _drive_daemon
from tests.test_pandad import listener, lka, pandad, sendcan_msg
from tests.test_run import make_config
from tools.lib import netns as netns_lib
from tools.run import choose_can

CONFIG_ERROR = 78  # sysexits' EX_CONFIG: what a daemon exits with when its inputs are wrong


def cli(*argv: str, timeout: float = 120, env: dict | None = None) -> subprocess.CompletedProcess:
  return subprocess.run([sys.executable, "-m", "tools.cli", *argv], cwd=REPO, capture_output=True, text=True,
                        timeout=timeout, env={**os.environ, **(env or {})})


def assert_one_line_error(r: subprocess.CompletedProcess, *fragments: str) -> str:
  assert r.returncode != 0, r.stderr
  assert "Traceback" not in r.stderr, r.stderr
  lines = r.stderr.strip().splitlines()
  assert len(lines) == 1, r.stderr
  for f in fragments:
    assert f in lines[0], lines[0]
  return lines[0]


@contextmanager
def tmpfs(path: Path, size: str):
  if os.geteuid() != 0:
    pytest.skip("mounting a small tmpfs needs root")
  path.mkdir(parents=True, exist_ok=True)
  subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], check=True)
  try:
    yield path
  finally:
    subprocess.run(["umount", "-l", str(path)], check=False)


def dualpilot_netns() -> set[str]:
  r = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True)
  return {line.split()[0] for line in r.stdout.splitlines() if line.startswith("dualpilot")}


def run_dirs() -> set[Path]:
  return set(Path("/tmp").glob("dualpilot-run*"))


def processes_of(namespace: str) -> list[int]:
  """Every live process started for a run's bus namespace."""
  marker = f"DUALPILOT_NAMESPACE={namespace}".encode()
  pids = []
  for d in Path("/proc").iterdir():
    if d.name.isdigit():
      try:
        if marker in (d / "environ").read_bytes().split(b"\0") and (d / "stat").read_text().split(") ")[1][0] != "Z":
          pids.append(int(d.name))
      except (OSError, IndexError):
        pass
  return pids


def leftovers(namespace: str, netns_before: set[str]) -> list[str]:
  left = [f"process {p}" for p in processes_of(namespace)]
  left += [str(p) for p in SHM_DIR.glob(f"dualpilot-{namespace}-*")]
  left += [str(ipc_dir(namespace))] if ipc_dir(namespace).exists() else []
  left += [f"netns {n}" for n in dualpilot_netns() - netns_before]
  return left


# --- process lifetime ------------------------------------------------------------------------------

@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_stopping_the_manager_leaves_no_process_and_no_file(tmp_path, synth_drive_10s, tiny_models, sig):
  if os.geteuid() != 0:
    pytest.skip("the realtime run's CAN bus lives in a network namespace (root)")
  netns_before, dirs_before = dualpilot_netns(), run_dirs()
  out = tmp_path / "run"
  p = subprocess.Popen([sys.executable, "-m", "tools.cli", "run", "--drive", str(synth_drive_10s), "--out", str(out),
                        "--supercombo", str(tiny_models["supercombo"]), "--deepdive", str(tiny_models["deepdive"]),
                        "--quiet"], cwd=REPO, stderr=subprocess.PIPE, text=True)
  deadline = time.monotonic() + 60
  while not (out / "stderr/camerad.log").exists():  # the drive has started
    assert time.monotonic() < deadline and p.poll() is None, p.stderr.read() if p.poll() is not None else "no drive"
    time.sleep(0.1)
  new = run_dirs() - dirs_before
  assert len(new) == 1
  namespace = new.pop().name.removeprefix("dualpilot-")
  assert dualpilot_netns() - netns_before  # the run made its namespace
  while not (ipc_dir(namespace) / "drive_start").exists():
    assert time.monotonic() < deadline, "the drive never started"
    time.sleep(0.05)
  wait_for_frame(namespace, 40, deadline)  # 2 s into the drive
  assert len(processes_of(namespace)) >= 7
  p.send_signal(sig)
  p.wait(20)
  assert p.returncode == (128 + signal.SIGTERM if sig == signal.SIGTERM else -signal.SIGKILL)
  deadline = time.monotonic() + 10
  while leftovers(namespace, netns_before) and time.monotonic() < deadline:
    time.sleep(0.1)
  assert leftovers(namespace, netns_before) == []
  # what was recorded is kept: the log reads up to its last flush
  assert sum(1 for e in read_log(out, services={"roadCameraState"})) > 10


@pytest.mark.parametrize("timing", [[], ["--lockstep"]])
def test_a_wrong_model_fails_the_run_at_once_in_one_line(tmp_path, synth_drive_10s, tiny_models, timing):
  bad = tiny_models["supercombo"]  # a real model, but of the other contract
  t0 = time.monotonic()
  r = cli("run", "--drive", str(synth_drive_10s), "--out", str(tmp_path / "run"), "--supercombo",
          str(tiny_models["supercombo"]), "--deepdive", str(bad), "--quiet", *timing)
  elapsed = time.monotonic() - t0
  line = assert_one_line_error(r, "modeld_deepdive", str(bad), "does not match the deepdive contract")
  assert r.returncode == 1 and elapsed < 30, (elapsed, line)
  log = (tmp_path / "run/stderr/modeld_deepdive.log").read_text().strip().splitlines()
  assert len(log) == 1  # started once, never restarted


def test_a_stopped_daemon_is_found_killed_and_restarted_and_the_drive_completes(tmp_path, synth_drive_10s, tiny_models):
  """SIGSTOP of each daemon in turn, in one realtime run at a quarter of the drive's speed."""
  cfg = make_config(synth_drive_10s, tmp_path / "run", tiny_models, speed=0.25, hang_seconds=1.5)
  cfg.drive_seconds = 10.0
  want_ns, _ = choose_can(cfg, "auto", True)
  manager: Manager | None = None
  order = ["loggerd", "pandad", "controlsd", "planmerger", "modeld_supercombo", "modeld_deepdive", "can_replay",
           "camerad"]
  result: dict[str, str] = {}

  def stop_each() -> None:
    while manager is None or not manager.drive_started:
      time.sleep(0.05)
    time.sleep(1.0)
    for name in order:
      m = manager.process(name)
      if m is None:  # no CAN bus here (not root): no pandad, no can_replay
        continue
      pid = m.proc.pid
      os.kill(pid, signal.SIGSTOP)
      deadline = time.monotonic() + 20
      while time.monotonic() < deadline and not (m.proc.pid != pid and m.running):
        time.sleep(0.05)
      result[name] = "restarted" if m.proc.pid != pid else "still stopped"
      time.sleep(1.0)

  with netns_lib.private(bool(want_ns)) as ns:
    manager = Manager(cfg, netns=ns, quiet=True)
    rc = manager.run(on_ready=lambda _: threading.Thread(target=stop_each, daemon=True).start())
  expected = [n for n in order if manager.process(n) is not None]
  assert result == dict.fromkeys(expected, "restarted")
  assert rc == 0
  for name in expected:
    m = manager.process(name)
    assert m.hangs == 1 and m.restarts >= 1, name
  events = list(read_log(cfg.out, services={"roadCameraState", "processStats"}))
  frames = [e.roadCameraState.frameId for e in events if e.which() == "roadCameraState"]
  assert frames[-1] == 200 and frames == sorted(set(frames))  # to the end, each frame once, in order
  hangs = {p.name: p.hangs for p in [e for e in events if e.which() == "processStats"][-1].processStats.processes}
  assert all(hangs[n] == 1 for n in expected if n != "loggerd")  # logged (loggerd's own hang predates its log)


def test_silence_counts_only_while_the_input_is_unanswered(tmp_path, synth_drive_10s, tiny_models):
  """The rate rule on a fake clock: a model is hung when a frame it was given stays unanswered
  longer than its allowance, not merely because nothing came (camerad stopped)."""
  from runtime.manager import Managed
  from runtime.process_config import PROCS
  cfg = make_config(synth_drive_10s, tmp_path / "run", tiny_models, hang_seconds=3.0)
  manager = Manager(cfg, quiet=True)
  manager.heard = type("Heard", (), {"last": {"roadCameraState": 0.0, "modelV2Supercombo": 0.0}})()
  pc = next(p for p in PROCS if p.name == "modeld_supercombo")
  sleeper = subprocess.Popen(["sleep", "30"])  # a running process (state S): only the rate rule applies
  try:
    m = Managed(pc, [], proc=sleeper, started_at=100.0)
    heard = manager.heard.last
    assert manager.hang_reason(m, 120.0) is None  # nothing came, nothing answered: not hung
    heard["roadCameraState"], heard["modelV2Supercombo"] = 120.0, 120.02
    assert manager.hang_reason(m, 121.0) is None  # answered
    heard["roadCameraState"] = 121.05  # a frame comes, no answer
    assert manager.hang_reason(m, 121.1) is None
    assert manager.hang_reason(m, 123.9) is None  # within 3 s of the frame
    assert "published no modelV2Supercombo" in manager.hang_reason(m, 124.2)
    heard["modelV2Supercombo"] = 124.3  # it answered after all
    assert manager.hang_reason(m, 124.4) is None
  finally:
    sleeper.kill()
    sleeper.wait()


def test_a_quiet_loggerd_is_kept_and_a_hung_one_flushes_before_it_is_killed(tmp_path, synth_drive_10s, tiny_models):
  """loggerd on a quiet bus writes nothing for longer than the hang limit and is not hung: its loop
  beats. A loggerd stopped with events it has not flushed yet is ended with SIGTERM first, and
  those events reach the log."""
  from runtime.lib.daemon import ready_path
  from runtime.manager import Managed
  from runtime.process_config import PROCS
  cfg = make_config(synth_drive_10s, tmp_path / "run", tiny_models, hang_seconds=1.0)
  manager = Manager(cfg, quiet=True)
  manager.heard = type("Heard", (), {"last": {}})()
  pc = next(p for p in PROCS if p.name == "loggerd")
  log = tmp_path / "log"
  p = subprocess.Popen([sys.executable, "-m", "runtime.loggerd", "--out", str(log)], cwd=REPO,
                       start_new_session=True)  # its own process group, as the manager starts it
  try:
    assert wait_until(lambda: ready_path("loggerd").exists(), 20)
    m = Managed(pc, [], proc=p, started_at=time.monotonic() - 100)
    time.sleep(1.5)  # nothing published, nothing to write, longer than the hang limit
    assert manager.hang_reason(m, time.monotonic()) is None
    pm = PubMaster(["carState"])
    assert pm.wait_for_subscriber("carState", 10)
    for k in range(20):
      msg = new_message("carState")
      msg.carState.vEgo = float(k)
      pm.send("carState", msg)
    time.sleep(0.3)  # received, not flushed yet (every second)
    os.kill(p.pid, signal.SIGSTOP)
    manager.end_hung(m)
    assert p.returncode == 0  # it ended on SIGTERM, not SIGKILL
    assert [e.carState.vEgo for e in read_log(log)] == [float(k) for k in range(20)]
    pm.close()
  finally:
    if p.poll() is None:
      p.kill()
      p.wait()
  sleeper = subprocess.Popen(["sleep", "30"])  # a loop that no longer turns, in a running process
  try:
    old = time.time() - 5
    os.utime(ready_path("loggerd"), (old, old))
    reason = manager.hang_reason(Managed(pc, [], proc=sleeper, started_at=time.monotonic() - 100), time.monotonic())
    assert reason is not None and "no heartbeat for" in reason
  finally:
    sleeper.kill()
    sleeper.wait()


def test_a_drive_past_its_deadline_is_stopped_and_its_log_kept(tmp_path, synth_drive_10s, tiny_models):
  r = cli("run", "--drive", str(synth_drive_10s), "--out", str(tmp_path / "run"), "--supercombo",
          str(tiny_models["supercombo"]), "--deepdive", str(tiny_models["deepdive"]), "--can", "log", "--deadline", "3")
  assert r.returncode == 3, r.stderr
  assert "deadline of 3 s" in r.stderr and "Traceback" not in r.stderr
  report = json.loads((tmp_path / "run/report.json").read_text())
  assert 20 < report["frames"] < 201


# --- loggerd and the log reader --------------------------------------------------------------------

def _can_event(k: int, rng: np.random.Generator) -> bytes:
  m = new_message("can", 32)
  for f in m.can:
    f.address, f.dat, f.src = k, rng.bytes(8), 0  # random payloads: zstd cannot shrink them
  return m.to_bytes()


def test_loggerd_on_a_full_disk_keeps_running_and_loses_nothing(tmp_path):
  with tmpfs(tmp_path / "disk", "1m") as disk:
    filler = disk / "filler"
    filler.write_bytes(b"\0" * (1024 * 1024 - 64 * 1024))  # 64 kB left
    p = subprocess.Popen([sys.executable, "-m", "runtime.loggerd", "--out", str(disk / "log")], cwd=REPO,
                         stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(p.stderr), daemon=True).start()

    def said(text: str) -> bool:
      return any(text in line for line in lines)
    try:
      pm = PubMaster(["can"])
      assert pm.wait_for_subscriber("can", 30)
      rng = np.random.default_rng(0)
      for k in range(300):  # ~380 kB of events: the disk fills after a few flushes
        pm.send("can", _can_event(k, rng))
        time.sleep(0.01)  # pacing: the events over ~3 s, several flushes
      assert wait_until(lambda: said("No space left on device"), 10), lines
      assert p.poll() is None  # alive on a full disk
      filler.unlink()  # the disk has room again
      assert wait_until(lambda: said("writing again"), 10), lines
      assert p.poll() is None
    finally:
      p.terminate()
      p.wait(10)
    assert said("nothing lost"), lines
    got = [e.can[0].address for e in read_log(disk / "log")]
    assert got == list(range(300))  # every event, in order, once


LOGGED = ("roadCameraState", "roadCameraBuffer", "cameraReplayState", "liveCalibration", "modelV2Supercombo",
          "supercomboRun", "deepdivePlan", "cameraOdometry", "modelV2", "planProvenance", "carState", "carControl",
          "controlsState", "selfdriveState", "controlsTrace", "sendcan", "can", "canRecvTimes", "pandaStates",
          "pandaDebug", "pandaStep", "managerState", "processStats",
          "simState")  # written out: a service loggerd forgot to subscribe to must fail here


def test_loggerd_records_one_message_of_every_logged_service(tmp_path):
  assert set(LOGGED) == {s for s, svc in SERVICES.items() if svc.logged}  # a new service: add it above
  p = subprocess.Popen([sys.executable, "-m", "runtime.loggerd", "--out", str(tmp_path / "log")], cwd=REPO)
  try:
    pm = PubMaster(list(LOGGED))
    for service in LOGGED:
      assert pm.wait_for_subscriber(service, 30), service
    for k, service in enumerate(LOGGED):
      msg = new_message(service, 0) if service in ("sendcan", "can", "pandaStates") else new_message(service)
      msg.logMonoTime = k + 1
      pm.send(service, msg)
    deadline = time.monotonic() + 10  # loggerd flushes every second
    while len(got := list(read_log(tmp_path / "log"))) < len(LOGGED) and time.monotonic() < deadline:
      time.sleep(0.1)
  finally:
    p.send_signal(signal.SIGTERM)
    p.wait(10)
  got = [(e.which(), e.logMonoTime) for e in read_log(tmp_path / "log")]
  assert sorted(got, key=lambda x: x[1]) == [(s, k + 1) for k, s in enumerate(LOGGED)]


def test_segments_are_read_in_number_order_past_999(tmp_path):
  from msgs.logreader import segments
  for name in ("rlog.1000.zst", "rlog.999.zst", "rlog.001.zst", "rlog.notes.zst", "rlog.zst"):
    (tmp_path / name).touch()
  assert [p.name for p in segments(tmp_path)] == ["rlog.001.zst", "rlog.999.zst", "rlog.1000.zst"]


def _car_states(logger: Logger, values) -> None:
  for k in values:
    m = new_message("carState")
    m.carState.vEgo = float(k)
    logger.write("carState", m.to_bytes())


def test_a_stop_during_a_flush_logs_each_event_once(tmp_path, monkeypatch):
  """SIGTERM raises SystemExit in loggerd (daemon_setup), and its exit path flushes what it holds.
  A real SIGTERM sent while a flush syncs to disk must not leave those events held, to be
  written a second time."""
  logger = Logger(tmp_path / "log", 60.0)
  _car_states(logger, range(50))
  real_fsync = os.fsync

  def fsync_stopped(fd: int) -> None:
    os.kill(os.getpid(), signal.SIGTERM)  # the manager's stop, in the middle of the flush
    real_fsync(fd)

  before = signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
  try:
    monkeypatch.setattr(os, "fsync", fsync_stopped)
    with pytest.raises(SystemExit):
      logger.flush()
    monkeypatch.setattr(os, "fsync", real_fsync)
    logger.close()  # as loggerd's exit path does
  finally:
    signal.signal(signal.SIGTERM, before)
  assert [e.carState.vEgo for e in read_log(tmp_path / "log")] == [float(k) for k in range(50)]


def test_a_restarted_logger_continues_in_a_new_segment_and_never_follows_a_symlink(tmp_path):
  out = tmp_path / "run"
  route = route_name()
  victim = tmp_path / "victim"
  victim.mkdir()
  first = Logger(out, 60.0, route=route)
  _car_states(first, range(50))
  first.flush()
  (out / f"{route}--1").symlink_to(victim)  # planted where the next segment would go
  first.new_segment()
  _car_states(first, range(50, 60))
  first.flush()  # then it "crashes": no close
  kept = {p.parent.name: p.read_bytes() for p in out.glob("*--[02]/rlog.zst")}
  second = Logger(out, 60.0, route=route)  # a restart
  _car_states(second, range(60, 90))
  second.close()
  assert len(kept) == 2 and {p.parent.name: p.read_bytes() for p in out.glob("*--[02]/rlog.zst")} == kept  # nothing it wrote was touched
  assert list(victim.iterdir()) == [] and (out / f"{route}--3" / "rlog.zst").exists()
  (out / f"{route}--1").unlink()
  assert [e.carState.vEgo for e in read_log(out)] == [float(k) for k in range(90)]


def test_the_log_reader_resynchronises_after_damaged_bytes(tmp_path, capsys):
  out = tmp_path / "log"
  logger = Logger(out, 60.0)
  for k in range(300):
    m = new_message("carState")
    m.carState.vEgo = float(k)
    logger.write("carState", m.to_bytes())
    if k % 100 == 99:
      logger.flush()  # three zstd frames of 100 events
  os.close(logger.fd)  # killed before it could seal the segment: the flushed frames are what is left
  seg = logger.path
  data = bytearray(seg.read_bytes())
  frame2 = data.find(b"\x28\xb5\x2f\xfd", 4)
  frame3 = data.find(b"\x28\xb5\x2f\xfd", frame2 + 4)
  middle = (frame2 + frame3) // 2
  data[middle:middle + 16] = bytes(range(16))  # 16 corrupted bytes in the second frame
  seg.write_bytes(bytes(data))
  got = [e.carState.vEgo for e in read_log(out)]
  assert got == [float(k) for k in range(100)] + [float(k) for k in range(200, 300)]  # intact frames, nothing invented
  err = capsys.readouterr().err
  assert "rlog.zst: skipped" in err and "1 frames" in err
  seg.write_bytes(bytes(data[: len(data) - 7]))  # a cut-off tail as well
  assert [e.carState.vEgo for e in read_log(out)] == [float(k) for k in range(100)]


def test_a_sealed_segment_cut_anywhere_keeps_the_events_before_the_cut(tmp_path):
  logger = Logger(tmp_path / "log", 60.0)
  _car_states(logger, range(3000))
  logger.close()  # sealed: one zstd frame of ~400 KB decompressed, a few blocks
  seg = logger.path
  data = seg.read_bytes()
  assert data.count(b"\x28\xb5\x2f\xfd") == 1
  for share, least in ((1 / 3, 0.3), (2 / 3, 0.6)):
    seg.write_bytes(data[:int(len(data) * share)])
    damaged: list[str] = []
    got = [e.carState.vEgo for e in read_log(tmp_path / "log", damaged=damaged)]
    assert len(got) >= least * 3000 and got == [float(k) for k in range(len(got))]  # a prefix, in order
    assert len(damaged) == 1 and "the log was cut (cut at byte" in damaged[0] and f"read {len(got)} events" in damaged[0]


def test_report_on_a_cut_run_works_on_what_is_left_and_says_the_log_was_cut(tmp_path):
  run = tmp_path / "run"
  (run / "log").mkdir(parents=True)  # an older run's layout
  data = log_files(REPO / "tests" / "data" / "replay" / "controlsd")[0].read_bytes()  # 2 s of a lockstep run
  (run / "log" / "rlog.000.zst").write_bytes(data[:len(data) * 2 // 3])
  r = subprocess.run([sys.executable, "-m", "tools.cli", "report", str(run)], capture_output=True, text=True, cwd=REPO)
  assert r.returncode == 0, r.stderr
  assert "NOTE: log damaged" in r.stdout and "the log was cut" in r.stdout and "Traceback" not in r.stderr
  assert json.loads((run / "report.json").read_text())["frames"] > 0


# --- bounded decoding ------------------------------------------------------------------------------

def _one_frame(service: str) -> bytes:
  m = new_message(service, 1)
  getattr(m, service)[0].address, getattr(m, service)[0].dat = 0x2E4, lka(0, req=False)
  return m.to_bytes()


# the tag word of a one-element List(CanData): 1 element of 1 data word (cereal's layout) and 1 pointer
CAN_LIST_TAG = struct.pack("<Q", (1 << 48) | (1 << 32) | (1 << 2))


def oversized(service: str = "sendcan") -> bytes:
  """A ~80-byte message whose frame list claims 536 870 911 zero-size frames."""
  b = _one_frame(service)
  assert b.count(CAN_LIST_TAG) == 1
  return b.replace(CAN_LIST_TAG, struct.pack("<Q", 536870911 << 2))


def out_of_bounds(service: str = "sendcan") -> bytes:
  """A message whose frame's `dat` points far outside the message."""
  b = bytearray(_one_frame(service))
  dat_pointer = b.index(CAN_LIST_TAG) + 8 + 1 * 8  # the element's pointer section, after its data word
  struct.pack_into("<Q", b, dat_pointer, (((len(lka(0)) << 3) | 2) << 32) | (100000 << 2) | 1)
  return bytes(b)


def test_malformed_messages_are_refused_quickly():
  for bad in (oversized(), out_of_bounds(), b"\x00" * 48, b"garbage"):
    t0 = time.perf_counter()
    with pytest.raises(ValueError):
      decode_event(bad, "sendcan")
    assert time.perf_counter() - t0 < 1.0  # refused before touching a list of half a billion frames
  assert len(decode_event(_one_frame("sendcan"), "sendcan").sendcan) == 1


def test_pandad_counts_malformed_sendcan_and_keeps_sending(netns, tmp_path):
  out = tmp_path / "bus.jsonl"
  lis = listener(netns, 6, out)
  p = pandad(netns)
  pm = PubMaster(["sendcan", "carControl"])
  states = sub_sock("pandaDebug")
  try:
    assert pm.wait_for_subscriber("sendcan", 30) and pm.wait_for_subscriber("carControl", 30)
    wait_ready(p, "pandad")
    for bad in (oversized(), out_of_bounds(), b"garbage!"):
      pm.send("sendcan", bad)
      pm.send("carControl", bad)
    t_good = time.monotonic_ns()
    for _ in range(30):
      pm.send("carControl", new_message("carControl"))
      pm.send("sendcan", sendcan_msg([(0x2E4, lka(0, req=False), 0)]))
      time.sleep(0.01)
    debug = []  # pandaDebug goes out at 10 Hz: until one counts all six

    def counted() -> bool:
      debug.extend(decode_event(d, "pandaDebug").pandaDebug for d in _drain(states))
      return bool(debug) and debug[-1].malformedMessages >= 6
    wait_until(counted, 10, 0.05)
    assert p.poll() is None  # alive
    last = debug[-1]
    lis.wait(20)
  finally:
    p.terminate()
    p.wait(10)
    lis.kill()
  assert last.malformedMessages == 6
  frames = [json.loads(line) for line in out.read_text().splitlines()]
  assert sum(1 for f in frames if f[0] == 0x2E4 and f[3] > t_good) >= 25  # the good commands after them went out


def _drain(sock) -> list[bytes]:
  from msgs.messaging import drain_sock_raw
  return drain_sock_raw(sock)


# --- non-finite model outputs ----------------------------------------------------------------------

def test_a_model_that_outputs_nan_publishes_invalid_finite_plans(tmp_path):
  valid: list[bool] = []
  outs = _drive_daemon("runtime.modeld_deepdive", deepdive_nan(tmp_path / "nan.onnx"), "deepdivePlan", frames=3,
                       valid=valid)
  assert valid == [False, False, False]
  for o in outs:
    values = [v for t in o.trajectories for v in (*t.x, *t.y, *t.z, t.prob)]
    assert np.isfinite(values).all()
  # and the echo model after it starts from a clean GRU state: the daemon itself is unharmed
  assert [round(o.trajectories[0].x[0], 4) for o in _drive_daemon("runtime.modeld_deepdive",
                                                                   deepdive_echo(tmp_path / "e.onnx"), "deepdivePlan",
                                                                   frames=2)] == [1.0, 2.0]


def test_controlsd_engaged_on_nan_plans_and_malformed_can_alerts_and_stays_alive(synth_drive_10s):
  from car.interface import CarInterface
  from common.comma2k19 import Segment
  from runtime.lib.frame_out import can_event
  from tests.test_controlsd import can_batches, model_msg, straight
  socks = {s: sub_sock(s) for s in ("controlsState", "selfdriveState", "controlsTrace")}
  p = subprocess.Popen([sys.executable, "-m", "runtime.controlsd", "--car", "TOYOTA_RAV4", "--engage"], cwd=REPO)
  pm = PubMaster(["can", "modelV2"])
  try:
    assert pm.wait_for_subscriber("can", 30) and pm.wait_for_subscriber("modelV2", 30)
    batches = can_batches(Segment(synth_drive_10s), CarInterface("TOYOTA_RAV4"))
    nan = np.full((33, 3), np.nan)
    t0 = time.monotonic()
    for k in range(400):  # 4 s: a good plan for 2 s (the first is initialisation), then NaN plans; real CAN with
      # malformed frames between
      pm.send("can", can_event(next(batches)))
      if k % 10 == 5:
        pm.send("can", oversized("can") if k % 20 == 5 else out_of_bounds("can"))
      if k % 5 == 0:
        pm.send("modelV2", model_msg(k // 5, straight() if k < 200 else nan))
      time.sleep(max(0.0, t0 + (k + 1) * 0.01 - time.monotonic()))
    t_end = time.monotonic_ns()
    time.sleep(0.2)
    assert p.poll() is None  # alive, engaged, on NaN plans and malformed CAN
  finally:
    p.terminate()
    p.wait(10)
  events = {s: [decode_event(d, s) for d in _drain(sock)] for s, sock in socks.items()}
  assert any(e.selfdriveState.enabled for e in events["selfdriveState"][150:200])  # engaged on the good plan

  def late(s):  # while NaN plans were still coming
    return [getattr(e, s) for e in events[s] if t_end - 0.5e9 < e.logMonoTime < t_end]
  assert len(late("selfdriveState")) > 30 and all(s.alertType == "planInvalid" and not s.active
                                                   for s in late("selfdriveState"))
  assert late("controlsTrace")[-1].malformedMessages == 40
  assert np.isfinite([v for s in late("controlsState") for v in (s.desiredCurvature, s.curvature)]).all()
  assert np.isfinite([s.desiredAccel for s in late("controlsTrace")]).all()


# --- frame identity --------------------------------------------------------------------------------

def corrupt_one_picture(src: Path, dst: Path) -> int:
  """Damage the slice header of a non-reference picture in the middle; returns its frame number."""
  with av.open(str(src), format="hevc") as c:
    packets = [(p.pos, bytes(p)) for p in c.demux(c.streams.video[0]) if p.size]
  from common.hevc import display_order
  order = display_order([b for _, b in packets])
  k = next(i for i in range(len(packets) // 2, len(packets)) if (packets[i][1][4] >> 1) & 0x3F == 0)  # TRAIL_N
  data = bytearray(src.read_bytes())
  data[packets[k][0] + 6: packets[k][0] + 10] = b"\x5a\xa5\x5a\xa5"
  dst.write_bytes(bytes(data))
  return order[k]


def test_a_gop_longer_than_the_poc_wrap_keeps_every_frames_id_and_pixels(tmp_path):
  # as the device's encoder: one IDR, then more pictures than the POC LSB counts (x265 writes 64 here)
  path, n = tmp_path / "long_gop.hevc", 200
  with av.open(str(path), mode="w", format="hevc") as c:
    s = c.add_stream("libx265", rate=20)
    s.width, s.height, s.pix_fmt = 64, 64, "yuv420p"
    s.options = {"preset": "ultrafast", "x265-params": f"log-level=error:keyint={2 * n}:min-keyint={2 * n}:scenecut=0:"
                 "bframes=3:log2-max-poc-lsb=4:lossless=1"}
    for k in range(n):
      img = np.full((96, 64), 128, np.uint8)
      img[:64] = 20 + k  # frame k's brightness says which it is
      for packet in s.encode(av.VideoFrame.from_ndarray(img, format="yuv420p")):
        c.mux(packet)
    for packet in s.encode():
      c.mux(packet)
  with av.open(str(path), format="hevc") as c:
    units = [bytes(p) for p in c.demux(c.streams.video[0]) if p.size]
  counter = PocCounter()
  counter.display_key(units[0])
  assert (1 << counter.sps[0].log2_max_poc_lsb) < n # it wraps:
  assert sum(any((nal[0] >> 1) & 0x3F in (19, 20) for nal in nal_units(u)) for u in units) == 1  # one IDR
  got = list(decode_nv12(path))
  assert [f.index for f in got] == list(range(n))
  assert [int(f.y[0, 0]) - 20 for f in got] == list(range(n))


def test_a_damaged_picture_is_reported_lost_and_the_others_keep_their_frame_ids(tmp_path, synth_drive_10s):
  seg = tmp_path / "seg"
  shutil.copytree(synth_drive_10s, seg)
  lost = corrupt_one_picture(synth_drive_10s / "video.hevc", seg / "video.hevc")
  clean = {f.index: f.y for f in decode_nv12(synth_drive_10s / "video.hevc")}
  got = list(decode_nv12(seg / "video.hevc"))
  assert [f.index for f in got] == list(range(201))
  assert [f.index for f in got if f.y is None] == [lost]
  for f in got:
    if f.y is not None:  # the same picture under the same number, not its neighbour's
      assert np.abs(f.y.astype(np.int16) - clean[f.index]).mean() < 0.5, f.index
  # camerad publishes every other frame under its own id and says which one it lost
  p = subprocess.Popen([sys.executable, "-m", "runtime.camerad", "--drive", str(seg), "--speed", "4"], cwd=REPO,
                       stderr=subprocess.PIPE, text=True)
  frames = sub_sock("roadCameraState")
  sm = SubMaster(["cameraReplayState"])
  ids = []
  deadline = time.monotonic() + 60
  while time.monotonic() < deadline and not (sm.updated["cameraReplayState"] and sm["cameraReplayState"].done):
    sm.update(20)
    ids += [decode_event(dat).roadCameraState.frameId for dat in _drain(frames)]
  ids += [decode_event(dat).roadCameraState.frameId for dat in _drain(frames)]
  _, err = p.communicate(timeout=30)
  assert ids == [i for i in range(201) if i != lost]
  assert sm["cameraReplayState"].framesSkipped == 1 and f"frame {lost}" in err


# --- resources -------------------------------------------------------------------------------------

def test_a_full_dev_shm_is_one_line_and_leaves_no_segment(tmp_path, synth_drive_10s):
  with tmpfs(tmp_path / "shm", "1m") as shm:
    r = subprocess.run([sys.executable, "-m", "runtime.camerad", "--drive", str(synth_drive_10s)], cwd=REPO,
                       capture_output=True, text=True, timeout=60, env={**os.environ, "DUALPILOT_SHM_DIR": str(shm)})
    assert r.returncode == CONFIG_ERROR
    assert_one_line_error(r, "No space left on device", str(shm))
    assert list(shm.iterdir()) == []


def test_a_runtime_folder_of_another_user_is_refused(bus_namespace):
  if os.geteuid() != 0:
    pytest.skip("making a folder another user owns needs root")
  d = ipc_dir()
  d.mkdir(mode=0o777)
  os.chown(d, 12345, 12345)
  r = subprocess.run([sys.executable, "-m", "runtime.planmerger"], cwd=REPO, capture_output=True, text=True, timeout=60)
  assert r.returncode == CONFIG_ERROR
  assert_one_line_error(r, str(d), "belongs to uid 12345")
  d.rmdir()
  d.symlink_to(Path("/tmp"))
  r = subprocess.run([sys.executable, "-m", "runtime.planmerger"], cwd=REPO, capture_output=True, text=True, timeout=60)
  assert r.returncode == CONFIG_ERROR and "not a folder" in r.stderr
  d.unlink()


# --- CAN replay onto fewer channels ----------------------------------------------------------------

def test_a_two_bus_log_onto_one_channel_replays_bus_0_and_says_so(capsys):
  """Socketcan channels cannot be opened here: two python-can virtual buses stand in for them
  (CanBus with shared=False is exactly what open_bus builds for socketcan:vcan0,vcan1)."""
  import argparse

  import can

  from car.bus import BusError, CanBus
  from common.can import CanFrame
  from tools.can_replay import fit_channels
  frames = [CanFrame(0x100, b"\x01", 0, 0), CanFrame(0x200, b"\x02", 1, 10_000_000), CanFrame(0x300, b"\x03", 2, 20_000_000),
            CanFrame(0x101, b"\x04", 0, 30_000_000)]
  one = CanBus("socketcan:vcan0", [can.Bus(interface="virtual", channel="fit0")], shared=False)
  try:
    kept = fit_channels(frames, one.channels, argparse.Namespace(can=one.spec, quiet=False))
    assert kept == [frames[0], frames[3]]
    assert "2 frames of bus 1, 2 left out" in capsys.readouterr().err
    with pytest.raises(BusError, match="no channel for bus 1"):
      one.send(CanFrame(0x200, b"\x02", 1))
  finally:
    one.close()
  assert fit_channels(frames, None, argparse.Namespace(can="udp_multicast:x", quiet=False)) == frames


# --- one line for every bad input ------------------------------------------------------------------

def _bad_drive(tmp_path: Path, drive: Path, what: str) -> Path:
  seg = tmp_path / f"drive_{what}"
  shutil.copytree(drive, seg)
  times = np.load(seg / "global_pose/frame_times")
  if what == "nan_times":
    times[5] = np.nan
  elif what == "scalar_times":
    times = np.float64(1.0)
  elif what == "garbage_video":
    (seg / "video.hevc").write_bytes(os.urandom(50000))
  with open(seg / "global_pose/frame_times", "wb") as f:
    np.save(f, times)
  return seg


@pytest.mark.parametrize("case", ["garbage.bz2", "garbage.zst", "candump", "asc", "blf", "car", "speed", "nan_times",
                                  "scalar_times", "garbage_video", "onnx", "report", "threads"])
def test_every_bad_cli_input_is_one_line(tmp_path, synth_drive_10s, case):
  junk = tmp_path / case
  junk.write_bytes(os.urandom(3000))
  expect = {
    "garbage.bz2": (["can-replay", str(junk), "--can", "virtual:x"], [str(junk), "not a readable openpilot rlog"]),
    "garbage.zst": (["can-replay", str(junk), "--can", "virtual:x"], [str(junk), "not a readable openpilot rlog"]),
    "candump": (None, [":2:", "not a candump -L line"]),
    "asc": (None, ["not a readable .asc CAN log"]),
    "blf": (None, ["not a readable .blf CAN log"]),
    "car": (["can-replay", str(synth_drive_10s), "--car", "NOPE", "--can", "virtual:x"], ["unknown car 'NOPE'"]),
    "speed": (["run", "--out", str(tmp_path / "o"), "--speed", "0"], ["--speed", "must be greater than 0"]),
    "threads": (["run", "--out", str(tmp_path / "o"), "--threads", "0"], ["--threads", "greater than 0"]),
    "onnx": (["models", "check", str(junk)], [str(junk)]),
    "report": (["report", str(tmp_path / "nowhere")], ["nowhere"]),
  }
  if case in ("candump", "asc", "blf"):
    f = tmp_path / f"bad.{'log' if case == 'candump' else case}"
    f.write_bytes(b"(1.000000) can0 123#1122\n(1.1) can0 12G#zz\n" if case == "candump" else os.urandom(2000))
    argv, fragments = ["can-replay", str(f), "--can", "virtual:x"], [str(f), *expect[case][1]]
  elif case in ("nan_times", "scalar_times", "garbage_video"):
    seg = _bad_drive(tmp_path, synth_drive_10s, case)
    argv = ["run", "--drive", str(seg), "--out", str(tmp_path / "o"), "--can", "log"]
    fragments = {"nan_times": ["frame_times", "frame 5 is not a finite number"],
                 "scalar_times": ["frame_times", "expected a list"],
                 "garbage_video": ["video.hevc"]}[case]
  else:
    argv, fragments = expect[case]
  r = cli(*argv)
  if case in ("speed", "threads"):  # argparse's own error: usage line + one line saying what is wrong
    assert r.returncode == 2 and "Traceback" not in r.stderr and fragments[1] in r.stderr.strip().splitlines()[-1]
    return
  assert_one_line_error(r, *fragments)
