"""Which frames the models run when they cannot keep up: the paired schedule's logic on a fake
clock, then the whole stack with models slower than the camera (a device budget)."""
import dataclasses
import itertools
import os
from pathlib import Path

import pytest

from msgs.logreader import read_log
from runtime.lib.frame_schedule import PairedOffer
from runtime.lib.modeld_loop import accelerated
from runtime.manager import Manager
from runtime.process_config import MODELS as MODEL_DAEMONS
from runtime.process_config import PROCS, RunConfig
from tests.test_run import make_config
from tools.report import analyse, compare_rows

MS = 1_000_000
MODELS = ["modelV2Supercombo", "deepdivePlan"]


def test_the_first_frame_is_offered_at_once_and_a_busy_pair_holds_the_newest():
  s = PairedOffer(MODELS)
  assert s.captured(0, "f0", 0) == "f0"
  assert s.captured(1, "f1", 50 * MS) is None       # both still on frame 0
  assert s.captured(2, "f2", 100 * MS) is None
  assert s.answer("deepdivePlan", 0, 110 * MS) is None  # one of the two is free: not yet
  assert s.answer("modelV2Supercombo", 0, 120 * MS) == "f2"  # the newest, frame 1 is skipped by both
  assert s.captured(3, "f3", 150 * MS) is None


def test_answers_that_come_together_offer_the_pending_frame_once():
  s = PairedOffer(MODELS)
  s.captured(0, "f0", 0)
  assert s.captured(1, "f1", 50 * MS) is None
  assert s.answers([(MODELS[0], 0)], 60 * MS) is None
  assert s.answers([(MODELS[1], 0), (MODELS[0], 1)], 70 * MS) == "f1"
  assert s.answers([], 80 * MS) is None  # offered once


def test_a_free_pair_takes_the_next_frame_when_it_comes():
  s = PairedOffer(MODELS)
  s.captured(0, "f0", 0)
  for m in MODELS:
    assert s.answer(m, 0, 20 * MS) is None  # nothing new to offer
  assert s.offer(30 * MS) is None
  assert s.captured(1, "f1", 50 * MS) == "f1"


def test_a_model_that_never_answers_does_not_hold_the_other_back():
  s = PairedOffer(MODELS, timeout_ns=500 * MS)
  s.captured(0, "f0", 0)
  s.answer("deepdivePlan", 0, 30 * MS)
  assert s.captured(9, "f9", 450 * MS) is None
  assert s.offer(499 * MS) is None
  assert s.offer(501 * MS) == "f9"
  assert s.captured(10, "f10", 550 * MS) is None  # OP-Deepdive is busy with frame 9 ...
  assert s.answer("deepdivePlan", 9, 560 * MS) == "f10"  # ... and once it answers, the silent one is not waited for
  assert s.answer("modelV2Supercombo", 3, 570 * MS) is None  # it is back (restarted): waited for again
  assert s.captured(11, "f11", 600 * MS) is None


def test_a_model_that_answers_again_after_timing_out_is_paired_again():
  s = PairedOffer(MODELS, timeout_ns=500 * MS)
  s.captured(0, "f0", 0)
  s.answer("deepdivePlan", 0, 30 * MS)
  assert s.offer(501 * MS) is None and s.captured(1, "f1", 510 * MS) == "f1"  # Supercombo timed out
  assert s.answer("modelV2Supercombo", 1, 520 * MS) is None  # restarted, it answers the frame offered
  assert s.captured(2, "f2", 530 * MS) is None  # OP-Deepdive is still on frame 1
  assert s.answer("deepdivePlan", 1, 540 * MS) == "f2"
  assert s.captured(3, "f3", 550 * MS) is None
  assert s.answer("deepdivePlan", 2, 560 * MS) is None  # Supercombo is waited for again: no frame without its pair
  assert s.answer("modelV2Supercombo", 2, 570 * MS) == "f3"


def simulate(paired: bool, exec_ms: dict[str, int], seconds: float = 30.0) -> float:
  """A 20 Hz camera and two models of fixed execution times, on a 1 ms clock: the fraction of
  Supercombo's frames OP-Deepdive also ran (what the merger can pair)."""
  s = PairedOffer(MODELS)
  busy_until = dict.fromkeys(MODELS, -1)
  running: dict[str, int] = {}
  ran: dict[str, set] = {m: set() for m in MODELS}
  offered = None  # the newest frame offered to the models
  for t in range(int(seconds * 1000)):
    now = t * MS
    for m in MODELS:
      if m in running and t >= busy_until[m]:
        fid = running.pop(m)
        ran[m].add(fid)
        if paired and (o := s.answer(m, fid, now)) is not None:
          offered = o
    if t % 50 == 0:
      fid = t // 50
      if not paired:
        offered = fid
      elif (o := s.captured(fid, fid, now)) is not None:
        offered = o
    for m in MODELS:  # a free model takes the newest frame offered, once
      if m not in running and offered is not None and offered not in ran[m]:
        running[m], busy_until[m] = offered, t + exec_ms[m]
  done = {f for f in ran["modelV2Supercombo"] if f < seconds * 20 - 5}  # the last frames may still be running
  return len(done & ran["deepdivePlan"]) / len(done)


def test_paired_frames_stay_same_frame_where_each_taking_its_newest_does_not():
  """Models of 70 and 85 ms (each alone would drop 30-40% of a 20 Hz camera's frames): paired,
  every frame Supercombo runs OP-Deepdive runs too; each taking its own newest, 59% here."""
  exec_ms = {"modelV2Supercombo": 70, "deepdivePlan": 85}
  assert simulate(True, exec_ms) == 1.0
  assert simulate(False, exec_ms) < 0.7


def test_a_device_budget_the_dual_model_cannot_meet(tmp_path, synth_drive_10s, tiny_models):
  """Real daemons, models padded to 120 ms on a 20 Hz camera (echo-cheap models that wait out the
  budget: artificial execution times): each drops over half the frames, the drops raise
  modeldLagging, and paired, both models run the same frames. (At ~30% drops, openpilot's 10 s
  drop filter crosses modeldLagging's 20% only near the end of a 10 s drive: the pure schedule
  test above checks pairing there.)"""
  cfg = make_config(synth_drive_10s, tmp_path / "run", tiny_models, can_mode="log", budget_by="wait",
                    model_ms={"supercombo": 120.0, "deepdive": 120.0})
  assert Manager(cfg, quiet=True).run() == 0
  r = analyse(cfg.out)
  assert r.schedule == "paired"
  for m in r.models.values():
    assert m.budget_ms == pytest.approx(120.0) and m.execution_ms.p50 >= 120.0
    assert 45 <= m.dropped_pct <= 75, m
  assert r.merge.same_frame_fraction >= 0.9, r.merge
  assert "modeldLagging" in r.alerts, r.alerts


def stalled_frames(run_dir: Path, period_ns: int) -> set[int]:
  """The frames a realtime paired run skipped because the machine stalled, not the schedule.
  A frame captured after offered frame `o` can only be skipped when a model answered `o` more
  than a period after its offer (the pending frame is always the newest), or when camerad was
  late by over half a period and announced frames back to back. A loaded CI runner does both."""
  captured, offered, answered = {}, {}, {}
  for e in read_log(run_dir):
    kind = e.which()
    if kind == "roadCameraState":
      captured[e.roadCameraState.frameId] = e.logMonoTime - e.roadCameraState.timestampSof
    elif kind == "roadCameraBuffer":
      offered[e.roadCameraBuffer.frameId] = e.logMonoTime
    elif kind in MODELS:
      fid = getattr(e, kind).frameId
      answered[fid] = max(answered.get(fid, 0), e.logMonoTime)
  stalled: set[int] = set()
  order = sorted(offered)
  for o, nxt in itertools.pairwise(order):
    skipped = set(range(o + 1, nxt))
    slow_answer = answered.get(o, offered[o] + period_ns + 1) - offered[o] > period_ns
    late_camera = any(captured.get(f, 0) > period_ns // 2 for f in range(o + 1, nxt + 1))
    if skipped and (slow_answer or late_camera):
      stalled |= skipped
  return stalled


def test_a_budget_the_dual_model_meets_drops_nothing(tmp_path, synth_drive_10s, tiny_models):
  """Each model its own budget (as a --device profile gives), both met: nothing dropped but
  what the machine's own stalls skipped (each one shown to be a stall)."""
  budgets = {"supercombo": 30.0, "deepdive": 20.0}
  cfg = make_config(synth_drive_10s, tmp_path / "run", tiny_models, can_mode="log", budget_by="wait", model_ms=budgets)
  policy = {}

  def scheduling(manager: Manager) -> None:
    for name in ("modeld_supercombo", "modeld_deepdive"):
      policy[name] = os.sched_getscheduler(manager.process(name).proc.pid)
  assert Manager(cfg, quiet=True).run(on_ready=scheduling) == 0
  if os.geteuid() == 0:  # the tiny models' CPU work is small beside the budget: realtime as openpilot's modeld
    assert policy == {"modeld_supercombo": os.SCHED_FIFO, "modeld_deepdive": os.SCHED_FIFO}
  r = analyse(cfg.out)
  stalled = stalled_frames(cfg.out, 50 * MS)
  for name, m in r.models.items():
    assert m.budget_ms == pytest.approx(budgets[name]) and m.execution_ms.p50 >= budgets[name], m
    done = set(getattr(r.timeline, name))
    assert set(r.timeline.eof) - done <= stalled, (m, sorted(stalled))
  assert r.merge.same_frame_fraction == 1.0 and "modeldLagging" not in r.alerts
  assert r.device is None  # budgets given by hand, not a device profile: `compare` says so
  rows = {label: (x, y) for label, x, y in compare_rows(r, dataclasses.replace(r, device="rk3588-npu"))}
  dropped = f"{r.models['deepdive'].dropped_pct:.2f}%"
  assert rows["device"] == ("—", "rk3588-npu") and rows["deepdive frames dropped"] == (dropped, dropped)


def test_a_device_profile_gives_each_model_its_published_time():
  from tools.lib.devices import PROFILES
  from tools.run import set_budget
  cfg = RunConfig(drive=Path(), out=Path())
  set_budget(cfg, 0.0, "eon-2020-03", None)
  assert cfg.device == "eon-2020-03" and cfg.budget_by == "wait"
  assert cfg.model_ms == PROFILES["eon-2020-03"].model_ms == {"supercombo": 50.0, "deepdive": 50.0}
  deepdive = [a for a in PROCS if a.name == "modeld_deepdive"][0]
  assert deepdive.args(cfg)[4:8] == ["--model-ms", "50.0", "--budget-by", "wait"]
  set_budget(cfg, 70.0, None, None)  # --model-ms: the same for both, by CPU quota
  assert (cfg.device, cfg.model_ms, cfg.budget_by) == ("", {"supercombo": 70.0, "deepdive": 70.0}, "quota")
  # a budget waited out stands for an accelerator only when the CPU work is small beside it
  assert accelerated(1.0, 40.0) and not accelerated(34.7, 40.0) and not accelerated(10.0, 40.0)
  for p in PROFILES.values():  # each one says where its figure was published
    assert p.source.startswith("https://") and set(p.model_ms) == set(MODEL_DAEMONS)
