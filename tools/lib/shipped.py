"""The model dualpilot ships: an OP-Deepdive trained by `dualpilot train` on synthetic drives,
its model card beside it. `dualpilot sim` drives with it when no OP-Deepdive file is given; the
card says how it was trained and where it keeps its lane."""
from __future__ import annotations

from pathlib import Path

MODELS_DIR = Path(__file__).resolve().parent.parent / "data" / "models"
SHIPPED_DEEPDIVE = MODELS_DIR / "deepdive-synthetic.onnx"
MODEL_CARD = MODELS_DIR / "deepdive-synthetic.md"
WEIGHTS_TEXT = "trained on synthetic drives (dualpilot train; tools/data/models/deepdive-synthetic.md)"
