"""onnxruntime on the CPU, checked against its contract when it is created (never at frame 1)."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from runtime.lib.model_contract import STAND_IN_KEY, WEIGHTS_KEY, Contract, ContractError, check


class ModelRunner:
  def __init__(self, path: str | Path, contract: Contract, threads: int = 1):
    import onnxruntime as ort
    self.path, self.contract = Path(path), contract
    if not self.path.is_file():
      raise ContractError(f"{self.path}: no such model file; build stand-ins with `dualpilot models build DIR`")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.log_severity_level = 3
    try:
      self.session = ort.InferenceSession(str(self.path), opts, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types for unreadable files
      raise ContractError(f"{self.path}: not a loadable ONNX model ({str(e).splitlines()[0][:200]})") from None
    check(self.session, contract, self.path)
    meta = self.session.get_modelmeta().custom_metadata_map
    self.stand_in = meta.get(STAND_IN_KEY, "false") == "true"
    self.weights = meta.get(WEIGHTS_KEY, "")
    self.output_names = [o.name for o in self.session.get_outputs()]

  def warm_up(self, runs: int = 3) -> None:
    """onnxruntime's first runs are several times slower (allocation, kernel selection): do them
    before the first real frame, so start-up does not drop frames."""
    zeros = {n: np.zeros(s, np.float32) for n, s in self.contract.inputs.items()}
    for _ in range(runs):
      self.run(zeros)

  def ready(self, frame_id: int) -> bool:
    """Whether it has what it needs to run on this frame: the frame alone (an oracle needs the truth too)."""
    return True

  def run(self, inputs: dict[str, np.ndarray], frame_id: int | None = None) -> dict[str, np.ndarray]:
    """The outputs on `inputs` (`frame_id`, which frame they are of, matters only to an oracle)."""
    outs = self.session.run(self.output_names, inputs)
    return dict(zip(self.output_names, outs, strict=True))

  def median_ms(self, feed: dict[str, np.ndarray] | None = None, runs: int = 5) -> float:
    """How long a run takes here, the median of `runs` (on zeros unless given a feed), in ms."""
    feed = feed if feed is not None else {n: np.zeros(s, np.float32) for n, s in self.contract.inputs.items()}
    times = []
    for _ in range(runs):
      t0 = time.perf_counter()
      self.run(feed)
      times.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(times))
