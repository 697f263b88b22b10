"""The slot layout of Cap'n Proto structs as plain data, so that schemas which cannot share a process
(cereal's car.capnp and opendbc's have one file id) can be compared: `python -m tests.schema_slots
cereal|opendbc` prints cereal's (openpilot-logging) or opendbc's layout as JSON.

A field is where it lives on the wire: its section (data or pointer), its bit offset and width,
its type and default, its union discriminant value, and for struct-typed fields the layout of
that struct. Groups are keyed by their lowest member ordinal (their names are not on the wire).
"""
from __future__ import annotations

import json
import sys
from typing import Any

WIDTH = {"void": 0, "bool": 1, "int8": 8, "uint8": 8, "int16": 16, "uint16": 16, "enum": 16,
         "int32": 32, "uint32": 32, "float32": 32, "int64": 64, "uint64": 64, "float64": 64}


def _nested_schema(field: Any) -> Any | None:
  """The struct schema a field leads to: its group, its struct, or its list's struct element."""
  proto = field.proto
  if proto.which() == "group":
    return field.schema
  t = proto.slot.type
  if t.which() == "struct":
    return field.schema
  if t.which() == "list" and t.list.elementType.which() == "struct":
    return field.schema.elementType
  return None


def _field(field: Any, structs: dict) -> tuple[str, dict]:
  proto = field.proto
  entry: dict[str, Any] = {"name": proto.name, "disc": proto.discriminantValue}
  nested = _nested_schema(field)
  if proto.which() == "group":
    key = f"group@{min(f.ordinal.explicit for f in nested.node.struct.fields)}"
    entry.update(section="group")
  else:
    slot, kind = proto.slot, proto.slot.type.which()
    key = str(proto.ordinal.explicit)
    width = WIDTH.get(kind)
    if kind == "list":
      kind = f"list({slot.type.list.elementType.which()})"
    elif kind == "enum":
      entry["enumerants"] = dict(field.schema.enumerants)
    default = slot.defaultValue
    entry.update(section="data" if width is not None else "pointer", type=kind,
                 bits=width, offset=slot.offset * width if width else slot.offset,
                 default=repr(getattr(default, default.which())) if width else None)
  entry["struct"] = layout(nested, structs) if nested is not None else None
  return key, entry


def layout(schema: Any, structs: dict | None = None) -> str:
  """Fill `structs` (id -> layout) from `schema` down; returns the schema's id."""
  structs = {} if structs is None else structs
  sid = str(schema.node.id)
  if sid in structs:
    return sid
  st = schema.node.struct
  structs[sid] = {"name": schema.node.displayName.split(":")[-1], "dataWords": st.dataWordCount,
                  "pointers": st.pointerCount, "discOffset": st.discriminantOffset,
                  "discCount": st.discriminantCount, "fields": {}}
  for f in schema.fields.values():
    key, entry = _field(f, structs)
    structs[sid]["fields"][key] = entry
  return sid


def dump(roots: dict[str, Any]) -> dict:
  structs: dict = {}
  return {"roots": {name: layout(s, structs) for name, s in roots.items()}, "structs": structs}


def main(which: str) -> None:
  if which == "cereal":
    from openpilot_logging.cereal import car, log
    roots = {"Event": log.Event.schema}
  else:
    from opendbc.car.structs import car
    roots = {}
  roots.update(CarState=car.CarState.schema, CarControl=car.CarControl.schema, CarParams=car.CarParams.schema)
  json.dump(dump(roots), sys.stdout)


if __name__ == "__main__":
  main(sys.argv[1])
