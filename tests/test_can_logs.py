"""can-replay's readers on each log format, written by the formats' own writers: openpilot rlogs
through opendbc's schema (zstd and bz2), candump -L and asc through python-can."""
import bz2
import os

import can
import capnp
import pytest
import zstandard
from opendbc.car.common.basedir import BASEDIR

from common.comma2k19 import DriveError
from tools.lib.can_logs import read_can_log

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
  got = [(round(r.t - 100, 3), r.address, r.data, r.bus) for r in read_can_log(path)]
  assert got == FRAMES


@pytest.mark.parametrize("suffix", [".log", ".asc"])
def test_python_can_formats(tmp_path, suffix):
  path = tmp_path / f"drive{suffix}"
  with can.Logger(str(path)) as writer:
    for t, a, d, b in FRAMES:
      writer.on_message_received(can.Message(timestamp=1000 + t, arbitration_id=a, data=d, is_extended_id=False,
                                             channel=f"can{b}" if suffix == ".log" else b))
  got = [(a, d, b) for r in read_can_log(path) for a, d, b in [(r.address, r.data, r.bus)]]
  assert got == [(a, d, b) for _, a, d, b in FRAMES]
  times = [r.t for r in read_can_log(path)]
  assert times[-1] - times[0] == pytest.approx(0.02, abs=1e-3)


def test_unknown_format_is_one_clear_error(tmp_path):
  path = tmp_path / "drive.xyz"
  path.write_text("?")
  with pytest.raises(DriveError, match="unknown CAN log format"):
    list(read_can_log(path))
