"""Things built from code and kept between runs, outside the repository (common/paths.py):
stand-in models and the rendered default drive."""
from __future__ import annotations

import os
import shutil
import sys
import tempfile
from pathlib import Path

from common.paths import cache_dir, stand_in_model_path


def stand_in_models(size: str = "full") -> dict[str, Path]:
  """supercombo.onnx and deepdive.onnx stand-ins, built once (atomically, so parallel runs are safe)."""
  from tools.lib.standin import build_all
  paths = {name: stand_in_model_path(name, size) for name in ("supercombo", "deepdive")}
  d = paths["supercombo"].parent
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
