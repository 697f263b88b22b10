"""The service graph (runtime/graph.py) is the one copy: the process table, the drive processes'
waits, process replay and the architecture doc agree with it, and a run's log holds what it
declares and nothing else."""
from __future__ import annotations

import argparse
import dataclasses
import itertools
from pathlib import Path

import pytest

from msgs.services import SERVICES
from runtime import graph
from runtime.process_config import MODELS, PROCS, ProcessConfig, RunConfig, drive_readers, graph_table, model_outputs, published
from tools.replay import PROCESSES

REPO = Path(__file__).resolve().parents[1]
NO_CALIBRATION = frozenset({"liveCalibration"})  # a comma2k19 drive logs none: camerad has none to replay


def configs():
  """Every combination of the settings that change a process's ports. A bus is `bus` live and
  `log_tx` in lockstep (tools.run.choose_can)."""
  for lockstep, mode, can_mode, schedule, oracle in itertools.product(
      (False, True), ("dual", "supercombo"), ("none", "log", "bus"), ("paper", "paired"), ([], list(MODELS))):
    can_mode = "log_tx" if lockstep and can_mode == "bus" else can_mode
    yield RunConfig(Path(), Path(), mode=mode, lockstep=lockstep, can_mode=can_mode, schedule=schedule, oracle=oracle)


def declared_outputs(cfg: RunConfig, table: list[ProcessConfig] = PROCS) -> dict[str, str]:
  """Each service the run's processes declare they publish, with its publisher."""
  out = {s: "manager" for s in graph.manager().outputs}
  for pc in table:
    if pc.enabled(cfg):
      for s in pc.ports(cfg).outputs:
        assert s not in out, f"{s} is declared by {out[s]} and {pc.name}"
        out[s] = pc.name
  return out


def assert_the_log_holds_the_graph(cfg: RunConfig, events: list, table: list[ProcessConfig] = PROCS,
                                   quiet: frozenset[str] = frozenset()) -> None:
  """Every service in the log was declared by the one process that publishes it, and every
  declared output that is logged came, except `quiet` ones that this drive gives nothing to say."""
  declared = declared_outputs(cfg, table)
  logged = {e.which() for e in events}
  assert logged - declared.keys() == set(), "published but declared by no process"
  missing = {s: declared[s] for s in declared.keys() - logged - quiet if SERVICES[s].logged}
  assert missing == {}, "declared but never published"


@pytest.mark.parametrize("cfg", list(configs()), ids=lambda c: f"{'lockstep' if c.lockstep else 'live'}-{c.mode}-"
                         f"{c.can_mode}-{c.schedule}{'-oracle' if c.oracle else ''}")
def test_every_service_has_one_publisher_and_each_liveness_service_is_in_the_graph(cfg):
  """A process is judged by one of its outputs, while a service of the run keeps coming. For the
  models that is the frames' announcement, not their own input: the paired schedule stops
  offering frames to a model that hangs, but camerad announces every frame."""
  publishers = declared_outputs(cfg)  # asserts one publisher each
  for pc in PROCS:
    if pc.enabled(cfg):
      ports = pc.ports(cfg)
      assert all(s in SERVICES for s in (*ports.inputs, *ports.outputs)), pc.name
      assert pc.publishes is None or pc.publishes in ports.outputs, pc.name
      assert pc.fed_by is None or pc.fed_by in publishers, pc.name


def test_a_drive_process_waits_for_every_reader_of_each_output_the_manager_included():
  cfg = RunConfig(Path(), Path(), lockstep=True, can_mode="log")
  counts = graph.readers_arg(drive_readers(cfg, graph.camerad(True).outputs))
  # the models and loggerd read the frames; controlsd (lockstep), loggerd and the manager the announcements
  assert counts == {"roadCameraBuffer": 3, "roadCameraState": 3, "cameraReplayState": 1, "liveCalibration": 3, "can": 2}
  supercombo = dataclasses.replace(cfg, mode="supercombo")
  assert graph.readers_arg(drive_readers(supercombo, ("roadCameraBuffer",))) == {"roadCameraBuffer": 2}
  assert model_outputs(supercombo) == ("modelV2Supercombo",)


def test_loggerd_subscribes_to_what_the_run_publishes_and_nothing_else():
  """A subscription to a service nobody publishes costs a failed connect every 10 ms."""
  live = RunConfig(Path(), Path(), can_mode="bus")
  live.published = published(live, PROCS)
  reads = next(pc for pc in PROCS if pc.name == "loggerd").ports(live).inputs
  assert "can" in reads and "managerState" in reads and "pandaStep" not in reads and "simState" not in reads
  assert set(reads) == set(declared_outputs(live)) & set(graph.LOGGED)
  assert "--services" in next(pc for pc in PROCS if pc.name == "loggerd").args(live)


def test_readers_refuse_what_is_not_a_service_count():
  assert graph.readers_arg("can=2,roadCameraBuffer=0") == {"can": 2, "roadCameraBuffer": 0}
  for bad in ("nosuchService=1", "can=two", "can"):
    with pytest.raises(argparse.ArgumentTypeError, match="SERVICE=COUNT"):
      graph.readers_arg(bad)


def test_process_replay_feeds_and_compares_the_lockstep_ports():
  lockstep = RunConfig(Path(), Path(), lockstep=True, can_mode="log")
  for name, spec in PROCESSES.items():
    ports = next(pc for pc in PROCS if pc.name == name).ports(lockstep)
    assert (set(spec.inputs), set(spec.outputs)) == (set(ports.inputs), set(ports.outputs)), name
    assert spec.answered_by in spec.outputs and spec.step in spec.inputs, name


def test_the_architecture_doc_shows_the_table_as_it_is():
  doc = (REPO / "docs" / "architecture.md").read_text()
  assert graph_table() in doc, "docs/architecture.md: paste `python -m runtime.process_config`'s table"
