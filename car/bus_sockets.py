"""Reading python-can's own sockets in bulk, and writing udp_multicast records made ahead.

pandad drains whatever the bus holds every 10 ms. Through `recv(0)` each frame costs python-can a
select, a recvmsg and a `can.Message`: about 9 us a frame here, half of it the select and the
Message. This reads the same socket with MSG_DONTWAIT until it is empty. Each frame is parsed by
python-can's own code for its wire format: `dissect_can_frame` for SocketCAN's struct, its
msgpack record for udp_multicast. The kernel's receive time comes from the SO_TIMESTAMPNS stamp
that python-can turns on for both.

On udp_multicast a frame is one datagram holding python-can's msgpack record (`pack_message`). A
sender that knows its frames ahead (the CAN replay) packs each one once, before the drive, and
sends the datagram with one sendto on python-can's socket."""
from __future__ import annotations

import os
import socket
import struct
from collections.abc import Callable

import can
import msgpack
from can.interfaces.socketcan import SocketcanBus
from can.interfaces.socketcan import constants as socketcan
from can.interfaces.socketcan.socketcan import dissect_can_frame
from can.interfaces.udp_multicast import UdpMulticastBus
from can.interfaces.udp_multicast.utils import pack_message

# address, data, the channel field (udp_multicast carries the panda bus there; None on SocketCAN),
# the kernel's receive time on the wall clock in ns (0: not stamped)
RawFrame = tuple[int, bytes, int | None, int]

TIMESPEC = struct.Struct("@ll")
ANCILLARY = socket.CMSG_SPACE(TIMESPEC.size)
UDP_DATAGRAM = 4096  # python-can's udp_multicast receive size (max_buffer)
UDP_PORT = 43113  # python-can's udp_multicast port (its default), given explicitly so that a sender knows it
EFF_MASK, SFF_MASK = 0x1FFFFFFF, 0x7FF


def _stamp_ns(ancillary: list[tuple[int, int, bytes]]) -> int:
  for level, kind, data in ancillary:
    if level == socket.SOL_SOCKET and kind == socketcan.SO_TIMESTAMPNS:
      seconds, ns = TIMESPEC.unpack_from(data)
      return seconds * 1_000_000_000 + ns
  return 0


def _socketcan_frame(data: bytes, stamp_ns: int) -> RawFrame | None:
  can_id, _dlc, _flags, payload = dissect_can_frame(data)
  if can_id & socketcan.CAN_ERR_FLAG:
    return None
  return can_id & (EFF_MASK if can_id & socketcan.CAN_EFF_FLAG else SFF_MASK), bytes(payload), None, stamp_ns


def _udp_multicast_frame(data: bytes, stamp_ns: int) -> RawFrame | None:
  record = msgpack.unpackb(data, raw=False)  # python-can's pack_message: one dict per frame
  if record.get("is_error_frame"):
    return None
  channel = record.get("channel")
  return record["arbitration_id"], bytes(record["data"]), channel if isinstance(channel, int) else None, stamp_ns


class SocketReader:
  """Takes what one python-can bus's socket holds, without waiting."""

  def __init__(self, sock: socket.socket, size: int, parse: Callable[[bytes, int], RawFrame | None], owned: bool):
    self.sock, self.size, self.parse, self.owned = sock, size, parse, owned

  def read(self, limit: int) -> list[RawFrame]:
    """Up to `limit` datagrams off the socket; an error frame counts toward the limit, then is dropped."""
    out: list[RawFrame] = []
    recvmsg = self.sock.recvmsg
    for _ in range(limit):
      try:
        data, ancillary, _flags, _address = recvmsg(self.size, ANCILLARY, socket.MSG_DONTWAIT)
      except BlockingIOError:
        break
      if (frame := self.parse(data, _stamp_ns(ancillary))) is not None:
        out.append(frame)
    return out

  def close(self) -> None:
    if self.owned:
      self.sock.close()


def socket_reader(bus: can.BusABC) -> SocketReader | None:
  """A bulk reader for a SocketCAN or udp_multicast bus; None for any other kind (read by recv)."""
  if isinstance(bus, SocketcanBus):
    return SocketReader(bus.socket, socketcan.CANFD_MTU, _socketcan_frame, owned=False)
  if isinstance(bus, UdpMulticastBus):
    # a second descriptor of python-can's socket: MSG_DONTWAIT leaves its blocking mode alone
    return SocketReader(socket.socket(fileno=os.dup(bus.fileno())), UDP_DATAGRAM, _udp_multicast_frame, owned=True)
  return None


class DatagramSender:
  """Sends udp_multicast records packed ahead, on a second descriptor of python-can's socket: the
  same socket options (TTL, loopback) and the same destination as python-can's own send."""

  def __init__(self, bus: UdpMulticastBus, group: str, port: int = UDP_PORT):
    self.sock = socket.socket(fileno=os.dup(bus.fileno()))
    self.destination = (group, port)

  @staticmethod
  def pack(msg: can.Message) -> bytes:
    return pack_message(msg)

  def send(self, datagram: bytes) -> None:
    if self.sock.sendto(datagram, self.destination) < len(datagram):
      raise can.CanOperationError(f"udp_multicast: sent part of a {len(datagram)}-byte frame")

  def close(self) -> None:
    self.sock.close()
