"""Where the model dualpilot ships goes: an OP-Deepdive trained by `dualpilot train` on synthetic
drives, its model card beside it. `dualpilot sim` drives with it when no OP-Deepdive file is
given. None is checked in yet: no model trained here has kept a lane in closed loop (issue 31,
docs/decisions.md), and until one does `sim` uses the stand-in."""
from __future__ import annotations

from pathlib import Path

MODELS_DIR = Path(__file__).resolve().parent.parent / "data" / "models"
SHIPPED_DEEPDIVE = MODELS_DIR / "deepdive-synthetic.onnx"
MODEL_CARD = MODELS_DIR / "deepdive-synthetic.md"
WEIGHTS_TEXT = "trained on synthetic drives (dualpilot train; tools/data/models/deepdive-synthetic.md)"
