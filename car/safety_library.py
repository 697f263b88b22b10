"""Building and loading the panda's safety library: opendbc's `opendbc/safety` C sources with
`car/panda_safety.c`'s entry points, compiled once with the system C compiler, cached by opendbc
version and shim source."""
from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
from importlib import metadata
from pathlib import Path

import opendbc

from common.paths import cache_dir

SHIM = Path(__file__).with_name("panda_safety.c")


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
  u8p, u32p = ctypes.POINTER(ctypes.c_uint8), ctypes.POINTER(ctypes.c_uint32)
  for name, args, res in (
    ("dp_set_timer", [ctypes.c_uint32], None),
    ("dp_set_safety_hooks", [ctypes.c_uint16, ctypes.c_uint16], ctypes.c_int),
    ("dp_rx", [ctypes.c_uint32, ctypes.c_uint8, u8p, ctypes.c_uint8], ctypes.c_bool),
    ("dp_tx", [ctypes.c_uint32, ctypes.c_uint8, u8p, ctypes.c_uint8], ctypes.c_bool),
    ("dp_rx_batch", [ctypes.c_int, u32p, u32p, u8p, u32p, u32p], ctypes.c_int),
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


def private_copy(tmp_dir: Path) -> ctypes.CDLL:
  """A second, independent panda in the same process (its own copy of the globals)."""
  path = Path(tmp_dir) / f"panda_safety_{os.getpid()}_{id(tmp_dir)}.so"
  shutil.copy(build(), path)
  try:
    return load(path)
  except OSError as e:
    raise SafetyBuildError(f"cannot load a copy of the safety library at {path} ({e})") from None
