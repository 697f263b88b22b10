"""Things built from code and kept between runs, outside the repository: stand-in models and the
rendered default drive. $DUALPILOT_CACHE, else ~/.cache/dualpilot."""
from __future__ import annotations

import os
import shutil
import sys
import tempfile
from pathlib import Path


def cache_dir() -> Path:
  d = Path(os.environ.get("DUALPILOT_CACHE", Path.home() / ".cache" / "dualpilot"))
  d.mkdir(parents=True, exist_ok=True)
  return d


def stand_in_models(size: str = "full") -> dict[str, Path]:
  """supercombo.onnx and deepdive.onnx stand-ins, built once (atomically, so parallel runs are safe)."""
  from tools.lib.standin import build_all
  d = cache_dir() / "models" / size
  paths = {"supercombo": d / "supercombo.onnx", "deepdive": d / "deepdive.onnx"}
  if not all(p.exists() for p in paths.values()):
    print(f"dualpilot: building {size} stand-in models into {d}", file=sys.stderr)
    tmp = Path(tempfile.mkdtemp(dir=cache_dir()))
    built = build_all(tmp, size)
    d.mkdir(parents=True, exist_ok=True)
    for name, p in built.items():
      os.replace(p, paths[name])
    shutil.rmtree(tmp, ignore_errors=True)
  return paths


def default_drive(seconds: float | None = None) -> Path:
  """The bundled example drive with its synthetic video, rendered once."""
  from tools.synth_drive import DEFAULT_DRIVE, synth_drive
  name = "default" if seconds is None else f"default-{seconds:g}s"
  d = cache_dir() / "drives" / name
  if not (d / "video.hevc").exists():
    print(f"dualpilot: rendering the default drive's video into {d} (once)", file=sys.stderr)
    tmp = Path(tempfile.mkdtemp(dir=cache_dir()))
    synth_drive(DEFAULT_DRIVE, tmp / "seg", seconds)
    d.parent.mkdir(parents=True, exist_ok=True)
    if d.exists():
      shutil.rmtree(d)
    os.replace(tmp / "seg", d)
    shutil.rmtree(tmp, ignore_errors=True)
  return d
