import itertools
import os
import shutil
import subprocess
import sys
import textwrap
import time
import uuid
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
EXAMPLE_SEGMENT = REPO.parent / "shared/data/comma2k19/Example_1/b0c9d2329ad1606b|2018-08-02--08-34-47/40"


BUS_BEFORE = pytest.StashKey[set]()


def bus_leftovers() -> set[str]:
  """Every bus namespace's folder (ipc sockets, ready marks) and frame ring on this machine."""
  from msgs.messaging import IPC_ROOT_ENV
  from msgs.visionipc import SHM_DIR
  root = Path(os.environ.get(IPC_ROOT_ENV, "/tmp"))
  return {str(p) for p in root.glob("dualpilot-*") if p.is_dir()} | {str(p) for p in SHM_DIR.glob("dualpilot-*")}


def pytest_sessionstart(session):
  session.config.stash[BUS_BEFORE] = bus_leftovers()


def pytest_sessionfinish(session, exitstatus):
  """Whatever makes a bus namespace removes it (runs, replays, benches): the suite fails on any
  folder or frame ring it left behind, beyond what was there when it started."""
  left = sorted(bus_leftovers() - session.config.stash.get(BUS_BEFORE, set()))
  if left and exitstatus == 0:
    print(f"\nthe suite left {len(left)} bus namespace files behind: {', '.join(left[:5])}", file=sys.stderr)
    session.exitstatus = 1


@pytest.fixture(autouse=True)
def bus_namespace(monkeypatch, tmp_path):
  """Every test gets its own bus namespace, so tests (and stacks) never see each other."""
  ns = f"t{uuid.uuid4().hex[:10]}"
  monkeypatch.setenv("DUALPILOT_NAMESPACE", ns)
  monkeypatch.delenv("DUALPILOT_ZMQ_TCP", raising=False)
  yield ns
  from msgs.messaging import ipc_dir
  from msgs.visionipc import SHM_DIR
  shutil.rmtree(ipc_dir(ns), ignore_errors=True)  # the test's sockets; its processes are gone by now
  for seg in SHM_DIR.glob(f"dualpilot-{ns}-*"):
    seg.unlink(missing_ok=True)


@pytest.fixture
def spawn():
  """Start Python code in a real child process (inheriting the test's bus namespace)."""
  procs: list[subprocess.Popen] = []

  def _spawn(code: str, env: dict | None = None, **kw) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", textwrap.dedent(code)], cwd=REPO,
                         env={**os.environ, **(env or {})}, **kw)
    procs.append(p)
    return p

  yield _spawn
  for p in procs:  # SIGTERM first: children that handle it clean up (shared memory, sockets)
    if p.poll() is None:
      p.terminate()
  for p in procs:
    try:
      p.wait(5)
    except subprocess.TimeoutExpired:
      p.kill()
      p.wait()


@pytest.fixture(scope="session")
def example_segment(tmp_path_factory) -> Path:
  """comma2k19's example segment; without the shared copy beside the checkout, the 30 s of it the
  repository ships (tools/data/default_drive) laid out the same way (its route folder, no CAR)."""
  if EXAMPLE_SEGMENT.is_dir():
    return EXAMPLE_SEGMENT
  from tools.synth_drive import DEFAULT_DRIVE
  seg = tmp_path_factory.mktemp("comma2k19") / EXAMPLE_SEGMENT.parent.name / EXAMPLE_SEGMENT.name
  shutil.copytree(DEFAULT_DRIVE, seg, ignore=shutil.ignore_patterns("CAR"))
  return seg


@pytest.fixture(scope="session")
def synth_drive_10s(tmp_path_factory) -> Path:
  """A real 10 s drive: the bundled example poses and CAN, with rendered HEVC video."""
  from tools.synth_drive import DEFAULT_DRIVE, synth_drive
  out = tmp_path_factory.mktemp("drive") / "synth10"
  synth_drive(DEFAULT_DRIVE, out, seconds=10.0, progress=False)
  return out


@pytest.fixture
def netns():
  """A private network namespace with multicast routed on its loopback: python-can's
  udp_multicast bus crosses processes there (this kernel has no SocketCAN). Deleted after."""
  if os.geteuid() != 0 or shutil.which("ip") is None:
    pytest.skip("network namespaces need root and iproute2 (`ip`)")
  name = f"dp{uuid.uuid4().hex[:8]}"
  r = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True)
  if r.returncode != 0:
    pytest.skip(f"cannot create a network namespace: {r.stderr.strip()}")
  try:
    subprocess.run(["ip", "netns", "exec", name, "ip", "link", "set", "lo", "up"], check=True)
    subprocess.run(["ip", "netns", "exec", name, "ip", "route", "add", "224.0.0.0/4", "dev", "lo"], check=True)
    yield name
  finally:
    subprocess.run(["ip", "netns", "del", name], capture_output=True)


def in_netns(ns: str, *argv: str) -> list[str]:
  return ["ip", "netns", "exec", ns, *argv]


@pytest.fixture(scope="session")
def tiny_models(tmp_path_factory) -> dict:
  """Stand-ins with the exact contracts that cost almost nothing: stack tests measure the stack."""
  from tools.lib.standin import build_all
  return build_all(tmp_path_factory.mktemp("models"), "tiny")


def wait_for_frame(namespace: str, frame_id: int, deadline: float) -> None:
  """Until the run in `namespace` has announced frame `frame_id` (its own roadCameraState)."""
  from msgs.messaging import NAMESPACE_ENV, drain_sock, sub_sock
  previous = os.environ.get(NAMESPACE_ENV)
  os.environ[NAMESPACE_ENV] = namespace
  try:
    sock = sub_sock("roadCameraState", timeout_ms=100)
  finally:
    if previous is None:
      del os.environ[NAMESPACE_ENV]
    else:
      os.environ[NAMESPACE_ENV] = previous
  try:
    while True:
      assert time.monotonic() < deadline, f"frame {frame_id} never came"
      events, _ = drain_sock(sock, "roadCameraState", wait_for_one=True)
      if any(e.roadCameraState.frameId >= frame_id for e in events):
        return
  finally:
    sock.close()


def wait_ready(proc: subprocess.Popen, daemon: str, timeout: float = 30.0) -> None:
  """Until `daemon` (started as `proc` in this test's bus namespace) has written its ready mark:
  its sockets are bound and connected, its model loaded."""
  from common.waiting import wait_until
  from runtime.lib.daemon import ready_path
  assert wait_until(lambda: ready_path(daemon).exists() or proc.poll() is not None, timeout), f"{daemon} never said ready"
  assert proc.poll() is None, f"{daemon} exited with {proc.returncode} while starting"


class Connected:
  """A handshake for a test's subscriber of a daemon it just started: ZeroMQ reports on the SUB
  socket when its connection to the publisher is up (the ZMTP handshake, after which its
  subscription is on the wire), so nothing the daemon publishes afterwards is lost. Watch each
  socket right after making it, before the daemon can have bound its publisher. Each monitor has
  its own address: pyzmq's default names it by the socket's descriptor, which a socket closed
  earlier (libzmq closes in the background) may still hold."""

  made = itertools.count()

  def __init__(self, *socks):
    import zmq
    self.monitors = [s.get_monitor_socket(zmq.EVENT_HANDSHAKE_SUCCEEDED, f"inproc://connected-{next(self.made)}")
                     for s in socks]

  def wait(self, timeout: float = 30.0) -> None:
    for m in self.monitors:
      assert m.poll(int(timeout * 1e3)), "a subscriber never connected to its publisher"
      m.recv_multipart()
      m.close()
