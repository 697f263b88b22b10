"""Shared constants of the model contracts (openpilot 0.8.x and OP-Deepdive)."""
import numpy as np

TRAJECTORY_SIZE = 33
T_IDXS = np.array([10.0 * (i / 32) ** 2 for i in range(TRAJECTORY_SIZE)], dtype=np.float32)  # s
T_IDXS_F64 = np.array([10.0 * (i / 32) ** 2 for i in range(TRAJECTORY_SIZE)])  # exact, for derivatives
X_IDXS = np.array([192.0 * (i / 32) ** 2 for i in range(TRAJECTORY_SIZE)], dtype=np.float32)  # m
MODEL_FREQ = 20  # Hz
# lockstep: a frame's plan is stamped, and used by controlsd, this long after its EOF: the dual
# stack's EOF -> merged modelV2 p50 in realtime here (32.8 ms, BENCHMARKS.md), rounded up
LOCKSTEP_MODEL_LATENCY = 0.035  # s
LOCKSTEP_TIMEOUT = 5.0  # s a lockstep daemon waits for its step's answer before it reports a stall
