"""The panda's real safety code: the pinned opendbc's `opendbc/safety` C sources (what the panda
firmware compiles), built once with the system C compiler into a shared library (cached by
opendbc version and shim source), and driven through `car/panda_safety.c`'s entry points.

Around it, what the firmware's main loop does and opendbc's safety code does not (board/main.c,
1 Hz): the heartbeat counter, `controls_allowed` dropped after 3 ticks of engaged-mismatch with
the host's heartbeat, SILENT mode once no heartbeat came for HEARTBEAT_IGNITION_CNT_ON seconds,
and the safety tick. One PandaSafety per process: the library holds the panda's globals.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
from collections import Counter
from importlib import metadata
from pathlib import Path

import opendbc

from common.paths import cache_dir

SHIM = Path(__file__).with_name("panda_safety.c")
SAFETY_SILENT, SAFETY_NOOUTPUT = 0, 19
HEARTBEAT_IGNITION_CNT_ON = 5  # s without a heartbeat before SILENT, ignition on (board/main.c)
HEARTBEAT_ENGAGED_MISMATCHES = 3  # 1 Hz ticks with controls allowed but the host not engaged
SENDCAN_MAX_AGE = 1.0  # s: openpilot's pandad drops older sendcan (host side)


class SafetyBuildError(Exception):
  """The safety library cannot be built; one line saying what to install."""


def library_path() -> Path:
  version = metadata.version("opendbc")
  digest = hashlib.sha256(SHIM.read_bytes()).hexdigest()[:12]
  return cache_dir() / "panda_safety" / f"opendbc-{version}-{digest}.so"


def build() -> Path:
  """The library for the installed opendbc, compiled on first use (about a second)."""
  path = library_path()
  if path.exists():
    return path
  cc = shutil.which(os.environ.get("CC", "cc"))
  if cc is None:
    raise SafetyBuildError("no C compiler (cc) to build the panda's safety code from opendbc's sources; "
                           "install one (Debian: apt-get install gcc)")
  path.parent.mkdir(parents=True, exist_ok=True)
  include = Path(opendbc.__file__).resolve().parents[1]
  fd, tmp = tempfile.mkstemp(suffix=".so", dir=path.parent)
  os.close(fd)
  r = subprocess.run([cc, "-shared", "-fPIC", "-O2", "-std=gnu11", "-I", str(include), str(SHIM), "-o", tmp],
                     capture_output=True, text=True)
  if r.returncode != 0:
    Path(tmp).unlink(missing_ok=True)
    first = (r.stderr.strip().splitlines() or ["(no output)"])[0]
    raise SafetyBuildError(f"building the panda's safety code failed: {first}")
  os.replace(tmp, path)  # whole, at once: a concurrent build loses nothing
  return path


def load(path: Path | None = None) -> ctypes.CDLL:
  lib = ctypes.CDLL(str(path or build()))
  u8p = ctypes.POINTER(ctypes.c_uint8)
  for name, args, res in (
    ("dp_set_timer", [ctypes.c_uint32], None),
    ("dp_set_safety_hooks", [ctypes.c_uint16, ctypes.c_uint16], ctypes.c_int),
    ("dp_rx", [ctypes.c_uint32, ctypes.c_uint8, u8p, ctypes.c_uint8], ctypes.c_bool),
    ("dp_tx", [ctypes.c_uint32, ctypes.c_uint8, u8p, ctypes.c_uint8], ctypes.c_bool),
    ("dp_fwd", [ctypes.c_int, ctypes.c_int], ctypes.c_int),
    ("dp_tick", [], None),
    ("dp_controls_allowed", [], ctypes.c_bool),
    ("dp_set_controls_allowed", [ctypes.c_bool], None),
    ("dp_relay_malfunction", [], ctypes.c_bool),
    ("dp_rx_checks_invalid", [], ctypes.c_bool),
    ("dp_safety_mode", [], ctypes.c_uint16),
    ("dp_heartbeat_engaged_mismatches", [], ctypes.c_uint32),
    ("dp_set_heartbeat_engaged_mismatches", [ctypes.c_uint32], None),
  ):
    fn = getattr(lib, name)
    fn.argtypes, fn.restype = args, res
  return lib


def _buf(dat: bytes):
  return (ctypes.c_uint8 * max(len(dat), 1)).from_buffer_copy(dat or b"\0")


class PandaSafety:
  """The panda's safety state machine for one car: `set_timer` with the caller's clock before
  each call, `rx` every frame read off the bus, `tx` every frame before it is sent, `heartbeat`
  on every heartbeat from the host, `tick_1hz` once a second."""

  def __init__(self, mode: int, param: int, lib: ctypes.CDLL | None = None):
    self.lib = lib or load()
    self.mode, self.param = mode, param
    self.blocked: Counter[int] = Counter()  # address -> TX frames refused
    self.rx_invalid = 0
    self.heartbeat_counter = 0
    self.heartbeat_engaged = False
    self.heartbeat_lost = False
    if self.lib.dp_set_safety_hooks(mode, param) != 0:
      raise ValueError(f"the panda firmware has no safety mode {mode} (param {param})")

  def set_timer(self, now_s: float) -> None:
    self.lib.dp_set_timer(int(now_s * 1e6) & 0xFFFFFFFF)  # the panda's 32-bit microsecond timer wraps too

  def rx(self, address: int, dat: bytes, bus: int) -> bool:
    valid = bool(self.lib.dp_rx(address, bus, _buf(dat), len(dat)))
    self.rx_invalid += not valid
    return valid

  def tx(self, address: int, dat: bytes, bus: int) -> bool:
    allowed = bool(self.lib.dp_tx(address, bus, _buf(dat), len(dat)))
    if not allowed:
      self.blocked[address] += 1
    return allowed

  def heartbeat(self, engaged: bool) -> None:
    """The host's heartbeat (openpilot's pandad sends one with the engaged state)."""
    self.heartbeat_counter = 0
    self.heartbeat_engaged = engaged
    self.heartbeat_lost = False

  def tick_1hz(self) -> None:
    """board/main.c's 1 Hz safety work, in its order."""
    self.heartbeat_counter += 1
    if self.controls_allowed and not self.heartbeat_engaged:
      mismatches = self.lib.dp_heartbeat_engaged_mismatches() + 1
      self.lib.dp_set_heartbeat_engaged_mismatches(mismatches)
      if mismatches >= HEARTBEAT_ENGAGED_MISMATCHES:
        self.lib.dp_set_controls_allowed(False)
    else:
      self.lib.dp_set_heartbeat_engaged_mismatches(0)
    if self.heartbeat_counter >= HEARTBEAT_IGNITION_CNT_ON and self.safety_mode not in (SAFETY_SILENT, SAFETY_NOOUTPUT):
      self.heartbeat_lost, self.heartbeat_engaged = True, False
      self.lib.dp_set_safety_hooks(SAFETY_SILENT, 0)
    self.lib.dp_tick()

  def restore_mode(self) -> None:
    """After a lost heartbeat the host sets the car's mode again once heartbeats are back."""
    if self.safety_mode == SAFETY_SILENT and self.mode != SAFETY_SILENT:
      self.lib.dp_set_safety_hooks(self.mode, self.param)

  @property
  def controls_allowed(self) -> bool:
    return bool(self.lib.dp_controls_allowed())

  @property
  def relay_malfunction(self) -> bool:
    return bool(self.lib.dp_relay_malfunction())

  @property
  def rx_checks_invalid(self) -> bool:
    return bool(self.lib.dp_rx_checks_invalid())

  @property
  def safety_mode(self) -> int:
    return int(self.lib.dp_safety_mode())


def private_copy(tmp_dir: Path) -> ctypes.CDLL:
  """A second, independent panda in the same process (its own copy of the globals)."""
  path = Path(tmp_dir) / f"panda_safety_{os.getpid()}_{id(tmp_dir)}.so"
  shutil.copy(build(), path)
  try:
    return load(path)
  except OSError as e:
    raise SafetyBuildError(f"cannot load a copy of the safety library at {path} ({e})") from None
