"""Layers import downward only: common (drive and video readers, constants) imports no other
package of the project; msgs, car and runtime never import tools."""
import ast
from pathlib import Path

from tests.conftest import REPO

ABOVE = {"common": {"msgs", "car", "runtime", "tools"}, "msgs": {"car", "runtime", "tools"}, "car": {"runtime", "tools"},
         "runtime": {"tools"}}


def imported_packages(path: Path) -> set[tuple[int, str]]:
  found = set()
  for node in ast.walk(ast.parse(path.read_text())):
    if isinstance(node, ast.Import):
      found |= {(node.lineno, a.name.split(".")[0]) for a in node.names}
    elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
      found.add((node.lineno, node.module.split(".")[0]))
  return found


def test_no_module_imports_a_layer_above_its_own():
  upward = [f"{path.relative_to(REPO)}:{line} imports {pkg}"
            for layer, above in ABOVE.items() for path in sorted((REPO / layer).rglob("*.py"))
            for line, pkg in imported_packages(path) if pkg in above]
  assert upward == []
