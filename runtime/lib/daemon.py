"""What every daemon shares: a clean exit on SIGTERM, one-line fatal errors with an exit code
that tells the manager whether a restart can help, ready marks and the drive start handshake."""
from __future__ import annotations

import contextlib
import ctypes
import gc
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, NoReturn

from common.waiting import wait_until

# The exit code of a daemon that cannot start because of its inputs (a model file that fails its
# contract, an unknown car, a missing video, no bus): restarting cannot help, so the manager
# stops the run and shows the reason. sysexits.h's EX_CONFIG.
EXIT_CONFIG = 78
EXIT_TRANSIENT = 1
READER_TIMEOUT_S = 30.0  # lockstep: how long an output waits for its first reader

PR_SET_PDEATHSIG = 1


def daemon_setup(daemon: str, realtime: bool = False) -> None:
  """SIGTERM raises SystemExit, so atexit handlers (shared-memory cleanup, log flush) run; an
  unsafe runtime folder ends the daemon in one line as a configuration error. A `realtime` loop
  runs without the cyclic garbage collector, as openpilot's config_realtime_process does: a
  collection is a pause of milliseconds at a random step."""
  if realtime:
    gc.disable()
  signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
  default_hook = sys.excepthook

  def hook(kind, value, tb) -> None:
    from msgs.messaging import UnsafeRuntimeDir
    if issubclass(kind, UnsafeRuntimeDir):
      print(f"{daemon}: {value}", file=sys.stderr, flush=True)
      os._exit(EXIT_CONFIG)
    default_hook(kind, value, tb)

  sys.excepthook = hook


@contextlib.contextmanager
def signals_held(*signums: int):
  """Hold these signals back until the block ends. SIGTERM's handler raises SystemExit, and a block
  cut in half by it (bytes written, the note that they were not yet made) would be done twice.
  Python runs signal handlers in the main thread, whichever thread the kernel chose, so the
  handlers are swapped for ones that only note the signal; it is raised again at the end. Off
  the main thread no handler can be set, and none runs there either."""
  if threading.current_thread() is not threading.main_thread():
    yield
    return
  caught: list[int] = []
  before = {n: signal.signal(n, lambda signum, _frame: caught.append(signum)) for n in signums}
  try:
    yield
  finally:
    for n, handler in before.items():
      signal.signal(n, handler)
    for n in dict.fromkeys(caught):
      signal.raise_signal(n)  # now to its own handler


def fatal(daemon: str, message: str, code: int = EXIT_CONFIG) -> NoReturn:
  print(f"{daemon}: {message}", file=sys.stderr, flush=True)
  sys.exit(code)


def die_with_parent(parent_pid: int, sig: int = signal.SIGTERM) -> None:
  """For a child between fork and exec: the kernel sends `sig` when the parent dies, even of
  SIGKILL, so no daemon outlives its manager. Survives exec (not of set-uid programs)."""
  libc = ctypes.CDLL(None, use_errno=True)
  libc.prctl(PR_SET_PDEATHSIG, sig, 0, 0, 0)
  if os.getppid() != parent_pid:  # the parent died before prctl took effect
    os.kill(os.getpid(), sig)


def ready_path(daemon: str) -> Path:
  from msgs.messaging import ipc_dir
  return ipc_dir() / "ready" / daemon


def heartbeat(daemon: str) -> None:
  """Tell the manager this daemon's loop still turns (a ProcessConfig with `heartbeat`): its
  ready mark's time is the last turn."""
  with contextlib.suppress(FileNotFoundError):
    os.utime(ready_path(daemon), follow_symlinks=False)


def mark_ready(daemon: str, pm: Any = None, lockstep: bool = False) -> None:
  """Tell the manager this daemon finished starting (models loaded, sockets connected). In
  lockstep nothing published may be lost, so each of `pm`'s outputs first waits for a reader
  (ZeroMQ drops what goes out before a subscription is up)."""
  from msgs.messaging import create_private_file, private_dir, runtime_dir
  if lockstep and pm is not None:
    for service in pm.sock:
      pm.wait_for_subscriber(service, READER_TIMEOUT_S)
  runtime_dir()
  path = ready_path(daemon)
  private_dir(path.parent)
  create_private_file(path)


def wait_for_readers(daemon: str, pms: list[Any], readers: dict[str, int], timeout_s: float) -> None:
  """Before a drive starts: each output of these PubMasters waits for as many readers as `readers`
  gives it, as a subscription made late loses the first messages. After timeout_s in all it says
  which fell short and goes on."""
  deadline = time.monotonic() + timeout_s
  for pm in pms:
    for service in pm.sock:
      n = readers.get(service, 0)
      if n and not pm.wait_for_subscriber(service, max(0.0, deadline - time.monotonic()), n):
        print(f"{daemon}: fewer than {n} readers of {service} after {timeout_s:.0f} s; starting anyway",
              file=sys.stderr, flush=True)


def wait_for_start(sync_file: str | None, daemon: str, timeout: float = 120.0) -> int:
  """The drive processes' start handshake: say ready, then wait for the manager to write the
  monotonic ns at which the drive starts into `sync_file` (once every drive process is ready).
  Without a sync file: now."""
  if not sync_file:
    return time.monotonic_ns()
  mark_ready(daemon)
  path, start = Path(sync_file), []

  def written() -> bool:
    try:
      text = path.read_text().strip()
      if text:
        start.append(int(text))
    except (FileNotFoundError, ValueError):
      pass
    return bool(start)

  if wait_until(written, timeout, 0.002):
    return start[0]
  fatal(daemon, f"no start time in {sync_file} after {timeout:.0f} s", EXIT_TRANSIENT)
