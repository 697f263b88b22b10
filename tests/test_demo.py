"""`dualpilot demo`, the README's first command, end to end: the full stand-ins and the default
drive (built into the cache on first use, as on a fresh machine), a dual run and a Supercombo-only
run on the CAN path it picks, the report and the comparison."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.process


def test_demo_runs_both_modes_and_compares_them(tmp_path):
  out = tmp_path / "demo"
  r = subprocess.run([sys.executable, "-m", "tools.cli", "demo", "--seconds", "3", "--out", str(out)], cwd=REPO,
                     capture_output=True, text=True, timeout=900)
  assert r.returncode == 0, r.stderr[-3000:]
  assert "Traceback" not in r.stderr
  for mode in ("dual", "supercombo"):
    report = json.loads((out / mode / "report.json").read_text())
    assert report["mode"] == mode and report["frames"] == 60  # 3 s at 20 Hz, every frame announced
    assert report["models"]["supercombo"]["processed"] > 0
  assert "mode dual" in r.stdout  # the dual run's report
  assert "A: dual" in r.stdout and "B: supercombo" in r.stdout  # and the comparison
