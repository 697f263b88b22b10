"""argparse value types that refuse nonsense in argparse's own one-line error."""
from __future__ import annotations

import argparse
import math
from pathlib import Path

from common.paths import run_of_segment


def _number(kind, test, what: str):
  def parse(text: str):
    try:
      value = kind(text)
    except ValueError:
      raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(value) and test(value)):
      raise argparse.ArgumentTypeError(f"{text!r}: must be {what}")
    return value
  return parse


positive_float = _number(float, lambda v: v > 0, "greater than 0")
non_negative_float = _number(float, lambda v: v >= 0, "0 or more")
positive_int = _number(int, lambda v: v > 0, "a whole number greater than 0")
unit_fraction = _number(float, lambda v: 0 <= v < 1, "0 or more and below 1")


def run_folder(text: str) -> Path:
  """A run's folder. Given one of its route's segment folders (what openpilot's tools show), the
  run folder that holds it; any other path as it is (an openpilot route's segment, a log file)."""
  p = Path(text)
  return (p.is_dir() and run_of_segment(p)) or p
