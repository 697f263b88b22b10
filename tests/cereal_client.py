"""openpilot's side of the wire, with cereal's own schema (the PyPI package openpilot-logging), in a
process of its own: cereal's car.capnp has the same file id as opendbc's, and capnp aborts a
process that loads both.

  python -m tests.cereal_client can OUT FRAMES_JSON    an rlog of CAN interleaved with other services
  python -m tests.cereal_client filled OUT SERVICES    an rlog of one filled event per service; prints them
  python -m tests.cereal_client route OUT SPEC_JSON    a route segment's rlog, as a device logs one
  python -m tests.cereal_client read FILE...           openpilot's LogReader on a log; prints its events
  python -m tests.cereal_client find DATA_DIR NAME     openpilot's Route(NAME, data_dir=DATA_DIR); prints
                                                       its log and camera paths as one JSON object

Printed events are JSON lines `[which, valid, payload as a dict or a list of them]` (bytes as hex).
"""
import json
import sys

import capnp
from openpilot_logging.cereal import log
from openpilot_logging.logreader import LogReader
from openpilot_logging.route import Route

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


def write_route(out: str, spec: dict) -> None:
  """An rlog interleaved as a device logs it: initData and carParams first, then by time the CAN
  in 10 ms batches each with openpilot's carState, and for each camera frame its roadCameraState, roadEncodeIdx and openpilot's
  modelV2 (the plan `spec["plan_y"]` m to the side); liveCalibration at 4 Hz. SPEC_JSON names a
  file: frame_times and CAN [(t, address, hex, bus)] on the drive's clock (s), fingerprint, rpy,
  and qcamera (index the frames as qcamera.ts's, qRoadEncodeIdx, instead of fcamera.hevc's)."""
  t0 = spec["frame_times"][0] - 100.0  # the drive's clock minus 100 s: logMonoTime
  ns = lambda t: int((t - t0) * 1e9)  # noqa: E731
  timed = []
  init = log.Event.new_message(logMonoTime=ns(spec["frame_times"][0] - 1.0), valid=True)
  init.init("initData").dongleId = "0123456789abcdef"
  cp = log.Event.new_message(logMonoTime=ns(spec["frame_times"][0] - 0.9), valid=True)
  if spec.get("fingerprint"):
    cp.init("carParams").carFingerprint = spec["fingerprint"]
    timed.append(cp)
  timed.insert(0, init)
  batch: list = []
  for t, address, dat, bus in spec["can"]:
    if batch and t >= batch[0][0] + 0.01:
      timed.append(_can_event(batch, ns(batch[-1][0])))
      cs = log.Event.new_message(logMonoTime=ns(batch[-1][0]) + 500_000, valid=True)
      cs.init("carState").vEgo = -1.0  # openpilot's own carState: a replay must not take it for its own
      timed.append(cs)
      batch = []
    batch.append((t, address, dat, bus))
  if batch:
    timed.append(_can_event(batch, ns(batch[-1][0])))
  for k, t in enumerate(spec["frame_times"]):
    fid, sof = 1000 + k, ns(t)
    cam = log.Event.new_message(logMonoTime=sof + 2_000_000, valid=True)
    cam.init("roadCameraState").frameId, cam.roadCameraState.timestampSof = fid, sof
    enc = log.Event.new_message(logMonoTime=sof + 3_000_000, valid=True)
    e = enc.init("qRoadEncodeIdx" if spec.get("qcamera") else "roadEncodeIdx")
    e.frameId, e.segmentId, e.encodeId, e.timestampSof, e.timestampEof = fid, k, k, sof, sof + 1_000_000
    e.type = "qcameraH264" if spec.get("qcamera") else "fullHEVC"
    md = log.Event.new_message(logMonoTime=sof + 40_000_000, valid=True)
    m = md.init("modelV2")
    m.frameId = fid
    pos = m.init("position")
    pos.x, pos.y, pos.z = [float(i) for i in range(33)], [spec["plan_y"]] * 33, [0.0] * 33
    timed += [cam, enc, md]
    if k % 5 == 0:
      cal = log.Event.new_message(logMonoTime=sof + 1_000_000, valid=True)
      cal.init("liveCalibration").rpyCalib, cal.liveCalibration.calStatus = spec["rpy"], "calibrated"
      timed.append(cal)
  timed.sort(key=lambda e: e.logMonoTime)
  with open(out, "wb") as fh:
    fh.write(b"".join(e.to_bytes() for e in timed))


def _can_event(frames: list, mono: int):
  e = log.Event.new_message(logMonoTime=mono, valid=True)
  for f, (_, address, dat, bus) in zip(e.init("can", len(frames)), frames, strict=True):
    f.address, f.dat, f.src = address, bytes.fromhex(dat), bus
  return e


def main(argv: list[str]) -> None:
  if argv[0] == "can":
    write_can(argv[1], json.loads(argv[2]))
  elif argv[0] == "route":
    with open(argv[2]) as f:
      write_route(argv[1], json.load(f))
  elif argv[0] == "filled":
    write_filled(argv[1], json.loads(argv[2]))
  elif argv[0] == "find":
    route = Route(argv[2], data_dir=argv[1])
    print(json.dumps({"logs": route.log_paths(), "cameras": route.camera_paths()}))
  else:
    for event in LogReader(argv[1:]):
      print(dump(event))


if __name__ == "__main__":
  main(sys.argv[1:])
