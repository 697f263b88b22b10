"""manager: starts every process of the table as its own process in a private bus namespace,
watches them (a crashed daemon is restarted with backoff, logged in managerState, the others
keep running), and stops everything cleanly at the end of the drive or on Ctrl-C.
"""
from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from msgs.messaging import NAMESPACE_ENV, PubMaster, ipc_dir, new_message
from msgs.visionipc import SHM_DIR
from runtime.lib.daemon import ready_path
from runtime.process_config import PROCS, ProcessConfig, RunConfig

REPO = Path(__file__).resolve().parents[1]
MAX_RESTARTS = 5
BACKOFF_S = (0.5, 1.0, 2.0, 4.0, 8.0)
READY_TIMEOUT_S = 90.0
START_MARGIN_S = 0.2  # from the start time being written to the first frame: the drive processes read it
CLK_TCK = os.sysconf("SC_CLK_TCK")


@dataclass
class Managed:
  cfg: ProcessConfig
  args: list[str]
  proc: subprocess.Popen | None = None
  restarts: int = 0
  restart_at: float = 0.0
  finished: bool = False   # a drive process that ended the drive (exit 0), or one given up on
  exit_codes: list[int] = field(default_factory=list)
  cpu_done: float = 0.0    # CPU seconds of its earlier (restarted) runs
  cpu_now: float = 0.0     # CPU seconds of the current run, last sampled

  def sample_cpu(self) -> None:
    if self.proc is None:
      return
    try:
      fields = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
      self.cpu_now = (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime + stime
    except (OSError, IndexError, ValueError):
      pass

  @property
  def cpu_seconds(self) -> float:
    return self.cpu_done + self.cpu_now


class Manager:
  def __init__(self, cfg: RunConfig, netns: str | None = None, quiet: bool = False):
    self.cfg, self.netns, self.quiet = cfg, netns, quiet
    self.namespace = f"run{uuid.uuid4().hex[:10]}"
    self.env = {**os.environ, NAMESPACE_ENV: self.namespace, "PYTHONUNBUFFERED": "1"}
    self.procs: list[Managed] = []
    self.stderr_dir = cfg.out / "stderr"
    self.pm: PubMaster | None = None
    self.interrupted = False

  def say(self, msg: str) -> None:
    if not self.quiet:
      print(f"manager: {msg}", file=sys.stderr, flush=True)

  # --- processes ---

  def spawn(self, m: Managed) -> None:
    cmd = [sys.executable, "-m", m.cfg.module, *m.args]
    if m.cfg.netns and self.netns:
      cmd = ["ip", "netns", "exec", self.netns, *cmd]
    log = open(self.stderr_dir / f"{m.cfg.name}.log", "ab")  # noqa: SIM115 (the child owns it)
    nice = m.cfg.nice

    def set_priority() -> None:
      with contextlib.suppress(PermissionError):  # not root: every process at the default priority
        os.nice(nice)

    m.proc = subprocess.Popen(cmd, cwd=REPO, env=self.env, stdout=log, stderr=log, start_new_session=True,
                              preexec_fn=set_priority if nice else None)
    log.close()

  def start(self, cfgs: list[ProcessConfig]) -> None:
    for pc in cfgs:
      m = Managed(pc, pc.args(self.cfg))
      self.spawn(m)
      self.procs.append(m)

  def wait_ready(self, names: list[str]) -> list[str]:
    """Wait for the daemons' ready marks; those that died or never said so are returned."""
    deadline = time.monotonic() + READY_TIMEOUT_S
    pending = set(names)
    while pending and time.monotonic() < deadline:
      for m in self.procs:
        if m.cfg.name in pending:
          if ready_path(m.cfg.name).exists():
            pending.discard(m.cfg.name)
          elif m.proc.poll() is not None:
            pending.discard(m.cfg.name)
            self.say(f"{m.cfg.name} exited with {m.proc.returncode} while starting: {self.last_line(m)}")
      time.sleep(0.05)
    return sorted(pending)

  def last_line(self, m: Managed) -> str:
    try:
      lines = (self.stderr_dir / f"{m.cfg.name}.log").read_text(errors="replace").strip().splitlines()
      return lines[-1] if lines else "(no output)"
    except OSError:
      return "(no output)"

  def watch(self) -> bool:
    """One pass over the processes; True once the drive is over."""
    now = time.monotonic()
    for m in self.procs:
      if m.finished or m.proc is None:
        continue
      rc = m.proc.poll()
      if rc is None:
        continue
      if m.restart_at:
        if now >= m.restart_at:
          m.restart_at = 0.0
          m.restarts += 1
          self.say(f"restarting {m.cfg.name} (restart {m.restarts})")
          m.cpu_done, m.cpu_now = m.cpu_done + m.cpu_now, 0.0
          self.spawn(m)
        continue
      m.exit_codes.append(rc)
      if m.cfg.drive and rc == 0:
        m.finished = True
        continue
      if m.cfg.drive or m.restarts >= MAX_RESTARTS:
        self.say(f"{m.cfg.name} exited with {rc}: {self.last_line(m)}; not restarted")
        m.finished = True
        continue
      delay = BACKOFF_S[min(m.restarts, len(BACKOFF_S) - 1)]
      m.restart_at = now + delay
      self.say(f"{m.cfg.name} exited with {rc}: {self.last_line(m)}; restart in {delay} s")
    camerad = next((m for m in self.procs if m.cfg.name == "camerad"), None)
    return camerad is None or camerad.finished

  def publish_state(self) -> None:
    msg = new_message("managerState")
    ps = msg.managerState.init("processes", len(self.procs))
    for out, m in zip(ps, self.procs, strict=True):
      m.sample_cpu()
      out.cpuSeconds = m.cpu_seconds
      running = m.proc is not None and m.proc.poll() is None
      out.name, out.pid, out.running, out.restarts = m.cfg.name, m.proc.pid if m.proc else 0, running, m.restarts
      out.exitCode = m.exit_codes[-1] if m.exit_codes else 0
    self.pm.send("managerState", msg)

  def stop(self, names: list[str] | None = None, timeout: float = 5.0) -> None:
    targets = [m for m in self.procs if (names is None or m.cfg.name in names) and m.proc and m.proc.poll() is None]
    for m in targets:
      os.killpg(m.proc.pid, signal.SIGTERM)
    deadline = time.monotonic() + timeout
    for m in targets:
      try:
        m.proc.wait(max(0.1, deadline - time.monotonic()))
      except subprocess.TimeoutExpired:
        self.say(f"{m.cfg.name} did not stop in {timeout} s: killed")
        os.killpg(m.proc.pid, signal.SIGKILL)
        m.proc.wait()

  def cleanup(self) -> None:
    for p in SHM_DIR.glob(f"dualpilot-{self.namespace}-*"):
      p.unlink(missing_ok=True)
    d = ipc_dir(self.namespace)
    if d.exists():
      for p in sorted(d.rglob("*"), reverse=True):
        p.unlink() if not p.is_dir() else p.rmdir()
      d.rmdir()

  # --- a run ---

  def run(self, on_ready=None) -> int:
    cfg = self.cfg
    cfg.out.mkdir(parents=True, exist_ok=True)
    self.stderr_dir.mkdir(exist_ok=True)
    os.environ[NAMESPACE_ENV] = self.namespace
    self.pm = PubMaster(["managerState"])
    enabled = [pc for pc in PROCS if pc.enabled(cfg)]
    daemons = [pc for pc in enabled if not pc.drive]
    previous = signal.signal(signal.SIGINT, self._interrupt)
    try:
      self.start(daemons[:1])  # loggerd first: it must hear everything
      self.wait_ready([daemons[0].name])
      self.start(daemons[1:])
      not_ready = self.wait_ready([pc.name for pc in daemons[1:]])
      if not_ready:
        self.say(f"not ready after {READY_TIMEOUT_S:.0f} s: {', '.join(not_ready)}; the run goes on without them")
      if on_ready is not None:
        on_ready(self)
      # the drive processes set up (video open, bus joined, subscribers connected), say ready, and
      # wait for one start time: frames and CAN then keep the drive's relative timing
      cfg.sync_file = ipc_dir(self.namespace) / "drive_start"
      drive = [pc for pc in enabled if pc.drive]
      self.start(drive)
      late = self.wait_ready([pc.name for pc in drive])
      if late:
        self.say(f"not ready: {', '.join(late)}; the drive starts without them")
      tmp = cfg.sync_file.with_suffix(".tmp")
      tmp.write_text(str(time.monotonic_ns() + int(START_MARGIN_S * 1e9)))
      tmp.rename(cfg.sync_file)  # whole, at once
      next_state = time.monotonic()
      while not self.interrupted:
        if self.watch():
          break
        if time.monotonic() >= next_state:  # 2 Hz, on a fixed schedule
          self.publish_state()
          next_state += 0.5
        time.sleep(0.02)
      if self.interrupted:
        self.say("interrupted: stopping")
      time.sleep(0.5)  # the last frame's outputs travel through the stack
      self.publish_state()
      self.stop([m.cfg.name for m in self.procs if m.cfg.name != "loggerd"])
      time.sleep(0.3)
      self.stop(["loggerd"])  # last: it flushes what everyone said
    finally:
      signal.signal(signal.SIGINT, previous)
      self.stop()
      self.cleanup()
    return 130 if self.interrupted else 0

  def _interrupt(self, *_) -> None:
    self.interrupted = True

  def process(self, name: str) -> Managed | None:
    return next((m for m in self.procs if m.cfg.name == name), None)
