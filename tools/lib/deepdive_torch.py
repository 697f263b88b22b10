"""OP-Deepdive's SequencePlanningNetwork in PyTorch (extra `models`), layer for layer as in the
OpenDriveLab/Openpilot-Deepdive repo, so that its checkpoints load by state_dict, and its ONNX
export with the GRU state as an input and an output."""
from __future__ import annotations

from pathlib import Path

import torch
from efficientnet_pytorch import EfficientNet
from torch import nn

from runtime.lib.model_contract import CONTRACT_KEY, DEEPDIVE

M, NUM_PTS = 5, 33


class SequencePlanningNetwork(nn.Module):
  def __init__(self, m: int = M, num_pts: int = NUM_PTS):
    super().__init__()
    self.M, self.num_pts = m, num_pts
    # from_name: the architecture without downloading ImageNet weights (the repo used
    # from_pretrained; its checkpoints overwrite those weights anyway)
    self.backbone = EfficientNet.from_name("efficientnet-b2", in_channels=6)
    self.plan_head = nn.Sequential(
      nn.BatchNorm2d(1408),
      nn.Conv2d(1408, 32, 1),
      nn.BatchNorm2d(32),
      nn.Flatten(),
      nn.ELU(),
    )
    self.gru = nn.GRU(input_size=1024, hidden_size=512, bidirectional=True, batch_first=True)
    self.plan_head_tip = nn.Sequential(
      nn.Flatten(),
      nn.ELU(),
      nn.Linear(1024, 4096),
      nn.ReLU(),
      nn.Linear(4096, m * (num_pts * 3 + 1)),
    )

  def raw(self, x: torch.Tensor, hidden: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    features = self.backbone.extract_features(x)
    raw = self.plan_head(features)
    raw, hidden = self.gru(raw[:, None, :], hidden)
    return self.plan_head_tip(raw), hidden

  def forward(self, x: torch.Tensor, hidden: torch.Tensor):
    raw, hidden = self.raw(x, hidden)
    pred_cls = raw[:, :self.M]
    traj = raw[:, self.M:].reshape(-1, self.M, self.num_pts, 3)
    xyz = torch.cat((traj[..., 0:1].exp(), traj[..., 1:2].sinh(), traj[..., 2:3]), dim=3)
    return pred_cls, xyz, hidden


class _RawExport(nn.Module):
  """What the ONNX file holds: raw outputs (parsing applies exp/sinh) and the GRU state."""

  def __init__(self, net: SequencePlanningNetwork):
    super().__init__()
    self.net = net

  def forward(self, input_imgs: torch.Tensor, hidden_state: torch.Tensor):
    return self.net.raw(input_imgs, hidden_state)


class CheckpointError(ValueError):
  """A checkpoint whose keys cannot be mapped onto SequencePlanningNetwork; one line."""


# The prefixes the repo's checkpoints carry: main.py saves `model.module.state_dict()` of its
# SequenceBaselineV1 wrapper (the network is its `.net`), a DDP model's own state_dict adds
# `module.`, and the bare network has none.
PREFIXES = ("module.net.", "net.", "module.", "")


def network_state(state: object) -> dict:
  """The SequencePlanningNetwork state_dict inside a checkpoint of any layout the repo writes."""
  if isinstance(state, dict):
    for key in ("state_dict", "model", "model_state_dict"):
      if key in state and isinstance(state[key], dict):
        state = state[key]
        break
  if not isinstance(state, dict) or not all(isinstance(k, str) for k in state):
    raise CheckpointError(f"not a state_dict (a {type(state).__name__})")
  order = list(SequencePlanningNetwork().state_dict())
  expected = set(order)
  best, best_score = {}, (-1, -1)
  for prefix in PREFIXES:
    mapped = {k.removeprefix(prefix): v for k, v in state.items()}  # keys without the prefix stay as they are
    score = (len(expected & set(mapped)), sum(k.startswith(prefix) for k in state))  # the best fit, then the most used
    if score > best_score:
      best, best_score = mapped, score
  missing = [k for k in order if k not in best]  # in the network's order: the first is the first layer's
  unexpected = [k for k in best if k not in expected]
  if missing or unexpected:
    first = state and next(iter(state))
    raise CheckpointError(f"its keys do not map onto SequencePlanningNetwork ({len(missing)} missing, first "
                          f"{missing[0] if missing else '-'}; {len(unexpected)} unexpected, first "
                          f"{unexpected[0] if unexpected else '-'}; its first key is {first!r}; known prefixes: "
                          f"{', '.join(p or '(none)' for p in PREFIXES)})")
  return best


def load_network(checkpoint: Path | None = None, seed: int = 0) -> SequencePlanningNetwork:
  torch.manual_seed(seed)
  net = SequencePlanningNetwork()
  if checkpoint is not None:
    state = torch.load(str(checkpoint), map_location="cpu", weights_only=False)
    net.load_state_dict(network_state(state))  # SyncBatchNorm's keys are BatchNorm's
  net.backbone.set_swish(memory_efficient=False)  # the memory-efficient swish cannot be exported
  return net.eval()


def export_onnx(net: SequencePlanningNetwork, out: Path, stand_in: bool) -> None:
  import onnx
  x = torch.zeros(DEEPDIVE.inputs["input_imgs"])
  h = torch.zeros(DEEPDIVE.inputs["hidden_state"])
  with torch.no_grad():
    torch.onnx.export(_RawExport(net), (x, h), str(out), dynamo=False, opset_version=17,
                      input_names=list(DEEPDIVE.inputs), output_names=list(DEEPDIVE.outputs))
  model = onnx.load(str(out))
  onnx.helper.set_model_props(model, {CONTRACT_KEY: DEEPDIVE.name, "dualpilot_stand_in": "true" if stand_in else "false",
                                      "dualpilot_source": "OP-Deepdive SequencePlanningNetwork"})
  onnx.save(model, str(out))
