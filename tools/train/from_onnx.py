"""Start a network from an OP-Deepdive ONNX file that `dualpilot models export-deepdive` wrote,
such as the shipped model, so that `dualpilot train --init-from` fine-tunes it.

The export folds each BatchNorm that follows a convolution into that convolution. The folded
statistics cannot be split apart again, so they are measured anew on training frames. The network
then computes what the file computes: exactly in eval mode, and in train mode its batch statistics
start where the measured ones are."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from tools.lib.deepdive_torch import MOTION_PREFIXES, SequencePlanningNetwork, architecture, build_network

NAMED_PREFIX = "net."  # the export's own names for the tensors it did not fold (its wrapper holds the network as `.net`)
MIN_VARIANCE = 1e-6  # a channel that hardly varies on the frames measured keeps a usable scale
MATCH_TOLERANCE = 1e-3  # the largest difference from the file's raw outputs, relative to their largest magnitude


class InitError(ValueError):
  """The file is not an OP-Deepdive export of this network."""


def conv_bn_pairs(net: nn.Module) -> list[tuple[nn.Conv2d, nn.BatchNorm2d | None]]:
  """Each convolution in the order the network runs them, with the BatchNorm right after it."""
  modules = list(net.modules())
  pairs = []
  for i, m in enumerate(modules):
    if isinstance(m, nn.Conv2d):
      after = modules[i + 1] if i + 1 < len(modules) else None
      pairs.append((m, after if isinstance(after, nn.BatchNorm2d) else None))
  return pairs


def _gru_gates(a: np.ndarray) -> np.ndarray:
  """ONNX orders a GRU's gates z, r, h; torch r, z, n: swapping the first two blocks maps either way."""
  z, r, h = np.split(a, 3, axis=0)
  return np.concatenate([r, z, h], axis=0)


def _put(tensor: torch.Tensor, value: np.ndarray, what: str) -> None:
  if tuple(tensor.shape) != value.shape:
    raise InitError(f"{what} is {value.shape} in the file, {tuple(tensor.shape)} in the network; "
                    f"give the --backbone and --tip-width it was trained with")
  with torch.no_grad():
    tensor.copy_(torch.from_numpy(np.array(value, np.float32)))  # a copy: the file's arrays are read-only


def initializers(graph) -> dict[str, np.ndarray]:
  """The graph's constant tensors by name. The export writes a tensor equal to one before it
  (a fresh network's biases, say) once, and names the copy an Identity of it: the copy's name
  maps to the same array."""
  from onnx import numpy_helper
  tensors = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
  aliases = {n.output[0]: n.input[0] for n in graph.node if n.op_type == "Identity"}
  for name in aliases:
    source = name
    while source in aliases and source not in tensors:
      source = aliases[source]
    if source in tensors:
      tensors[name] = tensors[source]
  return tensors


def load_weights(net: SequencePlanningNetwork, path: Path) -> tuple[list[tuple[nn.Conv2d, nn.BatchNorm2d]], bool]:
  """Copy the file's weights into `net`. A BatchNorm the export folded becomes the identity with the
  folded bias; the folded pairs are returned for `measure_folded`, and whether `net` gained a
  motion branch the file does not have (it stays at its start, which adds nothing)."""
  import onnx
  try:
    graph = onnx.load(str(path)).graph
  except Exception as e:  # onnx raises DecodeError, OSError and others for a file that is not a model
    raise InitError(f"not an ONNX file ({e})") from None
  tensors = initializers(graph)
  done: set[str] = set()
  state = dict(net.named_parameters()) | dict(net.named_buffers())
  for name, value in tensors.items():
    key = name.removeprefix(NAMED_PREFIX)
    if name.startswith(NAMED_PREFIX) and key in state:
      _put(state[key], value, key)
      done.add(key)
  if net.motion is None and any(k.removeprefix(NAMED_PREFIX).startswith(MOTION_PREFIXES) for k in tensors):
    raise InitError("the file has a motion branch (train --motion); give --motion")
  names = {id(m): n for n, m in net.named_modules()}
  convs = [n for n in graph.node if n.op_type == "Conv"]
  pairs = conv_bn_pairs(net)
  if len(convs) != len(pairs):
    raise InitError(f"{len(convs)} convolutions, the network has {len(pairs)}; "
                    f"give the --backbone and --tip-width it was trained with")
  folded = []
  for node, (conv, bn) in zip(convs, pairs, strict=True):
    prefix = names[id(conv)]
    _put(conv.weight, tensors[node.input[1]], f"{prefix}.weight")
    bias = tensors[node.input[2]] if len(node.input) > 2 and node.input[2] else np.zeros(conv.out_channels, np.float32)
    done.add(f"{prefix}.weight")
    if bn is None:
      if conv.bias is None:
        raise InitError(f"{prefix} has a bias in the file and none in the network")
      _put(conv.bias, bias, f"{prefix}.bias")
    else:
      bn_prefix = names[id(bn)]
      with torch.no_grad():
        if conv.bias is not None:
          conv.bias.zero_()
        bn.weight.fill_(1.0)
        bn.running_mean.zero_()
        bn.running_var.fill_(1.0 - bn.eps)  # sqrt(var + eps) = 1: the identity before the bias
      _put(bn.bias, bias, f"{bn_prefix}.bias")
      folded.append((conv, bn))
      done |= {f"{bn_prefix}.{k}" for k in ("weight", "bias", "running_mean", "running_var")}
    if conv.bias is not None:
      done.add(f"{prefix}.bias")
  _load_gru(net.gru, graph, tensors)
  done |= {k for k in state if k.startswith("gru.")}
  missing = [k for k in net.state_dict() if k not in done and not k.endswith("num_batches_tracked")]
  gained = bool(missing) and all(k.startswith(MOTION_PREFIXES) for k in missing)
  if missing and not gained:
    raise InitError(f"nothing in the file for {len(missing)} of the network's tensors, first {missing[0]}")
  return folded, gained


def _load_gru(gru: nn.GRU, graph, tensors: dict[str, np.ndarray]) -> None:
  nodes = [n for n in graph.node if n.op_type == "GRU"]
  if len(nodes) != 1 or gru.num_layers != 1:
    raise InitError(f"{len(nodes)} GRU nodes in the file; the network has one GRU of one layer")
  w, r, b = (tensors[name] for name in nodes[0].input[1:4])
  if w.shape[0] != (2 if gru.bidirectional else 1):
    raise InitError(f"the file's GRU has {w.shape[0]} directions")
  for d, suffix in enumerate(["_l0", "_l0_reverse"][:w.shape[0]]):
    wb, rb = np.split(b[d], 2)
    _put(getattr(gru, f"weight_ih{suffix}"), _gru_gates(w[d]), f"gru.weight_ih{suffix}")
    _put(getattr(gru, f"weight_hh{suffix}"), _gru_gates(r[d]), f"gru.weight_hh{suffix}")
    _put(getattr(gru, f"bias_ih{suffix}"), _gru_gates(wb), f"gru.bias_ih{suffix}")
    _put(getattr(gru, f"bias_hh{suffix}"), _gru_gates(rb), f"gru.bias_hh{suffix}")


def measure_folded(net: SequencePlanningNetwork, folded: list[tuple[nn.Conv2d, nn.BatchNorm2d]], imgs: torch.Tensor) -> None:
  """Give each folded BatchNorm the statistics of its convolution's output on `imgs`. Its eval
  output stays what it was: (x - mean) / sqrt(var + eps) * sqrt(var + eps) + bias + mean."""
  sums: dict[int, list] = {}

  def measured(conv: nn.Module, _inputs, output: torch.Tensor) -> None:
    o = output.detach().double()
    acc = sums.setdefault(id(conv), [0.0, 0.0, 0])
    acc[0] = acc[0] + o.sum(dim=(0, 2, 3))
    acc[1] = acc[1] + (o * o).sum(dim=(0, 2, 3))
    acc[2] += o.shape[0] * o.shape[2] * o.shape[3]

  hooks = [conv.register_forward_hook(measured) for conv, _ in folded]
  was_training = net.training
  net.eval()
  try:
    with torch.no_grad():
      for chunk in torch.split(imgs, 16):
        net.raw(chunk, torch.zeros((2, len(chunk), 512)))
  finally:
    for h in hooks:
      h.remove()
  with torch.no_grad():
    for conv, bn in folded:
      total, squares, n = sums[id(conv)]
      mean = total / n
      var = torch.clamp(squares / n - mean * mean, min=MIN_VARIANCE)
      bn.running_mean.copy_(mean.float())
      bn.running_var.copy_(var.float())
      bn.weight.copy_(torch.sqrt(var + bn.eps).float())
      bn.bias.add_(mean.float())
  net.train(was_training)


def check_matches(net: SequencePlanningNetwork, path: Path, imgs: torch.Tensor) -> float:
  """The largest difference of the network's raw outputs from the file's, run by onnxruntime on
  `imgs`, relative to the outputs' largest magnitude; InitError when it is not close."""
  import onnxruntime as ort
  sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
  was_training = net.training
  net.eval()
  worst = 0.0
  with torch.no_grad():
    for img in imgs[:4]:
      x, h = img[None], torch.zeros((2, 1, 512))
      ours = net.raw(x, h)[0].numpy()  # what the export holds
      theirs = sess.run(None, {sess.get_inputs()[0].name: x.numpy(), sess.get_inputs()[1].name: h.numpy()})[0]
      worst = max(worst, float(np.abs(ours - theirs).max() / max(np.abs(theirs).max(), 1e-6)))
  net.train(was_training)
  if worst > MATCH_TOLERANCE:
    raise InitError(f"the network loaded from it differs from it by {worst:.2g} (relative); it is not an "
                    f"export of this network")
  return worst


def file_motion(path: Path) -> str:
  """The motion branch a file holds, by its tensors' names ("": none)."""
  import onnx
  try:
    names = {name.removeprefix(NAMED_PREFIX) for name in initializers(onnx.load(str(path)).graph)}
  except Exception as e:  # onnx raises DecodeError, OSError and others for a file that is not a model
    raise InitError(f"not an ONNX file ({e})") from None
  return architecture(dict.fromkeys(names)).get("motion", "")


def still(imgs: torch.Tensor) -> torch.Tensor:
  """Each pair (N, 6, 128, 256) made of its newer frame twice: there is no motion to match."""
  return torch.cat((imgs[:, 3:6], imgs[:, 3:6]), 1)


def start_from(net: SequencePlanningNetwork, path: Path, imgs: torch.Tensor) -> float:
  """`net` set to the file's weights, its folded BatchNorms measured on `imgs` (N, 6, 128, 256);
  returns how closely it computes what the file does. A network that gains the motion branch
  is compared with the branch off: the file has none. One whose kind of branch is not the
  file's is loaded through a twin with the file's kind, which is compared; then all but the
  branch is copied, and the new branch starts as it would. A matched network is compared on
  `still` frames from a drive's start: its plan is then the tip's alone, so a file whose match
  was set otherwise (its patch, how its rows are weighed) still loads. The match has no learned
  weights to load; its calibration is fitted again by `train`."""
  kind = file_motion(path)
  if kind and net.motion_kind and kind != net.motion_kind:
    twin = build_network({**net.arch, "motion": kind})
    worst = start_from(twin, path, imgs)
    net.load_state_dict({k: v for k, v in twin.state_dict().items() if not k.startswith(MOTION_PREFIXES)}, strict=False)
    return worst
  folded, gained = load_weights(net, path)
  measure_folded(net, folded, imgs)
  motion, net.motion = net.motion, (None if gained else net.motion)
  try:
    return check_matches(net, path, still(imgs) if net.motion_kind == "matched" else imgs)
  finally:
    net.motion = motion
