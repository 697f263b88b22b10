"""camerad as a real process: frames through shared memory, announcements over ZeroMQ."""
import shutil
import subprocess
import sys
import time

import numpy as np
import zmq

from msgs.messaging import PubMaster, SubMaster, drain_sock, new_message, sub_sock
from msgs.visionipc import VisionIpcClient
from tests.conftest import REPO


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


def test_realtime_paces_at_20hz(synth_drive_10s):
  p = _camerad(synth_drive_10s)
  frames, t, _, state, rc = _collect(p)
  assert rc == 0 and state.done
  assert frames == list(range(201))
  rate = (len(t) - 1) / (t[-1] - t[0])
  assert abs(rate - 20.0) / 20.0 < 0.01, rate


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
