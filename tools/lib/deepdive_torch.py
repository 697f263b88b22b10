"""OP-Deepdive's SequencePlanningNetwork in PyTorch (extra `models`), layer for layer as in the
OpenDriveLab/Openpilot-Deepdive repo, so that its checkpoints load by state_dict, and its ONNX
export with the GRU state as an input and an output.

The one definition that training, export and the tests use. Its defaults are the repo's
(EfficientNet-B2, a 4096-wide tip); `backbone="convnet"` and a narrower tip make a network small
enough to train on a CPU and ship, with the same I/O contract: (6, 128, 256) in, the GRU state
(2, 1, 512) carried, 500 raw floats out. A checkpoint says which it is by its own tensors
(`architecture`)."""
from __future__ import annotations

from pathlib import Path

import torch
from efficientnet_pytorch import EfficientNet
from torch import nn

from runtime.lib.model_contract import CONTRACT_KEY, DEEPDIVE, WEIGHTS_KEY

M, NUM_PTS = 5, 33
CONVNET_WIDTHS = (16, 32, 48, 64, 96)
TIP_WIDTH = 4096


class ConvBackbone(nn.Module):
  """A plain stride-32 conv stack: per stage a 3x3 stride-2 conv and a 3x3 conv, each with
  BatchNorm and ReLU. (6, 128, 256) -> (widths[-1], 4, 8), as EfficientNet-B2's features."""

  def __init__(self, widths: tuple[int, ...] = CONVNET_WIDTHS, in_channels: int = 6):
    super().__init__()
    stages, c = [], in_channels
    for w in widths:
      stages.append(nn.Sequential(nn.Conv2d(c, w, 3, 2, 1, bias=False), nn.BatchNorm2d(w), nn.ReLU(inplace=True),
                                  nn.Conv2d(w, w, 3, 1, 1, bias=False), nn.BatchNorm2d(w), nn.ReLU(inplace=True)))
      c = w
    self.stages = nn.Sequential(*stages)
    self.out_channels = c

  def extract_features(self, x: torch.Tensor) -> torch.Tensor:
    return self.stages(x)

  def set_swish(self, memory_efficient: bool = True) -> None:
    """EfficientNet's export switch; this stack has no swish."""


def make_backbone(name: str, widths: tuple[int, ...] = CONVNET_WIDTHS) -> tuple[nn.Module, int]:
  if name == "efficientnet-b2":
    # from_name: the architecture without downloading ImageNet weights (the repo used
    # from_pretrained; its checkpoints overwrite those weights anyway)
    return EfficientNet.from_name("efficientnet-b2", in_channels=6), 1408
  if name == "convnet":
    net = ConvBackbone(widths)
    return net, net.out_channels
  raise ValueError(f"unknown backbone {name!r}: efficientnet-b2 or convnet")


class SequencePlanningNetwork(nn.Module):
  def __init__(self, m: int = M, num_pts: int = NUM_PTS, backbone: str = "efficientnet-b2", tip_width: int = TIP_WIDTH,
               widths: tuple[int, ...] = CONVNET_WIDTHS):
    super().__init__()
    self.M, self.num_pts = m, num_pts
    self.arch = {"backbone": backbone, "tip_width": tip_width, **({"widths": list(widths)} if backbone == "convnet" else {})}
    self.backbone, channels = make_backbone(backbone, widths)
    self.plan_head = nn.Sequential(
      nn.BatchNorm2d(channels),
      nn.Conv2d(channels, 32, 1),
      nn.BatchNorm2d(32),
      nn.Flatten(),
      nn.ELU(),
    )
    self.gru = nn.GRU(input_size=1024, hidden_size=512, bidirectional=True, batch_first=True)
    self.plan_head_tip = nn.Sequential(
      nn.Flatten(),
      nn.ELU(),
      nn.Linear(1024, tip_width),
      nn.ReLU(),
      nn.Linear(tip_width, m * (num_pts * 3 + 1)),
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


def _unwrap(state: object) -> dict:
  if isinstance(state, dict):
    for key in ("state_dict", "model", "model_state_dict"):
      if key in state and isinstance(state[key], dict):
        state = state[key]
        break
  if not isinstance(state, dict) or not all(isinstance(k, str) for k in state):
    raise CheckpointError(f"not a state_dict (a {type(state).__name__})")
  return state


def architecture(state: object) -> dict:
  """The network a checkpoint holds, read off its tensors: the repo's EfficientNet-B2, or the
  conv stack with its stage widths; and the tip's width."""
  state = _unwrap(state)
  arch: dict = {"backbone": "efficientnet-b2", "tip_width": TIP_WIDTH}
  widths: dict[int, int] = {}
  for k, v in state.items():
    rest = k.split("backbone.stages.", 1)
    if len(rest) == 2 and rest[1].endswith(".0.weight") and hasattr(v, "shape") and len(v.shape) == 4:
      widths[int(rest[1].split(".")[0])] = int(v.shape[0])
    if k.endswith("plan_head_tip.2.weight") and hasattr(v, "shape"):
      arch["tip_width"] = int(v.shape[0])
  if widths:
    arch["backbone"], arch["widths"] = "convnet", [widths[i] for i in sorted(widths)]
  return arch


def build_network(arch: dict) -> SequencePlanningNetwork:
  return SequencePlanningNetwork(backbone=arch["backbone"], tip_width=arch["tip_width"],
                                 widths=tuple(arch.get("widths", CONVNET_WIDTHS)))


def network_state(state: object, arch: dict | None = None) -> dict:
  """The SequencePlanningNetwork state_dict inside a checkpoint of any layout the repo writes."""
  state = _unwrap(state)
  order = list(build_network(arch or architecture(state)).state_dict())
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
  if checkpoint is None:
    net = SequencePlanningNetwork()
  else:
    state = torch.load(str(checkpoint), map_location="cpu", weights_only=False)
    arch = architecture(state)
    net = build_network(arch)
    net.load_state_dict(network_state(state, arch))  # SyncBatchNorm's keys are BatchNorm's
  net.backbone.set_swish(memory_efficient=False)  # the memory-efficient swish cannot be exported
  return net.eval()


def export_onnx(net: SequencePlanningNetwork, out: Path, stand_in: bool, weights: str | None = None) -> None:
  """The ONNX file modeld_deepdive runs. `weights` says where trained weights came from (e.g.
  "trained on synthetic drives"); reports show it."""
  import onnx
  x = torch.zeros(DEEPDIVE.inputs["input_imgs"])
  h = torch.zeros(DEEPDIVE.inputs["hidden_state"])
  with torch.no_grad():
    torch.onnx.export(_RawExport(net), (x, h), str(out), dynamo=False, opset_version=17,
                      input_names=list(DEEPDIVE.inputs), output_names=list(DEEPDIVE.outputs))
  model = onnx.load(str(out))
  props = {CONTRACT_KEY: DEEPDIVE.name, "dualpilot_stand_in": "true" if stand_in else "false",
           "dualpilot_source": f"OP-Deepdive SequencePlanningNetwork ({net.arch['backbone']})"}
  if weights:
    props[WEIGHTS_KEY] = weights
  onnx.helper.set_model_props(model, props)
  onnx.save(model, str(out))
