"""The report's statistics and the paper's metrics on hand-built cases whose answers are written out:
percentiles of a known sequence, each latency hop through the log's own links, range buckets and
AP thresholds with points exactly on the bounds."""
import numpy as np
import pytest

from common.constants import T_IDXS_F64 as T_IDXS
from msgs.messaging import new_message
from tools.lib.latency import (
  BLOCKED,
  DROPPED,
  NO_BUS,
  NO_SENDCAN,
  NOT_ECHOED,
  NOT_MERGED,
  SENT_NOTHING,
  SUPERSEDED,
  frame_latencies,
  pct,
)
from tools.lib.metrics import comfort, imitation, imitation_paper, plan_distance

MS = 1_000_000


def test_pct_of_one_to_a_hundred():
  assert pct(range(1, 101)) == {"n": 100, "p50": 50.5, "p90": pytest.approx(90.1), "p99": pytest.approx(99.01),
                                "max": 100.0}
  assert pct([]) is None
  assert pct(iter([3.0])) == {"n": 1, "p50": 3.0, "p90": 3.0, "p99": 3.0, "max": 3.0}


def _event(service: str, mono: int, size: int | None = None):
  ev = new_message(service, size)
  ev.logMonoTime = mono
  return ev


def _sendcan(t: float, frames: tuple = ()):
  e = _event("sendcan", int(t * MS), len(frames))
  for f, (address, dat, bus) in zip(e.sendcan, frames, strict=True):
    f.address, f.dat, f.src = address, dat, bus
  return e


def _log() -> dict[str, list]:
  """Frame 1 (EOF at 1000 ms) through every hop; frame 2's step was refused by the panda; frame 3's
  step's sendcan is not in the log (the next sendcan is the next step's); frame 4's step published none;
  frame 5's step sent no frames; frame 6's plan was superseded before a step; frame 9 was never
  announced."""
  ev: dict[str, list] = {k: [] for k in ("modelV2Supercombo", "deepdivePlan", "modelV2", "controlsTrace", "sendcan", "can",
                                     "canRecvTimes")}
  for service, frame, t, exec_s in (("modelV2Supercombo", 1, 1010, 0.006), ("deepdivePlan", 1, 1015, 0.009),
                                    ("modelV2Supercombo", 2, 1061, 0.006), ("modelV2Supercombo", 9, 1070, 0.006)):
    e = _event(service, t * MS)
    getattr(e, service).frameId, getattr(e, service).modelExecutionTime = frame, exec_s
    ev[service].append(e)
  for frame, t in ((9, 1016), (1, 1020), (2, 1070), (3, 1150), (4, 1260), (5, 1310), (6, 1400)):
    e = _event("modelV2", t * MS)
    e.modelV2.frameId = frame
    ev["modelV2"].append(e)
  for model_t, t, sendcan_t in ((1016, 1017, 0), (1020, 1025, 1026), (1020, 1035, 0), (1070, 1080, 1084),
                                (1150, 1200, 1199), (1150, 1204, 1205), (1260, 1300, 0), (1310, 1320, 1321)):
    e = _event("controlsTrace", t * MS)  # the step's carControl time; the third acts on the same plan again
    e.controlsTrace.modelMonoTime, e.controlsTrace.sendcanMonoTime = model_t * MS, sendcan_t * MS
    ev["controlsTrace"].append(e)
  ev["sendcan"] += [_sendcan(1026, ((0x2E4, b"\x01", 0),)), _sendcan(1084, ((0x2E4, b"\x02", 0),)), _sendcan(1205),
                    _sendcan(1321)]
  # an echo of an earlier step's frame, the car's own frame, an echo of another frame after the
  # sendcan, this step's echo; frame 2's step refused (192 + bus)
  returns = ((0x2E4, b"\x00", 128, 1025.5), (0x2E4, b"\x01", 0, 1026.5), (0x343, b"\x01", 128, 1026.8),
             (0x2E4, b"\x01", 128, 1027.0), (0x2E4, b"\x02", 192, 1084.5))
  can, times = _event("can", 1090 * MS, len(returns)), _event("canRecvTimes", 1090 * MS)
  for f, (address, dat, src, _) in zip(can.can, returns, strict=True):
    f.address, f.dat, f.src = address, dat, src
  times.canRecvTimes.recvMonoTime = [int(t * MS) for *_, t in returns]
  ev["can"].append(can)
  ev["canRecvTimes"].append(times)
  return ev


EOF_NS = {k: t * MS for k, t in ((1, 1000), (2, 1050), (3, 1100), (4, 1250), (5, 1300), (6, 1390))}


def test_each_hop_is_matched_through_the_logs_links():
  lat = frame_latencies(_log(), EOF_NS)
  assert lat.hops["modelV2Supercombo"] == [10.0, 11.0] and lat.hops["deepdivePlan"] == [15.0]
  assert lat.hops["modelV2"] == [20.0, 20.0, 50.0, 10.0, 10.0, 10.0]
  assert lat.hops["carControl"] == [25.0, 30.0, 100.0, 50.0, 20.0]  # the first carControl naming each modelV2
  assert lat.hops["sendcan"] == [26.0, 34.0, 21.0]  # the one its step's trace names, not the next step's
  assert lat.hops["canBus"] == [27.0]  # the echo of its own frame: not an earlier one, not another frame's
  assert lat.overhead == [pytest.approx(27.0 - 9.0)]  # minus the slower model's execution (float32)
  # where it went: EOF -> OP-Deepdive's output (the later) minus 9 ms, its output -> merged, -> sendcan, -> bus
  assert {k: [pytest.approx(x) for x in v] for k, v in lat.stages.items()} == {
    "models": [15.0 - 9.0], "planmerger": [5.0], "controlsd": [6.0], "pandad": [1.0]}
  assert sum(v[0] for v in lat.stages.values()) == pytest.approx(lat.overhead[0])
  assert lat.missing["modelV2Supercombo"][DROPPED] == 4 and lat.missing["deepdivePlan"][DROPPED] == 5
  assert lat.missing["modelV2"][NOT_MERGED] == 0
  assert lat.missing["carControl"] == {SUPERSEDED: 1}
  assert lat.missing["sendcan"] == {NO_SENDCAN: 2}
  assert lat.missing["canBus"] == {BLOCKED: 1, SENT_NOTHING: 1}


def test_an_echo_outside_the_window_or_before_the_sendcan_is_not_its_frame():
  ev = _log()
  ev["canRecvTimes"][0].canRecvTimes.recvMonoTime[3] = 1126 * MS  # 100 ms after its sendcan
  assert frame_latencies(ev, EOF_NS).hops["canBus"] == []
  ev["canRecvTimes"][0].canRecvTimes.recvMonoTime[3] = 1025 * MS  # before it: another step's
  lat = frame_latencies(ev, EOF_NS)
  assert lat.hops["canBus"] == [] and lat.missing["canBus"][NOT_ECHOED] == 1


def test_a_run_without_a_bus_says_so():
  ev = _log()
  ev["can"], ev["canRecvTimes"] = [], []
  assert frame_latencies(ev, EOF_NS).missing["canBus"] == {NO_BUS: 3}


def test_a_step_whose_frame_never_came_back_is_not_echoed_even_with_nothing_refused():
  ev = _log()
  can, times = ev["can"][0], ev["canRecvTimes"][0]
  keep = [i for i, f in enumerate(can.can) if f.src < 192]  # the run's only refusal taken out
  ev["can"], ev["canRecvTimes"] = [_event("can", can.logMonoTime, len(keep))], [_event("canRecvTimes", times.logMonoTime)]
  for f, i in zip(ev["can"][0].can, keep, strict=True):
    f.address, f.dat, f.src = can.can[i].address, can.can[i].dat, can.can[i].src
  ev["canRecvTimes"][0].canRecvTimes.recvMonoTime = [times.canRecvTimes.recvMonoTime[i] for i in keep]
  assert frame_latencies(ev, EOF_NS).missing["canBus"] == {NOT_ECHOED: 1, SENT_NOTHING: 1}


def test_a_sendcan_reaches_the_bus_with_the_first_of_its_frames_back_not_the_last():
  ev = _log()
  ev["sendcan"][0] = _sendcan(1026, ((0x2E4, b"\x01", 0), (0x343, b"\x05", 0)))
  # the first frame's echo at 1027.0, the second's at 1029.0
  add, add_t = _event("can", 1095 * MS, 1), _event("canRecvTimes", 1095 * MS)
  add.can[0].address, add.can[0].dat, add.can[0].src = 0x343, b"\x05", 128
  add_t.canRecvTimes.recvMonoTime = [1029 * MS]
  ev["can"].append(add)
  ev["canRecvTimes"].append(add_t)
  assert frame_latencies(ev, EOF_NS).hops["canBus"] == [27.0]


def test_a_can_event_whose_times_the_log_lost_is_left_out():
  ev = _log()
  ev["can"].append(_event("can", 1500 * MS, 2))  # the log ended before its canRecvTimes
  assert frame_latencies(ev, EOF_NS).hops["canBus"] == [27.0]


def test_a_merged_frame_whose_model_outputs_the_log_lost_puts_its_time_in_the_models_stage():
  ev = _log()
  ev["modelV2Supercombo"], ev["deepdivePlan"] = ev["modelV2Supercombo"][1:], []  # frame 1's outputs lost
  lat = frame_latencies(ev, EOF_NS)
  assert lat.stages == {"models": [20.0], "planmerger": [0.0], "controlsd": [6.0], "pandad": [1.0]}


def test_a_frame_that_was_never_merged_is_counted():
  lat = frame_latencies(_log(), {**EOF_NS, 7: 1450 * MS})
  assert lat.missing["modelV2"] == {NOT_MERGED: 1}


def _truth() -> np.ndarray:
  """One frame, 33 points at x = 0, 5, ..., 160 m: on every bucket bound."""
  x = 5.0 * np.arange(33)
  return np.stack([x, 0 * x, 0 * x], 1)[None]


def test_points_on_a_bound_fall_in_the_upper_bucket():
  r = imitation(_truth(), _truth())
  assert {k: v["n"] for k, v in r.items()} == {"0-10": 2, "10-20": 2, "20-30": 2, "30-50": 4, "50+": 23}
  paper = imitation_paper(_truth(), _truth())
  assert list(paper) == ["0-10", "10-20", "20-30", "30-50", "50+"] and all(v["frames"] == 1 for v in paper.values())


def test_errors_exactly_on_an_ap_threshold_count_within_it():
  """Lateral errors of 0.5, 1, 2 and 2.5 m in turn: AP@d counts those <= d (the repo's: < d)."""
  truth = _truth()
  plan = truth.copy()
  plan[0, :, 1] = np.resize([0.5, 1.0, 2.0, 2.5], 33)
  r = imitation(plan, truth)["30-50"]  # x = 30, 35, 40, 45: errors 0.5, 1, 2, 2.5
  assert (r["ap@0.5"], r["ap@1"], r["ap@2"]) == (0.25, 0.5, 0.75)
  assert r["de"] == pytest.approx(1.5) and r["de_y"] == pytest.approx(1.5) and r["de_x"] == 0.0
  paper = imitation_paper(plan, truth)["30-50"]
  assert (paper["ap@0.5"], paper["ap@1"], paper["ap@2"]) == (0.0, 0.25, 0.5)
  assert paper["de"] == pytest.approx(1.5) and paper["de_y"] == pytest.approx(1.5) and paper["de_x"] == 0.0


def test_longitudinal_and_lateral_errors_are_kept_apart():
  truth = _truth()
  r = imitation(truth + np.array([3.0, 4.0, 0.0]), truth)["0-10"]
  assert (r["de"], r["de_x"], r["de_y"]) == pytest.approx((5.0, 3.0, 4.0))
  p = imitation_paper(truth + np.array([3.0, 4.0, 0.0]), truth)["0-10"]
  assert (p["de"], p["de_x"], p["de_y"]) == pytest.approx((5.0, 3.0, 4.0))


def test_a_range_without_points_is_none_not_zero():
  slow = np.stack([1.0 * T_IDXS, 0 * T_IDXS, 0 * T_IDXS], 1)[None]  # reaches 10 m at 10 s exactly
  r = imitation(slow, slow)
  assert r["10-20"]["n"] == 1 and r["20-30"] == {"n": 0, "de": None, "de_x": None, "de_y": None, "ap@0.5": None,
                                                 "ap@1": None, "ap@2": None}
  assert imitation_paper(slow, slow)["50+"] == {"frames": 0, "de": None, "de_x": None, "de_y": None, "ap@0.5": None,
                                                "ap@1": None, "ap@2": None}


def test_ranges_after_an_empty_one_are_still_measured():
  x = np.array([1.0] * 3 + [60.0] * 30)  # points at 1 m and 60 m only
  truth = np.stack([x, 0 * x, 0 * x], 1)[None]
  r = imitation(truth, truth)
  assert (r["0-10"]["n"], r["10-20"]["n"], r["50+"]["n"]) == (3, 0, 30) and r["50+"]["de"] == 0.0
  assert imitation_paper(truth, truth)["50+"]["frames"] == 1


def test_comfort_of_a_cubic_has_the_jerk_it_was_built_with():
  """Jerk 3 m/s^3 throughout; second-order differences on the plan's uneven time points are exact
  up to quadratics, so a cubic's jerk comes out within 10%."""
  pts = np.stack([10 * T_IDXS + 0.5 * T_IDXS**3, 0 * T_IDXS, 0 * T_IDXS], 1)
  c = comfort(np.stack([pts, pts]))
  assert c["jerk_mean"] == pytest.approx(3.0, rel=0.1) and c["jerk_max"] == pytest.approx(3.0, rel=0.1)
  assert c["lat_accel_max"] == pytest.approx(0.0, abs=1e-9)
  assert comfort(np.zeros((0, 33, 3))) == {"jerk_mean": None, "jerk_max": None, "lat_accel_mean": None,
                                           "lat_accel_max": None}


def test_plan_distance_at_the_plan_points_nearest_each_horizon():
  """The distance grows as the plan index (k metres at T_IDXS[k]): 1 s is index 10, 2 s 14,
  5 s 23 and 10 s 32."""
  a = np.zeros((2, 33, 3))
  b = a.copy()
  b[:, :, 1] = np.arange(33)
  assert plan_distance(a, b) == {"mean": 16.0, "at_1s": 10.0, "at_2s": 14.0, "at_5s": 23.0, "at_10s": 32.0}
  assert plan_distance(np.zeros((0, 33, 3)), np.zeros((0, 33, 3))) == {"mean": None}


def test_alerts_and_engagement_are_counted_over_the_drive_and_apart_before_and_after_it():
  from tools.report import alert_counts, engaged_share
  events: dict[str, list] = {"controlsTrace": [], "selfdriveState": []}
  for t, alerts, enabled in ((1, ["canError"], False), (5, ["planStale"], False), (6, [], True), (9, [], True),
                             (12, ["canError", "planStale"], False)):
    trace, state = new_message("controlsTrace"), new_message("selfdriveState")
    trace.logMonoTime = state.logMonoTime = t
    trace.controlsTrace.alerts = alerts
    state.selfdriveState.enabled = enabled
    events["controlsTrace"].append(trace)
    events["selfdriveState"].append(state)
  counts = alert_counts(events, 5, 10)  # the drive's first frame at 5, its last at 10
  assert counts == {"drive": {"planStale": 1}, "before": {"canError": 1}, "after": {"canError": 1, "planStale": 1}}
  assert engaged_share(events, 5, 10) == pytest.approx(2 / 3)


def _process_stats(t_s: float, cpu: dict[str, float]):
  ev = _event("processStats", int(t_s * 1e9))
  procs = ev.processStats.init("processes", len(cpu))
  for p, (name, seconds) in zip(procs, cpu.items(), strict=True):
    p.name, p.cpuSeconds = name, seconds
  return ev


def test_cpu_counts_only_while_the_drive_plays_and_the_stack_is_all_but_the_models():
  from collections import defaultdict

  from tools.report import process_stats, stack_cpu
  events = defaultdict(list)
  # loading took 5 s of controlsd's CPU and 9 s of the model's before the drive (10 s to 20 s)
  events["processStats"] = [_process_stats(t, {"controlsd": c, "modeld_deepdive": m, "camerad": k})
                            for t, c, m, k in ((1.0, 5.0, 9.0, 0.5), (10.5, 5.1, 9.4, 0.6), (19.5, 7.1, 13.9, 1.5),
                                               (21.0, 7.5, 14.0, 1.6))]
  procs = process_stats(events, int(10e9), int(20e9))
  assert procs["controlsd"].cpu_percent == pytest.approx(100 * 2.0 / 9.0)
  assert procs["modeld_deepdive"].cpu_percent == pytest.approx(100 * 4.5 / 9.0)
  assert stack_cpu(procs) == pytest.approx(100 * (2.0 + 0.9) / 9.0)
  # a drive with fewer than two samples in it (lockstep: the drive's own clock): the run's first to last
  lockstep = process_stats(events, 0, int(3e9))
  assert lockstep["controlsd"].cpu_percent == pytest.approx(100 * 2.5 / 20.0)
  # one sample in all: it, over the drive's length
  single = process_stats({**events, "processStats": events["processStats"][-1:]}, int(10e9), int(12e9))
  assert single["controlsd"].cpu_percent == pytest.approx(100 * 7.5 / 2.0)
  assert stack_cpu({}) is None


def test_the_stand_in_note_names_the_model_that_ran_stand_in_weights():
  import dataclasses
  from collections import defaultdict

  from tools.lib.run_report import Report
  from tools.report import model_stats, stand_in_note
  events = defaultdict(list)
  for service, stand_in in (("supercomboRun", True), ("deepdivePlan", False)):
    ev = new_message(service)
    getattr(ev, service).standIn = stand_in
    events[service].append(ev)
  events["modelV2Supercombo"].append(new_message("modelV2Supercombo"))
  models, any_stand_in = model_stats(events, {0: 0})
  assert any_stand_in and models["supercombo"].stand_in and not models["deepdive"].stand_in
  note = stand_in_note(Report(run="r", duration_s=1.0, frames=1, stand_in_weights=True, models=models))
  assert "for supercombo" in note and "deepdive" not in note and "its plans" in note
  both_models = {**models, "deepdive": dataclasses.replace(models["deepdive"], stand_in=True)}
  both = stand_in_note(Report(run="r", duration_s=1.0, frames=1, stand_in_weights=True, models=both_models))
  assert "for supercombo and deepdive" in both and "their plans" in both
