"""The `dualpilot` command line: every command's options build, and a call imports only the
module of the command it runs."""
import subprocess
import sys

import pytest

from tests.conftest import REPO
from tools.cli import COMMANDS, parser


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_each_command_builds_its_options_and_its_help(command, capsys):
  with pytest.raises(SystemExit) as e:
    parser(command).parse_args([command, "--help"])
  assert e.value.code == 0
  assert capsys.readouterr().out.startswith(f"usage: dualpilot {command}")


def test_a_call_imports_its_own_command_only():
  code = ("import sys; from tools.cli import main\n"
          "try:\n  main(['report', '--help'])\nexcept SystemExit:\n  pass\n"
          "print(' '.join(sorted(m for m in sys.modules if m.startswith('tools.'))))")
  r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
  assert r.returncode == 0, r.stderr
  loaded = set(r.stdout.split("\n")[-2].split())
  assert "tools.report" in loaded
  others = {module for name, (module, _) in COMMANDS.items() if name != "report" and module != "tools.report"}
  assert not loaded & others, loaded & others


def test_an_unknown_command_gets_the_list_of_commands():
  r = subprocess.run([sys.executable, "-m", "tools.cli", "rn"], cwd=REPO, capture_output=True, text=True, timeout=60)
  assert r.returncode == 2 and "invalid choice: 'rn'" in r.stderr and "'run'" in r.stderr
