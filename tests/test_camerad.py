"""camerad as a real process: frames through shared memory, announcements over ZeroMQ."""
import contextlib
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zmq

from msgs.messaging import PubMaster, SubMaster, drain_sock, new_message, sub_sock, sub_sock_of
from msgs.visionipc import VisionIpcClient
from tests.conftest import REPO, wait_for_frame


def _camerad(drive, *args):
  return subprocess.Popen([sys.executable, "-m", "runtime.camerad", "--drive", str(drive), *args], cwd=REPO,
                          stderr=subprocess.PIPE, text=True)


def _collect(proc, lockstep=False, timeout=60):
  """Receive every roadCameraBuffer until the replay says it is done; as a lockstep 'model',
  answer each frame with its modelV2 after checking its pixels arrived intact."""
  cam = sub_sock("roadCameraBuffer")
  sm = SubMaster(["cameraReplayState"])
  pm = PubMaster(["modelV2"]) if lockstep else None
  cam.setsockopt(zmq.RCVTIMEO, 50)
  client = VisionIpcClient("road")
  frames, recv_times, intact = [], [], 0
  deadline = time.monotonic() + timeout
  while time.monotonic() < deadline:
    sm.update(0)
    for msg in drain_sock(cam, "roadCameraBuffer", wait_for_one=True)[0]:
      f = msg.roadCameraBuffer
      frames.append(f.frameId)
      recv_times.append(time.monotonic())
      buf = client.get(f.bufferIndex, f.frameId, f.bufferSequence)
      if buf is not None and float(buf.y[600:].mean()) > 40 and buf.intact():
        intact += 1
      if lockstep:
        m = new_message("modelV2")
        m.modelV2.frameId = f.frameId
        pm.send("modelV2", m)
    if sm.updated["cameraReplayState"] and sm["cameraReplayState"].done:
      break
  rc = proc.wait(20)
  return frames, np.array(recv_times), intact, sm["cameraReplayState"], rc


def test_lockstep_delivers_every_frame(synth_drive_10s):
  p = _camerad(synth_drive_10s, "--lockstep")
  frames, _, intact, state, rc = _collect(p, lockstep=True)
  assert rc == 0
  assert frames == list(range(201))
  assert intact == 201
  assert state.done and state.framesSent == 201 and state.lockstepTimeouts == 0


def test_a_logger_that_subscribes_late_still_gets_the_first_frame(synth_drive_10s):
  """camerad waits for the readers the process table gives each output (--readers), not only for
  the frames' readers: a logger whose roadCameraState subscription lands a second after the
  frames' reader (loggerd's one socket connects to each service on its own) still logs the first
  frame. Without the wait it would miss the first second's frames."""
  readers = "roadCameraBuffer=1,roadCameraState=1,cameraReplayState=1,liveCalibration=1"
  p = _camerad(synth_drive_10s, "--readers", readers, "--seconds", "2")
  frames = sub_sock("roadCameraBuffer")
  time.sleep(1.0)
  logger = sub_sock_of(["roadCameraState", "cameraReplayState", "liveCalibration"])
  logged, done = [], False
  deadline = time.monotonic() + 60
  while not done and time.monotonic() < deadline:
    logger.poll(100)
    for ev in drain_sock(logger)[0]:
      if ev.which() == "roadCameraState":
        logged.append(ev.roadCameraState.frameId)
      done = done or (ev.which() == "cameraReplayState" and ev.cameraReplayState.done)
    drain_sock(frames)
  assert p.wait(20) == 0
  assert logged[:3] == [0, 1, 2] and logged == sorted(logged)


def test_readers_that_are_not_service_counts_are_one_line(synth_drive_10s):
  p = _camerad(synth_drive_10s, "--readers", "roadCamera=1")
  _, err = p.communicate(timeout=30)
  assert p.returncode == 2 and "'roadCamera=1' is not SERVICE=COUNT" in err and "Traceback" not in err


def test_realtime_paces_at_20hz(synth_drive_10s):
  p = _camerad(synth_drive_10s)
  frames, t, _, state, rc = _collect(p)
  assert rc == 0 and state.done
  assert frames == list(range(201))
  rate = (len(t) - 1) / (t[-1] - t[0])
  assert abs(rate - 20.0) / 20.0 < 0.01, rate


@pytest.mark.parametrize("ahead", ["default", "0"])
def test_realtime_decodes_the_drive_ahead_when_it_fits_and_plays_the_same_frames(synth_drive_10s, ahead):
  """By default the span is decoded before it plays (the camera's decoding is not the stack's
  CPU); --decode-ahead-mb 0 decodes as it plays. Both play every frame of the span, intact, in
  order, on two laps."""
  extra = [] if ahead == "default" else ["--decode-ahead-mb", ahead]
  p = _camerad(synth_drive_10s, "--speed", "4", "--start", "1", "--seconds", "2", "--laps", "2", *extra)
  frames, _, intact, state, rc = _collect(p)
  err = p.stderr.read()
  assert rc == 0 and state.done and state.framesSent == 80
  assert frames == list(range(20, 100)) and intact == 80
  assert ("decoded 40 frames ahead" in err) == (ahead == "default"), err


def test_realtime_speed_and_window(synth_drive_10s):
  p = _camerad(synth_drive_10s, "--speed", "2", "--start", "2", "--seconds", "4")
  frames, t, _, _, rc = _collect(p)
  assert rc == 0
  assert frames[0] == 40 and len(frames) == 80
  rate = (len(t) - 1) / (t[-1] - t[0])
  assert abs(rate - 40.0) / 40.0 < 0.02, rate


def test_truncated_video_is_reported_and_the_replay_still_ends(tmp_path, synth_drive_10s):
  seg = tmp_path / "trunc"
  shutil.copytree(synth_drive_10s, seg)
  data = (seg / "video.hevc").read_bytes()
  (seg / "video.hevc").write_bytes(data[: len(data) * 2 // 3])
  p = _camerad(seg, "--speed", "4")
  frames, _, _, state, rc = _collect(p)
  err = p.stderr.read()
  assert rc == 0 and state.done
  assert 20 < len(frames) < 201
  assert "may be truncated" in err and f"replayed {len(frames)} of 201 frames" in err


def test_missing_video_fails_at_start_in_one_line(tmp_path, synth_drive_10s):
  seg = tmp_path / "novideo"
  shutil.copytree(synth_drive_10s, seg)
  (seg / "video.hevc").unlink()
  p = _camerad(seg)
  _, err = p.communicate(timeout=30)
  assert p.returncode == 78  # EX_CONFIG: the manager does not restart it
  lines = err.strip().splitlines()
  assert len(lines) == 1 and "video.hevc: missing" in lines[0]


def _policies(pid: int) -> dict[int, int]:
  """Each of a process's threads' scheduling policy, by thread id."""
  out = {}
  for task in Path(f"/proc/{pid}/task").iterdir():
    with contextlib.suppress(ProcessLookupError, FileNotFoundError):
      out[int(task.name)] = os.sched_getscheduler(int(task.name))
  return out


@pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO needs root")
def test_realtime_camerad_keeps_its_decoder_threads_off_realtime(synth_drive_10s, bus_namespace):
  """Started SCHED_FIFO as the manager starts it, camerad publishes from a realtime thread while
  the decoder (the emulated sensor) and the codec threads it starts run SCHED_OTHER: decoding ahead
  must never preempt the models' frame handling."""
  p = subprocess.Popen([sys.executable, "-m", "runtime.camerad", "--drive", str(synth_drive_10s), "--wait-subscriber", "0",
                        "--decode-ahead-mb", "0"],  # decoded as it plays: the decoder thread is there
                       cwd=REPO, stderr=subprocess.PIPE, text=True,
                       preexec_fn=lambda: os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(53)))
  try:
    wait_for_frame(bus_namespace, 5, time.monotonic() + 30)
    policies = _policies(p.pid)
  finally:
    p.terminate()
    p.wait(10)
  assert policies.pop(p.pid) == os.SCHED_FIFO  # the publishing thread
  assert os.SCHED_OTHER in policies.values(), policies  # the decoder thread and its codec threads
