"""The declared I/O contracts of the two models, and the check every model file must pass at
start-up: a file that does not match is refused with one line naming expected and actual I/O."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

STAND_IN_KEY = "dualpilot_stand_in"
CONTRACT_KEY = "dualpilot_contract"
WEIGHTS_KEY = "dualpilot_weights"  # where trained weights came from, e.g. "trained on synthetic drives"


def weights_note(meta: dict[str, str]) -> str:
  """What a model file says of its weights, in a report's words."""
  if meta.get(STAND_IN_KEY) == "true":
    return "stand-in weights"
  return meta.get(WEIGHTS_KEY) or "as shipped in the file"


@dataclass(frozen=True)
class Contract:
  name: str
  inputs: dict[str, tuple[int, ...]]
  outputs: dict[str, tuple[int, ...]]


SUPERCOMBO = Contract(
  "supercombo-0.8",
  inputs={"input_imgs": (1, 12, 128, 256), "desire": (1, 8), "traffic_convention": (1, 2), "initial_state": (1, 512)},
  outputs={"outputs": (1, 6472)},
)

# OP-Deepdive SequencePlanningNetwork as exported by `dualpilot models export-deepdive`: the raw
# 500 outputs (5 logits, then 5 x 33 x 3 before exp/sinh) and the GRU state in and out.
DEEPDIVE = Contract(
  "deepdive",
  inputs={"input_imgs": (1, 6, 128, 256), "hidden_state": (2, 1, 512)},
  outputs={"plan": (1, 500), "hidden_state_out": (2, 1, 512)},
)

CONTRACTS = {c.name: c for c in (SUPERCOMBO, DEEPDIVE)}


class ContractError(Exception):
  """A model file that cannot serve its contract; the message is one line."""


def _fmt(io: dict[str, tuple]) -> str:
  return " ".join(f"{n}{tuple(s)}" for n, s in io.items()) or "(none)"


def _dims(shape: list) -> tuple:
  # symbolic dims (e.g. a named batch axis) stand for 1 here: we always run batch 1
  return tuple(d if isinstance(d, int) else 1 for d in shape)


def session_io(session) -> tuple[dict[str, tuple], dict[str, tuple]]:
  ins = {i.name: _dims(i.shape) for i in session.get_inputs()}
  outs = {o.name: _dims(o.shape) for o in session.get_outputs()}
  return ins, outs


def matches(session, contract: Contract) -> bool:
  ins, outs = session_io(session)
  return ins == contract.inputs and outs == contract.outputs


def check(session, contract: Contract, path: Path | str) -> None:
  ins, outs = session_io(session)
  if ins != contract.inputs or outs != contract.outputs:
    raise ContractError(f"{path}: does not match the {contract.name} contract: expected inputs {_fmt(contract.inputs)} "
                        f"outputs {_fmt(contract.outputs)}; got inputs {_fmt(ins)} outputs {_fmt(outs)}")
  for i in session.get_inputs():
    if i.type != "tensor(float)":
      raise ContractError(f"{path}: input {i.name} is {i.type}, the {contract.name} contract needs tensor(float)")
