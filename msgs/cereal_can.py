"""cereal's CAN lists (the `can` and `sendcan` events' List(CanData)) as the (address, data, bus)
frames every layer handles. The fields are read with pycapnp's `_get_by_field` (see
msgs.messaging), their schema fields resolved once: three times faster than by name, which
counts at 100 events a second of some 16 frames each."""
from __future__ import annotations

import functools
from typing import Any

from common.can import Frame
from msgs.schema import log


@functools.cache
def _fields() -> tuple[Any, Any, Any]:
  fields = log.CanData.schema.fields
  return fields["address"], fields["dat"], fields["src"]


def can_frames(frames: Any) -> list[Frame]:
  """A validated List(CanData) -> [(address, data, bus)], `src` as the bus."""
  address, dat, src = _fields()
  return [(f._get_by_field(address), bytes(f._get_by_field(dat)), f._get_by_field(src)) for f in frames]
