"""train.png: the loss per epoch, and the validation displacement error beside the straight-ahead
path's."""
from __future__ import annotations

from pathlib import Path


def plot_history(history: list[dict], out: Path) -> None:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  epochs = [r["epoch"] for r in history]
  fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.8))
  a.plot(epochs, [r["loss"] for r in history], "o-", label="total")
  a.plot(epochs, [r["cls_loss"] for r in history], ".--", label="cls (cross-entropy)")
  a.plot(epochs, [r["reg_loss"] for r in history], ".--", label="reg (SmoothL1, m)")
  a.set_xlabel("epoch")
  a.set_title("training loss")
  a.legend()
  val = [(r["epoch"], r["val"]) for r in history if r.get("val")]
  if val:
    b.plot([e for e, _ in val], [v["de_mean"] for _, v in val], "o-", label="model")
    b.plot([e for e, _ in val], [v["straight_de_mean"] for _, v in val], "--", label="straight ahead, constant speed")
    b.plot([e for e, _ in val], [v["de_at_10s"] for _, v in val], ".:", label="model at 10 s")
  b.set_xlabel("epoch")
  b.set_ylabel("m")
  b.set_title("validation: mean displacement error")
  b.legend()
  fig.tight_layout()
  tmp = out.with_name(out.stem + ".tmp.png")
  fig.savefig(tmp, dpi=90)
  plt.close(fig)
  tmp.replace(out)
