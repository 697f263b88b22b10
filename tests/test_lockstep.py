"""Lockstep on the drive's clock alone: the same drive gives the same log, event for event, apart
from the fields that measure wall-clock cost (msgs/services.py `timing`), however fast each
process ran; controlsd steps once per 10 ms of drive time."""
from __future__ import annotations

import contextlib
import json
import os
import signal
import threading
import time

from common.comma2k19 import Segment
from msgs.logreader import read_log
from runtime.manager import Manager
from tests.test_graph import NO_CALIBRATION, assert_the_log_holds_the_graph
from tests.test_run import make_config
from tools.eval import evaluate
from tools.lib.logdiff import diff_logs
from tools.run import choose_can


def lockstep_run(drive, out, models, slow: str | None = None, can: str = "auto", netns: str | None = None, **kw):
  cfg = make_config(drive, out, models, lockstep=True, **kw)
  choose_can(cfg, can, True)
  manager = Manager(cfg, netns=netns, quiet=True)
  stop = threading.Event()

  def slow_down() -> None:  # the process really runs slower: stopped 0.2 s out of every 0.5 s
    while not stop.wait(0.3):
      m = manager.process(slow)
      if m is not None and m.running:
        with contextlib.suppress(ProcessLookupError):  # the run may end meanwhile
          os.kill(m.proc.pid, signal.SIGSTOP)
          time.sleep(0.2)
          os.kill(m.proc.pid, signal.SIGCONT)

  def on_ready(_):
    if slow:
      threading.Thread(target=slow_down, daemon=True).start()

  try:
    assert manager.run(on_ready=on_ready) == 0
  finally:
    stop.set()
  return cfg


def test_two_lockstep_runs_give_the_same_log_however_slow_a_model(tmp_path, synth_drive_10s, tiny_models):
  a = lockstep_run(synth_drive_10s, tmp_path / "a", tiny_models)
  b = lockstep_run(synth_drive_10s, tmp_path / "b", tiny_models, slow="modeld_deepdive")
  assert diff_logs(a.out, b.out) == []
  ea, eb = (evaluate(run.out, synth_drive_10s) | {"run": None} for run in (a, b))  # what eval --json prints
  assert json.dumps(ea) == json.dumps(eb)
  events = list(read_log(a.out))
  assert_the_log_holds_the_graph(a, events, quiet=NO_CALIBRATION)
  steps = sum(1 for e in events if e.which() == "carState")
  times = Segment(synth_drive_10s).frame_times
  assert steps == sum(1 for e in events if e.which() == "can")  # one step per 10 ms of CAN
  assert abs(steps - round(100 * (times[200] - times[0]))) <= 1  # ... of the drive's 10 s


def test_the_comparison_names_what_differs(tmp_path):
  """The comparison can fail, and says where: one field of one event, one event missing; a
  timing field alone is no difference."""
  from msgs.messaging import new_message
  from runtime.loggerd import Logger

  def log(path, speeds, exec_time=0.01, drop_last=False):
    logger = Logger(path, 60.0)
    for k, v in enumerate(speeds):
      m = new_message("carState")
      m.logMonoTime, m.carState.vEgo = k, v
      logger.write("carState", m.to_bytes())
    for k in range(2 if drop_last else 3):
      m = new_message("modelV2Supercombo")
      m.logMonoTime, m.modelV2Supercombo.frameId, m.modelV2Supercombo.modelExecutionTime = k, k, exec_time
      logger.write("modelV2Supercombo", m.to_bytes())
    logger.close()
    return path

  a = log(tmp_path / "a", [1.0, 2.0, 3.0])
  assert diff_logs(a, log(tmp_path / "b", [1.0, 2.0, 3.0], exec_time=0.5)) == []
  assert diff_logs(a, log(tmp_path / "c", [1.0, 2.5, 3.0], drop_last=True)) == [
    "carState #1.carState.vEgo: 2.0 != 2.5", "modelV2Supercombo: 3 events, 2 events"]


def commands_on_the_bus(events: list, car: str = "TOYOTA_RAV4") -> list[tuple[int, bytes, int]]:
  """What the panda firmware, called directly, lets out of a lockstep log: each `can` through the
  RX hook at its drive time, then that step's heartbeat and sendcan (the firmware's 1 Hz tick on
  the drive's clock), in the log's order."""
  from car.interface import CarInterface
  from car.panda_safety import PandaSafety
  cfg = CarInterface(car).CP.safetyConfigs[0]
  safety = PandaSafety(cfg.safetyModel.raw, cfg.safetyParam)
  cans = [e for e in events if e.which() == "can"]
  beats = [e for e in events if e.which() == "carControl"]
  sends = [e for e in events if e.which() == "sendcan"]
  out, next_tick = [], cans[0].logMonoTime + 1_000_000_000
  for ev in cans:
    t = ev.logMonoTime
    for f in ev.can:
      safety.set_timer(t / 1e9)
      safety.rx(f.address, bytes(f.dat), f.src)
    while t >= next_tick:
      safety.set_timer(t / 1e9)
      safety.tick_1hz()
      next_tick += 1_000_000_000
    safety.set_timer(t / 1e9)
    while beats and beats[0].logMonoTime <= t:
      safety.heartbeat(beats.pop(0).carControl.enabled)
      safety.restore_mode()
    while sends and sends[0].logMonoTime <= t:
      out += [(f.address, bytes(f.dat), f.src) for f in sends.pop(0).sendcan if safety.tx(f.address, bytes(f.dat), f.src)]
  return out


def test_lockstep_with_a_bus_puts_the_firmwares_verdicts_on_it_the_same_every_time(tmp_path, synth_drive_10s,
                                                                                   tiny_models, netns):
  """Lockstep with a CAN bus (udp_multicast here; socketcan:vcan0 in tests/test_vcan.py): the CAN
  comes from the log on the drive's clock and pandad puts the commands through the firmware's
  safety onto the bus. An independent listener sees exactly what the firmware lets out of the
  log's inputs, and two runs give the same log, pandaStates included."""
  from tests.test_pandad import listener as bus_listener
  runs = []
  for name in ("a", "b"):
    seen = tmp_path / f"bus-{name}.jsonl"
    listener = bus_listener(netns, 300, seen)
    try:
      runs.append(lockstep_run(synth_drive_10s, tmp_path / name, tiny_models, can="udp_multicast:239.74.163.2",
                               netns=netns, engage=True))
    finally:
      listener.terminate()
      listener.wait(10)
    assert runs[-1].can_mode == "log_tx"
    events = list(read_log(runs[-1].out))
    assert_the_log_holds_the_graph(runs[-1], events, quiet=NO_CALIBRATION)
    on_bus = [(a, bytes.fromhex(d), int(ch)) for a, d, ch, _ in map(json.loads, seen.read_text().splitlines())]
    expected = commands_on_the_bus(events)
    assert on_bus == expected
    allowed = {a for a, _, _ in expected}
    assert 0x2E4 in allowed and len(expected) < sum(len(e.sendcan) for e in events if e.which() == "sendcan")
    states = [e.pandaStates[0] for e in events if e.which() == "pandaStates"]
    assert str(states[0].safetyModel) == "toyota" and not states[0].controlsAllowed and states[-1].controlsAllowed
  assert diff_logs(runs[0].out, runs[1].out) == []
