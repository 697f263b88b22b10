"""A short seeded fuzz campaign (tools/bench/fuzz.py): each reader of outside input, fed random and
mutated inputs by hypothesis, raises nothing but its one-line error. The long campaign's counts
are in docs/reliability.md."""
import pytest

from tools.bench.fuzz import TARGETS, campaign


@pytest.mark.parametrize("target", sorted(TARGETS))
def test_fuzzed_input_gets_only_its_one_line_error(target):
  outcome = campaign(target, examples=40, seed=1)
  assert outcome.failures == [] and outcome.inputs >= 40


def test_the_campaign_finds_a_reader_that_crashes(monkeypatch):
  import tools.bench.fuzz as fuzz

  def fragile(case) -> None:
    if len(case[0]) > 3:
      raise KeyError("a crash")
  monkeypatch.setitem(fuzz.TARGETS, "bus_message", (fuzz.BUS, fragile))
  outcome = campaign("bus_message", examples=100, seed=1)
  assert len(outcome.failures) == 1 and "KeyError" in outcome.failures[0]
