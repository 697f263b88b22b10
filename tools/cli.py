"""The `dualpilot` command. Each subcommand lives in its own module, imported only when used."""
from __future__ import annotations

import argparse
import importlib
import os
import sys

DEBUG_ENV = "DUALPILOT_DEBUG"
PYTHONS = ((3, 11), (3, 13))  # supported: 3.11 up to, not including, 3.13 (pyproject's requires-python)

# name -> (module with add_arguments(parser) and run(args) -> int, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
  "demo": ("tools.demo", "build stand-in models and the default drive, run dual vs single model, report"),
  "can-replay": ("tools.can_replay", "logged CAN onto a bus with its original timing"),
  "run": ("tools.run", "the whole stack against a logged drive, then its report"),
  "report": ("tools.report", "frame loss and latency of a run, from its log"),
  "compare": ("tools.compare", "two runs side by side"),
  "bench": ("tools.bench.repeat", "the same realtime run repeated per mode: median / min / max of loss and latency"),
  "sim": ("tools.sim.cli", "closed loop: the stack drives a simulated car on a rendered road (lockstep or realtime)"),
  "batch": ("tools.batch", "many segments, each a full stack run as a Ray task, pooled into one evaluation"),
  "eval": ("tools.eval", "the paper's imitation and comfort metrics of a run's plans"),
  "render": ("tools.render", "a run's frames with both plans, lanes and a bird's-eye view, as MP4 or PNGs"),
  "view": ("tools.view", "a run in Rerun: every service, the camera frames with the plans, latency per frame"),
  "logcat": ("tools.logcat", "print live messages of one service or all"),
  "replay": ("tools.replay", "one process fed a log's recorded inputs, its outputs compared with the log's"),
  "models": ("tools.models", "build stand-in models, export OP-Deepdive, check a model file"),
  "synth-drive": ("tools.synth_drive", "render a comma2k19-layout segment whose video follows a drive's poses"),
  "synth-drives": ("tools.synth_drives", "training drives on generated roads, most recovering from off-centre starts"),
  "train": ("tools.train.cli", "train OP-Deepdive on comma2k19-layout segments, as its repository does"),
}


def unsupported_python() -> str | None:
  """One line when this interpreter is not one dualpilot runs on (a run from source, not installed)."""
  if PYTHONS[0] <= sys.version_info[:2] < PYTHONS[1]:
    return None
  return (f"dualpilot: Python {sys.version.split()[0]} is not supported: dualpilot runs on Python 3.11 and 3.12 "
          "(opendbc 0.3.1 needs one of them); get one with `uv venv --python 3.12` or `pyenv install 3.12`")


def main(argv: list[str] | None = None) -> int:
  if (msg := unsupported_python()) is not None:
    print(msg, file=sys.stderr)
    return 1
  argv = sys.argv[1:] if argv is None else argv
  args = parser(argv[0] if argv else None).parse_args(argv)
  try:
    return int(importlib.import_module(args._module).run(args) or 0)
  except KeyboardInterrupt:
    return 130
  except Exception as e:  # no traceback reaches a user: one line, the traceback on request
    if os.environ.get(DEBUG_ENV):
      raise
    known = isinstance(e, user_errors())
    what = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    if known:
      print(f"{args.command}: {what}", file=sys.stderr)
      return 1
    print(f"{args.command}: unexpected {type(e).__name__}: {what} (run again with {DEBUG_ENV}=1 for the traceback, "
          f"and please report it)", file=sys.stderr)
    return 70  # sysexits' EX_SOFTWARE


def parser(command: str | None) -> argparse.ArgumentParser:
  """Every command with its help line; only the given one's module is imported for its options.
  Importing them all would cost each call about a second (onnx, torch's config, the simulator)."""
  top = argparse.ArgumentParser(prog="dualpilot", description=__doc__)
  sub = top.add_subparsers(dest="command", required=True, metavar="COMMAND")
  for name, (module, help_text) in COMMANDS.items():
    p = sub.add_parser(name, help=help_text, description=help_text)
    p.set_defaults(_module=module)
    if name == command:
      importlib.import_module(module).add_arguments(p)
  return top


def user_errors() -> tuple[type[Exception], ...]:
  """The errors that mean bad input (each message one line saying what is wrong and what to do)."""
  from car.bus import BusError
  from car.interface import CarError
  from common.comma2k19 import DriveError
  from msgs.messaging import UnsafeRuntimeDir
  from runtime.lib.model_contract import ContractError
  return (BusError, CarError, ContractError, DriveError, UnsafeRuntimeDir, OSError)


if __name__ == "__main__":
  sys.exit(main())
