"""Cereal-style messaging over ZeroMQ: new_message, PubMaster, SubMaster and socket helpers.

One PUB socket per service, bound by its publisher; subscribers connect. Each ZeroMQ message is
one frame holding one serialized Event. Endpoints:
- ipc (default): `ipc://<DUALPILOT_IPC_ROOT or /tmp>/dualpilot-<namespace>/<service>`, where the
  namespace comes from $DUALPILOT_NAMESPACE, so that parallel stacks never see each other.
- tcp ($DUALPILOT_ZMQ_TCP=1): 127.0.0.1, port 8023 + fnv1a64(service) % 57512, the mapping of
  openpilot's ZMQ bridge, so openpilot-side tools can subscribe. One stack per machine then.
"""
from __future__ import annotations

import os
import time
from collections import deque
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import capnp
import zmq

from msgs.schema import log
from msgs.services import SERVICES

NAMESPACE_ENV = "DUALPILOT_NAMESPACE"
IPC_ROOT_ENV = "DUALPILOT_IPC_ROOT"
TCP_ENV = "DUALPILOT_ZMQ_TCP"

ALIVE_PERIODS = 10  # a service is alive while its last message is younger than 10 periods
FREQ_TOLERANCE = 0.2  # freq_ok: measured rate within ±20% of the table's
NO_TRAVERSAL_LIMIT = 2**64 - 1
# services whose payload is a list (CAN frames, panda states): their builders need a size
LIST_SERVICES = frozenset({"can", "sendcan", "pandaStates"})


class MalformedMessage(ValueError):
  pass


# --- endpoints ----------------------------------------------------------------------------------

def namespace() -> str:
  return os.environ.get(NAMESPACE_ENV, "default")


def ipc_dir(ns: str | None = None) -> Path:
  return Path(os.environ.get(IPC_ROOT_ENV, "/tmp")) / f"dualpilot-{ns or namespace()}"


def fnv1a64(s: str) -> int:
  h = 0xcbf29ce484222325
  for c in s.encode():
    h = ((h ^ c) * 0x100000001b3) & 0xffffffffffffffff
  return h


def tcp_port(service: str) -> int:
  return 8023 + fnv1a64(service) % (2**16 - 1 - 8023)


def use_tcp() -> bool:
  return os.environ.get(TCP_ENV, "") not in ("", "0")


def endpoint(service: str) -> str:
  if service not in SERVICES:
    raise KeyError(f"unknown service {service!r}: add it to msgs/services.py")
  if use_tcp():
    return f"tcp://127.0.0.1:{tcp_port(service)}"
  return f"ipc://{ipc_dir() / service}"


def context() -> zmq.Context:
  return zmq.Context.instance()


# --- messages -----------------------------------------------------------------------------------

def new_message(service: str | None = None, size: int | None = None, valid: bool = True) -> Any:
  """An Event builder stamped with logMonoTime, its union initialised for `service`."""
  msg = log.Event.new_message(logMonoTime=time.monotonic_ns(), valid=valid)
  if service is not None:
    if size is None:
      msg.init(service)
    else:
      msg.init(service, size)
  return msg


def log_from_bytes(dat: bytes) -> Any:
  with log.Event.from_bytes(dat, traversal_limit_in_words=NO_TRAVERSAL_LIMIT) as msg:
    return msg


def decode_event(dat: bytes, service: str | None = None) -> Any:
  """Decode one bus frame, raising MalformedMessage for anything that is not a whole Event
  (of `service`, when given)."""
  try:
    msg = log_from_bytes(dat)
    which = msg.which()
    getattr(msg, which)  # touch the payload so a truncated message fails here, not in a daemon
  except (capnp.KjException, ValueError, AttributeError) as e:
    raise MalformedMessage(str(e).splitlines()[0] if str(e) else type(e).__name__) from None
  if service is not None and which != service:
    raise MalformedMessage(f"expected {service}, got {which}")
  return msg


# --- sockets ------------------------------------------------------------------------------------

def pub_sock(service: str) -> zmq.Socket:
  if not use_tcp():
    ipc_dir().mkdir(parents=True, exist_ok=True)
  sock = context().socket(zmq.XPUB)  # XPUB: a publisher can tell when someone has subscribed
  sock.setsockopt(zmq.XPUB_VERBOSE, 1)  # every subscriber's subscription, not just the first
  sock.setsockopt(zmq.LINGER, 0)
  sock.setsockopt(zmq.SNDHWM, 100)
  sock.bind(endpoint(service))
  return sock


def sub_sock(service: str, conflate: bool = False, timeout_ms: int | None = None) -> zmq.Socket:
  sock = context().socket(zmq.SUB)
  sock.setsockopt(zmq.LINGER, 0)
  if conflate:
    sock.setsockopt(zmq.CONFLATE, 1)  # keep only the newest message
  else:
    sock.setsockopt(zmq.RCVHWM, 1000)
  sock.setsockopt(zmq.SUBSCRIBE, b"")
  sock.setsockopt(zmq.RECONNECT_IVL, 10)  # ms: a subscriber started before its publisher joins quickly
  if timeout_ms is not None:
    sock.setsockopt(zmq.RCVTIMEO, timeout_ms)
  sock.connect(endpoint(service))
  return sock


def recv_bytes_or_none(sock: zmq.Socket) -> bytes | None:
  try:
    return sock.recv(zmq.NOBLOCK)
  except zmq.Again:
    return None


def drain_sock_raw(sock: zmq.Socket, wait_for_one: bool = False) -> list[bytes]:
  out = []
  if wait_for_one:
    try:
      out.append(sock.recv())
    except zmq.Again:
      return out
  while (dat := recv_bytes_or_none(sock)) is not None:
    out.append(dat)
  return out


def drain_sock(sock: zmq.Socket, service: str | None = None, wait_for_one: bool = False) -> tuple[list[Any], int]:
  """Every queued message, decoded, and how many malformed ones were dropped."""
  msgs, bad = [], 0
  for dat in drain_sock_raw(sock, wait_for_one):
    try:
      msgs.append(decode_event(dat, service))
    except MalformedMessage:
      bad += 1
  return msgs, bad


# --- PubMaster / SubMaster ----------------------------------------------------------------------

class PubMaster:
  def __init__(self, services: Iterable[str]):
    self.sock = {s: pub_sock(s) for s in services}
    self._subscribers: dict[str, int] = dict.fromkeys(self.sock, 0)

  def send(self, service: str, dat: Any) -> None:
    if not isinstance(dat, bytes):
      dat = dat.to_bytes()
    self.sock[service].send(dat)

  def subscribers(self, service: str) -> int:
    """How many subscriptions arrived so far (a subscriber that left still counts)."""
    for frame in drain_sock_raw(self.sock[service]):
      if frame[:1] == b"\x01":
        self._subscribers[service] += 1
    return self._subscribers[service]

  def has_subscriber(self, service: str) -> bool:
    return self.subscribers(service) > 0

  def wait_for_subscriber(self, service: str, timeout: float = 5.0, count: int = 1) -> bool:
    """ZeroMQ drops what is published before a subscriber's connection is up: wait for `count`."""
    deadline = time.monotonic() + timeout
    while self.subscribers(service) < count:
      if time.monotonic() > deadline:
        return False
      self.sock[service].poll(20)
    return True

  def close(self) -> None:
    for s in self.sock.values():
      s.close()


class SubMaster:
  """openpilot's SubMaster: the newest message of each service plus its health checks.

  `update()` waits up to `timeout` ms (on the `poll` service only, when given), then takes every
  queued message of every service, keeping the newest. Malformed frames are dropped and counted
  in `malformed`, never raised.
  """

  def __init__(self, services: Iterable[str], poll: str | None = None, conflate: bool = False,
               ignore_alive: Iterable[str] = (), ignore_avg_freq: Iterable[str] = (), ignore_valid: Iterable[str] = ()):
    self.services = list(services)
    self.poll = poll
    self.frame = -1
    self.sock = {s: sub_sock(s, conflate=conflate) for s in self.services}
    self.poller = zmq.Poller()
    for s in ([poll] if poll else self.services):
      self.poller.register(self.sock[s], zmq.POLLIN)

    self.data: dict[str, Any] = {s: getattr(new_message(s, 0 if s in LIST_SERVICES else None), s)
                                 for s in self.services}
    self.updated = dict.fromkeys(self.services, False)
    self.seen = dict.fromkeys(self.services, False)
    self.alive = dict.fromkeys(self.services, False)
    self.freq_ok = dict.fromkeys(self.services, False)
    self.valid = dict.fromkeys(self.services, True)
    self.recv_time = dict.fromkeys(self.services, 0.0)
    self.recv_frame = dict.fromkeys(self.services, 0)
    self.logMonoTime = dict.fromkeys(self.services, 0)
    self.malformed = dict.fromkeys(self.services, 0)
    self.received = dict.fromkeys(self.services, 0)
    self._recv_times = {s: deque(maxlen=max(int(SERVICES[s].frequency * 5), 10)) for s in self.services}
    self.ignore_alive = set(ignore_alive)
    self.ignore_avg_freq = set(ignore_avg_freq)
    self.ignore_valid = set(ignore_valid)

  def __getitem__(self, service: str) -> Any:
    return self.data[service]

  def update(self, timeout: int = 100) -> None:
    self.frame += 1
    self.updated = dict.fromkeys(self.services, False)
    self.poller.poll(timeout)
    now = time.monotonic()
    for s in self.services:
      for dat in drain_sock_raw(self.sock[s]):
        try:
          msg = decode_event(dat, s)
        except MalformedMessage:
          self.malformed[s] += 1
          continue
        self._record(s, msg, now)
    self.update_checks(now)

  def _record(self, s: str, msg: Any, now: float) -> None:
    self.updated[s] = True
    self.seen[s] = True
    self.received[s] += 1
    self.recv_time[s] = now
    self.recv_frame[s] = self.frame
    self.data[s] = getattr(msg, s)
    self.logMonoTime[s] = msg.logMonoTime
    self.valid[s] = msg.valid
    self._recv_times[s].append(now)

  def update_checks(self, now: float | None = None) -> None:
    now = time.monotonic() if now is None else now
    for s in self.services:
      freq = SERVICES[s].frequency
      if freq <= 0:
        self.alive[s] = self.freq_ok[s] = self.seen[s]
        continue
      self.alive[s] = self.seen[s] and (now - self.recv_time[s]) < ALIVE_PERIODS / freq
      times = self._recv_times[s]
      if not self.alive[s] or len(times) < 5:
        self.freq_ok[s] = False
        continue
      # include the time since the last message, so a publisher that slows down shows at once
      avg_freq = (len(times) - 1) / max(max(times[-1], now - 1.0 / freq) - times[0], 1e-9)
      self.freq_ok[s] = freq * (1 - FREQ_TOLERANCE) <= avg_freq <= freq * (1 + FREQ_TOLERANCE)

  def all_alive(self, services: Iterable[str] | None = None) -> bool:
    return all(self.alive[s] or s in self.ignore_alive for s in (services or self.services))

  def all_freq_ok(self, services: Iterable[str] | None = None) -> bool:
    return all(self.freq_ok[s] or s in self.ignore_avg_freq for s in (services or self.services))

  def all_valid(self, services: Iterable[str] | None = None) -> bool:
    return all(self.valid[s] or s in self.ignore_valid for s in (services or self.services))

  def all_checks(self, services: Iterable[str] | None = None) -> bool:
    services = list(services or self.services)
    return self.all_alive(services) and self.all_freq_ok(services) and self.all_valid(services)

  def close(self) -> None:
    for s in self.sock.values():
      s.close()

