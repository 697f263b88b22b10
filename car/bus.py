"""CAN bus access through python-can: `socketcan:vcan0[,vcan1,...]` (one channel per panda bus),
`udp_multicast:GROUP` (across processes, e.g. inside a network namespace) or `virtual:NAME` (in
one process). On the two shared kinds the panda bus number travels in the frame's channel field."""
from __future__ import annotations

import socket
import time
from collections import deque
from dataclasses import dataclass, field

import can

DEFAULT_CAN = "socketcan:vcan0"
VCAN_HOWTO = "modprobe vcan; ip link add dev vcan0 type vcan; ip link set up vcan0"


class BusError(Exception):
  """The bus cannot be opened; the message is one line saying what to do."""


def socketcan_supported() -> bool:
  try:
    socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    return True
  except (AttributeError, OSError):
    return False


def vcan0_exists() -> bool:
  return socketcan_supported() and _iface_exists("vcan0")


def _iface_exists(name: str) -> bool:
  try:
    socket.if_nametoindex(name)
    return True
  except OSError:
    return False


Received = tuple[int, bytes, int, int]  # address, data, panda bus, arrival (time.monotonic_ns)


def _wall_to_mono_ns() -> int:
  """What to add to a wall-clock time (ns) for the monotonic clock, read once per batch so that
  frames keep their order whatever happens between the two reads."""
  return time.monotonic_ns() - time.time_ns()


OWN_ECHO_S = 0.5  # how long a frame we sent may take to come back to us on a shared bus


@dataclass
class CanBus:
  """One or more python-can buses seen as the panda's numbered buses."""
  spec: str
  buses: list[can.BusABC]
  shared: bool  # bus numbers ride in the channel field of one shared bus
  # python-can's udp_multicast hands a sender its own frames back (it cannot turn that off); a CAN
  # controller never receives what it sent, so those are recognised and dropped
  own: dict = field(default_factory=dict)  # (address, data, bus) -> send times still expecting their echo
  sends: int = 0

  @property
  def channels(self) -> int | None:
    """How many panda buses it carries: one per socketcan channel; None on a shared bus (any)."""
    return None if self.shared else len(self.buses)

  def send(self, address: int, dat: bytes, bus: int) -> None:
    msg = can.Message(arbitration_id=address, data=dat, is_extended_id=address > 0x7FF, channel=bus)
    if self.shared:  # the echo to expect (every user sends and receives in one thread)
      now = time.monotonic()
      times = self.own.setdefault((address, bytes(dat), bus), deque())
      while times and now - times[0] > OWN_ECHO_S:  # a sender that never reads (the CAN replay) keeps none for long
        times.popleft()
      times.append(now)
      self.sends += 1
      if self.sends % 1000 == 0:  # forget echoes that never came
        for key in [k for k, times in self.own.items() if not times or now - times[-1] > OWN_ECHO_S]:
          del self.own[key]
    if not self.shared and bus >= len(self.buses):
      raise BusError(f"{self.spec}: no channel for bus {bus} (it has {len(self.buses)}); name one per bus, "
                     f"e.g. socketcan:vcan0,vcan1,vcan2")
    (self.buses[0] if self.shared else self.buses[bus]).send(msg)

  def _is_own(self, key: tuple[int, bytes, int]) -> bool:
    now = time.monotonic()
    times = self.own.get(key)
    while times and now - times[0] > OWN_ECHO_S:
      times.popleft()
    if times:
      times.popleft()
      return True
    return False

  def _frame(self, msg: can.Message, index: int, to_mono_ns: int) -> Received | None:
    """What bus `index` received; None for an error frame or, on a shared bus, our own frame
    coming back. python-can stamps each frame with the kernel's receive time (SO_TIMESTAMPNS on
    socketcan and udp_multicast), on the wall clock: a reader that drains every 10 ms keeps each
    frame's own arrival this way, as the panda stamps each frame it receives. (The kernel turns
    the stamps on a moment after the first socket asks: a frame before that is stamped when read.)"""
    if msg.is_error_frame:
      return None
    bus, dat = index, bytes(msg.data)
    if self.shared:
      bus = msg.channel if isinstance(msg.channel, int) else 0
      if self._is_own((msg.arbitration_id, dat, bus)):
        return None
    now = time.monotonic_ns()
    arrival = int(msg.timestamp * 1e9) + to_mono_ns if msg.timestamp > 0 else now
    return msg.arbitration_id, dat, bus, min(arrival, now)  # never ahead: the wall clock may step

  def recv(self, timeout: float) -> Received | None:
    """The next frame, or None."""
    share = timeout / len(self.buses)  # several socketcan channels: polled in turn
    for i, b in enumerate(self.buses):
      if (msg := b.recv(share)) is not None:
        return self._frame(msg, i, _wall_to_mono_ns())
    return None

  def drain(self, limit: int) -> list[Received]:
    """The frames already received, up to `limit` taken off each channel (a flood's rest waits in
    its socket buffer for the next call), without waiting; each with the time it arrived."""
    out, to_mono_ns = [], _wall_to_mono_ns()
    for i, b in enumerate(self.buses):
      taken = 0
      while taken < limit and (msg := b.recv(0)) is not None:
        taken += 1
        if (frame := self._frame(msg, i, to_mono_ns)) is not None:
          out.append(frame)
    return out

  def close(self) -> None:
    for b in self.buses:
      b.shutdown()


def open_bus(spec: str, receive_own_messages: bool = False) -> CanBus:
  kind, _, channel = spec.partition(":")
  if kind == "socketcan":
    channels = [c for c in (channel or "vcan0").split(",") if c]
    if not socketcan_supported():
      raise BusError(f"{spec}: this kernel has no SocketCAN (AF_CAN unsupported); where it has, create vcan0 with "
                     f"`{VCAN_HOWTO}`; here use --can udp_multicast:239.74.163.2 (across processes, inside a network "
                     f"namespace) or --can virtual:NAME (one process)")
    missing = [c for c in channels if not _iface_exists(c)]
    if missing:
      raise BusError(f"{spec}: no CAN interface {', '.join(missing)}; create it with `{VCAN_HOWTO}`")
    return CanBus(spec, [can.Bus(interface="socketcan", channel=c, receive_own_messages=receive_own_messages)
                         for c in channels], shared=False)
  if kind == "udp_multicast":
    try:
      bus = can.Bus(interface="udp_multicast", channel=channel or "239.74.163.2", receive_own_messages=receive_own_messages)
    except (OSError, can.CanError) as e:
      raise BusError(f"{spec}: cannot join the multicast group ({e}); inside a network namespace add "
                     f"`ip route add 224.0.0.0/4 dev lo`") from None
    return CanBus(spec, [bus], shared=True)
  if kind == "virtual":
    return CanBus(spec, [can.Bus(interface="virtual", channel=channel or "dualpilot",
                                 receive_own_messages=receive_own_messages)], shared=True)
  raise BusError(f"{spec}: unknown bus; use socketcan:vcan0, udp_multicast:GROUP or virtual:NAME")
