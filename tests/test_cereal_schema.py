"""dualpilot's schema is cereal's on the wire: every field we declare sits in the same slot, with
the same type and default, as in cereal's log.capnp / car.capnp (openpilot-logging 0.1.5) and in
opendbc's car.capnp. Cereal's and opendbc's schemas share a file id and cannot be loaded in one
process, so each is dumped by tests/schema_slots.py in a process of its own."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from msgs.schema import car, log
from tests import schema_slots

RENAMED = {("Actuators", "torque"): "steer"}  # opendbc's name; cereal 0.1.5 still says steer
OURS = schema_slots.dump({"Event": log.Event.schema, "CarState": car.CarState.schema,
                          "CarControl": car.CarControl.schema, "CarParams": car.CarParams.schema})


def _theirs(which: str) -> dict:
  out = subprocess.run([sys.executable, "-m", "tests.schema_slots", which], capture_output=True, text=True, check=True)
  return json.loads(out.stdout)


@pytest.fixture(scope="module")
def cereal() -> dict:
  return _theirs("cereal")


def _placeholder(name: str) -> bool:
  return name.endswith(("Unused", "DEPRECATED"))


def compare(ours: dict, theirs: dict, our_id: str, their_id: str, path: str, problems: list[str], seen: set,
            names: bool = True) -> None:
  if (our_id, their_id) in seen:
    return
  seen.add((our_id, their_id))
  a, b = ours["structs"][our_id], theirs["structs"][their_id]
  if a["discCount"] and (a["discOffset"], a["discCount"] > b["discCount"]) != (b["discOffset"], False):
    problems.append(f"{path}: union tag at {a['discOffset']} ({a['discCount']} members), cereal's at {b['discOffset']}")
  for key, f in a["fields"].items():
    where = f"{path}.{f['name']}"
    g = b["fields"].get(key)
    if g is None:
      problems.append(f"{where} (@{key}): no such field in cereal")
      continue
    if f["disc"] != g["disc"]:
      problems.append(f"{where}: union member {f['disc']}, cereal's {g['disc']}")
    if g["name"].startswith("customReserved"):  # ours fills a fork's slot: it must be a pointer there
      if f["section"] != "pointer":
        problems.append(f"{where}: custom slot holds {f['type']}")
      continue
    if names and not _placeholder(f["name"]) and RENAMED.get((a["name"].split(".")[-1], f["name"]), f["name"]) != g["name"]:
      problems.append(f"{where}: cereal calls @{key} {g['name']}")
    if f["section"] == "group":
      compare(ours, theirs, f["struct"], g["struct"], where, problems, seen, names)
      continue
    if f.get("type") == "anyPointer":
      if g["section"] != "pointer":
        problems.append(f"{where}: cereal's @{key} is {g['type']}, not a pointer")
      continue
    # a placeholder only has to fill the slot; a field we use must be cereal's exactly
    for prop in ("section", "offset", "bits") if _placeholder(f["name"]) else ("section", "type", "offset", "bits", "default"):
      if f[prop] != g[prop]:
        problems.append(f"{where}: {prop} {f[prop]!r}, cereal's {g[prop]!r}")
    for name, value in f.get("enumerants", {}).items():
      if name in g["enumerants"] and g["enumerants"][name] != value:
        problems.append(f"{where}: enumerant {name} = {value}, cereal's {g['enumerants'][name]}")
    if f["struct"] is not None:
      compare(ours, theirs, f["struct"], g["struct"], where, problems, seen, names)


def _problems(theirs: dict, roots: list[str], names: bool = True) -> list[str]:
  problems: list[str] = []
  for root in roots:
    compare(OURS, theirs, OURS["roots"][root], theirs["roots"][root], root, problems, set(), names)
  return problems


def test_every_slot_is_cerealS(cereal):
  assert _problems(cereal, ["Event", "CarState", "CarControl", "CarParams"]) == []


def test_car_structs_are_opendbcS():
  """Layout only: opendbc renames and deprecates fields cereal 0.1.5 still names (gas, steer)."""
  assert _problems(_theirs("opendbc"), ["CarState", "CarControl", "CarParams"], names=False) == []


def test_the_comparison_sees_a_moved_field(cereal):
  """The comparison itself can fail: a field one slot off, and a service under the wrong ordinal."""
  moved = json.loads(json.dumps(OURS))
  event = moved["structs"][moved["roots"]["Event"]]
  event["fields"]["67"]["offset"] = 81
  frame = moved["structs"][event["fields"]["2"]["struct"]]
  frame["fields"]["8"]["name"] = "timestampEof"
  problems: list[str] = []
  compare(moved, cereal, moved["roots"]["Event"], cereal["roots"]["Event"], "Event", problems, set())
  assert sorted(problems) == ["Event.roadCameraState.timestampEof: cereal calls @8 timestampSof",
                             "Event.valid: offset 81, cereal's 80"]


def test_shared_services_sit_at_cerealS_ordinals():
  """The issue's list, literally: what openpilot's tools look for, and where."""
  fields = OURS["structs"][OURS["roots"]["Event"]]["fields"]
  names = {f["name"]: int(k) for k, f in fields.items()}
  assert {s: names[s] for s in ("roadCameraState", "can", "controlsState", "sendcan", "liveCalibration", "carState",
                                "carControl", "cameraOdometry", "modelV2", "managerState", "pandaStates")} == {
    "roadCameraState": 2, "can": 5, "controlsState": 7, "sendcan": 17, "liveCalibration": 19, "carState": 22,
    "carControl": 23, "cameraOdometry": 63, "modelV2": 75, "managerState": 78, "pandaStates": 81}
  assert names["valid"] == 67
  assert all(107 <= names[s] <= 116 or 136 <= names[s] <= 145
             for s in ("modelV2Supercombo", "deepdivePlan", "cameraReplayState", "roadCameraBuffer", "planProvenance"))
