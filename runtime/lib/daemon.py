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


def wait_for_start(sync_file: str | None, daemon: str, timeout: float = 120.0) -> int:
  """The drive processes' start handshake: say ready, then wait for the manager to write the
  monotonic ns at which the drive starts into `sync_file` (once every drive process is ready).
  Without a sync file: now."""
  import time
  from pathlib import Path
  if not sync_file:
    return time.monotonic_ns()
  mark_ready(daemon)
  path, deadline = Path(sync_file), time.monotonic() + timeout
  while time.monotonic() < deadline:
    try:
      text = path.read_text().strip()
      if text:
        return int(text)
    except (FileNotFoundError, ValueError):
      pass
    time.sleep(0.002)
  fatal(daemon, f"no start time in {sync_file} after {timeout:.0f} s")
