"""Fill every field of a Cap'n Proto builder with distinct values, walking the schema."""
from __future__ import annotations

import itertools
from typing import Any

_counter = itertools.count(1)

_PRIMS = {
  "bool": lambda: next(_counter) % 2 == 0,
  "int8": lambda: next(_counter) % 100, "int16": lambda: next(_counter) % 1000,
  "int32": lambda: next(_counter), "int64": lambda: next(_counter),
  "uint8": lambda: next(_counter) % 200, "uint16": lambda: next(_counter) % 60000,
  "uint32": lambda: next(_counter), "uint64": lambda: next(_counter) * 10**9,
  "float32": lambda: next(_counter) + 0.5, "float64": lambda: next(_counter) + 0.25,
  "text": lambda: f"t{next(_counter)}", "data": lambda: bytes([next(_counter) % 256]) * 3,
}


def _value(type_: Any) -> Any:
  which = type_.which()
  if which in _PRIMS:
    return _PRIMS[which]()
  if which == "enum":
    return 0
  raise TypeError(which)


def fill(builder: Any) -> None:
  """Every field but placeholders: deprecated ones, the slots dualpilot declares only to keep
  cereal's layout (`*Unused`, AnyPointer), and groups (cereal's hold only those)."""
  schema = builder.schema
  names = [n for n in schema.non_union_fields
           if schema.fields[n].proto.which() == "slot" and not n.endswith(("Unused", "DEPRECATED"))]
  for name in names + list(schema.union_fields[:1]):
    type_ = schema.fields[name].proto.slot.type
    if type_.which() != "anyPointer":
      _fill_field(builder, name, type_)


def _fill_field(builder: Any, name: str, type_: Any) -> None:
  which = type_.which()
  if which == "struct":
    fill(builder.init(name))
  elif which == "list":
    elem = type_.list.elementType
    if elem.which() in ("enum", "list", "anyPointer"):  # only cereal's deprecated fields are lists of these
      return
    lst = builder.init(name, 2)
    for i in range(2):
      if elem.which() == "struct":
        fill(lst[i])
      else:
        lst[i] = _value(elem)
  elif which == "enum":
    setattr(builder, name, type_.enum and 1)
  else:
    setattr(builder, name, _value(type_))
