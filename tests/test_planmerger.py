"""planmerger as a real process: pairing by frameId under reordered, late and missing inputs."""
import subprocess
import sys
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from common.constants import T_IDXS
from msgs.messaging import PubMaster, drain_sock, new_message, sub_sock
from runtime.lib.merge import plan_from_points
from tests.conftest import REPO, Connected

BUDGET = 0.25  # s: generous, so that a loaded machine still tells "in time" from "late"


@pytest.fixture
def merger(request):
  mode, *extra = getattr(request, "param", "dual").split()
  p = subprocess.Popen([sys.executable, "-m", "runtime.planmerger", "--mode", mode, "--wait-budget", str(BUDGET),
                        "--max-age", "1.0", *extra], cwd=REPO)
  pm = PubMaster(["modelV2Supercombo", "deepdivePlan"])
  out = sub_sock("modelV2", timeout_ms=100), sub_sock("planProvenance", timeout_ms=100)
  outputs_up = Connected(*out)
  assert pm.wait_for_subscriber("modelV2Supercombo", 30) and pm.wait_for_subscriber("deepdivePlan", 30)
  outputs_up.wait()
  yield pm, out
  p.terminate()
  p.wait(10)


def sc_msg(frame_id, lane_y=1.5):
  m = new_message("modelV2Supercombo")
  md = m.modelV2Supercombo
  md.frameId, md.timestampEof = frame_id, time.monotonic_ns()
  pos = md.init("position")
  pos.x, pos.y, pos.z, pos.t = (20 * T_IDXS).tolist(), [0.0] * 33, [0.0] * 33, T_IDXS.tolist()
  lines = md.init("laneLines", 4)
  for i in range(4):
    lines[i].y = [lane_y * (i - 1.5)] * 33
  md.laneLineProbs = [0.9] * 4
  return m


def dd_msg(frame_id, curve=0.0, valid=True):
  m = new_message("deepdivePlan", valid=valid)
  dp = m.deepdivePlan
  dp.frameId, dp.timestampEof, dp.bestIndex = frame_id, time.monotonic_ns(), 2
  trajs = dp.init("trajectories", 5)
  for i in range(5):
    x = 15.0 * T_IDXS
    trajs[i].x, trajs[i].y, trajs[i].z = x.tolist(), (curve * x**2 + frame_id * (i == 2)).tolist(), [0.0] * 33
    trajs[i].prob = 0.6 if i == 2 else 0.1
  return m


@dataclass
class Merged:
  ev: Any    # the modelV2 event
  md: Any    # its payload
  prov: Any  # the planProvenance published with it


def receive(out, n, timeout=10.0) -> list[Merged]:
  models, provs = [], []
  deadline = time.monotonic() + timeout
  while min(len(models), len(provs)) < n and time.monotonic() < deadline:
    models += drain_sock(out[0], "modelV2", wait_for_one=True)[0]
    provs += drain_sock(out[1], "planProvenance")[0]
  assert [e.logMonoTime for e in models] == [e.logMonoTime for e in provs]  # one provenance per modelV2
  return [Merged(e, e.modelV2, p.planProvenance) for e, p in zip(models, provs, strict=True)]


@pytest.mark.parametrize("merger", ["dual"], indirect=True)
def test_same_frame_pairing_in_any_order(merger):
  pm, out = merger
  # plan first, then Supercombo; Supercombo first, plan within the budget; plans out of order
  pm.send("deepdivePlan", dd_msg(1))
  pm.send("modelV2Supercombo", sc_msg(1))
  pm.send("modelV2Supercombo", sc_msg(2))
  time.sleep(0.05)
  pm.send("deepdivePlan", dd_msg(2))
  pm.send("deepdivePlan", dd_msg(4))
  pm.send("deepdivePlan", dd_msg(3))
  pm.send("modelV2Supercombo", sc_msg(3))
  pm.send("modelV2Supercombo", sc_msg(4))
  got = receive(out, 4)
  assert [m.md.frameId for m in got] == [1, 2, 3, 4]
  for m in got:
    md = m.md
    assert m.prov.source == "deepdiveSameFrame" and m.prov.frameId == md.frameId
    assert m.prov.deepdiveFrameId == m.prov.supercomboFrameId == md.frameId
    # the plan is OP-Deepdive's best trajectory of that frame; the lanes are Supercombo's
    assert np.allclose(md.position.y, md.frameId) and np.allclose(md.position.x, 15.0 * T_IDXS, atol=1e-4)
    assert np.allclose(md.velocity.x, 15.0, atol=1e-3) and np.allclose(md.acceleration.x, 0.0, atol=1e-3)
    assert md.laneLines[0].y[0] == pytest.approx(-2.25)
    assert m.ev.valid
  assert got[1].prov.waitNs >= 40e6  # frame 2 waited for its plan
  assert got[-1].prov.countSameFrame == 4


@pytest.mark.parametrize("merger", ["dual"], indirect=True)
def test_late_plan_uses_newest_then_falls_back(merger):
  pm, out = merger
  pm.send("deepdivePlan", dd_msg(10))
  pm.send("modelV2Supercombo", sc_msg(10))
  assert receive(out, 1)[0].prov.source == "deepdiveSameFrame"
  pm.send("modelV2Supercombo", sc_msg(11))  # its plan never comes: the newest one (frame 10) is used
  m = receive(out, 1)[0]
  assert m.md.frameId == 11 and m.prov.source == "deepdiveNewest" and m.prov.deepdiveFrameId == 10
  assert m.prov.waitNs >= BUDGET * 1e9 * 0.9
  time.sleep(1.1)  # now frame 10's plan is older than the maximum age
  pm.send("modelV2Supercombo", sc_msg(12))
  m = receive(out, 1)[0]
  assert m.prov.source == "supercomboFallback" and np.allclose(m.md.position.x, 20 * T_IDXS, atol=1e-4)
  assert (m.prov.countSameFrame, m.prov.countNewest, m.prov.countFallback) == (1, 1, 1)
  pm.send("deepdivePlan", dd_msg(11))  # arrives after its frame was published: used for nothing
  pm.send("deepdivePlan", dd_msg(13))
  pm.send("modelV2Supercombo", sc_msg(13))
  assert receive(out, 1)[0].prov.deepdiveFrameId == 13


@pytest.mark.parametrize("merger", ["dual --lockstep --lockstep-timeout 0.3"], indirect=True)
def test_in_lockstep_a_plan_that_never_comes_ends_its_wait_on_the_drives_clock(merger):
  """The drive's clock moves only with the inputs. Once none came for the lockstep timeout, the
  plan is not coming: the output goes out as its wait's end, on the drive's clock."""
  pm, out = merger
  sc = sc_msg(1)
  sc.logMonoTime = 5_000_000_000
  pm.send("modelV2Supercombo", sc)
  m = receive(out, 1)[0]
  assert m.ev.logMonoTime == 5_000_000_000 + int(BUDGET * 1e9) and m.prov.source == "supercomboFallback"
  dd, sc = dd_msg(2), sc_msg(2)
  dd.logMonoTime = sc.logMonoTime = 5_050_000_000
  pm.send("deepdivePlan", dd)
  pm.send("modelV2Supercombo", sc)
  m = receive(out, 1)[0]
  assert m.ev.logMonoTime == 5_050_000_000 and m.prov.source == "deepdiveSameFrame"


@pytest.mark.parametrize("merger", ["supercombo"], indirect=True)
def test_supercombo_mode_passes_its_plan_through(merger):
  pm, out = merger
  pm.send("deepdivePlan", dd_msg(1))
  pm.send("modelV2Supercombo", sc_msg(1))
  m = receive(out, 1)[0]
  assert m.prov.source == "supercombo" and np.allclose(m.md.position.x, 20 * T_IDXS, atol=1e-4)


@pytest.mark.parametrize("merger", ["deepdive"], indirect=True)
def test_deepdive_mode_has_no_fallback(merger):
  pm, out = merger
  pm.send("modelV2Supercombo", sc_msg(1))
  m = receive(out, 1)[0]
  assert m.prov.source == "noPlan" and not m.ev.valid and len(m.md.position.x) == 0
  pm.send("deepdivePlan", dd_msg(2, valid=False))
  pm.send("modelV2Supercombo", sc_msg(2))
  m = receive(out, 1)[0]
  assert m.prov.source == "deepdiveSameFrame" and not m.ev.valid  # an invalid plan stays invalid


def test_plan_from_points_derives_velocity_acceleration_and_yaw_rate():
  a = 1.5
  pts = np.stack([10 * T_IDXS + 0.5 * a * T_IDXS**2, 0 * T_IDXS, 0 * T_IDXS], 1)
  plan = plan_from_points(pts)
  assert np.allclose(plan[:, 3], 10 + a * T_IDXS, atol=1e-3) and np.allclose(plan[:, 6], a, atol=1e-3)
  v, radius = 20.0, 200.0
  w = v / radius
  circle = np.stack([radius * np.sin(w * T_IDXS), radius * (1 - np.cos(w * T_IDXS)), 0 * T_IDXS], 1)
  plan = plan_from_points(circle)
  assert np.allclose(plan[:, 11], w * T_IDXS, atol=2e-3)  # yaw: turning right is positive
  assert np.allclose(plan[:, 14], w, atol=2e-3)
