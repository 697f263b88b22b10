"""Writes an rlog as openpilot does, with cereal's own schema (shipped in the PyPI package
openpilot-logging): `python -m tests.cereal_rlog OUT FRAMES_JSON`. A process of its own: cereal's
car.capnp has the same file id as opendbc's, and capnp aborts a process that loads both."""
import json
import sys

from openpilot_logging.cereal import log


def main(out: str, frames: list) -> None:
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


if __name__ == "__main__":
  main(sys.argv[1], json.loads(sys.argv[2]))
