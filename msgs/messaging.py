"""Cereal-style messaging over ZeroMQ: new_message, PubMaster, SubMaster and socket helpers.

One PUB socket per service, bound by its publisher; subscribers connect. Each ZeroMQ message is
one frame holding one serialized Event. Endpoints:
- ipc (default): `ipc://<DUALPILOT_IPC_ROOT or /tmp>/dualpilot-<namespace>/<service>`, where the
  namespace comes from $DUALPILOT_NAMESPACE, so that parallel stacks never see each other.
- tcp ($DUALPILOT_ZMQ_TCP=1): 127.0.0.1, port 8023 + fnv1a64(service) % 57512, the mapping of
  openpilot's ZMQ bridge, so openpilot-side tools can subscribe. One stack per machine then.
"""
from __future__ import annotations

import contextlib
import functools
import os
import stat
import struct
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
# Reading a message may touch at most this many words per word it holds: enough to read every
# field many times over, while a small message claiming millions of elements fails at once
TRAVERSAL_WORDS_PER_WORD = 32
TRAVERSAL_SLACK_WORDS = 4096
# services whose payload is a list (CAN frames, panda states): their builders need a size
LIST_SERVICES = frozenset(s for s in SERVICES if log.Event.schema.fields[s].proto.slot.type.which() == "list")


class MalformedMessage(ValueError):
  pass


class UnsafeRuntimeDir(PermissionError):
  """A runtime folder that is not ours alone (another user's, a symlink, group/world access)."""


# --- endpoints ----------------------------------------------------------------------------------

def namespace() -> str:
  return os.environ.get(NAMESPACE_ENV, "default")


def ipc_dir(ns: str | None = None) -> Path:
  return Path(os.environ.get(IPC_ROOT_ENV, "/tmp")) / f"dualpilot-{ns or namespace()}"


def private_dir(path: Path) -> Path:
  """Create `path` 0700, or accept it only if it is a real folder of ours that nobody else can
  enter: the folder holds the bus sockets and the start handshake, so another local user who
  made it first could inject messages."""
  path.parent.mkdir(parents=True, exist_ok=True)
  with contextlib.suppress(FileExistsError):
    os.mkdir(path, 0o700)
  st = os.lstat(path)
  if not stat.S_ISDIR(st.st_mode):
    raise UnsafeRuntimeDir(f"{path}: exists and is not a folder (a symlink?); remove it or pick another $DUALPILOT_NAMESPACE")
  if st.st_uid != os.geteuid():
    raise UnsafeRuntimeDir(f"{path}: belongs to uid {st.st_uid}, not to us; remove it or pick another $DUALPILOT_NAMESPACE")
  if st.st_mode & 0o077:
    os.chmod(path, 0o700)
  return path


def runtime_dir(ns: str | None = None) -> Path:
  """The namespace's folder of sockets and marks, private to this user."""
  return private_dir(ipc_dir(ns))


def create_private_file(path: Path, data: bytes = b"", exclusive: bool = False) -> None:
  """Write a small file without following a symlink planted at its name."""
  flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW | (os.O_EXCL if exclusive else 0)
  fd = os.open(path, flags, 0o600)
  try:
    os.write(fd, data)
  finally:
    os.close(fd)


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


def traversal_limit(n_bytes: int) -> int:
  return TRAVERSAL_SLACK_WORDS + TRAVERSAL_WORDS_PER_WORD * (n_bytes // 8)


def decode_event(dat: bytes, service: str | None = None) -> Any:
  """Decode one bus frame or log record, raising MalformedMessage for anything that is not a
  whole, in-bounds Event (of `service`, when given). The one validator of Events: everything
  the bus, loggerd and the log readers take goes through it."""
  try:
    with log.Event.from_bytes(dat, traversal_limit_in_words=traversal_limit(len(dat))) as msg:
      pass
    which = msg._which_str()
    touch_pointers(msg, _event_walk(), which)
  except (capnp.KjException, ValueError, AttributeError, TypeError) as e:
    raise MalformedMessage(str(e).splitlines()[0][:200] if str(e) else type(e).__name__) from None
  if service is not None and which != service:
    raise MalformedMessage(f"expected {service}, got {which}")
  return msg


_POINTER_KINDS = frozenset({"text", "data", "list", "struct", "anyPointer"})


class _Walk:
  """How to read every pointer of one struct type: per field (the schema's field, kind, whether
  it is a pointer of its own, the walk of what it points to), kind being "leaf" (text, data, a
  list of values), "struct" or "structs"; a group is a "struct" that is no pointer. The fields
  outside the struct's union are in `fields`; the union's are in `members`, by name, as only the
  active one is read (an Event holds one of some 150). The walk of a field's struct type is
  learnt from the first one read, so a message's walk asks capnp for no schema after its first
  time.

  Fields are read with pycapnp's `_has_by_field`, `_get_by_field` and `_which_str`: the same C++
  reads as hasattr-like checks, getattr and which(), without the lookup by name, 3 to 6 times
  faster (pycapnp is pinned)."""
  __slots__ = ("fields", "members", "leaves")

  def __init__(self, schema: Any):
    self.fields: list[list] = []
    self.members: dict[str, list] = {}
    by_name = schema.fields
    for f in schema.node.struct.fields:
      if f.which() == "group":
        kind, pointer = "struct", False
      elif (slot := f.slot.type.which()) in _POINTER_KINDS:
        element = f.slot.type.list.elementType.which() if slot == "list" else ""
        if element == "list":
          raise NotImplementedError(f"{schema.node.displayName}.{f.name}: lists of lists are not validated")
        kind, pointer = "struct" if slot == "struct" else "structs" if element == "struct" else "leaf", True
      else:
        continue
      entry = [by_name[f.name], kind, pointer, None]
      if f.discriminantValue != 0xFFFF:
        self.members[f.name] = entry
      else:
        self.fields.append(entry)
    # a struct of blobs and value lists only (e.g. CanData, XYZTData): its fields are read in a row
    self.leaves = [field for field, _, _, _ in self.fields] \
        if not self.members and all(kind == "leaf" for _, kind, _, _ in self.fields) else None


_walks: dict[int, _Walk] = {}  # per struct schema's node id: the top-level types (Event) only


def _walk_of(schema: Any) -> _Walk:
  node_id = schema.node.id
  walk = _walks.get(node_id)
  if walk is None:
    walk = _walks[node_id] = _Walk(schema)
  return walk


@functools.cache
def _event_walk() -> _Walk:
  return _Walk(log.Event.schema)


def _touch_leaves(reader: Any, leaves: list) -> None:
  for field in leaves:
    if reader._has_by_field(field):
      reader._get_by_field(field)


def touch_pointers(reader: Any, walk: _Walk | None = None, active: str | None = None) -> None:
  """Read every pointer of a message once: capnp checks each one's bounds, and charges each list
  against the traversal limit, when it is read; afterwards no field read can raise. Each pointer
  is first asked whether it is set, and a null one is not read. That check also refuses a
  pointer of no known kind in an AnyPointer field (cereal's deprecated ones): the getter takes
  it as opaque, but capnp's printer fails on it. (pycapnp's total_size and
  as_builder walk in C++ but abort the process on a bad pointer.) `active`: the union member the
  caller already knows is set."""
  walk = walk or _walk_of(reader.schema)
  if walk.leaves is not None:
    _touch_leaves(reader, walk.leaves)
    return
  entries = walk.fields
  if walk.members and (member := walk.members.get(active or reader._which_str())) is not None:
    entries = [*entries, member]
  for entry in entries:
    field, kind, pointer, inner = entry
    if pointer and not reader._has_by_field(field):
      continue  # null: the default, nothing to read
    value = reader._get_by_field(field)
    if kind == "struct":
      if inner is None:
        inner = entry[3] = _Walk(value.schema)
      touch_pointers(value, inner)
    elif kind == "structs" and len(value):
      if inner is None:
        inner = entry[3] = _Walk(value[0].schema)
      if inner.leaves is not None:
        leaves = inner.leaves
        for element in value:
          _touch_leaves(element, leaves)
      else:
        for element in value:
          touch_pointers(element, inner)


def message_length(buf: bytes | memoryview, pos: int) -> int | None:
  """Bytes of the Cap'n Proto message (stream framing) starting at `pos`, or None when the
  framing is cut off or impossible."""
  if len(buf) - pos < 8:
    return None
  n_segments = struct.unpack_from("<I", buf, pos)[0] + 1
  if n_segments > 512:  # no message of ours has more than a few segments
    return None
  header = (4 + 4 * n_segments + 7) // 8 * 8
  if len(buf) - pos < header:
    return None
  words = sum(struct.unpack_from(f"<{n_segments}I", buf, pos + 4))
  total = header + 8 * words
  return total if total <= len(buf) - pos else None


# --- sockets ------------------------------------------------------------------------------------

def pub_sock(service: str) -> zmq.Socket:
  if not use_tcp():
    runtime_dir()
  sock = context().socket(zmq.XPUB)  # XPUB: a publisher can tell when someone has subscribed
  sock.setsockopt(zmq.XPUB_VERBOSE, 1)  # every subscriber's subscription, not just the first
  sock.setsockopt(zmq.LINGER, 0)
  sock.setsockopt(zmq.SNDHWM, 100)
  sock.bind(endpoint(service))
  return sock


def _sub(conflate: bool = False, timeout_ms: int | None = None) -> zmq.Socket:
  if not use_tcp():
    runtime_dir()  # never connect into a folder another user planted
  sock = context().socket(zmq.SUB)
  sock.setsockopt(zmq.LINGER, 0)
  if conflate:
    sock.setsockopt(zmq.CONFLATE, 1)  # keep only the newest message
  else:
    sock.setsockopt(zmq.RCVHWM, 1000)  # per publisher: each connection has its own queue
  sock.setsockopt(zmq.SUBSCRIBE, b"")
  sock.setsockopt(zmq.RECONNECT_IVL, 10)  # ms: a subscriber started before its publisher joins quickly
  if timeout_ms is not None:
    sock.setsockopt(zmq.RCVTIMEO, timeout_ms)
  return sock


def sub_sock(service: str, conflate: bool = False, timeout_ms: int | None = None) -> zmq.Socket:
  sock = _sub(conflate, timeout_ms)
  sock.connect(endpoint(service))
  return sock


def sub_sock_of(services: Iterable[str]) -> zmq.Socket:
  """One SUB socket connected to several services' publishers: a reader of many services (loggerd)
  polls and drains one socket instead of one per service. Each message still names its service
  (the Event's union), and each publisher's messages keep their order."""
  sock = _sub()
  for service in services:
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


def close_with_drain(deadline_s: float) -> None:
  """A process's last act on the bus: close every socket, giving what they still queue up to
  deadline_s to reach its subscribers. Sockets linger 0, so a plain exit drops it. Nothing waits
  for a subscriber that is gone: ZeroMQ drops its pipe when it disconnects."""
  context().destroy(linger=int(deadline_s * 1000))


def poller(socks: Iterable[zmq.Socket]) -> zmq.Poller:
  """One poller over several sockets' input: a daemon's wait for whichever comes first."""
  p = zmq.Poller()
  for sock in socks:
    p.register(sock, zmq.POLLIN)
  return p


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
    self.poller = poller(self.sock[s] for s in ([poll] if poll else self.services))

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

