"""Where things built from code are kept between runs (outside the repository)."""
from __future__ import annotations

import os
from pathlib import Path


def cache_dir() -> Path:
  """$DUALPILOT_CACHE, else ~/.cache/dualpilot."""
  d = Path(os.environ.get("DUALPILOT_CACHE", Path.home() / ".cache" / "dualpilot"))
  d.mkdir(parents=True, exist_ok=True)
  return d


def stand_in_model_path(name: str, size: str = "full") -> Path:
  """What `dualpilot models build` / `dualpilot demo` cache; the model daemons' default --model."""
  return cache_dir() / "models" / size / f"{name}.onnx"
