"""CAN on a real SocketCAN kernel (vcan0 and vcan1), checked by can-utils' own candump: run inside
the VM by tests/test_vm.py (tools/vm.py), which boots a kernel with SocketCAN; skipped, saying
so, on a kernel without it (these machines' own)."""
import contextlib
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time

import can
import pytest

from car.bus import vcan0_exists
from common.comma2k19 import Segment
from msgs.can_logs import read_can_log
from msgs.logreader import read_log
from msgs.messaging import PubMaster, drain_sock, new_message, sub_sock
from tests.conftest import REPO
from tests.test_can_logs import FRAMES, _rlog_bytes
from tests.test_pandad import lka, sendcan_msg
from tools.report import analyse

pytestmark = pytest.mark.skipif(not vcan0_exists() or shutil.which("candump") is None,
                                reason="no SocketCAN vcan0 (or can-utils) here: tests/test_vm.py runs these in a VM")
MARKER = 0x7FF  # a frame nobody else sends: candump is listening once it shows
SLOW = "15" if os.environ.get("DUALPILOT_IN_VM") else "1"  # Python runs ~15 times slower under TCG here


class Candump:
  """can-utils' candump -L on the given interfaces, started and proven listening."""

  def __init__(self, *ifaces: str):
    self.p = subprocess.Popen(["stdbuf", "-oL", "candump", "-L", *ifaces], stdout=subprocess.PIPE, text=True)
    self.lines: list[str] = []
    self.reader = threading.Thread(target=lambda: self.lines.extend(line.strip() for line in self.p.stdout), daemon=True)
    self.reader.start()
    bus = can.Bus(interface="socketcan", channel=ifaces[0])
    deadline = time.monotonic() + 30
    try:
      while not any(f"{MARKER:03X}#" in line for line in list(self.lines)):
        assert time.monotonic() < deadline, "candump never showed the marker"
        bus.send(can.Message(arbitration_id=MARKER, data=b"\x01", is_extended_id=False))
        time.sleep(0.2)
    finally:
      bus.shutdown()

  def frames(self, quiet: float = 2.0, limit: float = 30.0) -> list[tuple[str, int, bytes]]:
    """(interface, address, data) of everything but the markers, in arrival order: read until
    candump has printed nothing for `quiet` seconds (it lags under emulation)."""
    end = time.monotonic() + limit
    while time.monotonic() < end:
      before = len(self.lines)
      time.sleep(quiet)
      if len(self.lines) == before:
        break
    self.p.terminate()
    self.p.wait(10)
    self.reader.join(5)
    out = []
    for line in self.lines:
      _, iface, frame = line.split()
      addr, data = frame.split("#", 1)
      if int(addr, 16) != MARKER:
        out.append((iface, int(addr, 16), bytes.fromhex(data)))
    return out


def dualpilot_here(*argv: str) -> subprocess.CompletedProcess:
  """A `dualpilot` command, in this process: under emulation a new interpreter's imports cost
  ~20 s a call (the command line itself is tested on the host)."""
  from tools.cli import main
  with tempfile.TemporaryFile("w+") as err:  # a real file: a run hands its stderr on to a child
    with contextlib.redirect_stderr(err):
      rc = main(list(argv))
    err.seek(0)
    return subprocess.CompletedProcess(argv, rc, "", err.read())


def replay(source, can_spec: str, *extra: str) -> subprocess.CompletedProcess:
  return dualpilot_here("can-replay", str(source), "--can", can_spec, *extra)


def sources(tmp_path):
  """The bundled drive (comma2k19), and a two-bus log in candump -L, asc and rlog.zst form."""
  import zstandard

  from tools.synth_drive import DEFAULT_DRIVE
  yield "comma2k19", DEFAULT_DRIVE, ["--start", "10", "--seconds", "1"]
  log = tmp_path / "two.log"
  with can.Logger(str(log)) as w:
    for t, a, d, b in FRAMES:
      w.on_message_received(can.Message(timestamp=1000 + t, arbitration_id=a, data=d, is_extended_id=False, channel=f"can{b}"))
  yield "candump", log, []
  asc = tmp_path / "two.asc"
  with can.Logger(str(asc)) as w:
    for t, a, d, b in FRAMES:
      w.on_message_received(can.Message(timestamp=1000 + t, arbitration_id=a, data=d, is_extended_id=False, channel=b))
  yield "asc", asc, []
  rlog = tmp_path / "rlog.zst"
  rlog.write_bytes(zstandard.ZstdCompressor().compress(_rlog_bytes()))
  yield "rlog", rlog, []


def test_every_format_replays_onto_vcan0_and_vcan1_complete_and_in_order(tmp_path):
  from car.interface import CarInterface
  car = CarInterface("TOYOTA_RAV4")
  for name, source, extra in sources(tmp_path):
    dump = Candump("vcan0", "vcan1")
    r = replay(source, "socketcan:vcan0,vcan1", *extra)
    assert r.returncode == 0, (name, r.stderr)
    got = dump.frames()
    records = list(read_can_log(source, pad=lambda a, d, b: car.pad(a, d, b)))
    t0 = records[0].t_ns / 1e9
    if extra:
      records = [x for x in records if 10 <= x.t_ns / 1e9 - t0 < 11]
    want = [(f"vcan{x.bus}", x.address, x.dat) for x in records if x.bus < 2]  # echoes (128+) are not replayed
    for iface in ("vcan0", "vcan1"):
      g, w = [x for x in got if x[0] == iface], [x for x in want if x[0] == iface]
      first = next((i for i, (a, b) in enumerate(zip(g, w, strict=False)) if a != b), min(len(g), len(w)))
      assert g == w, (name, iface, len(g), len(w), first, g[first:first + 2], w[first:first + 2], r.stderr[-300:])
    assert len(got) == len(want) > 0, name


def test_a_two_bus_log_onto_one_channel_replays_bus_0_and_says_so(tmp_path):
  log = next(s for n, s, _ in sources(tmp_path) if n == "candump")
  dump = Candump("vcan0", "vcan1")
  r = replay(log, "socketcan:vcan0")
  got = dump.frames()
  assert r.returncode == 0 and "1 frames of bus 1 left out" in r.stderr, r.stderr
  assert got == [("vcan0", a, d) for _, a, d, b in FRAMES if b == 0]


def test_pandad_on_vcan0_gives_the_firmwares_verdicts_and_reads_the_bus(tmp_path):
  from car.panda_safety import PandaSafety
  from car.safety_library import private_copy
  ref = PandaSafety(2, 841, lib=private_copy(tmp_path))
  p = subprocess.Popen([sys.executable, "-m", "runtime.pandad", "--can", "socketcan:vcan0", "--car", "TOYOTA_RAV4"],
                       cwd=REPO)
  states, can_sock = sub_sock("pandaStates"), sub_sock("can")
  pm = PubMaster(["sendcan", "carControl"])
  try:
    deadline = time.monotonic() + 120  # pandad starts slowly under emulation
    while not drain_sock(states, "pandaStates")[0]:
      assert time.monotonic() < deadline and p.poll() is None, "pandad never published pandaStates"
      time.sleep(0.1)
    assert pm.wait_for_subscriber("sendcan", 30)
    dump = Candump("vcan0")
    frames = [(0x2E4, lka(0, False, k), 0) for k in range(5)] + [(0x2E4, lka(300, True, 9), 0), (0x123, b"\0" * 8, 0),
                                                                 (0x412, b"\0" * 8, 0), (0x750, b"\0" * 7, 0)]
    expected = [("vcan0", a, d) for a, d, b in frames if ref.tx(a, d, b)]
    pm.send("carControl", new_message("carControl"))
    pm.send("sendcan", sendcan_msg(frames))
    time.sleep(1.0)
    got = [g for g in dump.frames() if g[1] != 0x7FE]
    assert got == expected and len(expected) == 6  # the zero commands and the HUD; not the torque, 0x123, 0x750
    sender = can.Bus(interface="socketcan", channel="vcan0")
    sender.send(can.Message(arbitration_id=0x7FE, data=b"\x42" * 8, is_extended_id=False))  # the car says something
    sender.shutdown()
    deadline = time.monotonic() + 10
    seen = []
    while time.monotonic() < deadline and not any(f[0] == 0x7FE for f in seen):
      seen += [(f.address, bytes(f.dat), f.src) for ev in drain_sock(can_sock, "can")[0] for f in ev.can]
      time.sleep(0.05)
    assert (0x7FE, b"\x42" * 8, 0) in seen  # pandad read it off vcan0 and published it
    # its own frames come back only as the panda returns them: sent (128 + bus) or refused (192 + bus)
    assert {f[2] for f in seen if f[0] == 0x2E4} <= {128, 192}
    # no heartbeat any more: SILENT after 5 s, then nothing goes out
    deadline = time.monotonic() + 30
    while not any(str(e.pandaStates[0].safetyModel) == "silent" for e in drain_sock(states, "pandaStates")[0]):
      assert time.monotonic() < deadline, "pandad never went SILENT"
      time.sleep(0.1)
    dump = Candump("vcan0")
    pm.send("sendcan", sendcan_msg([(0x2E4, lka(0, False, k), 0) for k in range(5)]))
    time.sleep(1.0)
    assert dump.frames() == []
  finally:
    p.terminate()
    p.wait(20)



@pytest.fixture
def stack_inputs(request) -> tuple[str, dict]:
  """A rendered drive and tiny models: the host prepares them for the VM (tests/test_vm.py), where
  rendering would take minutes; elsewhere the session's fixtures."""
  if os.environ.get("DUALPILOT_VM_DRIVE"):
    models = os.environ["DUALPILOT_VM_MODELS"]
    return os.environ["DUALPILOT_VM_DRIVE"], {m: f"{models}/{m}.onnx" for m in ("supercombo", "deepdive")}
  return request.getfixturevalue("synth_drive_10s"), request.getfixturevalue("tiny_models")


def test_the_whole_stack_in_lockstep_on_vcan0_processes_every_frame_and_sends_the_firmwares_verdicts(tmp_path,
                                                                                                     stack_inputs):
  """`dualpilot run --lockstep --can socketcan:vcan0`: every frame through both models and the
  merger, and on vcan0 (candump) exactly what the panda firmware, called directly, lets out of the
  log's inputs (tests/test_lockstep.py does the same on udp_multicast)."""
  from tests.test_lockstep import commands_on_the_bus
  drive, models = stack_inputs
  out = tmp_path / "run"
  dump = Candump("vcan0", "vcan1")
  # the report's figures without its plots: matplotlib alone takes ~25 s to import under emulation
  r = dualpilot_here("run", "--drive", str(drive), "--out", str(out), "--quiet", "--lockstep", "--seconds", "2",
                     "--can", "socketcan:vcan0", "--car", "TOYOTA_RAV4", "--engage", "--slow", SLOW, "--no-report",
                     "--supercombo", str(models["supercombo"]), "--deepdive", str(models["deepdive"]))
  on_bus = dump.frames()
  assert r.returncode == 0, (r.returncode, r.stderr[-3000:])
  report = analyse(out)
  times = Segment(drive).frame_times
  frames = int((times < times[0] + 2 - 1e-3).sum())  # the drive's first 2 s, as camerad counts them
  assert report.frames == frames and report.merge.count == frames, report.merge
  for name in ("supercombo", "deepdive"):
    assert report.models[name].dropped == 0, report.models
  events = list(read_log(out))
  expected = [(f"vcan{b}", a, d) for a, d, b in commands_on_the_bus(events)]
  assert on_bus == expected and expected, (len(on_bus), len(expected), on_bus[:3], expected[:3])
  assert {str(e.pandaStates[0].safetyModel) for e in events if e.which() == "pandaStates"} == {"toyota"}
