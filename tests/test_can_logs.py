"""can-replay's readers on each log format, written by the formats' own writers: openpilot rlogs
through opendbc's schema (zstd and bz2), candump -L and asc through python-can."""
import bz2
import json
import os
import subprocess
import sys
import tempfile

import can
import capnp
import pytest
import zstandard
from opendbc.car.common.basedir import BASEDIR

from common.comma2k19 import DriveError
from msgs.can_logs import read_can_log
from tests.conftest import REPO

FRAMES = [(0.00, 0x2E4, b"\x01\x02\x03\x04\x05", 0), (0.01, 0x1D2, bytes(8), 0), (0.01, 0x25, b"\xff" * 8, 1),
          (0.02, 0x2E4, b"\x05\x04\x03\x02\x01", 128)]


def _rlog_bytes():
  log = capnp.load(os.path.join(BASEDIR, "rlog.capnp"))
  out = b""
  for t, a, d, b in FRAMES:
    e = log.Event.new_message(logMonoTime=int((100 + t) * 1e9))
    f = e.init("can", 1)[0]
    f.address, f.dat, f.src = a, d, b
    out += e.to_bytes()
  return out


@pytest.mark.parametrize("name, pack", [("rlog.zst", lambda b: zstandard.ZstdCompressor().compress(b)),
                                        ("rlog.bz2", bz2.compress)])
def test_openpilot_rlogs(tmp_path, name, pack):
  path = tmp_path / name
  path.write_bytes(pack(_rlog_bytes()))
  got = [(round(r.t_ns / 1e9 - 100, 3), r.address, r.dat, r.bus) for r in read_can_log(path)]
  assert got == FRAMES


def _cereal_rlog_bytes() -> bytes:
  """An rlog as openpilot writes it, by cereal's own schema: initData, carParams, then the CAN
  interleaved with roadEncodeIdx, liveCalibration, carState and modelV2 (tests/cereal_client.py)."""
  pytest.importorskip("openpilot_logging", reason="openpilot-logging (a test dependency) is missing")
  with tempfile.TemporaryDirectory() as d:
    out = os.path.join(d, "rlog")
    frames = json.dumps([(t, a, dat.hex(), b) for t, a, dat, b in FRAMES])
    subprocess.run([sys.executable, "-m", "tests.cereal_client", "can", out, frames], cwd=REPO, check=True)
    with open(out, "rb") as f:
      return f.read()


def test_a_real_rlog_of_any_content_gives_its_can_and_skips_the_rest(tmp_path):
  path = tmp_path / "rlog.zst"
  path.write_bytes(zstandard.ZstdCompressor().compress(_cereal_rlog_bytes()))
  got = [(round(r.t_ns / 1e9 - 100, 3), r.address, r.dat, r.bus) for r in read_can_log(path)]
  assert got == FRAMES
  raw = tmp_path / "rlog"  # uncompressed, as in older routes
  raw.write_bytes(_cereal_rlog_bytes())
  assert [(r.address, r.bus) for r in read_can_log(raw)] == [(a, b) for _, a, _, b in FRAMES]


def test_a_route_folder_and_a_dualpilot_segment_file_are_told_apart_by_content(tmp_path):
  from msgs.can_logs import detect_format
  route = tmp_path / "2024-01-01--00-00-00--3"
  route.mkdir()
  (route / "rlog.zst").write_bytes(zstandard.ZstdCompressor().compress(_cereal_rlog_bytes()))
  assert detect_format(route) == "openpilot-route"
  assert [r.address for r in read_can_log(route)] == [a for _, a, _, _ in FRAMES]
  from msgs.messaging import new_message
  from runtime.loggerd import Logger
  logger = Logger(tmp_path / "run", 60.0)
  (tmp_path / "run" / "run.json").write_text("{}")
  for t, a, d, b in FRAMES:
    m = new_message("can", 1)
    m.logMonoTime = int((100 + t) * 1e9)
    m.can[0].address, m.can[0].dat, m.can[0].src = a, d, b
    logger.write("can", m.to_bytes())
    logger.write("carState", new_message("carState").to_bytes())
  logger.close()
  segment = logger.path
  assert detect_format(tmp_path / "run") == "dualpilot" and detect_format(segment) == "dualpilot-segment"
  for path in (tmp_path / "run", segment):  # a segment passed directly gave 0 frames, silently
    assert [(round(r.t_ns / 1e9 - 100, 3), r.address, r.dat, r.bus) for r in read_can_log(path)] == FRAMES


@pytest.mark.parametrize("suffix", [".log", ".asc"])
def test_python_can_formats(tmp_path, suffix):
  path = tmp_path / f"drive{suffix}"
  with can.Logger(str(path)) as writer:
    for t, a, d, b in FRAMES:
      writer.on_message_received(can.Message(timestamp=1000 + t, arbitration_id=a, data=d, is_extended_id=False,
                                             channel=f"can{b}" if suffix == ".log" else b))
  got = [(a, d, b) for r in read_can_log(path) for a, d, b in [(r.address, r.dat, r.bus)]]
  assert got == [(a, d, b) for _, a, d, b in FRAMES]
  times = [r.t_ns / 1e9 for r in read_can_log(path)]
  assert times[-1] - times[0] == pytest.approx(0.02, abs=1e-3)


def test_unknown_format_is_one_clear_error(tmp_path):
  path = tmp_path / "drive.xyz"
  path.write_text("?")
  with pytest.raises(DriveError, match="unknown CAN log format"):
    list(read_can_log(path))
