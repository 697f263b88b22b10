"""`dualpilot compare DIR_A DIR_B`: two runs side by side (see tools/report.py)."""
from tools.report import add_compare_arguments as add_arguments
from tools.report import run_compare as run

__all__ = ["add_arguments", "run"]
