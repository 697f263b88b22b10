"""What every daemon shares: turning SIGTERM into a clean exit, and a one-line fatal error."""
from __future__ import annotations

import signal
import sys
from typing import NoReturn


def exit_on_sigterm() -> None:
  """SIGTERM raises SystemExit, so atexit handlers (shared-memory cleanup, log flush) run."""
  signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))


def fatal(daemon: str, message: str, code: int = 1) -> NoReturn:
  print(f"{daemon}: {message}", file=sys.stderr, flush=True)
  sys.exit(code)


def ready_path(daemon: str):
  from msgs.messaging import ipc_dir
  return ipc_dir() / "ready" / daemon


def mark_ready(daemon: str) -> None:
  """Tell the manager this daemon finished starting (models loaded, sockets connected)."""
  path = ready_path(daemon)
  path.parent.mkdir(parents=True, exist_ok=True)
  path.touch()
