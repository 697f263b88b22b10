"""openpilot's side of the wire, with cereal's own schema (the PyPI package openpilot-logging), in a
process of its own: cereal's car.capnp has the same file id as opendbc's, and capnp aborts a
process that loads both.

  python -m tests.cereal_client can OUT FRAMES_JSON    an rlog of CAN interleaved with other services
  python -m tests.cereal_client filled OUT SERVICES    an rlog of one filled event per service; prints them
  python -m tests.cereal_client read FILE...           openpilot's LogReader on a log; prints its events

Printed events are JSON lines `[which, valid, payload as a dict or a list of them]` (bytes as hex).
"""
import json
import sys

import capnp
from openpilot_logging.cereal import log
from openpilot_logging.logreader import LogReader

from tests.schema_fill import fill


def plain(value):
  if isinstance(value, dict):
    return {k: plain(v) for k, v in value.items()}
  if isinstance(value, list):
    return [plain(v) for v in value]
  return value.hex() if isinstance(value, bytes) else value


def dump(event) -> str:
  which = event.which()
  payload = getattr(event, which)
  is_list = isinstance(payload, (capnp.lib.capnp._DynamicListReader, capnp.lib.capnp._DynamicListBuilder))
  body = [plain(p.to_dict()) for p in payload] if is_list else plain(payload.to_dict())
  return json.dumps([which, event.valid, body])


def write_can(out: str, frames: list) -> None:
  events = [log.Event.new_message(logMonoTime=int(99e9), valid=True, initData={"kernelVersion": "x"})]
  cp = log.Event.new_message(logMonoTime=int(99.5e9), valid=True)
  cp.init("carParams").carFingerprint = "TOYOTA_RAV4"
  events.append(cp)
  for k, (t, address, dat, bus) in enumerate(frames):
    mono = int((100 + t) * 1e9)
    e = log.Event.new_message(logMonoTime=mono, valid=True)
    f = e.init("can", 1)[0]
    f.address, f.dat, f.src = address, bytes.fromhex(dat), bus
    other = log.Event.new_message(logMonoTime=mono + 1, valid=True)
    other.init(("roadEncodeIdx", "liveCalibration", "carState", "modelV2")[k % 4])
    events += [e, other]
  with open(out, "wb") as fh:
    fh.write(b"".join(e.to_bytes() for e in events))


def write_filled(out: str, services: list[str]) -> None:
  events = []
  for k, service in enumerate(services):
    e = log.Event.new_message(logMonoTime=1_000_000_000 + k, valid=k % 3 != 1)
    is_list = log.Event.schema.fields[service].proto.slot.type.which() == "list"
    payload = e.init(service, 2) if is_list else e.init(service)
    for item in payload if is_list else [payload]:
      fill(item)
    events.append(e)
  with open(out, "wb") as fh:
    fh.write(b"".join(e.to_bytes() for e in events))
  for e in events:
    print(dump(e))


def main(argv: list[str]) -> None:
  if argv[0] == "can":
    write_can(argv[1], json.loads(argv[2]))
  elif argv[0] == "filled":
    write_filled(argv[1], json.loads(argv[2]))
  else:
    for event in LogReader(argv[1:]):
      print(dump(event))


if __name__ == "__main__":
  main(sys.argv[1:])
