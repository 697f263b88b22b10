"""Real ONNX models with the exact contracts whose outputs reveal their inputs, so a test can see
what a model daemon fed the model (a test double for the trained weights we cannot have)."""
import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from runtime.lib.model_contract import DEEPDIVE, SUPERCOMBO
from runtime.lib.supercombo_layout import STATE_IDX


def _io(contract):
  ins = [helper.make_tensor_value_info(n, TensorProto.FLOAT, list(s)) for n, s in contract.inputs.items()]
  outs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, list(s)) for n, s in contract.outputs.items()]
  return ins, outs


def _save(nodes, inits, contract, path):
  ins, outs = _io(contract)
  m = helper.make_model(helper.make_graph(nodes, "echo", ins, outs, inits), opset_imports=[helper.make_opsetid("", 17)])
  m.ir_version = 8
  onnx.checker.check_model(m)
  onnx.save(m, str(path))
  return path


def supercombo_echo(path, shape_override=None):
  """outputs[0] (best plan's x at t=0) = mean(initial_state); outputs[1] = mean(input_imgs);
  next state = initial_state + 1; everything else zero."""
  c = SUPERCOMBO if shape_override is None else type(SUPERCOMBO)("bad", {**SUPERCOMBO.inputs, **shape_override},
                                                                SUPERCOMBO.outputs)
  inits = [numpy_helper.from_array(np.zeros((1, STATE_IDX - 2), np.float32), "zeros"),
           numpy_helper.from_array(np.ones((1, 512), np.float32), "one"),
           numpy_helper.from_array(np.array([1, 1], np.int64), "shape11")]
  nodes = [
    helper.make_node("ReduceMean", ["initial_state"], ["state_mean"], keepdims=0),
    helper.make_node("Reshape", ["state_mean", "shape11"], ["state_mean11"]),
    helper.make_node("ReduceMean", ["input_imgs"], ["img_mean"], keepdims=0),
    helper.make_node("Reshape", ["img_mean", "shape11"], ["img_mean11"]),
    helper.make_node("Add", ["initial_state", "one"], ["next_state"]),
    helper.make_node("Concat", ["state_mean11", "img_mean11", "zeros", "next_state"], ["outputs"], axis=1),
  ]
  return _save(nodes, inits, c, path)


def deepdive_echo(path):
  """trajectory 0, point 0: raw x = log(mean(hidden) + 1), so the published x = mean(hidden) + 1;
  raw y = asinh(mean(input_imgs)); next hidden = hidden + 1."""
  inits = [numpy_helper.from_array(np.zeros((1, 5), np.float32), "logits"),
           numpy_helper.from_array(np.zeros((1, 493), np.float32), "rest"),
           numpy_helper.from_array(np.ones((2, 1, 512), np.float32), "one"),
           numpy_helper.from_array(np.array([1.0], np.float32), "one1"),
           numpy_helper.from_array(np.array([1, 1], np.int64), "shape11")]
  nodes = [
    helper.make_node("ReduceMean", ["hidden_state"], ["h_mean"], keepdims=0),
    helper.make_node("Add", ["h_mean", "one1"], ["h_mean1"]),
    helper.make_node("Log", ["h_mean1"], ["x_raw0"]),
    helper.make_node("Reshape", ["x_raw0", "shape11"], ["x_raw"]),
    helper.make_node("ReduceMean", ["input_imgs"], ["i_mean"], keepdims=0),
    helper.make_node("Asinh", ["i_mean"], ["y_raw0"]),
    helper.make_node("Reshape", ["y_raw0", "shape11"], ["y_raw"]),
    helper.make_node("Concat", ["logits", "x_raw", "y_raw", "rest"], ["plan"], axis=1),
    helper.make_node("Add", ["hidden_state", "one"], ["hidden_state_out"]),
  ]
  return _save(nodes, inits, DEEPDIVE, path)


def deepdive_nan(path):
  """A broken model file: NaN class logits, a trajectory whose exp() overflows, a NaN GRU state."""
  raw = np.zeros((1, 500), np.float32)
  raw[0, :5] = np.nan
  raw[0, 5] = 1e4  # x = exp(1e4): inf
  inits = [numpy_helper.from_array(raw, "raw"), numpy_helper.from_array(np.full((2, 1, 512), np.nan, np.float32), "nan")]
  nodes = [helper.make_node("Identity", ["raw"], ["plan"]),
           helper.make_node("Mul", ["hidden_state", "nan"], ["hidden_state_out"])]
  return _save(nodes, inits, DEEPDIVE, path)
