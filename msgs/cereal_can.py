"""cereal's CAN lists (the `can` and `sendcan` events' List(CanData)) as the CanFrames every
layer handles, and back. The fields are read with pycapnp's `_get_by_field` (see
msgs.messaging), their schema fields resolved once: three times faster than by name, which
counts at 100 events a second of some 16 frames each."""
from __future__ import annotations

import functools
from typing import Any

from common.can import CanFrame
from msgs.schema import log


@functools.cache
def _fields() -> tuple[Any, Any, Any]:
  fields = log.CanData.schema.fields
  return fields["address"], fields["dat"], fields["src"]


def can_frames(frames: Any, t_ns: int = 0) -> list[CanFrame]:
  """A validated List(CanData) -> CanFrames, `src` as the bus, each at `t_ns` (its event's time)."""
  address, dat, src = _fields()
  return [CanFrame(f._get_by_field(address), bytes(f._get_by_field(dat)), f._get_by_field(src), t_ns) for f in frames]


def fill_can(out: Any, frames: list[CanFrame]) -> None:
  """Fill a List(CanData) initialised to len(frames) with them (their times are the event's)."""
  for c, f in zip(out, frames, strict=True):
    c.address, c.dat, c.src = f.address, f.dat, f.bus
