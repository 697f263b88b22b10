"""`dualpilot train`, on drives `dualpilot synth-drives` renders here (real HEVC, real torch): the
loop learns, its checkpoints are the repo's layout and export to an ONNX file that reproduces
torch, its inputs are the daemon's, its loss is the repo's, resume and DDP work, and bad input
gets one line."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from common.comma2k19 import Segment, paper_future_trajectory, rot_from_quat  # noqa: E402
from common.constants import T_IDXS_F64  # noqa: E402
from common.poses import quat_from_rot  # noqa: E402
from runtime.lib.camera import camera_frame_from_model_frame  # noqa: E402
from runtime.lib.preprocess import DeepdiveInput  # noqa: E402
from tools.sim.drives import DriveSpec, drive_poses  # noqa: E402
from tools.sim.road import straight  # noqa: E402
from tools.train.data import Window, batches, labels_of, load_drives, step_inputs, windows  # noqa: E402
from tools.train.loss import MTPLoss  # noqa: E402

SMALL = ["--backbone", "convnet", "--tip-width", "64", "--optimizer", "adamw", "--lr", "2e-3", "--batch-size", "2",
         "--optimize-per-n-step", "5", "--seq-len", "20", "--sampling", "all", "--labels", "exact", "--threads", "2", "--quiet"]


def dualpilot(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
  return subprocess.run([sys.executable, "-m", "tools.cli", *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def drives(tmp_path_factory) -> Path:
  """Two 11 s training drives (20 labelled frames each) at one speed, rendered once for the
  module, one on each core: two drives cannot teach a network speeds, roads, looks and
  recoveries all at once."""
  out = tmp_path_factory.mktemp("drives")
  p = dualpilot("synth-drives", str(out), "--count", "2", "--seconds", "11", "--seed", "31", "--speed", "25", "--quiet")
  assert p.returncode == 0, p.stderr
  return out


@pytest.fixture(scope="module")
def trained(drives: Path, tmp_path_factory) -> Path:
  """120 optimiser steps on two drives, validated on them: the test checks that the loop learns
  (the validation error is 0.41 of the untrained network's by then, 0.37 after 240). Two drives
  cannot teach what generalises (speeds, roads, looks); the shipped model's
  card measures that, on drives and roads it never saw."""
  out = tmp_path_factory.mktemp("train")
  names = [str(d) for d in sorted(d for d in drives.iterdir() if d.is_dir())[:2]]
  p = dualpilot("train", *names, "--val", *names, "--out", str(out), "--epochs", "100", "--max-steps", "120", *SMALL)
  assert p.returncode == 0, p.stderr
  return out


def test_a_hundred_steps_bring_the_validation_error_well_below_the_untrained_networks(trained: Path, drives: Path):
  r = json.loads((trained / "train.json").read_text())
  assert r["steps"] >= 120
  # the untrained network as train made it: its plan bias at the labels' mean, so what falls is
  # what the network learnt from the pictures
  before, last = r["untrained_val"]["de_mean"], r["history"][-1]["val"]
  assert last["de_mean"] < 0.5 * before, (before, last["de_mean"])
  assert r["history"][-1]["loss"] < r["history"][0]["loss"]
  assert set(last["imitation"]) == {"0-10", "10-20", "20-30", "30-50", "50+"}  # the paper's ranges, from tools/lib/metrics
  assert (trained / "train.png").stat().st_size > 0
  # drawn at most every 30 s, and again after the last epoch: never older than the last train.json
  assert (trained / "train.png").stat().st_mtime_ns >= (trained / "train.json").stat().st_mtime_ns
  assert (trained / f"epoch_{r['epochs_done'] - 1}.pth").exists()


def test_a_checkpoint_from_train_exports_and_onnxruntime_reproduces_torch_over_three_recurrent_steps(trained: Path, tmp_path):
  from tools.lib.deepdive_torch import load_network
  ckpt = sorted(trained.glob("epoch_*.pth"), key=lambda p: int(p.stem.split("_")[1]))[-1]
  state = torch.load(ckpt, weights_only=False)
  assert all(k.startswith("net.") for k in state)  # main.py's layout: SequenceBaselineV1's state_dict
  onnx_path = tmp_path / "dd.onnx"
  p = dualpilot("models", "export-deepdive", str(onnx_path), "--checkpoint", str(ckpt), "--weights", "trained in a test")
  assert p.returncode == 0, p.stderr
  check = dualpilot("models", "check", str(onnx_path), "--runs", "3")
  assert "contract:  deepdive" in check.stdout and "trained in a test" in check.stdout, check.stdout
  net = load_network(ckpt)
  assert_onnx_runs_as_torch(net, onnx_path, np.random.default_rng(3))


def assert_onnx_runs_as_torch(net, onnx_path: Path, rng: np.random.Generator) -> None:
  """Three recurrent steps of random frames: the file's plan and state are torch's."""
  import onnxruntime as ort
  sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
  h_torch = torch.zeros(2, 1, 512)
  h_onnx = np.zeros((2, 1, 512), np.float32)
  for _ in range(3):
    x = rng.standard_normal((1, 6, 128, 256)).astype(np.float32)
    with torch.no_grad():
      raw, h_torch = net.raw(torch.from_numpy(x), h_torch)
    plan, h_onnx = sess.run(None, {"input_imgs": x, "hidden_state": h_onnx})
    np.testing.assert_allclose(plan, raw.numpy(), atol=1e-4)
    np.testing.assert_allclose(h_onnx, h_torch.numpy(), atol=1e-4)


def test_a_run_from_an_exported_model_starts_where_the_model_is(trained: Path, drives: Path, tmp_path):
  """The export folds BatchNorm into the convolutions; --init-from measures it again. The new
  run's network before its first step validates as the checkpoint did."""
  r = json.loads((trained / "train.json").read_text())
  ckpt = trained / f"epoch_{r['epochs_done'] - 1}.pth"
  onnx_path = tmp_path / "dd.onnx"
  assert dualpilot("models", "export-deepdive", str(onnx_path), "--checkpoint", str(ckpt)).returncode == 0
  names = [str(d) for d in sorted(d for d in drives.iterdir() if d.is_dir())[:2]]
  out = tmp_path / "fine"
  p = dualpilot("train", *names, "--val", *names, "--out", str(out), "--epochs", "1", "--max-steps", "1", *SMALL,
                "--init-from", str(onnx_path))
  assert p.returncode == 0, p.stderr
  fine = json.loads((out / "train.json").read_text())
  assert fine["config"]["init_from"] == str(onnx_path)
  assert fine["untrained_val"]["de_mean"] == pytest.approx(r["history"][-1]["val"]["de_mean"], rel=1e-4)
  assert fine["untrained_val"]["de_mean"] < 0.5 * r["untrained_val"]["de_mean"]  # not a fresh network's
  # a network that gains the motion branch starts from the file too, compared with the branch off
  from tools.lib.deepdive_torch import SequencePlanningNetwork
  from tools.train.from_onnx import start_from
  imgs = torch.from_numpy(np.random.default_rng(6).standard_normal((4, 6, 128, 256)).astype(np.float32))
  for kind in ("learned", "matched"):
    assert start_from(SequencePlanningNetwork(backbone="convnet", tip_width=64, motion=kind), onnx_path, imgs) < 1e-5


@pytest.mark.parametrize("bad", ["other_width", "not_onnx", "with_resume"])
def test_a_model_train_cannot_start_from_gets_one_line(drives: Path, tmp_path, bad: str):
  seg = str(sorted(d for d in drives.iterdir() if d.is_dir())[0])
  model = Path(__file__).parent.parent / "tools" / "data" / "models" / "deepdive-synthetic.onnx"  # tip width 512, SMALL's is 64
  if bad == "not_onnx":
    model = tmp_path / "x.onnx"
    model.write_text("not a model")
  extra = ["--resume"] if bad == "with_resume" else []
  p = dualpilot("train", seg, "--out", str(tmp_path / "o"), *SMALL, "--init-from", str(model), *extra)
  assert p.returncode == 1
  lines = p.stderr.strip().splitlines()
  assert len(lines) == 1 and lines[0].startswith("train: ") and "Traceback" not in p.stderr, p.stderr
  expected = {"other_width": "--tip-width", "not_onnx": "not an ONNX file", "with_resume": "give one of them"}[bad]
  assert expected in lines[0], lines[0]


def test_the_shipped_model_loads_into_torch_and_computes_what_its_file_does():
  """The shipped file has the matched motion branch (its card): a network with it computes what
  the file does, and one without a branch refuses the file in one line."""
  from tools.lib.deepdive_torch import MOTION_PREFIXES, SequencePlanningNetwork
  from tools.train.from_onnx import InitError, file_motion, start_from
  model = Path(__file__).parent.parent / "tools" / "data" / "models" / "deepdive-synthetic.onnx"
  assert file_motion(model) == "matched"
  net = SequencePlanningNetwork(backbone="convnet", tip_width=512, motion="matched")
  imgs = torch.from_numpy(np.random.default_rng(5).standard_normal((8, 6, 128, 256)).astype(np.float32))
  assert start_from(net, model, imgs) < 1e-5
  bn = net.backbone.stages[0][1]
  assert torch.all(bn.running_var > 0) and not torch.allclose(bn.running_mean, torch.zeros_like(bn.running_mean))
  assert float(net.motion_calib.weight.abs().sum() + net.motion_calib.bias.abs().sum()) > 0.0  # fitted, not as it starts
  with pytest.raises(InitError, match="give --motion"):
    start_from(SequencePlanningNetwork(backbone="convnet", tip_width=512), model, imgs[:1])
  # a network with the other kind of branch starts from it through a twin of the file's kind
  learned = SequencePlanningNetwork(backbone="convnet", tip_width=512, motion="learned")
  assert start_from(learned, model, imgs) < 1e-5
  kept = {k: v for k, v in net.state_dict().items() if not k.startswith(MOTION_PREFIXES)}
  assert all(torch.equal(learned.state_dict()[k], v) for k, v in kept.items())
  assert all(float(layer.weight.abs().sum() + layer.bias.abs().sum()) == 0.0  # as they start
             for layer in (learned.motion_in, learned.motion_scale))


def test_the_motion_branch_matches_the_two_frames_where_the_road_moved_at_the_cars_speed(drives: Path):
  """Real rendered and HEVC-coded frames at 25 m/s: 1.25 m a frame, the branch's shift 12.5.
  Where the patch holds a dash's ends, the costs are lowest there. Between dashes the road's
  smooth shading can match best unshifted; the branch's MLP learns to read past that."""
  from tools.lib.deepdive_torch import MOTION_SHIFTS, MOTION_STEP_M, MOTION_STRIPS, MotionBranch
  branch = MotionBranch()
  expected = 25.0 * 0.05 / MOTION_STEP_M
  for drive in load_drives([d for d in sorted(drives.iterdir()) if d.is_dir()], "exact"):
    imgs, _ = step_inputs([drive], [Window(0, i, 1) for i in range(1, drive.labelled)], 0)
    with torch.no_grad():
      costs = branch.costs(torch.from_numpy(imgs)).reshape(len(imgs), MOTION_STRIPS, MOTION_SHIFTS)
    best = costs.mean(1).argmin(1).numpy()
    moved = best > 2
    assert moved.mean() >= 0.5, np.bincount(best, minlength=MOTION_SHIFTS)
    assert np.mean(np.abs(best[moved] - expected) < 1) >= 0.9, np.bincount(best, minlength=MOTION_SHIFTS)


def test_the_motion_branch_keeps_its_speed_in_the_states_last_unit_and_exports_as_torch_runs_it(tmp_path):
  """The plan's scale along the road is a moving average of each frame's estimate, carried in
  the GRU state's last unit. The ONNX file does the same."""

  from tools.lib.deepdive_torch import MOTION_MEMORY, SequencePlanningNetwork, architecture, export_onnx, load_network
  torch.manual_seed(0)
  net = SequencePlanningNetwork(backbone="convnet", tip_width=64, motion=True).eval()
  with torch.no_grad():
    for layer in (net.motion_in, net.motion_scale):  # as training would leave them (they start at zero)
      layer.weight.normal_(0.0, 0.05)
  estimates = []
  net.motion_scale.register_forward_hook(lambda _m, _i, out: estimates.append(float(out[0, 0])))
  rng = np.random.default_rng(4)
  h = torch.zeros(2, 1, 512)
  for _ in range(3):
    x = torch.from_numpy(rng.standard_normal((1, 6, 128, 256)).astype(np.float32))
    with torch.no_grad():
      before = float(h[1, 0, -1])
      _, h = net.raw(x, h)
    assert float(h[1, 0, -1]) == pytest.approx(before + MOTION_MEMORY * (estimates[-1] - before), abs=1e-6)
  assert len(set(estimates)) == 3 and float(h[1, 0, -1]) != 0.0
  state = {"net." + k: v for k, v in net.state_dict().items()}
  assert architecture(state)["motion"]
  assert "motion" not in architecture(SequencePlanningNetwork(backbone="convnet", tip_width=64).state_dict())
  ckpt, onnx_path = tmp_path / "epoch_0.pth", tmp_path / "dd.onnx"
  torch.save(state, ckpt)
  net = load_network(ckpt)  # as export-deepdive reads a checkpoint
  export_onnx(net, onnx_path, stand_in=False)
  assert_onnx_runs_as_torch(net, onnx_path, rng)
  from tools.train.from_onnx import InitError, file_motion, start_from
  with pytest.raises(InitError, match="give --motion"):  # a network without the branch refuses the file
    start_from(SequencePlanningNetwork(backbone="convnet", tip_width=64), onnx_path, torch.zeros(1, 6, 128, 256))
  assert file_motion(onnx_path) == "learned"
  # a fresh network's equal biases are written once, the copies as Identities of it: they load too
  import onnx
  assert any(n.op_type == "Identity" for n in onnx.load(str(onnx_path)).graph.node)
  again = SequencePlanningNetwork(backbone="convnet", tip_width=64, motion="learned")
  imgs = torch.from_numpy(rng.standard_normal((2, 6, 128, 256)).astype(np.float32))
  assert start_from(again, onnx_path, imgs) < 1e-5


def test_a_matched_file_starts_a_network_whose_match_is_set_otherwise(tmp_path, monkeypatch):
  """The match has no weights: a file exported with another patch (rows twice as far apart, each
  weighed by the square of its resolution) starts a network with today's patch. The two are
  compared where no match reaches the plan, and then compute the same there."""
  import onnxruntime as ort

  import tools.lib.deepdive_torch as dt
  from tools.train.from_onnx import start_from, still
  torch.manual_seed(1)
  with monkeypatch.context() as m:
    m.setattr(dt, "MATCH_STEP_M", 0.1)
    m.setattr(dt, "MATCH_SHIFTS", 25)
    m.setattr(dt, "MATCH_ROW_POWER", 2)
    old = dt.SequencePlanningNetwork(backbone="convnet", tip_width=64, motion="matched").eval()
    assert old.motion.grid.shape[1] == 121
    dt.export_onnx(old, tmp_path / "old.onnx", stand_in=False)
  imgs = torch.from_numpy(np.random.default_rng(2).standard_normal((4, 6, 128, 256)).astype(np.float32))
  new = dt.SequencePlanningNetwork(backbone="convnet", tip_width=64, motion="matched")
  assert new.motion.grid.shape[1] == 241
  assert start_from(new, tmp_path / "old.onnx", imgs) < 1e-5
  assert all(torch.equal(new.state_dict()[k], v) for k, v in old.state_dict().items() if k.startswith(("gru.", "plan_head_tip.")))
  sess = ort.InferenceSession(str(tmp_path / "old.onnx"), providers=["CPUExecutionProvider"])
  x, h = still(imgs[:1]), torch.zeros((2, 1, 512))
  theirs = sess.run(None, {sess.get_inputs()[0].name: x.numpy(), sess.get_inputs()[1].name: h.numpy()})[0]
  with torch.no_grad():
    np.testing.assert_allclose(new.eval().raw(x, h)[0].numpy(), theirs, atol=1e-4)


def test_a_path_read_along_its_distances_is_np_interp_inside_and_its_end_chord_beyond():
  from tools.lib.deepdive_torch import END_CHORD, along_path, asinh, sinh
  rng = np.random.default_rng(3)
  x_old = np.cumsum(rng.uniform(0.1, 5.0, (2, 4, 33)), axis=-1)
  values = rng.standard_normal((2, 4, 33))
  x_new = x_old * rng.uniform(0.8, 1.2, (2, 4, 1))
  got = along_path(*(torch.from_numpy(a) for a in (x_new, x_old, values))).numpy()
  for b, m in np.ndindex(2, 4):
    xo, v, xn = x_old[b, m], values[b, m], x_new[b, m]
    inside = (xn >= xo[0]) & (xn <= xo[-1])
    np.testing.assert_allclose(got[b, m, inside], np.interp(xn[inside], xo, v), atol=1e-9)
    before, beyond, c = xn < xo[0], xn > xo[-1], -1 - END_CHORD
    np.testing.assert_allclose(got[b, m, before], v[0] + (xn[before] - xo[0]) / (xo[1] - xo[0]) * (v[1] - v[0]), atol=1e-9)
    np.testing.assert_allclose(got[b, m, beyond], v[-1] + (xn[beyond] - xo[-1]) / (xo[-1] - xo[c]) * (v[-1] - v[c]), atol=1e-9)
  same = along_path(*(torch.from_numpy(a) for a in (x_old, x_old, values)))
  np.testing.assert_allclose(same.numpy(), values, atol=1e-12)  # read at its own points: unchanged
  # a plan that steps back, at its end too: each distance counts as the furthest up to it, and
  # every reading stays between the values it lies between (none runs off to infinity)
  back = x_old[0, 0].copy()
  back[[2, 20, 32]] = back[[1, 19, 31]] - 0.5
  xn = back[-1] + np.linspace(-50, 30, 33)
  got = along_path(*(torch.from_numpy(a) for a in (xn, back, values[0, 0]))).numpy()
  furthest, v = np.maximum.accumulate(back), values[0, 0]
  for x, y in zip(xn, got, strict=True):
    if x < furthest[-1]:  # between the values of the points at the distances either side
      near = np.isin(furthest, (furthest[furthest <= x].max(), furthest[furthest > x].min()))
      assert v[near].min() - 1e-9 <= y <= v[near].max() + 1e-9
  assert np.all(np.abs(got) < 10 * np.abs(v).max())
  v = torch.linspace(-6, 6, 49, dtype=torch.float64)
  np.testing.assert_allclose(sinh(v).numpy(), torch.sinh(v).numpy(), rtol=1e-12)
  np.testing.assert_allclose(asinh(torch.sinh(v)).numpy(), v.numpy(), atol=1e-12)


def test_the_least_shift_lies_between_two_shifts_where_a_v_through_the_costs_is_least():
  from tools.lib.deepdive_torch import least_shift
  shifts = torch.arange(25, dtype=torch.float64)
  costs = torch.stack([(shifts - m).abs() * 0.7 + 3.0 for m in (7.3, 12.5, 0.0, 24.0, 9.85)])
  np.testing.assert_allclose(least_shift(costs).numpy(), [7.3, 12.5, 0.0, 24.0, 9.85], atol=1e-9)
  assert float(least_shift(torch.zeros(1, 25))[0]) == 1.0  # flat costs say nothing: the middle of the first three


def test_a_frames_match_counts_by_how_deep_its_least_cost_lies():
  """A clear dip in flat costs is a sure match; a straight V of costs is 1.7 standard deviations
  deep, a third sure; costs whose least is not a standard deviation below their mean tell nothing,
  and nor does a least at either end of the shifts, however deep."""
  from tools.lib.deepdive_torch import MATCH_SHIFTS, match_sureness

  def normalised(c: np.ndarray) -> torch.Tensor:
    return torch.from_numpy((c - c.mean()) / c.std())[None]

  k = np.arange(MATCH_SHIFTS, dtype=np.float64)
  dip, spike = np.zeros(MATCH_SHIFTS), np.zeros(MATCH_SHIFTS)
  dip[20], spike[20] = -1.0, 1.0
  assert float(match_sureness(normalised(dip))) == 1.0
  assert float(match_sureness(normalised(np.abs(k - 24)))) == pytest.approx((np.sqrt(3.0) - 1.0) / 2.0, abs=0.01)
  assert float(match_sureness(normalised(spike))) == 0.0
  for end in (0, MATCH_SHIFTS - 1):
    at_end = np.zeros(MATCH_SHIFTS)
    at_end[end] = -1.0
    assert float(match_sureness(normalised(at_end))) == 0.0


def test_the_matched_branch_reads_the_cars_speed_off_real_frames_to_about_one_per_cent(drives: Path):
  """Real rendered and HEVC-coded frames at 25 m/s: the road moves 1.25 m a frame. Each frame's
  costs alone can match best unshifted between dashes; their average over frames cannot. The
  median frame's match is checked to within 3.5% of the speed here, each frame's after the
  first five to within 5%; `train` fits the mean offset (`motion_calib`)."""
  from tools.lib.deepdive_torch import MATCH_SHIFTS, MatchedMotion
  branch = MatchedMotion()
  for drive in load_drives([d for d in sorted(drives.iterdir()) if d.is_dir()], "exact"):
    memory, speeds = torch.zeros(1, MATCH_SHIFTS), []
    for i in range(drive.labelled):  # frame 0 is paired with itself, as a sequence's first
      imgs, _ = step_inputs([drive], [Window(0, i, 1)], 0)
      with torch.no_grad():
        memory, moved, known = branch(torch.from_numpy(imgs), memory)
      speeds.append(float(moved.exp()) / 0.05 if float(known) else None)
    assert speeds[0] is None and all(v is not None for v in speeds[1:])  # no match at all until two frames differ
    np.testing.assert_allclose(speeds[5:], 25.0, rtol=0.05)
    assert abs(np.median(speeds[5:]) / 25.0 - 1) < 0.035, speeds


def test_the_match_calibration_is_a_least_absolute_line_that_failed_frames_do_not_pull():
  from tools.train.calibrate import least_absolute_line
  rng = np.random.default_rng(3)
  x = rng.uniform(-0.7, 0.5, 400)
  y = 0.01 - 0.006 * x + rng.normal(0.0, 0.002, 400)
  y[:60] -= 0.2  # frames whose match failed, far short
  slope, intercept = least_absolute_line(x, y)
  assert intercept == pytest.approx(0.01, abs=1e-3) and slope == pytest.approx(-0.006, abs=3e-3)
  assert abs(np.polyfit(x, y, 1)[1] - 0.01) > 0.02  # least squares is pulled by them


def test_training_the_matched_kind_fits_its_calibration_to_the_poses_and_holds_it(drives: Path, tmp_path):
  """Real frames at 25 m/s: the fitted line leaves the match's median error against the poses
  at nothing, and the optimiser steps leave the line as fitted, a resume's too."""
  from tools.lib.deepdive_torch import load_network
  from tools.train.calibrate import match_errors
  names = [str(d) for d in sorted(d for d in drives.iterdir() if d.is_dir())]
  out = tmp_path / "matched"
  p = dualpilot("train", *names, "--val", *names, "--out", str(out), "--epochs", "1", "--max-steps", "3", "--motion", "matched",
                *SMALL)
  assert p.returncode == 0, p.stderr
  fitted = json.loads((out / "train.json").read_text())["match_calibration"]
  assert fitted["frames"] == 2 * 120  # 1.5-7.5 s of each drive
  net = load_network(out / "epoch_0.pth")
  assert float(net.motion_calib.weight) == pytest.approx(fitted["slope"], abs=1e-7)
  assert float(net.motion_calib.bias) == pytest.approx(fitted["intercept"], abs=1e-7)
  said, off = match_errors(net, load_drives([Path(n) for n in names], "exact"))
  calibrated = said + net.motion_calib(torch.from_numpy(said[:, None]).float()).detach().numpy()[:, 0]
  assert abs(np.median(said + off - calibrated)) < 1e-3 < abs(np.median(off))
  # a resume goes on with the line it has: it fits none (here it would fit the one drive given)
  p = dualpilot("train", names[0], "--val", *names, "--out", str(out), "--epochs", "2", "--max-steps", "6", "--motion", "matched",
                "--resume", *SMALL)
  assert p.returncode == 0, p.stderr
  assert json.loads((out / "train.json").read_text())["match_calibration"] == fitted
  net = load_network(out / "epoch_1.pth")
  assert float(net.motion_calib.weight) == pytest.approx(fitted["slope"], abs=1e-7)
  assert float(net.motion_calib.bias) == pytest.approx(fitted["intercept"], abs=1e-7)


def test_the_matched_branch_keeps_its_costs_in_the_state_and_exports_as_torch_runs_it(tmp_path):
  """The averaged costs ride in the state's backward half's last units, which the GRU never
  reads. Every mode goes on at the matched speed, and its points lie on the tip's path. Before
  any match (a frame paired with itself), the tip's own plan. The ONNX file does the same."""
  from tools.lib.deepdive_torch import (
    MATCH_MEMORY,
    MATCH_SHIFTS,
    SequencePlanningNetwork,
    architecture,
    export_onnx,
    load_network,
    match_sureness,
  )
  torch.manual_seed(0)
  net = SequencePlanningNetwork(backbone="convnet", tip_width=64, motion="matched").eval()
  with torch.no_grad():  # a tip whose plans run ahead and bend, as a trained one's do
    last = net.plan_head_tip[-1]
    last.weight.mul_(0.01)
    modes = last.bias[net.M:].view(net.M, net.num_pts, 3)
    ahead = torch.from_numpy(20.0 * T_IDXS_F64 + 0.5).float()
    modes[..., 0] = ahead.log()
    modes[..., 1] = torch.asinh(ahead ** 2 / 800.0 * torch.linspace(-1, 1, net.M)[:, None])
  plain = SequencePlanningNetwork(backbone="convnet", tip_width=64).eval()
  plain.load_state_dict({k: v for k, v in net.state_dict().items() if not k.startswith("motion_calib.")})
  rng = np.random.default_rng(4)
  x = torch.from_numpy(rng.standard_normal((1, 6, 128, 256)).astype(np.float32))
  same = torch.cat((x[:, 3:], x[:, 3:]), 1)
  h = torch.zeros(2, 1, 512)
  with torch.no_grad():
    raw, h1 = net.raw(same, h)
    np.testing.assert_allclose(raw.numpy(), plain.raw(same, h)[0].numpy(), atol=1e-6)  # no match yet: the tip's plan
    assert torch.all(h1[1, :, -MATCH_SHIFTS:] == 0)
    tip_out = []
    hook = net.plan_head_tip.register_forward_hook(lambda _m, _i, out: tip_out.append(out))
    raw, h2 = net.raw(x, h1)
    hook.remove()
    memory = h2[1, :, -MATCH_SHIFTS:].clone()
    assert torch.equal(memory, net.motion(x, torch.zeros(1, MATCH_SHIFTS))[0])
    costs, _ = net.motion.frame_costs(x)
    assert float(costs.std()) == pytest.approx(1.0, rel=0.1)  # normalised over the shifts
    sure = match_sureness(costs)
    assert 0.0 < float(sure) < 1.0  # noise: a match, but not a sure one
    np.testing.assert_allclose(memory.numpy(), (MATCH_MEMORY * sure * costs).numpy(), atol=1e-7)  # counted as sure as it is
    poisoned = h2.clone()
    poisoned[1, :, -MATCH_SHIFTS:] = 0
    _, h3 = net.raw(same, h2)  # a frame paired with itself leaves the average as it was
    assert torch.equal(h3[1, :, -MATCH_SHIFTS:], memory)
    # the GRU never reads those units: its own state comes out the same without them
    _, h4 = net.raw(same, poisoned)
    np.testing.assert_allclose(h4[:, :, :-MATCH_SHIFTS].numpy(), h3[:, :, :-MATCH_SHIFTS].numpy(), atol=1e-6)
  traj = raw[0, net.M:].reshape(net.M, net.num_pts, 3)
  # every mode goes on at one speed: each point's distance over its time is the same
  speeds = traj[:, 1:, 0].double().exp().numpy() / T_IDXS_F64[1:net.num_pts]
  np.testing.assert_allclose(speeds, speeds[0, 0], rtol=1e-4)
  # each point lies on the tip's own path, read at the point's distance (the controller reads a path by distance)
  tip = tip_out[0][0, net.M:].reshape(net.M, net.num_pts, 3).double()
  x_tip, x = tip[:, :, 0].exp().numpy(), traj[:, :, 0].double().exp().numpy()
  checked = 0
  for m in range(net.M):
    if np.all(np.diff(x_tip[m]) > 0):
      inside = (x[m] >= x_tip[m, 0]) & (x[m] <= x_tip[m, -1])
      for k, to_metres in ((1, np.sinh), (2, lambda v: v)):
        want = np.interp(x[m, inside], x_tip[m], to_metres(tip[m, :, k].numpy()))
        np.testing.assert_allclose(to_metres(traj[m, inside, k].double().numpy()), want, rtol=1e-4, atol=1e-5)
      checked += int(inside.sum())
  assert checked > net.num_pts
  state = {"net." + k: v for k, v in net.state_dict().items()}
  assert architecture(state)["motion"] == "matched"
  ckpt, onnx_path = tmp_path / "epoch_0.pth", tmp_path / "dd.onnx"
  torch.save(state, ckpt)
  net = load_network(ckpt)
  export_onnx(net, onnx_path, stand_in=False)
  assert_onnx_runs_as_torch(net, onnx_path, rng)
  from tools.train.from_onnx import file_motion
  assert file_motion(onnx_path) == "matched"


def test_training_inputs_are_what_modeld_deepdive_feeds_the_network(drives: Path):
  seg_path = sorted(d for d in drives.iterdir() if d.is_dir())[0]
  drive = load_drives([seg_path], "exact")[0]
  daemon = DeepdiveInput()
  cam_from_model = camera_frame_from_model_frame()
  for k, frame in enumerate(Segment(seg_path).frames()):
    if k == 4:
      break
    expected, _ = daemon.update(k, frame.y, frame.uv, cam_from_model)
    got, _ = step_inputs([drive], [Window(0, k, 1)], 0)
    np.testing.assert_array_equal(got, expected)  # frame 0 paired with itself, frame k with k - 1


def test_repo_labels_are_its_time_axis_and_exact_labels_the_drives_timestamps(drives: Path):
  seg = Segment(sorted(d for d in drives.iterdir() if d.is_dir())[0])
  repo, exact = labels_of(seg, "repo"), labels_of(seg, "exact")
  assert len(repo) == seg.num_pose_frames - 199  # a label takes the next 200 frames
  np.testing.assert_allclose(repo[5], paper_future_trajectory(seg.positions, seg.orientations, 5), atol=1e-5)
  n, times = len(exact), seg.frame_times  # exact: the frames with 10 s of drive after them, by their own times
  assert times[-1] - times[n - 1] >= 10.0 - 1e-6 and times[-1] - times[n] < 10.0
  np.testing.assert_allclose(exact[5], seg.ground_truth(5)[0], atol=1e-5)


def test_all_sampling_steps_every_labelled_frame_once_and_random_one_window_per_segment():
  from tools.train.data import Drive
  fake = [Drive(Path(f"d{i}"), np.zeros((n, 1, 1, 3), np.uint8), np.zeros((n, 33, 3), np.float32)) for i, n in enumerate((45, 20))]
  rng = np.random.default_rng(0)
  wins = windows(fake, 20, "all", rng)
  covered = sorted((w.drive, w.start + t) for w in wins for t in range(w.length))
  assert covered == [(0, i) for i in range(45)] + [(1, i) for i in range(20)]
  for batch in batches(wins, 2, rng):
    assert len({w.length for w in batch}) == 1  # a batch steps its windows together
  rand = windows(fake, 20, "random", rng)
  assert [w.drive for w in rand] == [0, 1] and all(w.length == 20 and w.start + 20 <= len(fake[w.drive].labels) for w in rand)


def test_the_mtp_loss_takes_the_mode_pointing_where_the_label_ends():
  gt = torch.zeros(1, 33, 3)
  gt[0, :, 0] = torch.linspace(0, 100, 33)
  gt[0, :, 1] = torch.linspace(0, 30, 33)  # ends to the right
  traj = torch.zeros(1, 3, 33, 3)
  traj[0, 0, :, 0] = torch.linspace(0, 100, 33)                    # straight on
  traj[0, 1, :, 0], traj[0, 1, :, 1] = torch.linspace(0, 50, 33), torch.linspace(0, 14, 33)  # right, half as far
  traj[0, 2, :, 1] = -torch.linspace(0, 30, 33)                     # left
  cls = torch.tensor([[5.0, 0.0, 0.0]])
  cls_loss, reg = MTPLoss()(cls, traj, gt)
  assert cls_loss.item() == pytest.approx(torch.nn.functional.cross_entropy(cls, torch.tensor([1])).item())
  expected = torch.nn.functional.smooth_l1_loss(traj[0, 1], gt[0], reduction="none").mean(dim=0)
  torch.testing.assert_close(reg, expected)
  _, every = MTPLoss(modes="all")(cls, traj, gt)  # every mode pulled onto the label
  expected = torch.nn.functional.smooth_l1_loss(traj[0], gt.expand(3, -1, -1), reduction="none").mean(dim=(0, 1))
  torch.testing.assert_close(every, expected)


def test_the_near_weight_makes_the_first_second_count_most():
  gt = torch.zeros(1, 33, 3)
  near, far = torch.zeros(1, 1, 33, 3), torch.zeros(1, 1, 33, 3)
  near[0, 0, 5, 1] = far[0, 0, 32, 1] = 0.3  # the same lateral error, at 0.24 s and at 10 s
  cls = torch.zeros(1, 1)
  alike = [MTPLoss()(cls, t, gt)[1][1].item() for t in (near, far)]
  assert alike[0] == pytest.approx(alike[1])
  weighed = [MTPLoss(near_weight=1.0)(cls, t, gt)[1][1].item() for t in (near, far)]
  assert weighed[0] == pytest.approx(weighed[1] * (1 + 10.0) / (1 + T_IDXS_F64[5]))
  flat = torch.full((1, 1, 33, 3), 0.3)  # an error alike everywhere costs what it did: the weights average 1
  torch.testing.assert_close(MTPLoss(near_weight=1.0)(cls, flat, gt)[1], MTPLoss()(cls, flat, gt)[1])


def test_the_steer_weight_scores_what_controlsd_steers_by():
  """The steer sum reads a path's lateral acceleration 0.32 s ahead, as planmerger's near fit and
  controlsd's lag-adjusted curvature do; the steer weight adds its SmoothL1 to the lateral axis only."""
  from tests.test_controls_lib import plan, steer
  from tools.train.loss import STEER_AT_S, steer_sum
  t = T_IDXS_F64
  w = steer_sum().double().numpy()
  assert w @ (1.5 * t**2) == pytest.approx(3.0) and w @ (0.4 * t**3) == pytest.approx(2.4 * STEER_AT_S)
  v = 25.0  # an arc of curvature 2e-3 /m at 25 m/s, held: 1.25 m/s^2, as controlsd reads it
  xyz = np.stack([v * t, 2e-3 * (v * t) ** 2 / 2, 0 * t], 1)
  assert w @ xyz[:, 1] == pytest.approx(1.25, rel=1e-6)
  assert -steer(plan(xyz), v, STEER_AT_S) * v**2 == pytest.approx(1.25, rel=0.02)
  gt = torch.zeros(1, 33, 3)
  pred = torch.zeros(1, 1, 33, 3)
  pred[0, 0, :, 1] = torch.tensor(0.2 * t**2, dtype=torch.float32)  # 0.4 m/s^2 of lateral acceleration
  cls = torch.zeros(1, 1)
  plain, steered = MTPLoss()(cls, pred, gt)[1], MTPLoss(steer_weight=2.0)(cls, pred, gt)[1]
  assert steered[1].item() - plain[1].item() == pytest.approx(2.0 * 0.5 * 0.4**2, rel=1e-4)  # SmoothL1, beta 1
  assert steered[0].item() == plain[0].item() and steered[2].item() == plain[2].item()


def test_a_recovery_drive_starts_off_centre_and_its_label_is_the_way_back():
  spec = DriveSpec(seed=1, seconds=12, speed=20.0, min_radius=0.0, start_s=0.0, offset=1.0, heading=0.0, return_s=3.0)
  road = straight(600)
  poses = drive_poses(spec, road, 240)
  assert poses.y[0] == pytest.approx(1.0) and abs(poses.y[-1]) < 1e-6  # 1 m left, then on the centre line
  r = np.stack([np.cos(poses.yaw), np.sin(poses.yaw), np.zeros_like(poses.yaw)], 1)
  assert np.all(np.abs(r[:, 1]) < 0.1)
  rots = rot_from_quat(np.array([[0.9, 0.1, -0.3, 0.2], [0.1, 0.0, 0.99, 0.0]]))
  np.testing.assert_allclose(rot_from_quat(quat_from_rot(rots)), rots, atol=1e-12)


def test_a_wandering_drive_spreads_as_asked_and_turns_back_towards_the_centre():
  from tools.sim.drives import wander_path
  base = dict(seconds=600, speed=20.0, min_radius=0.0, start_s=0.0, offset=0.0, heading=0.0, return_s=2.0)
  spec = DriveSpec(seed=4, wander=0.5, wander_rate=1.2, **base)
  y = wander_path(spec, 12000)
  assert y[0] == 0.0 and 0.4 < y[100:].std() < 0.6
  np.testing.assert_array_equal(wander_path(spec, 12000), y)  # the drive's seed fixes it
  assert not wander_path(DriveSpec(seed=4, **base), 100).any()  # no wander: the centre
  # where the car is 2 s later, on average, is nearer the centre: the labels teach the way back
  far = np.abs(y[:-40]) > 0.5
  later = y[40:][far] * np.sign(y[:-40][far])
  assert far.sum() > 500 and later.mean() < 0.6 * np.abs(y[:-40][far]).mean()


def test_radius_draws_each_roads_smallest_bend_radius_and_the_default_keeps_every_seeds_drive():
  from tools.lib.synth import Look
  from tools.sim.drives import MIN_RADII
  tight = [DriveSpec.random(seed, 30.0, radii=(250.0, 300.0)) for seed in range(40)]
  bends = [s.min_radius for s in tight if s.min_radius > 0]
  assert len(bends) > 25 and all(250.0 <= r <= 300.0 for r in bends)
  road = next(s for s in tight if s.min_radius > 0).road(Look())
  assert 1 / (3 * 300.0) < np.abs(road.curvature).max() < 1.02 / 250.0  # its bends are R to 3R
  for seed in range(40):  # the range only rescales the draw: the same speeds, starts and straight roads
    default = DriveSpec.random(seed, 30.0)
    assert tight[seed].speed == default.speed and (tight[seed].min_radius > 0) == (default.min_radius > 0)
  assert MIN_RADII == (250.0, 700.0)  # the shipped model's drives (its card) keep their seeds' roads
  assert DriveSpec.random(9300, 30.0).min_radius == pytest.approx(606.2904140202972)  # drive 9300 of BENCHMARKS.md


@pytest.mark.parametrize("bad", [["--radius", "400", "300"], ["--returns", "2", "1"], ["--seconds", "31"]])
def test_bad_drive_options_get_one_line_and_write_nothing(tmp_path, bad: list[str]):
  p = dualpilot("synth-drives", str(tmp_path / "out"), "--count", "1", *bad)
  assert p.returncode == 1 and len(p.stderr.strip().splitlines()) == 1 and "Traceback" not in p.stderr, p.stderr
  assert not (tmp_path / "out").exists()


def test_a_nudged_drive_turns_off_its_heading_and_returns_each_time():
  from tools.sim.drives import FPS, kicks, lateral_path
  spec = DriveSpec(seed=5, seconds=30, speed=25.0, min_radius=0.0, start_s=0.0, offset=0.0, heading=0.0, return_s=2.0,
                   kick_every=4.0)
  t = np.arange(30 * FPS * 10 + 1) / (FPS * 10)
  e = lateral_path(spec, t)
  nudges = kicks(spec, 30.0)
  assert 4 <= len(nudges) <= 13 and not lateral_path(DriveSpec(**{**spec.__dict__, "kick_every": 0.0}), t).any()
  for tk, turn, back in nudges:
    k = int(np.searchsorted(t, tk))
    side = np.diff(e) / np.diff(t)
    assert side[k] - side[k - 2] == pytest.approx(25.0 * np.sin(turn), abs=0.05)  # its heading turned there
    nxt = [n for n, _, _ in nudges if n > tk]
    if not nxt or nxt[0] > tk + back + 0.1:  # back on the centre before the next nudge
      assert abs(e[np.searchsorted(t, tk + back + 0.05)]) < 1e-9


def test_a_jumping_drive_is_put_elsewhere_in_its_lane_and_returns_each_time():
  from tools.sim.drives import FPS, jumps, lateral_path
  spec = DriveSpec(seed=6, seconds=30, speed=25.0, min_radius=0.0, start_s=0.0, offset=0.0, heading=0.0, return_s=1.0,
                   return_min=0.8, return_max=1.5, jump_every=2.5, jump_offset=1.5, jump_heading=float(np.radians(4.0)))
  t = np.arange(30 * FPS * 10 + 1) / (FPS * 10)
  e = lateral_path(spec, t)
  moves = jumps(spec, 30.0)
  assert 6 <= len(moves) <= 16 and not lateral_path(DriveSpec(**{**spec.__dict__, "jump_every": 0.0}), t).any()
  assert np.all(np.diff([m[0] for m in moves]) >= spec.return_max + 0.25 - 1e-9)  # back before the next one
  assert max(abs(m[1]) for m in moves) > 0.5
  for tk, left, heading, back in moves:
    k = int(np.searchsorted(t, tk))
    assert e[k] == pytest.approx(left) and abs(left) <= 1.5 and abs(heading) <= np.radians(4.0)
    assert (e[k + 1] - e[k]) / (t[k + 1] - t[k]) == pytest.approx(25.0 * np.sin(heading), abs=0.05)
    assert abs(e[np.searchsorted(t, tk + back + 0.05)]) < 1e-9
  poses = drive_poses(spec, straight(1000), 600)  # each piece has its own tangent: no spike where it jumps
  assert np.all(np.abs(np.degrees(poses.yaw)) < 10.0)


def test_a_drive_of_changing_speed_keeps_within_its_bounds_and_its_poses_follow_it():
  from tools.sim.drives import ACCEL_MAX, FPS, distance, speed_profile
  spec = DriveSpec(seed=9, seconds=30, speed=22.0, min_radius=0.0, start_s=10.0, offset=0.0, heading=0.0, return_s=2.0,
                   speed_change=8.0)
  t = np.arange(30 * FPS * 10 + 1) / (FPS * 10)
  v = speed_profile(spec, t)
  assert v[0] == 22.0 and v.min() >= 14.0 and v.max() <= 30.0 and v.max() - v.min() > 3.0
  assert np.abs(np.gradient(v, t)).max() <= ACCEL_MAX * 1.01  # a brisk change, never a jolt
  np.testing.assert_array_equal(speed_profile(spec, t), v)  # the drive's seed fixes it
  poses = drive_poses(spec, straight(1500), 600)
  frame_v = np.hypot(np.diff(poses.x), np.diff(poses.y)) * FPS  # what global_pose's velocities will say
  np.testing.assert_allclose(frame_v, 0.5 * (v[::10][:599] + v[::10][1:600]), atol=0.02)
  assert poses.s[0] == 10.0 and np.all(np.diff(poses.s) > 0)
  steady = DriveSpec(**{**spec.__dict__, "speed_change": 0.0})
  assert not np.any(speed_profile(steady, t) - 22.0) and np.array_equal(distance(steady, t), 10.0 + 22.0 * t)


def test_the_recovery_label_from_global_pose_returns_to_the_lane_centre(drives: Path, tmp_path):
  from tools.sim.drives import make_drive
  from tools.synth_drive import DEFAULT_DRIVE
  out = tmp_path / "straight"
  spec = make_drive(out, 3, 11.0, DEFAULT_DRIVE, default_look=True, spec=DriveSpec(
    seed=3, seconds=11.0, speed=25.0, min_radius=0.0, start_s=0.0, offset=0.8, heading=0.0, return_s=2.5))
  label = Segment(out).ground_truth(0)[0]
  assert label[-1, 1] == pytest.approx(spec.offset, abs=0.02)  # 0.8 m to the right: back on the centre line
  assert label[-1, 0] == pytest.approx(250.0, abs=0.5)


def test_resume_goes_on_from_the_last_epoch(drives: Path, tmp_path):
  seg = str(sorted(d for d in drives.iterdir() if d.is_dir())[0])
  out = tmp_path / "r"
  assert dualpilot("train", seg, "--out", str(out), "--epochs", "1", *SMALL).returncode == 0
  first = json.loads((out / "train.json").read_text())["history"]
  p = dualpilot("train", seg, "--out", str(out), "--epochs", "2", "--resume", *SMALL)
  assert p.returncode == 0, p.stderr
  history = json.loads((out / "train.json").read_text())["history"]
  assert [h["epoch"] for h in history] == [1, 2] and history[0] == first[0]
  assert (out / "epoch_1.pth").exists()


def test_with_ema_the_checkpoints_hold_the_moving_average_and_a_resume_takes_a_new_lr(drives: Path, tmp_path):
  seg = str(sorted(d for d in drives.iterdir() if d.is_dir())[0])
  out = tmp_path / "e"
  assert dualpilot("train", seg, "--out", str(out), "--epochs", "1", "--ema", "0.9", *SMALL).returncode == 0
  p = dualpilot("train", seg, "--out", str(out), "--epochs", "2", "--resume", "--ema", "0.9", *SMALL, "--lr", "5e-4")
  assert p.returncode == 0, p.stderr
  assert [h["lr"] for h in json.loads((out / "train.json").read_text())["history"]] == [2e-3, 5e-4]  # a resume takes the lr asked
  state = torch.load(out / "resume.pth", weights_only=False)
  saved = torch.load(out / "epoch_1.pth")
  key = "backbone.stages.0.0.weight"
  assert torch.equal(saved["net." + key], state["ema"]["module." + key])
  assert not torch.equal(saved["net." + key], state["net"][key])  # not the last step's weights
  assert int(state["ema"]["n_averaged"]) == state["steps"]  # every step averaged in, before and after the resume


def test_two_ddp_workers_train_and_rank_zero_writes_the_checkpoint(drives: Path, tmp_path):
  segs = [str(d) for d in sorted(d for d in drives.iterdir() if d.is_dir())[:2]]
  out = tmp_path / "ddp"
  p = dualpilot("train", *segs, "--out", str(out), "--epochs", "1", "--workers", "2", *SMALL, "--batch-size", "1", timeout=300)
  assert p.returncode == 0, p.stderr
  r = json.loads((out / "train.json").read_text())
  assert r["world_size"] == 2 and np.isfinite(r["history"][0]["loss"])
  assert r["history"][0]["samples"] >= 2 * 19  # a drive's window (19-20 labelled frames) on each rank
  assert (out / "epoch_0.pth").exists()


@pytest.mark.parametrize("bad", ["no_poses", "short_video", "too_short"])
def test_bad_training_input_gets_one_line(drives: Path, tmp_path, bad: str):
  import shutil
  src = sorted(d for d in drives.iterdir() if d.is_dir())[0]
  seg = tmp_path / "seg"
  shutil.copytree(src, seg)
  if bad == "no_poses":
    (seg / "global_pose" / "frame_positions").unlink()
  elif bad == "short_video":
    data = (seg / "video.hevc").read_bytes()
    (seg / "video.hevc").write_bytes(data[: len(data) // 3])
  else:
    p = dualpilot("synth-drives", str(tmp_path / "short"), "--count", "1", "--seconds", "4", "--quiet")
    assert p.returncode == 0, p.stderr
    seg = tmp_path / "short" / "drive-00000"
  p = dualpilot("train", str(seg), "--out", str(tmp_path / "o"), *SMALL)
  assert p.returncode == 1
  lines = p.stderr.strip().splitlines()
  assert len(lines) == 1 and lines[0].startswith("train: ") and "Traceback" not in p.stderr, p.stderr
  expected = {"no_poses": ["frame_positions"], "short_video": ["shorter than its poses", "needs every frame"],
              "too_short": ["10 s"]}[bad]
  assert any(e in lines[0] for e in expected), lines[0]


def test_train_without_torch_says_how_to_install_it(tmp_path):
  code = ("import sys; sys.modules['torch'] = None\n"
          "from tools.cli import main\n"
          f"sys.exit(main(['train', {str(tmp_path)!r}, '--out', {str(tmp_path / 'o')!r}]))")
  p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
  assert p.returncode == 1
  assert p.stderr.strip() == "train: needs PyTorch (not installed): pip install -e '.[models]'"
