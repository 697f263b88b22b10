"""CAN bus access through python-can: `socketcan:vcan0[,vcan1,...]` (one channel per panda bus),
`udp_multicast:GROUP` (across processes, e.g. inside a network namespace) or `virtual:NAME` (in
one process). On the two shared kinds the panda bus number travels in the frame's channel field."""
from __future__ import annotations

import socket
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import can

from car.bus_sockets import UDP_PORT, DatagramSender, RawFrame, SocketReader, socket_reader
from common.can import CanFrame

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


# a frame made ready for the wire: the frame and what is sent (a python-can Message, or on
# udp_multicast the datagram packed from it)
Encoded = tuple[CanFrame, Any]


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
  own: dict = field(default_factory=dict)  # a frame without its time -> send times still expecting their echo
  sends: int = 0
  reads: bool = True  # False: a sender that never reads (the CAN replay) expects no echoes
  readers: list[SocketReader | None] = field(init=False)  # bulk reads of each bus's socket
  datagrams: DatagramSender | None = None  # udp_multicast: sends records packed ahead

  def __post_init__(self) -> None:
    self.readers = [socket_reader(b) if self.reads else None for b in self.buses]

  @property
  def channels(self) -> int | None:
    """How many panda buses it carries: one per socketcan channel; None on a shared bus (any)."""
    return None if self.shared else len(self.buses)

  def encode(self, frame: CanFrame) -> Encoded:
    """The frame as it goes onto the wire. A sender that knows its frames ahead (the CAN replay)
    encodes them before the drive; `send` encodes as it sends."""
    address, dat, bus, _ = frame
    if not self.shared and bus >= len(self.buses):
      raise BusError(f"{self.spec}: no channel for bus {bus} (it has {len(self.buses)}); name one per bus, "
                     f"e.g. socketcan:vcan0,vcan1,vcan2")
    msg = can.Message(arbitration_id=address, data=dat, is_extended_id=address > 0x7FF, channel=bus)
    return frame, (self.datagrams.pack(msg) if self.datagrams is not None else msg)

  def send_encoded(self, encoded: Encoded) -> None:
    frame, wire = encoded
    if self.shared and self.reads:  # the echo to expect (every reader sends and receives in one thread)
      key = CanFrame(frame.address, bytes(frame.dat), frame.bus)
      now = time.monotonic()
      times = self.own.setdefault(key, deque())
      while times and now - times[0] > OWN_ECHO_S:  # a bus that seldom reads keeps none for long
        times.popleft()
      times.append(now)
      self.sends += 1
      if self.sends % 1000 == 0:  # forget echoes that never came
        for k in [k for k, times in self.own.items() if not times or now - times[-1] > OWN_ECHO_S]:
          del self.own[k]
    if self.datagrams is not None:
      self.datagrams.send(wire)
    else:
      (self.buses[0] if self.shared else self.buses[frame.bus]).send(wire)

  def send(self, frame: CanFrame) -> None:
    self.send_encoded(self.encode(frame))

  def _is_own(self, key: CanFrame, now: float) -> bool:
    times = self.own.get(key)
    if not times:
      return False
    while times and now - times[0] > OWN_ECHO_S:
      times.popleft()
    if times:
      times.popleft()
      return True
    return False

  def _received(self, frame: RawFrame, index: int, to_mono_ns: int, now: int) -> CanFrame | None:
    """What bus `index` received; None when, on a shared bus, it is our own frame coming back.
    python-can has the kernel stamp each frame's receive time (SO_TIMESTAMPNS on socketcan and
    udp_multicast), on the wall clock: a reader that drains every 10 ms keeps each frame's own
    arrival this way, as the panda stamps each frame it receives. (The kernel turns the stamps on
    a moment after the first socket asks: a frame before that is stamped when read.)"""
    address, dat, channel, stamp_ns = frame
    bus = index
    if self.shared:
      bus = channel if channel is not None else 0
      if self._is_own(CanFrame(address, dat, bus), now / 1e9):  # monotonic s, as the send times
        return None
    arrival = stamp_ns + to_mono_ns if stamp_ns > 0 else now
    return CanFrame(address, dat, bus, min(arrival, now))  # never ahead: the wall clock may step

  def recv(self, timeout: float) -> CanFrame | None:
    """The next frame, arrived at its `t_ns` on the monotonic clock, or None."""
    share = timeout / len(self.buses)  # several socketcan channels: polled in turn
    for i, b in enumerate(self.buses):
      if (msg := b.recv(share)) is not None and (frame := _raw(msg)) is not None:
        return self._received(frame, i, _wall_to_mono_ns(), time.monotonic_ns())
    return None

  def drain(self, limit: int) -> list[CanFrame]:
    """The frames already received, up to `limit` taken off each channel (a flood's rest waits in
    its socket buffer for the next call), without waiting; each with the time it arrived."""
    taken = [reader.read(limit) if reader is not None else _recv_now(b, limit)
             for b, reader in zip(self.buses, self.readers, strict=True)]
    to_mono_ns, now = _wall_to_mono_ns(), time.monotonic_ns()
    return [r for i, frames in enumerate(taken) for f in frames if (r := self._received(f, i, to_mono_ns, now)) is not None]

  def close(self) -> None:
    for reader in self.readers:
      if reader is not None:
        reader.close()
    if self.datagrams is not None:
      self.datagrams.close()
    for b in self.buses:
      b.shutdown()


def _raw(msg: can.Message) -> RawFrame | None:
  """python-can's Message as the bulk readers give frames; None for an error frame."""
  if msg.is_error_frame:
    return None
  channel = msg.channel if isinstance(msg.channel, int) else None
  return msg.arbitration_id, bytes(msg.data), channel, int(msg.timestamp * 1e9) if msg.timestamp > 0 else 0


def _recv_now(bus: can.BusABC, limit: int) -> list[RawFrame]:
  """Up to `limit` frames through recv(0), for a bus without a bulk reader (python-can's virtual)."""
  out: list[RawFrame] = []
  for _ in range(limit):
    if (msg := bus.recv(0)) is None:
      break
    if (frame := _raw(msg)) is not None:
      out.append(frame)
  return out


def open_bus(spec: str, receive_own_messages: bool = False, reads: bool = True) -> CanBus:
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
                         for c in channels], shared=False, reads=reads)
  if kind == "udp_multicast":
    group = channel or "239.74.163.2"
    try:
      bus = can.Bus(interface="udp_multicast", channel=group, port=UDP_PORT, receive_own_messages=receive_own_messages)
    except (OSError, can.CanError) as e:
      raise BusError(f"{spec}: cannot join the multicast group ({e}); inside a network namespace add "
                     f"`ip route add 224.0.0.0/4 dev lo`") from None
    return CanBus(spec, [bus], shared=True, reads=reads, datagrams=DatagramSender(bus, group))
  if kind == "virtual":
    return CanBus(spec, [can.Bus(interface="virtual", channel=channel or "dualpilot",
                                 receive_own_messages=receive_own_messages)], shared=True, reads=reads)
  raise BusError(f"{spec}: unknown bus; use socketcan:vcan0, udp_multicast:GROUP or virtual:NAME")
