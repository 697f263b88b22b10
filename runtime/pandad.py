"""pandad: the panda emulation. Bus RX -> the panda's safety RX hook -> `can` (100 Hz batches,
bus numbers as src; frames it sent come back as 128 + bus, as the panda echoes them); `sendcan`
-> the safety TX hook -> bus TX; `pandaStates` at 10 Hz. The safety is the panda firmware's own
code for the car's safety mode (car/panda_safety.py), with its heartbeat rules: controlsd's
carControl is the host's heartbeat (its `enabled` the engaged state), controls are dropped after
3 s of engaged-mismatch, and the panda goes SILENT after 5 s without one. As openpilot's pandad,
sendcan older than 1 s is dropped.
"""
from __future__ import annotations

import argparse
import sys
import threading
import time
from collections import deque

import zmq

from car.bus import DEFAULT_CAN, BusError, open_bus
from car.interface import DEFAULT_CAR, CarError, CarInterface
from car.panda_safety import PandaSafety, SafetyBuildError, sendcan_fresh
from msgs.messaging import PubMaster, drain_sock, new_message, sub_sock
from msgs.schema import car
from runtime.lib.daemon import daemon_setup, fatal, mark_ready

DAEMON = "pandad"
SAFETY_MODELS = {v: k for k, v in car.CarParams.SafetyModel.schema.enumerants.items()}  # number -> the schema's name


def parse_args(argv: list[str] | None) -> argparse.Namespace:
  p = argparse.ArgumentParser(prog=DAEMON, description=__doc__)
  p.add_argument("--can", default=DEFAULT_CAN, help="socketcan:vcan0 | udp_multicast:GROUP | virtual:NAME")
  p.add_argument("--car", default=DEFAULT_CAR, help="opendbc platform whose safety configuration to enforce")
  return p.parse_args(argv)


class Pandad:
  def __init__(self, args: argparse.Namespace):
    try:
      car = CarInterface(args.car)
      cfg = car.CP.safetyConfigs[0]
      self.safety = PandaSafety(cfg.safetyModel.raw, cfg.safetyParam)
    except (CarError, ValueError, SafetyBuildError) as e:
      fatal(DAEMON, str(e))
    self.safety.set_timer(time.monotonic())
    try:
      self.bus = open_bus(args.can)
    except BusError as e:
      fatal(DAEMON, str(e))
    self.spec = args.can
    self.rx: deque = deque()
    self.rx_count = self.tx_count = self.send_errors = self.rx_errors = self.stale = self.malformed = 0
    self.sendcan = sub_sock("sendcan")
    self.heartbeat = sub_sock("carControl")
    self.pm = PubMaster(["can", "canRecvTimes", "pandaStates", "pandaDebug"])
    self.poller = zmq.Poller()
    self.poller.register(self.sendcan, zmq.POLLIN)
    self.poller.register(self.heartbeat, zmq.POLLIN)
    self.stop = threading.Event()
    self.reader = threading.Thread(target=self.read_bus, daemon=True)

  def read_bus(self) -> None:
    while not self.stop.is_set():
      try:
        frame = self.bus.recv(0.05)
      except Exception as e:  # a bus error must not kill RX: count it and go on
        self.rx_errors += 1
        print(f"{DAEMON}: bus receive error: {e}", file=sys.stderr)
        time.sleep(0.01)
        continue
      if frame is not None:
        address, dat, bus, _ = frame
        self.rx.append((address, dat, bus, time.monotonic_ns()))

  def handle_sendcan(self) -> None:
    beats, bad_beats = drain_sock(self.heartbeat, "carControl")
    sends, bad_sends = drain_sock(self.sendcan, "sendcan")
    self.malformed += bad_beats + bad_sends  # counted, dropped: never raised into this loop
    self.safety.set_timer(time.monotonic())
    if beats:
      self.safety.heartbeat(beats[-1].carControl.enabled)
      self.safety.restore_mode()  # the host sets the car's mode again after a lost heartbeat
    for ev in sends:
      if not sendcan_fresh(ev.logMonoTime, time.monotonic_ns()):
        self.stale += 1
        continue
      for f in ev.sendcan:
        dat = bytes(f.dat)
        if not self.safety.tx(f.address, dat, f.src):
          continue
        try:
          self.bus.send(f.address, dat, f.src)
          self.tx_count += 1
          self.rx.append((f.address, dat, 128 + f.src, time.monotonic_ns()))  # the panda's TX echo
        except Exception as e:  # python-can raises CanError subclasses and OSError
          self.send_errors += 1
          print(f"{DAEMON}: send failed: {e}", file=sys.stderr)

  def publish_can(self) -> None:
    frames = [self.rx.popleft() for _ in range(len(self.rx))]
    for address, dat, bus, t in frames:
      if bus < 128:
        self.safety.set_timer(t / 1e9)  # as the panda, on the frame's arrival
        self.safety.rx(address, dat, bus)
    self.rx_count += sum(1 for f in frames if f[2] < 128)
    msg = new_message("can", len(frames))
    for out, (address, dat, bus, _) in zip(msg.can, frames, strict=True):
      out.address, out.dat, out.src = address, dat, bus
    self.pm.send("can", msg)
    times = new_message("canRecvTimes")
    times.logMonoTime = msg.logMonoTime  # names the can event it times
    times.canRecvTimes.recvMonoTime = [t for *_, t in frames]
    self.pm.send("canRecvTimes", times)

  def publish_state(self) -> None:
    msg = new_message("pandaStates", 1)
    ps = msg.pandaStates[0]
    s = self.safety
    ps.controlsAllowed, ps.safetyModel, ps.safetyParam = s.controls_allowed, SAFETY_MODELS[s.safety_mode], s.param
    ps.safetyRxChecksInvalid, ps.heartbeatLost = s.rx_checks_invalid, s.heartbeat_lost
    ps.safetyTxBlocked, ps.safetyRxInvalid = sum(s.blocked.values()), s.rx_invalid
    self.pm.send("pandaStates", msg)
    msg = new_message("pandaDebug")
    d = msg.pandaDebug
    d.rxCount, d.txCount, d.canSendErrs, d.canRxErrs = self.rx_count, self.tx_count, self.send_errors, self.rx_errors
    d.sendcanStale, d.busChannel, d.blockedAddresses = self.stale, self.spec, sorted(s.blocked)
    d.relayMalfunction, d.heartbeatEngagedMismatches = s.relay_malfunction, s.lib.dp_heartbeat_engaged_mismatches()
    d.malformedMessages = self.malformed
    self.pm.send("pandaDebug", msg)

  def run(self) -> None:
    self.reader.start()
    mark_ready(DAEMON)
    tick, interval = 0, 0.01
    next_tick = time.monotonic() + interval
    next_safety_tick = time.monotonic() + 1.0
    try:
      while True:
        # sendcan goes out as soon as it comes; RX is batched at 100 Hz
        self.poller.poll(max(0, int((next_tick - time.monotonic()) * 1000)))
        self.handle_sendcan()
        if time.monotonic() >= next_tick:
          self.publish_can()
          tick += 1
          if tick % 10 == 0:
            self.publish_state()
          next_tick = max(next_tick + interval, time.monotonic() - interval)
        if time.monotonic() >= next_safety_tick:  # the firmware's 1 Hz tick, on a fixed schedule
          self.safety.set_timer(time.monotonic())
          self.safety.tick_1hz()
          next_safety_tick += 1.0
    finally:
      self.stop.set()
      self.reader.join(1.0)
      self.bus.close()


def main(argv: list[str] | None = None) -> int:
  daemon_setup(DAEMON)
  Pandad(parse_args(argv)).run()
  return 0


if __name__ == "__main__":
  sys.exit(main())
