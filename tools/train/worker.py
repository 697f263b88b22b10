"""Where training runs: in this process, or as DDP ranks (torch.multiprocessing here, joined
across machines by torch.distributed's TCP rendezvous). Rank 0 writes every output."""
from __future__ import annotations

import os
import socket
import sys
import time
from pathlib import Path

import torch
import torch.distributed as dist

from tools.train.config import Config
from tools.train.data import load_drives
from tools.train.loop import RESUME_FILE, Trainer, write_json
from tools.train.plot import plot_history

PLOT_EVERY_S = 30.0  # train.png is drawn again at most this often, and after the last epoch: a drawing costs ~0.4 s


def free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def summary(job: dict, trainer: Trainer) -> dict:
  best = min((r for r in trainer.history if r.get("val")), key=lambda r: r["val"]["de_mean"], default=None)
  return {"config": job["cfg"], "train": job["train"], "val": job["val"], "world_size": job["world"], "machine": job["machine"],
          "device": str(trainer.device), "torch": torch.__version__, "epochs_done": trainer.epoch, "steps": trainer.steps,
          "wall_s": trainer.wall_s, "best_epoch": best["epoch"] if best else None,
          "best_checkpoint": f"epoch_{best['epoch'] - 1}.pth" if best else None, "untrained_val": trainer.untrained,
          "match_calibration": trainer.calibration, "history": trainer.history}


def train(rank: int, job: dict) -> None:
  cfg = Config(**job["cfg"])
  torch.set_num_threads(cfg.threads)
  world = job["world"]
  if world > 1:
    backend = "nccl" if torch.cuda.is_available() else "gloo"
    dist.init_process_group(backend, init_method=f"tcp://{job['address']}", rank=rank, world_size=world)
  out = Path(job["out"])
  train_drives = load_drives([Path(p) for p in job["train"]], cfg.labels)
  val_drives = load_drives([Path(p) for p in job["val"]], cfg.labels) if rank == 0 else []
  trainer = Trainer(cfg, train_drives, val_drives, out, rank=rank, world=world, ddp=world > 1, quiet=job["quiet"],
                    resume_from=out / RESUME_FILE if job["resume"] else None)
  c = trainer.calibration
  if rank == 0 and not job["quiet"] and c and c["frames"]:
    print(f"train: the matched branch's calibration, fitted over {c['frames']} frames of the training drives and held: "
          f"log distance {c['intercept']:+.4f} {c['slope']:+.4f} x log distance", file=sys.stderr)
  t0 = time.monotonic()
  plotted = {"epoch": None, "at": -PLOT_EVERY_S}

  def plot(t: Trainer) -> None:
    plot_history(t.history, out / "train.png")
    plotted.update(epoch=t.history[-1]["epoch"], at=time.monotonic())

  def after_epoch(t: Trainer) -> None:
    write_json(out / "train.json", summary(job, t))
    if time.monotonic() - plotted["at"] >= PLOT_EVERY_S:
      plot(t)
    r = t.history[-1]
    checkpoint = out / f"epoch_{r['epoch'] - 1}.pth"
    if not job["quiet"]:
      val = r.get("val") or {}
      print(f"train: epoch {r['epoch']}: loss {r['loss']:.3f} (cls {r['cls_loss']:.3f}, reg {r['reg_loss']:.3f}), "
            f"{r['samples_per_s']:.1f} samples/s; validation D.E. {val.get('de_mean', float('nan')):.2f} m "
            f"(straight ahead {val.get('straight_de_mean', float('nan')):.2f} m); {checkpoint}",
            file=sys.stderr)
  trainer.fit(after_epoch if rank == 0 else None)
  if rank == 0 and trainer.history and plotted["epoch"] != trainer.history[-1]["epoch"]:
    plot(trainer)  # the last epoch's curve, whenever the one before was drawn
  if world > 1:
    dist.barrier()
    dist.destroy_process_group()
  if rank == 0 and not job["quiet"]:
    print(f"train: {trainer.epoch} epochs, {trainer.steps} steps in {time.monotonic() - t0:.0f} s; export with: dualpilot "
          f"models export-deepdive OUT.onnx --checkpoint {out / summary(job, trainer)['best_checkpoint']}", file=sys.stderr)


def _rank(local: int, job: dict) -> None:
  train(job["node_rank"] * job["workers"] + local, job)


def launch(job: dict) -> int:
  """Train as the job says: in this process, or its DDP ranks of this machine spawned."""
  if job["world"] == 1:
    train(0, job)
    return 0
  if job["address"] is None:
    job["address"] = f"127.0.0.1:{free_port()}"
  if job["address"].startswith("127."):
    os.environ.setdefault("GLOO_SOCKET_IFNAME", "lo")  # gloo's own interface lookup may pick another
  import torch.multiprocessing as tmp
  tmp.spawn(_rank, args=(job,), nprocs=job["workers"], join=True)
  return 0
