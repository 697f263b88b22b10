"""The panda firmware's own safety code (opendbc's C sources, compiled here), through the shim
pandad uses, on real CAN frames: the verdicts a hand-written copy got wrong. Expected values are
the firmware's (toyota.h, safety.h, board/main.c), written out, never read from the code tested.

Frames are packed with opendbc's DBCs (real checksums); the background traffic is the bundled
drive's real RAV4 CAN, whose driver switches the cruise on 9.02 s in.
"""
import numpy as np
import pytest
from opendbc.can.packer import CANPacker

from car.interface import CarInterface
from car.panda_safety import PandaSafety
from common.comma2k19 import Segment
from tools.synth_drive import DEFAULT_DRIVE

RAV4 = CarInterface("TOYOTA_RAV4")
PACKER = CANPacker(RAV4.dbc_names[0])
TOYOTA, SILENT = 2, 0  # the firmware's SAFETY_TOYOTA, SAFETY_SILENT


def real_can(seconds: float) -> list[tuple[float, int, bytes, int]]:
  """The bundled drive's CAN (bus < 128), padded to DBC lengths, times from 0."""
  can = Segment(DEFAULT_DRIVE).raw_can()
  order = np.argsort(can.t, kind="stable")
  t0 = float(can.t[order[0]])
  out = []
  for k in order:
    t, bus = float(can.t[k]) - t0, int(can.src[k])
    if t >= seconds:
      break
    if bus < 128:
      a = int(can.address[k])
      out.append((t, a, RAV4.pad(a, bytes(can.data[k]), bus), bus))
  return out


class Panda:
  """The library plus the clock and the 1 Hz tick, as pandad drives it."""

  def __init__(self, car: CarInterface = RAV4):
    cfg = car.CP.safetyConfigs[0]
    self.s = PandaSafety(cfg.safetyModel.raw, cfg.safetyParam)
    self.t, self.next_tick = 0.0, 1.0

  def at(self, t: float) -> None:
    while t >= self.next_tick:
      self.s.set_timer(self.next_tick)
      self.s.heartbeat(True)  # openpilot engaged: no mismatch
      self.s.tick_1hz()
      self.next_tick += 1.0
    self.t = t
    self.s.set_timer(t)

  def play(self, frames, keep=lambda a, d, b: (a, d)) -> None:
    for t, a, d, b in frames:
      self.at(t)
      if (kept := keep(a, d, b)) is not None:
        self.s.rx(kept[0], kept[1], b)

  def lka(self, torque: int, req: bool, counter: int = 0) -> bool:
    a, d, _ = PACKER.make_can_msg("STEERING_LKA", 0, {"STEER_TORQUE_CMD": torque, "STEER_REQUEST": int(req),
                                                      "COUNTER": counter % 64, "SET_ME_1": 1})
    return self.s.tx(a, d, 0)


def test_the_real_drive_passes_every_rx_check_and_engages_with_its_cruise():
  p = Panda()
  p.play(real_can(12.0))
  assert p.s.rx_invalid == 0 and not p.s.rx_checks_invalid and not p.s.relay_malfunction
  assert p.s.controls_allowed  # the driver had the cruise on: PCM_CRUISE's rising edge at the start


def test_a_pcm_cruise_with_a_bad_checksum_or_one_byte_long_never_engages():
  def bad_checksum(a, d, b):
    return (a, d[:-1] + bytes([d[-1] ^ 0x5A])) if a == 0x1D2 else (a, d)

  def one_byte(a, d, b):
    return (a, d[:1]) if a == 0x1D2 else (a, d)

  for keep in (bad_checksum, one_byte):
    p = Panda()
    p.play(real_can(12.0), keep)
    assert not p.s.controls_allowed, keep.__name__
    assert p.s.rx_checks_invalid  # the checked PCM_CRUISE never arrived whole
  p = Panda()
  p.play(real_can(12.0), bad_checksum)
  assert p.s.rx_invalid > 50  # every damaged frame counted (PCM_CRUISE runs at 33 Hz)


def test_pcm_cruise_missing_for_over_a_second_drops_controls():
  p = Panda()
  frames = real_can(14.0)
  p.play([f for f in frames if f[0] < 10.5])
  assert p.s.controls_allowed
  p.play([f for f in frames if 10.5 <= f[0] < 14.0], keep=lambda a, d, b: None if a == 0x1D2 else (a, d))
  assert not p.s.controls_allowed and p.s.rx_checks_invalid  # lagging: more than max(10 periods, 1 s)


def test_a_steer_request_cut_right_after_engaging_is_blocked_and_allowed_after_18_valid_frames():
  frames = real_can(10.0)
  p = Panda()
  p.play(frames)
  assert p.s.controls_allowed
  t = 10.0
  assert p.lka(5, True, 0) and p.lka(5, True, 1)
  assert not p.lka(5, False, 2)  # cut two frames after engaging: the firmware needs 18 valid frames first
  p = Panda()
  p.play(frames)
  for k in range(20):  # 20 valid requests at 100 Hz: 200 ms > the 170 ms the firmware also asks for
    t += 0.01
    p.at(t)
    assert p.lka(5, True, k)
  p.at(t + 0.01)
  assert p.lka(5, False, 20)  # one cut frame is tolerated now (max_invalid_request_frames 1)
  p.at(t + 0.02)
  assert not p.lka(5, False, 21)  # two in a row are not


def test_torque_above_1500_or_ramping_faster_than_15_a_frame_is_blocked():
  p = Panda()
  p.play(real_can(10.0))
  assert p.s.controls_allowed
  assert not p.lka(16, True, 0)  # from 0, at most +15 in one frame
  assert p.lka(15, True, 1)
  assert not p.lka(1600, True, 2)


def _eps(torque: int) -> tuple[int, bytes]:
  """STEER_TORQUE_SENSOR measuring `torque` in the firmware's units: the RAV4's EPS factor is 73%
  (safetyParam 841 & 0xFF), and the firmware allows at most 350 above the measurement."""
  a, d, _ = PACKER.make_can_msg("STEER_TORQUE_SENSOR", 0, {"STEER_TORQUE_EPS": round(torque * 100 / 73)})
  return a, d


def _ramp(commands: list[int], dt: float = 0.01) -> list[bool]:
  """Engaged on the real drive (whose CAN keeps playing), the EPS following each command: the
  firmware's verdict on each STEERING_LKA."""
  frames = real_can(13.0)
  p = Panda()
  p.play([f for f in frames if f[0] < 10.0])
  rest = [f for f in frames if f[0] >= 10.0 and f[1] != 0x260]  # our EPS measurement replaces the car's
  t, applied, verdicts = 10.0, 0, []
  for k, cmd in enumerate(commands):
    t += dt
    while rest and rest[0][0] < t:
      p.play([rest.pop(0)])
    p.at(t)
    p.s.rx(*_eps(applied), 0)
    verdicts.append(p.lka(cmd, True, k))
    applied = cmd if verdicts[-1] else applied
  return verdicts


def test_torque_ramps_at_15_a_frame_up_to_exactly_1500():
  """toyota.h: max_torque 1500, max_rate_up 15, max_torque_error 350, max_rt_delta 450 per 250 ms."""
  up = list(range(15, 1500, 15)) + [1500]
  assert all(_ramp(up))  # 100 frames, 1 s
  assert _ramp(list(range(15, 1500, 15)) + [1501])[-1] is False  # +1 past the maximum
  assert _ramp([15, 30, 46]) == [True, True, False]  # +16 in a frame
  assert _ramp([15, 30, 45, 370]) == [True, True, True, False]  # 325 above the EPS is fine, the rate is not


def test_torque_may_change_at_most_450_in_250_ms():
  """At 200 Hz, +15 a frame: the first command (15) starts the real-time window, so 465 is its
  +450 (31 frames, 155 ms) and 480 is past max_rt_delta."""
  verdicts = _ramp(list(range(15, 481, 15)), dt=0.005)
  assert verdicts[:31] == [True] * 31 and verdicts[31] is False


def test_sendcan_older_than_one_second_is_not_sent():
  from car.panda_safety import sendcan_fresh
  assert sendcan_fresh(0, 1_000_000_000) and sendcan_fresh(5, 5) and sendcan_fresh(2_000_000_000, 2_500_000_000)
  assert not sendcan_fresh(0, 1_000_000_001)


def test_the_stock_lka_message_on_the_car_bus_is_a_relay_malfunction_that_blocks_all_tx():
  p = Panda()
  p.play(real_can(10.5))  # past two ticks: the firmware waits 1 s after a mode change before judging the relay
  assert p.lka(0, False) and not p.s.relay_malfunction
  a, d, _ = PACKER.make_can_msg("STEERING_LKA", 0, {})
  p.s.rx(a, d, 0)  # the stock camera's LKA seen on bus 0: the harness relay did not cut it off
  assert p.s.relay_malfunction
  assert not p.lka(0, False)  # even a zero-torque frame


def test_heartbeat_engaged_mismatch_for_3_s_drops_controls_and_no_heartbeat_for_5_s_goes_silent():
  p = Panda()
  p.play(real_can(10.0))
  assert p.s.controls_allowed
  for k in range(3):  # the host says "not engaged" while the panda allows controls
    assert p.s.controls_allowed, k
    p.s.heartbeat(False)
    p.s.tick_1hz()
  assert not p.s.controls_allowed
  p.s.heartbeat(False)  # the last heartbeat
  for k in range(4):  # then none: 4 ticks keep the mode
    p.s.tick_1hz()
    assert p.s.safety_mode == TOYOTA, k
  p.s.tick_1hz()  # the 5th second without one
  assert p.s.safety_mode == SILENT and p.s.heartbeat_lost
  assert not p.lka(0, False)  # SILENT sends nothing
  p.s.heartbeat(False)
  p.s.restore_mode()
  assert p.s.safety_mode == TOYOTA and p.lka(0, False)


def test_refused_frames_are_counted_by_address_and_restoring_a_running_mode_changes_nothing():
  fresh = Panda().s
  assert (fresh.heartbeat_lost, fresh.heartbeat_engaged, fresh.heartbeat_counter, fresh.rx_invalid) == (False, False, 0, 0)
  p = Panda()
  p.play(real_can(10.0))
  assert not p.s.heartbeat_lost and p.s.heartbeat_counter == 1 and not p.s.blocked  # one tick after a heartbeat
  assert p.lka(0, False) and not p.s.blocked
  assert not p.s.tx(0x123, b"\0" * 8, 0) and not p.s.tx(0x123, b"\0" * 8, 0) and not p.lka(100, True)
  assert p.s.blocked == {0x123: 2, 0x2E4: 1}
  p.s.restore_mode()  # not SILENT: the mode and its state stay
  assert p.s.controls_allowed and p.s.safety_mode == TOYOTA


def test_an_engaged_heartbeat_resets_the_mismatch_count():
  p = Panda()
  p.play(real_can(10.0))
  for engaged in (False, False, True, False, False):  # never 3 mismatches in a row
    p.s.heartbeat(engaged)
    p.s.tick_1hz()
    assert p.s.controls_allowed
  assert p.s.lib.dp_heartbeat_engaged_mismatches() == 2
  p.s.heartbeat(True)
  for _ in range(5):
    p.s.tick_1hz()  # no heartbeat at all while engaged: 5 s to SILENT, which forgets the engagement
  assert p.s.heartbeat_lost and not p.s.heartbeat_engaged and p.s.safety_mode == SILENT


@pytest.mark.parametrize("car, message, zero, torque, mode", [
  ("HONDA_CIVIC", "STEERING_CONTROL", {"STEER_TORQUE": 0, "STEER_TORQUE_REQUEST": 0},
   {"STEER_TORQUE": 1000, "STEER_TORQUE_REQUEST": 1}, 1),  # SAFETY_HONDA_NIDEC
  ("HYUNDAI_SONATA", "LKAS11", {"CR_Lkas_StrToqReq": 0, "CF_Lkas_ActToi": 0},
   {"CR_Lkas_StrToqReq": 200, "CF_Lkas_ActToi": 1}, 8),  # SAFETY_HYUNDAI
])
def test_other_brands_run_their_own_firmware_modes(car, message, zero, torque, mode):
  ci = CarInterface(car)
  p = Panda(ci)
  p.at(1.5)
  packer = CANPacker(ci.dbc_names[0])
  assert p.s.safety_mode == mode and not p.s.controls_allowed
  a, d, _ = packer.make_can_msg(message, 0, zero)
  assert p.s.tx(a, d, 0)  # a zero command goes out while not engaged
  a, d, _ = packer.make_can_msg(message, 0, torque)
  assert not p.s.tx(a, d, 0)  # torque without engagement does not
  assert not p.s.tx(0x123, b"\0" * 8, 0)  # nor an address the mode does not list


def test_without_a_c_compiler_the_build_fails_in_one_line(tmp_path, monkeypatch):
  from car.safety_library import SafetyBuildError, build
  monkeypatch.setenv("DUALPILOT_CACHE", str(tmp_path))  # nothing cached: it must build
  monkeypatch.setenv("CC", "no-such-cc")
  with pytest.raises(SafetyBuildError, match=r"no C compiler \(cc\).*apt-get install gcc"):
    build()


def test_a_batch_of_frames_gets_the_verdicts_and_state_of_one_frame_at_a_time(tmp_path):
  """pandad hands the RX hook a tick's frames in one call (`rx_batch`). Two pandas in one process,
  each with its own copy of the library: the real drive's CAN with the cruise switched on, plus
  frames no bus carries (a 264-byte frame, a 9-byte one, bus 9), in 10 ms batches, must leave
  both with the same invalid count and the same firmware state at every batch."""
  from car.safety_library import private_copy
  cfg = RAV4.CP.safetyConfigs[0]
  one = PandaSafety(cfg.safetyModel.raw, cfg.safetyParam, lib=private_copy(tmp_path))
  (tmp_path / "b").mkdir()
  batched = PandaSafety(cfg.safetyModel.raw, cfg.safetyParam, lib=private_copy(tmp_path / "b"))
  frames = real_can(13.0)
  odd = [(0x2E4, bytes(264), 0), (0x2E4, bytes(9), 0), (0x1D2, bytes(8), 9)]
  frames[500:500] = [(frames[500][0], a, d, b) for a, d, b in odd]
  states = []
  for start in np.arange(0.0, 11.0, 0.01):
    batch = [(a, d, b, t) for t, a, d, b in frames if start <= t < start + 0.01]
    for a, d, b, t in batch:
      one.set_timer(t)
      one.rx(a, d, b)
    batched.rx_batch(batch)
    states.append([(p.rx_invalid, p.controls_allowed, p.rx_checks_invalid, p.relay_malfunction) for p in (one, batched)])
  assert all(a == b for a, b in states)
  assert states[-1][0][0] == 3  # the three odd frames, and nothing of the real drive
  assert states[-1][0][1]  # the driver's cruise went on at 9.02 s: controls allowed
  # each frame at its own time: two seconds in one batch, then the 1 Hz check of what lags
  batch = [(a, d, b, t) for t, a, d, b in frames if t >= 11.0]
  for a, d, b, t in batch:
    one.set_timer(t)
    one.rx(a, d, b)
  batched.rx_batch(batch)
  for p in (one, batched):
    p.set_timer(13.0)
    p.heartbeat(True)
    p.tick_1hz()
  assert not one.rx_checks_invalid and not batched.rx_checks_invalid


def test_a_tick_timed_before_the_last_frame_it_read_keeps_the_rx_checks_and_controls():
  """pandad (runtime/lib/panda.py) stamps each frame as it is drained, a moment after its step
  read the clock. A 1 Hz tick at the step's time must not set the firmware's timer back behind
  those frames: their age would read as nearly 2^32 us, lagging, and controls would drop."""
  from common.can import CanFrame
  from runtime.lib.panda import Panda as PandaLogic
  cfg = RAV4.CP.safetyConfigs[0]
  panda = PandaLogic(PandaSafety(cfg.safetyModel.raw, cfg.safetyParam), "test")
  frames, read_ns, start = real_can(14.0), 10_000_000, 0
  for k in range(1, 1400):  # reads every 10 ms, the step's clock read 1 ms before its drain
    t_ns = k * read_ns
    end = next((i for i in range(start, len(frames)) if frames[i][0] * 1e9 >= t_ns), len(frames))
    panda.receive([CanFrame(a, d, b, int(t * 1e9)) for t, a, d, b in frames[start:end]])
    start = end
    panda.heartbeat(True, t_ns - 1_000_000)
    panda.tick(t_ns - 1_000_000)
  assert not panda.safety.rx_checks_invalid and panda.safety.controls_allowed  # the driver's cruise is on from 9.02 s
