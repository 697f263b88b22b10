"""manager: starts every process of the table as its own process in a private bus namespace,
watches them, and stops everything cleanly at the end of the drive, on SIGINT, SIGTERM or
SIGHUP, or when the drive passes its deadline.

- A crashed daemon is restarted with backoff (logged in managerState); the others keep running.
- A daemon that exits with EXIT_CONFIG (its inputs are wrong: model contract, car, files) is
  not restarted: the run stops at once and fails with that daemon's one-line reason.
- A hung daemon (silent against the services table's rate while its inputs come, or stopped) is
  killed and restarted; camerad resumes after the last frame it published.
- No daemon outlives the manager: each gets a parent-death signal, and a reaper process removes
  the run's processes, sockets, shared memory and network namespace if the manager is SIGKILLed.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from common.paths import route_name, route_segments
from common.waiting import wait_until
from msgs.messaging import (
  NAMESPACE_ENV,
  PubMaster,
  create_private_file,
  decode_event,
  drain_sock_raw,
  ipc_dir,
  new_message,
  poller,
  runtime_dir,
  sub_sock,
)
from msgs.services import SERVICES
from msgs.visionipc import SHM_DIR, remove_namespace
from runtime import graph
from runtime.lib.cpu_budget import remove_stale
from runtime.lib.daemon import EXIT_CONFIG, die_with_parent, ready_path
from runtime.lib.route import full_camera_video
from runtime.process_config import PROCS, ProcessConfig, RunConfig, published

REPO = Path(__file__).resolve().parents[1]
MAX_RESTARTS = 5
BACKOFF_S = (0.5, 1.0, 2.0, 4.0, 8.0)
START_MARGIN_S = 0.2  # from the start time being written to the first frame: the drive processes read it
HANG_PERIODS = 20
HUNG_TERM_S = 2.0  # a hung process this long to end on SIGTERM (and flush) before SIGKILL
QUIET_S = 0.5  # after the last frame, this long without the awaited output: the stack is through
DRAIN_S = 10.0
EXIT_DEADLINE = 3
CLK_TCK = os.sysconf("SC_CLK_TCK")
PAGE_SIZE = os.sysconf("SC_PAGE_SIZE")
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class RunFailed(Exception):
  """The run cannot go on (a configuration error of one daemon); the message is one line."""


def proc_usage(pid: int) -> tuple[float, int, int] | None:
  """A process's CPU seconds (user + system), resident bytes and open files, from /proc; None
  when it is gone."""
  try:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK, int(fields[21]) * PAGE_SIZE, len(os.listdir(f"/proc/{pid}/fd"))
  except (OSError, IndexError, ValueError):
    return None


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
  started_at: float = 0.0  # monotonic s its current run started (drive processes: the drive's start)
  stopped_since: float = 0.0  # monotonic s it was first seen stopped (SIGSTOP), 0 while running
  unanswered_since: float = 0.0  # monotonic s its input first came after its last output, 0 if none
  hangs: int = 0
  memory_bytes: int = 0    # its resident set, last sampled
  open_files: int = 0      # its open file descriptors, last sampled

  def proc_state(self) -> str:
    try:
      return Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError, AttributeError):
      return "?"

  def sample(self) -> None:
    """Its CPU time, resident memory and open files now (what a soak watches for leaks)."""
    if self.proc is not None and (usage := proc_usage(self.proc.pid)) is not None:
      self.cpu_now, self.memory_bytes, self.open_files = usage

  @property
  def cpu_seconds(self) -> float:
    return self.cpu_done + self.cpu_now

  @property
  def running(self) -> bool:
    return self.proc is not None and self.proc.poll() is None


class Heard:
  """When each watched service was last heard (by the manager's clock), and camerad's last
  frame. Raw frames with conflate: the manager pays no decoding for watching."""

  def __init__(self, services: set[str]):
    self.socks = {s: sub_sock(s, conflate=True) for s in services}
    self.last: dict[str, float] = dict.fromkeys(services, 0.0)
    self.last_frame_id = -1

  def update(self) -> None:
    now = time.monotonic()
    for s, sock in self.socks.items():
      frames = drain_sock_raw(sock)
      if frames:
        self.last[s] = now
        if s == "roadCameraState":
          with contextlib.suppress(ValueError):
            self.last_frame_id = max(self.last_frame_id, decode_event(frames[-1], s).roadCameraState.frameId)

  def wait_quiet(self, service: str, quiet_s: float, deadline_s: float) -> bool:
    """A drain: wait until `service` has been silent for quiet_s (its last input handled), at most deadline_s."""
    wait = poller([self.socks[service]])
    end = time.monotonic() + deadline_s
    self.update()
    while (now := time.monotonic()) < end:
      if now - self.last[service] >= quiet_s:
        return True
      wait.poll(max(1, int((min(end, self.last[service] + quiet_s) - now) * 1000)))
      self.update()
    return False

  def close(self) -> None:
    for sock in self.socks.values():
      sock.close()


class Manager:
  def __init__(self, cfg: RunConfig, netns: str | None = None, quiet: bool = False,
               table: list[ProcessConfig] | None = None):
    cfg.make_absolute()
    self.cfg, self.netns, self.quiet = cfg, netns, quiet
    self.table = PROCS if table is None else table  # a simulator puts its own drive process in camerad's place
    self.namespace = f"run{uuid.uuid4().hex[:10]}"
    self.env = {**os.environ, NAMESPACE_ENV: self.namespace, "PYTHONUNBUFFERED": "1"}
    self.procs: list[Managed] = []
    self.stderr_dir = cfg.out / "stderr"
    self.pm: PubMaster | None = None
    self.heard: Heard | None = None
    self.reaper: subprocess.Popen | None = None
    self.signal_received = 0
    self.drive_started = 0.0
    self.failure = ""  # the one-line reason of a run that failed (configuration error)
    self.on_ready = None  # called with the manager once the daemons are ready (tests inject faults there)

  def say(self, msg: str) -> None:
    if not self.quiet:
      print(f"manager: {msg}", file=sys.stderr, flush=True)

  @property
  def interrupted(self) -> bool:
    return self.signal_received != 0

  # --- processes ---

  def spawn(self, m: Managed, extra: list[str] | None = None) -> None:
    cmd = [sys.executable, "-m", m.cfg.module, *m.args, *(extra or [])]
    if m.cfg.netns and self.netns:
      cmd = ["ip", "netns", "exec", self.netns, *cmd]  # ip execs the command: the pid stays the daemon's
    fd = os.open(self.stderr_dir / f"{m.cfg.name}.log", os.O_WRONLY | os.O_CREAT | os.O_APPEND | os.O_NOFOLLOW, 0o644)
    nice, realtime, parent = m.cfg.nice, m.cfg.realtime, os.getpid()

    def in_child() -> None:
      die_with_parent(parent)
      if nice:
        with contextlib.suppress(PermissionError):  # not root: every process at the default priority
          os.nice(nice)
      if realtime:  # the kernel keeps 5% of each second for others (sched_rt_runtime_us)
        with contextlib.suppress(PermissionError):
          os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(realtime))

    try:
      m.proc = subprocess.Popen(cmd, cwd=REPO, env=self.env, stdout=fd, stderr=fd, start_new_session=True,
                                preexec_fn=in_child)
    finally:
      os.close(fd)
    m.started_at, m.stopped_since, m.unanswered_since = time.monotonic(), 0.0, 0.0
    self.tell_reaper(str(m.proc.pid))

  def start(self, cfgs: list[ProcessConfig]) -> None:
    for pc in cfgs:
      m = Managed(pc, pc.args(self.cfg))
      self.spawn(m)
      self.procs.append(m)

  def wait_ready(self, names: list[str]) -> list[str]:
    """Wait for the daemons' ready marks; those that died or never said so are returned. A
    configuration error of any of them ends the run."""
    pending = set(names)

    def settled() -> bool:
      for m in self.procs:
        if m.cfg.name in pending:
          if ready_path(m.cfg.name).exists():
            pending.discard(m.cfg.name)
          elif m.proc.poll() is not None:
            self.check_config_error(m, m.proc.returncode)
            pending.discard(m.cfg.name)
            self.say(f"{m.cfg.name} exited with {m.proc.returncode} while starting: {self.last_line(m)}")
      return not pending or self.interrupted

    wait_until(settled, self.cfg.ready_timeout, 0.05)
    return sorted(pending)

  def last_line(self, m: Managed) -> str:
    try:
      lines = (self.stderr_dir / f"{m.cfg.name}.log").read_text(errors="replace").strip().splitlines()
      return lines[-1] if lines else "(no output)"
    except OSError:
      return "(no output)"

  def check_config_error(self, m: Managed, rc: int) -> None:
    if rc == EXIT_CONFIG:
      m.finished = True
      raise RunFailed(self.last_line(m))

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
          self.spawn(m, self.resume_args(m))
        continue
      m.exit_codes.append(rc)
      self.check_config_error(m, rc)
      if m.cfg.drive and rc == 0:
        m.finished = True
        continue
      if m.restarts >= MAX_RESTARTS:
        self.say(f"{m.cfg.name} exited with {rc}: {self.last_line(m)}; not restarted")
        m.finished = True
        continue
      delay = BACKOFF_S[min(m.restarts, len(BACKOFF_S) - 1)]
      m.restart_at = now + delay
      self.say(f"{m.cfg.name} exited with {rc}: {self.last_line(m)}; restart in {delay} s")
    ends = [m for m in self.procs if m.cfg.ends_drive]
    return not ends or all(m.finished for m in ends)

  def resume_args(self, m: Managed) -> list[str]:
    if m.cfg.resume is None or self.heard is None:
      return []
    return m.cfg.resume(self.heard.last_frame_id)

  # --- liveness ---

  def hang_timeout(self, m: Managed) -> float:
    periods = HANG_PERIODS / SERVICES[m.cfg.publishes].frequency if m.cfg.publishes else 0.0
    return max(self.cfg.hang_seconds, periods) + m.cfg.may_wait(self.cfg)

  def hang_reason(self, m: Managed, now: float) -> str | None:
    """Why `m` hangs, or None: the first of three detectors that finds it stopped by a signal,
    silent on its output, or with its loop's heartbeat stale. The last two start once its
    start-up grace has passed, from its start or the drive's, whichever is later."""
    stopped = self.stopped(m, now)
    since = m.started_at if not m.cfg.drive else max(m.started_at, self.drive_started)
    if stopped or not since or now - since < self.cfg.startup_grace:
      return stopped
    timeout = self.hang_timeout(m)
    return self.silent(m, now, since, timeout) or self.heartbeat_stale(m, now, since, timeout)

  def stopped(self, m: Managed, now: float) -> str | None:
    """Stopped (SIGSTOP, a debugger) for longer than the hang time: it answers nothing."""
    if m.proc_state() != "T":
      m.stopped_since = 0.0
      return None
    m.stopped_since = m.stopped_since or now
    return f"stopped for {now - m.stopped_since:.1f} s" if now - m.stopped_since > self.cfg.hang_seconds else None

  def silent(self, m: Managed, now: float, since: float, timeout: float) -> str | None:
    """No output for `timeout`; for a process fed by another, counted from the first input it
    has not answered."""
    if not m.cfg.publishes:
      return None
    last_out = max(self.heard.last[m.cfg.publishes], since)
    if m.cfg.fed_by is None:
      waiting = last_out
    else:
      if self.heard.last[m.cfg.fed_by] > last_out and not m.unanswered_since:
        m.unanswered_since = now
      elif self.heard.last[m.cfg.fed_by] <= last_out:
        m.unanswered_since = 0.0
      waiting = m.unanswered_since or now
    if now - waiting <= timeout:
      return None
    after = f" after its {m.cfg.fed_by} came" if m.cfg.fed_by else ""
    return f"published no {m.cfg.publishes} for {now - waiting:.1f} s{after}"

  def heartbeat_stale(self, m: Managed, now: float, since: float, timeout: float) -> str | None:
    """Its loop's ready mark not touched for `timeout` (both times on the wall clock: the mark's
    mtime and now)."""
    if not m.cfg.heartbeat:
      return None
    try:
      idle = min(time.time() - ready_path(m.cfg.name).stat().st_mtime, now - since)
    except FileNotFoundError:
      idle = 0.0  # not ready yet: the start handshake's own deadline covers it
    return f"its loop stopped: no heartbeat for {idle:.1f} s" if idle > timeout else None

  def check_liveness(self) -> None:
    self.heard.update()
    now = time.monotonic()
    for m in self.procs:
      if m.finished or m.restart_at or not m.running:
        continue
      reason = self.hang_reason(m, now)
      if reason:
        m.hangs += 1
        self.say(f"{m.cfg.name} hangs ({reason}): killed, to be restarted")
        self.end_hung(m)

  def end_hung(self, m: Managed) -> None:
    """SIGKILL; one that `flushes` gets SIGTERM (and SIGCONT, should it be stopped) first, so that
    it writes what it holds (loggerd its last second), and SIGKILL only when it does not end
    within HUNG_TERM_S. The others' output while hung is lost either way."""
    if m.cfg.flushes:
      with contextlib.suppress(ProcessLookupError):
        os.killpg(m.proc.pid, signal.SIGTERM)
        os.killpg(m.proc.pid, signal.SIGCONT)
      try:
        m.proc.wait(HUNG_TERM_S)
        return
      except subprocess.TimeoutExpired:
        pass
    with contextlib.suppress(ProcessLookupError):
      os.killpg(m.proc.pid, signal.SIGKILL)
    m.proc.wait()

  # --- state and stopping ---

  def publish_state(self) -> None:
    msg, stats = new_message("managerState"), new_message("processStats")
    ps = msg.managerState.init("processes", len(self.procs))
    accounts = stats.processStats.init("processes", len(self.procs))
    for out, account, m in zip(ps, accounts, self.procs, strict=True):
      m.sample()
      out.name, out.pid, out.running = m.cfg.name, m.proc.pid if m.proc else 0, m.running
      out.exitCode = m.exit_codes[-1] if m.exit_codes else 0
      account.name, account.restarts, account.cpuSeconds, account.hangs = m.cfg.name, m.restarts, m.cpu_seconds, m.hangs
      account.memoryBytes, account.openFiles = m.memory_bytes, m.open_files
    self.pm.send("managerState", msg)
    self.pm.send("processStats", stats)

  def stop(self, names: list[str] | None = None, timeout: float = 5.0) -> None:
    targets = [m for m in self.procs if (names is None or m.cfg.name in names) and m.running]
    for m in targets:
      for sig in (signal.SIGTERM, signal.SIGCONT):  # a stopped daemon must see its SIGTERM
        with contextlib.suppress(ProcessLookupError):
          os.killpg(m.proc.pid, sig)
    deadline = time.monotonic() + timeout
    for m in targets:
      try:
        m.proc.wait(max(0.1, deadline - time.monotonic()))
      except subprocess.TimeoutExpired:
        self.say(f"{m.cfg.name} did not stop in {timeout} s: killed")
        with contextlib.suppress(ProcessLookupError):
          os.killpg(m.proc.pid, signal.SIGKILL)
        m.proc.wait()

  def cleanup(self) -> None:
    remove_namespace(self.namespace)
    remove_stale()  # the model daemons' CPU caps (a budget by quota): empty once they exited

  def start_reaper(self) -> None:
    self.reaper = subprocess.Popen(
      [sys.executable, "-m", "runtime.lib.reaper", "--ipc-dir", str(ipc_dir(self.namespace)), "--shm-dir", str(SHM_DIR),
       "--shm-prefix", f"dualpilot-{self.namespace}-", *(["--netns", self.netns] if self.netns else [])],
      cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=sys.stderr, start_new_session=True, text=True)

  def tell_reaper(self, line: str) -> None:
    if self.reaper is not None and self.reaper.stdin is not None:
      with contextlib.suppress(BrokenPipeError, ValueError):
        self.reaper.stdin.write(line + "\n")
        self.reaper.stdin.flush()

  # --- a run ---

  def keep_previous_log(self) -> None:
    """A run into a folder that holds an earlier run's log (its route's segment folders, or an
    older run's log/): that log moves into previous/, replacing what was there. The folder then
    holds one route, this run's."""
    out = self.cfg.out
    earlier = route_segments(out) + ([out / "log"] if (out / "log").is_dir() else [])
    if earlier:
      old = out / "previous"
      shutil.rmtree(old, ignore_errors=True)
      old.mkdir()
      for p in earlier:
        p.rename(old / p.name)
      self.say(f"{out} held an earlier run's log: moved to {old}")

  def name_route(self) -> None:
    """The log's route name and the video it keeps (when camerad replays one)."""
    cfg = self.cfg
    cfg.route = cfg.route or route_name(cfg.drive)
    if cfg.video is None and any(pc.replays_video and pc.enabled(cfg) for pc in self.table):
      cfg.video = full_camera_video(cfg.drive)  # camerad says what is wrong with the drive

  def run(self, on_ready=None) -> int:
    """0 when the drive played to its end; 1 on a configuration error, EXIT_DEADLINE when the drive
    passed its deadline, 128 + the signal when stopped by one. The log is kept in every case."""
    cfg = self.cfg
    cfg.out.mkdir(parents=True, exist_ok=True)
    self.keep_previous_log()
    self.name_route()
    cfg.published = published(cfg, self.table)
    (cfg.out / "run.json").write_text(cfg.to_json())
    self.stderr_dir.mkdir(exist_ok=True)
    os.environ[NAMESPACE_ENV] = self.namespace
    runtime_dir(self.namespace)
    self.start_reaper()
    previous = {sig: signal.signal(sig, self._on_signal) for sig in STOP_SIGNALS}
    self.on_ready = on_ready
    rc = 0
    try:
      self.pm = PubMaster(graph.manager().outputs)
      rc = self.play()
    except RunFailed as e:
      self.failure = str(e)  # the caller says it, in one line
      rc = 1
    finally:
      for sig, handler in previous.items():
        signal.signal(sig, handler)
      self.stop()
      if self.heard is not None:
        self.heard.close()
      self.cleanup()
      self.tell_reaper("done")
      if self.reaper is not None:
        self.reaper.stdin.close()
        self.reaper.wait(5)
    return rc

  def play(self) -> int:
    cfg = self.cfg
    enabled = [pc for pc in self.table if pc.enabled(cfg)]
    daemons = [pc for pc in enabled if not pc.drive]
    self.heard = Heard({s for pc in enabled for s in (pc.publishes, pc.fed_by) if s})
    self.start(daemons[:1])  # loggerd first: it must hear everything
    self.wait_ready([daemons[0].name])
    self.start(daemons[1:])
    not_ready = self.wait_ready([pc.name for pc in daemons[1:]])
    if not_ready and not self.interrupted:
      self.say(f"not ready after {self.cfg.ready_timeout:.0f} s: {', '.join(not_ready)}; the run goes on without them")
    if self.on_ready is not None:
      self.on_ready(self)
    # the drive processes set up (video open, bus joined, subscribers connected), say ready, and
    # wait for one start time: frames and CAN then keep the drive's relative timing
    cfg.sync_file = ipc_dir(self.namespace) / "drive_start"
    drive = [pc for pc in enabled if pc.drive]
    if not self.interrupted:
      self.start(drive)
      late = self.wait_ready([pc.name for pc in drive])
      if late and not self.interrupted:
        self.say(f"not ready: {', '.join(late)}; the drive starts without them")
      tmp = cfg.sync_file.with_suffix(".tmp")
      create_private_file(tmp, str(time.monotonic_ns() + int(START_MARGIN_S * 1e9)).encode(), exclusive=True)
      tmp.rename(cfg.sync_file)  # whole, at once
      self.drive_started = time.monotonic()
    rc = self.drive_loop()
    if rc == 0 and not self.interrupted:  # a drain: the last frame's outputs travel through the stack
      self.heard.wait_quiet(cfg.drained_by(), QUIET_S * cfg.slow, DRAIN_S * cfg.slow)
    self.publish_state()
    self.stop([m.cfg.name for m in self.procs if m.cfg.name != "loggerd"])
    self.stop(["loggerd"])  # last: it drains what everyone said (runtime/loggerd.py), then flushes
    return rc

  def drive_loop(self) -> int:
    deadline = self.drive_started + self.cfg.drive_deadline()
    next_state = next_watch = time.monotonic()
    while not self.interrupted:
      if self.watch():
        return 0
      now = time.monotonic()
      if now >= next_watch:  # 10 Hz
        self.check_liveness()
        next_watch += 0.1
      if now >= next_state:  # 2 Hz, on a fixed schedule
        self.publish_state()
        next_state += 0.5
      if now > deadline:
        self.say(f"the drive did not end within its deadline of {self.cfg.drive_deadline():.0f} s "
                 f"(last frame published: {self.heard.last_frame_id}); stopping, the log is kept")
        return EXIT_DEADLINE
      time.sleep(0.02)  # the manager's own 50 Hz loop (rate keeping)
    self.say(f"{signal.Signals(self.signal_received).name}: stopping")
    return 128 + self.signal_received

  def _on_signal(self, signum, _frame) -> None:
    self.signal_received = signum

  def process(self, name: str) -> Managed | None:
    return next((m for m in self.procs if m.cfg.name == name), None)
