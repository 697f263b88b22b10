"""The closed-loop simulator: its road, car and CAN on their own (opendbc's parser reads the car's
CAN; the oracle's outputs go through the real model parsers), then the whole stack driving the
simulated car through pandad's safety on a udp_multicast bus, in lockstep."""
import json
import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from car.faults import SteerFault
from car.interface import CarInterface
from common.can import CanFrame
from common.comma2k19 import Segment
from common.constants import T_IDXS, X_IDXS
from msgs.logreader import read_log
from runtime.lib.oracle import encode_deepdive, encode_supercombo
from runtime.lib.parse_deepdive import parse as parse_deepdive
from runtime.lib.parse_supercombo import parse as parse_supercombo
from runtime.process_config import RunConfig
from tests.conftest import REPO
from tests.test_graph import assert_the_log_holds_the_graph
from tools.lib.shipped import MODEL_CARD, SHIPPED_DEEPDIVE, WEIGHTS_TEXT
from tools.sim.car_can import CarCan
from tools.sim.cli import sim_table
from tools.sim.road import curvy, from_file, straight
from tools.sim.vehicle import Vehicle
from tools.synth_drive import DEFAULT_DRIVE


def test_a_road_locates_a_point_and_shows_itself_from_the_car():
  road = straight(200)
  s, left, _ = road.locate(50.0, 1.2)
  assert s == pytest.approx(50.0) and left == pytest.approx(1.2)
  ahead = road.to_device(road.points(np.array([60.0, 70.0])), 50.0, 1.2, 0.0)
  assert np.allclose(ahead, [[10.0, 1.2], [20.0, 1.2]])  # the centre is 1.2 m to the right (device y)


def test_a_curvy_road_keeps_its_radius_and_turns_both_ways():
  road = curvy(3000, min_radius_m=300, seed=1)
  k = road.curvature
  assert 1 / np.abs(k).max() >= 300 - 1e-6 and k.max() > 0 > k.min()
  assert np.allclose(np.hypot(np.diff(road.x), np.diff(road.y)), 1.0, atol=1e-9)


def test_a_bad_road_file_is_one_line(tmp_path):
  bad = tmp_path / "road.json"
  bad.write_text('{"x": [0, 1]}')
  with pytest.raises(ValueError, match="not a road file"):
    from_file(bad)


def test_constant_torque_drives_the_circle_the_controller_expects():
  v = Vehicle(wheelbase=2.7, steer_ratio=15.0, lat_accel_factor=2.0, speed=20.0)
  for _ in range(300):
    v.step(0.5, None)
  assert v.lat_accel == pytest.approx(1.0, rel=1e-6) and v.curvature == pytest.approx(1.0 / 400)
  assert v.steering_angle_deg == pytest.approx(math.degrees(math.atan(2.7 / 400)) * 15.0)
  x0, y0, yaw0 = v.x, v.y, v.yaw
  for _ in range(100):
    v.step(0.5, None)
  assert v.yaw - yaw0 == pytest.approx(20.0 / 400)  # 1 s at 20 m/s on a 400 m radius, to the left
  assert math.hypot(v.x - x0, v.y - y0) == pytest.approx(2 * 400 * math.sin(20.0 / 800), rel=1e-6)


def test_the_simulated_cars_can_reads_as_that_car_and_its_commands_come_back():
  car = CarInterface("TOYOTA_RAV4")
  can = CarCan(CarInterface("TOYOTA_RAV4"), Segment(DEFAULT_DRIVE), 12.0)
  v = Vehicle(car.CP.wheelbase, car.CP.steerRatio, 2.0, speed=25.0)
  for k in range(300):
    v.step(0.3, None)
    cs = car.update(int((k + 1) * 1e7), can.frames(k, v))
  assert cs.canValid and cs.cruiseState.enabled and not cs.steerFaultTemporary and not cs.brakePressed
  assert cs.vEgo == pytest.approx(25.0, abs=0.05)
  assert cs.steeringAngleDeg == pytest.approx(v.steering_angle_deg, abs=0.1)
  assert cs.steeringTorqueEps == pytest.approx(0.3 * 1500, rel=0.01)  # what the panda measures the command against
  from opendbc.can.packer import CANPacker
  lka = CANPacker(can.dbc).make_can_msg("STEERING_LKA", 0, {"STEER_TORQUE_CMD": 600, "STEER_REQUEST": 1, "SET_ME_1": 1})
  cmd = can.read_commands(int(4e9), [CanFrame(lka[0], bytes(lka[1]), 0)])
  assert cmd.requested and cmd.torque == pytest.approx(0.4) and cmd.accel is None
  acc = CANPacker(can.dbc).make_can_msg("ACC_CONTROL", 0, {"ACCEL_CMD": 1.0})
  cmd = can.read_commands(int(4.01e9), [CanFrame(acc[0], bytes(acc[1]), 0)])
  assert cmd.accel == pytest.approx(1.0) and cmd.torque is None
  for _ in range(300):  # 3 s of +1 m/s^2 through the powertrain's lag
    v.step(None, cmd.accel)
  assert 25.0 + 2.0 < v.speed < 25.0 + 3.0
  v.fault = True  # the EPS's fault shows as opendbc reads it
  assert car.update(int(4e9), can.frames(300, v)).steerFaultTemporary


def test_the_oracles_outputs_parse_back_to_the_truth():
  points = np.stack([25.0 * T_IDXS, 0.3 * T_IDXS ** 2, 0 * T_IDXS], 1).astype(np.float32)
  center = (0.002 * X_IDXS ** 2).astype(np.float32)
  sc = parse_supercombo(encode_supercombo(points, center, 3.7))
  assert np.allclose(sc.plan[:, :3], points, atol=1e-4) and sc.plan_prob > 0.99
  assert np.allclose(sc.lane_lines[1, :, 0], center - 1.85, atol=1e-4) and np.allclose(sc.lane_lines[2, :, 0], center + 1.85)
  assert (sc.lane_line_probs > 0.99).all() and (sc.lead_probs < 1e-3).all()
  assert max(float(p.max()) for p in sc.disengage.values()) < 1e-3  # no hard-brake or disengage signal
  dd = parse_deepdive(encode_deepdive(points))
  assert dd.best == 0 and dd.probs[0] > 0.99
  assert np.allclose(dd.plan[1:], points[1:], rtol=1e-4, atol=1e-3) and dd.plan[0, 0] < 2e-3


def sim(out, *args):
  p = subprocess.run([sys.executable, "-m", "tools.cli", "sim", "--oracle", "--out", str(out), "--quiet", "--json", *args],
                     cwd=REPO, capture_output=True, text=True, timeout=600)
  assert p.returncode == 0, p.stderr[-2000:]
  return json.loads(p.stdout)


def assert_the_sim_log_holds_the_graph(run, realtime: bool) -> None:
  cfg = RunConfig.from_dict(json.loads((run / "run.json").read_text()))
  assert_the_log_holds_the_graph(cfg, list(read_log(run)), sim_table(Path(), realtime))  # its ports, not its arguments


def path(run):
  return [(s.t, s.x, s.y, s.yaw) for s in (e.simState for e in read_log(run, services={"simState"}))]


def test_the_oracle_loop_holds_a_straight_lane_the_same_way_twice(tmp_path):
  runs = [sim(tmp_path / f"run{k}", "--seconds", "4") for k in range(2)]
  for m in runs:
    assert m["lane_center_deviation_max_m"] < 0.1 and m["lane_departures"] == 0 and m["disengagements"] == 0
    assert m["engaged_fraction"] > 0.95 and m["commands_missing"] == 0
  assert_the_sim_log_holds_the_graph(tmp_path / "run0", realtime=False)
  states = [e.pandaStates[0] for e in read_log(tmp_path / "run0", services={"pandaStates"})]
  assert states[-1].controlsAllowed and states[-1].safetyTxBlocked == 0  # a sane controller: nothing refused
  first, second = path(tmp_path / "run0"), path(tmp_path / "run1")
  assert len(first) == 400 and first == second  # lockstep: the same drive, to the bit
  # `dualpilot render` draws a sim run from its log alone: the camera frames again, the road's lanes
  r = subprocess.run([sys.executable, "-m", "tools.cli", "render", str(tmp_path / "run0"), "--out", str(tmp_path / "png"),
                      "--max-frames", "3"], cwd=REPO, capture_output=True, text=True, timeout=120)
  assert r.returncode == 0 and sorted(p.name for p in (tmp_path / "png").iterdir()) == [f"frame_0000{k}.png" for k in range(3)]
  img = cv2.imread(str(tmp_path / "png" / "frame_00002.png"))
  assert img.shape == (874, 1164 + 400, 3) and img[500, 20, 1] > img[500, 20, 2] + 10  # the verge is green (NV12's chroma)


def test_off_centre_on_a_curvy_road_the_oracle_loop_comes_back_and_keeps_its_lane(tmp_path):
  """Started 0.5 m left of the centre on generated curves (radius down to 315 m at 25 m/s, what
  the RAV4's steering can just do: 2.0 of its 2.1 m/s^2), 60 s of lockstep."""
  run = tmp_path / "run"
  m = sim(run, "--curvy", "--seconds", "60", "--offset", "0.5")
  assert m["max_road_curvature"] > 1 / 330
  assert m["reached_center_s"] is not None and m["reached_center_s"] <= 3.0, m
  assert not any(e.pandaStep.refused for e in read_log(run, services={"pandaStep"}))  # a sane controller
  assert m["lane_center_deviation_p95_m"] < 0.3 and m["lane_departures"] == 0 and m["disengagements"] == 0, m
  assert m["commands_missing"] == 0


@pytest.mark.skipif(not SHIPPED_DEEPDIVE.is_file(), reason="no trained OP-Deepdive is shipped yet (issue 31)")
def test_the_shipped_op_deepdive_keeps_the_contract_says_what_it_is_and_has_its_card():
  import onnxruntime as ort

  from runtime.lib.model_contract import DEEPDIVE, WEIGHTS_KEY, check
  session = ort.InferenceSession(str(SHIPPED_DEEPDIVE), providers=["CPUExecutionProvider"])
  check(session, DEEPDIVE, SHIPPED_DEEPDIVE)  # raises ContractError unless modeld_deepdive can run it
  assert session.get_modelmeta().custom_metadata_map[WEIGHTS_KEY] == WEIGHTS_TEXT
  assert SHIPPED_DEEPDIVE.stat().st_size <= 25 * 2**20  # the rules' limit for a checked-in model
  card = MODEL_CARD.read_text()
  assert all(f"## {part}" in card for part in ("Command", "Data", "Wall time", "Metrics", "What it knows", "What it does not know"))


@pytest.mark.skipif(not SHIPPED_DEEPDIVE.is_file(), reason="no trained OP-Deepdive is shipped yet (issue 31)")
def test_the_shipped_op_deepdive_drives_a_road_it_never_saw(tmp_path):
  """`dualpilot sim --oracle supercombo` without --deepdive: OP-Deepdive's plan is the shipped
  model's (trained on drives of road seeds 6000-6047, 7000-7047, 8000-8031 and 8200-8231),
  started 0.5 m off the centre of road seed 11, one of the roads that chose it (its card);
  lockstep, so the same on every run."""
  run = tmp_path / "run"
  p = subprocess.run([sys.executable, "-m", "tools.cli", "sim", "--curvy", "--seed", "11", "--seconds", "40", "--offset", "0.5",
                      "--oracle", "supercombo", "--out", str(run), "--quiet", "--json"], cwd=REPO, capture_output=True, text=True,
                     timeout=600)
  assert p.returncode == 0, p.stderr[-2000:]
  m = json.loads(p.stdout)
  assert m["models"]["deepdive"].startswith("trained on synthetic drives"), m["models"]
  assert m["models"]["supercombo"].startswith("oracle")
  report = (run / "report.txt").read_text()
  assert "deepdive weights: trained on synthetic drives" in report and "stand-in weights" not in report
  assert m["lane_departures"] == 0 and m["disengagements"] == 0 and m["lane_center_deviation_p95_m"] < 0.5, m


def test_the_eps_holds_a_missing_command_briefly_then_faults_until_the_request_is_cut():
  v = Vehicle(wheelbase=2.7, steer_ratio=15.0, lat_accel_factor=2.0, speed=20.0)
  v.step(0.4, None)
  for _ in range(10):  # EPS_HOLD_S
    v.step(None, None)
    assert v.torque == 0.4 and not v.fault
  v.step(None, None)
  assert v.torque == 0.0 and v.fault
  v.step(0.4, None)  # still requesting: the fault stays
  assert v.torque == 0.0 and v.fault
  v.step(0.0, None, requested=False)
  v.step(0.1, None)
  assert not v.fault and v.torque == 0.1


def test_a_bad_fault_is_one_line():
  with pytest.raises(ValueError, match="T:TORQUE"):
    SteerFault.parse("3s:1500")
  assert SteerFault.parse("3:-1500:0.2") == SteerFault(3.0, -1500, 0.2)


def test_an_over_limit_command_is_refused_and_the_car_steers_only_with_what_the_panda_let_through(tmp_path):
  """A faulty controller asks full opposite torque for 0.1 s on a curve (the car steers ~250 of
  1500 there). The panda refuses those frames and, its torque history reset, the sane ones that
  follow; the EPS keeps its last allowed command briefly, then faults; the controller cuts the
  request (openpilot's rule) and ramps up again from zero with the panda: the lane is kept."""
  run = tmp_path / "run"
  m = sim(run, "--curvy", "--min-radius", "800", "--seconds", "7", "--inject-steer", "5:-1500:0.1")
  refused = [k for k, s in enumerate(e.pandaStep for e in read_log(run, services={"pandaStep"})) if s.refused]
  assert refused[:10] == list(range(500, 510)) and len(refused) <= 15, refused  # the injected steps, then the reset's
  blocked = [e.pandaStates[0].safetyTxBlocked for e in read_log(run, services={"pandaStates"})]
  assert blocked[-1] == len(refused)
  torque = [e.simState.steerTorque for e in read_log(run, services={"simState"})]
  assert len(torque) == 700  # every step's state logged, the first too: the indices below are steps
  # simState k shows the command acted on in step k - 1: step 499's, the last allowed, held for 500..509
  assert torque[500] > 0.1 and all(t == torque[500] for t in torque[501:511]) and torque[511] == 0.0, \
      (torque[495:515], refused, m["commands_missing"])  # a CI run once failed here: the evidence
  assert min(torque) > -0.1  # the injected -1.0 never reached the car
  alerts = {a for e in read_log(run, services={"controlsTrace"}) for a in e.controlsTrace.alerts}
  assert "steerTempUnavailable" in alerts
  assert m["lane_departures"] == 0 and m["disengagements"] == 0 and m["lane_center_deviation_max_m"] < 0.3, m


def test_the_oracle_loop_in_realtime_keeps_its_lane_and_reports_frame_loss_and_latency(tmp_path):
  """On the wall clock: the car's CAN goes onto the bus and pandad reads it (as boardd does), the
  frames are drawn while the car drives on. Tolerances a loaded 2-core machine meets."""
  run = tmp_path / "run"
  m = sim(run, "--realtime", "--seconds", "8")
  assert_the_sim_log_holds_the_graph(run, realtime=True)
  frames = [e.roadCameraState.frameId for e in read_log(run, services={"roadCameraState"})]
  state = [e.cameraReplayState for e in read_log(run, services={"cameraReplayState"})][-1]
  assert state.done and not state.lockstep and len(frames) == state.framesSent >= 100  # of 160 (20 Hz)
  assert len(frames) + state.framesSkipped == 160 and frames == sorted(frames)
  sources = {f.src for e in read_log(run, services={"can"}) for f in e.can}
  assert 0 in sources and 128 in sources  # pandad's: the car's frames off the bus and its own sends echoed
  assert set(m["frames_dropped_pct"]) == {"supercombo", "deepdive"} and m["latency_ms"]["canBus"]["n"] > 0
  assert m["lane_center_deviation_max_m"] < 0.3 and m["lane_departures"] == 0, m
  # the stack's commands reach the car: a straight lane is kept for 8 s without any, so count them
  # (a step misses one when pandad's send falls just after it: about 10% here, 50 more at the start)
  assert m["commands_missing"] < 400, m  # of 800 steps
