"""The `dualpilot` command. Each subcommand lives in its own module, imported only when used."""
from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module with add_arguments(parser) and run(args) -> int, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
  "demo": ("tools.demo", "build stand-in models and the default drive, run dual vs single model, report"),
  "can-replay": ("tools.can_replay", "logged CAN onto a bus with its original timing"),
  "run": ("tools.run", "the whole stack against a logged drive, then its report"),
  "report": ("tools.report", "frame loss and latency of a run, from its log"),
  "compare": ("tools.compare", "two runs side by side"),
  "eval": ("tools.eval", "the paper's imitation and comfort metrics of a run's plans"),
  "render": ("tools.render", "a run's frames with both plans, lanes and a bird's-eye view, as MP4 or PNGs"),
  "logcat": ("tools.logcat", "print live messages of one service or all"),
  "models": ("tools.models", "build stand-in models, export OP-Deepdive, check a model file"),
  "synth-drive": ("tools.synth_drive", "render a comma2k19-layout segment whose video follows a drive's poses"),
}


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(prog="dualpilot", description=__doc__)
  sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
  for name, (module, help_text) in COMMANDS.items():
    p = sub.add_parser(name, help=help_text, description=help_text)
    p.set_defaults(_module=module)
    importlib.import_module(module).add_arguments(p)
  args = parser.parse_args(argv)
  return int(importlib.import_module(args._module).run(args) or 0)


if __name__ == "__main__":
  sys.exit(main())
