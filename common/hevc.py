"""The display position of every picture of a raw HEVC stream, from its own headers.

Raw .hevc carries no timestamps, and a decoder that drops a damaged picture would silently
renumber the rest if frames were counted as they come out. Each picture's place in display
order is its picture order count (POC, H.265 8.3.1) within its coded video sequence, read from
the slice header with just enough of the SPS and PPS to find it. Frames are then numbered by
that place, and a picture the decoder never returns is a lost frame with its own number.
"""
from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

NAL_VPS, NAL_SPS, NAL_PPS = 32, 33, 34
IRAP = range(16, 24)
IDR_W_RADL, IDR_N_LP = 19, 20
BLA = range(16, 19)
RADL_RASL = range(6, 10)


class BitReader:
  def __init__(self, rbsp: bytes):
    self.data, self.pos = rbsp, 0

  def u(self, n: int) -> int:
    v = 0
    for _ in range(n):
      byte = self.data[self.pos >> 3]  # IndexError past the end: the caller treats it as unparsable
      v = (v << 1) | ((byte >> (7 - (self.pos & 7))) & 1)
      self.pos += 1
    return v

  def ue(self) -> int:
    zeros = 0
    while self.u(1) == 0:
      zeros += 1
      if zeros > 31:
        raise ValueError("bad exp-Golomb code")
    return (1 << zeros) - 1 + self.u(zeros)


def nal_units(data: bytes) -> Iterator[bytes]:
  """The NAL units of an Annex B byte stream (start codes removed)."""
  starts, i = [], data.find(b"\x00\x00\x01")
  while i != -1:
    starts.append(i + 3)
    i = data.find(b"\x00\x00\x01", i + 3)
  for k, s in enumerate(starts):
    end = starts[k + 1] - 3 if k + 1 < len(starts) else len(data)
    yield data[s:end].rstrip(b"\x00") if k + 1 < len(starts) else data[s:end]


def rbsp(nal: bytes) -> bytes:
  """The payload without emulation-prevention bytes (00 00 03 -> 00 00)."""
  return nal.replace(b"\x00\x00\x03", b"\x00\x00")


def _skip_profile_tier_level(r: BitReader, max_sub_layers_minus1: int) -> None:
  r.u(96)  # general profile (88 bits) and level (8 bits)
  present = [(r.u(1), r.u(1)) for _ in range(max_sub_layers_minus1)]
  if max_sub_layers_minus1 > 0:
    r.u(2 * (8 - max_sub_layers_minus1))
  for profile, level in present:
    r.u(88 if profile else 0)
    r.u(8 if level else 0)


@dataclass
class Sps:
  separate_colour_plane: bool
  log2_max_poc_lsb: int


@dataclass
class Pps:
  sps_id: int
  dependent_slices: bool
  output_flag_present: bool
  extra_slice_header_bits: int


def parse_sps(r: BitReader) -> tuple[int, Sps]:
  r.u(4)
  max_sub_layers_minus1 = r.u(3)
  r.u(1)
  _skip_profile_tier_level(r, max_sub_layers_minus1)
  sps_id = r.ue()
  chroma_format_idc = r.ue()
  separate = bool(r.u(1)) if chroma_format_idc == 3 else False
  r.ue()
  r.ue()  # width, height
  if r.u(1):  # conformance window
    for _ in range(4):
      r.ue()
  r.ue()
  r.ue()  # bit depths
  return sps_id, Sps(separate, r.ue() + 4)


def parse_pps(r: BitReader) -> tuple[int, Pps]:
  pps_id, sps_id = r.ue(), r.ue()
  return pps_id, Pps(sps_id, bool(r.u(1)), bool(r.u(1)), r.u(3))


class PocCounter:
  """Feed access units in decode order; `display_key` gives each picture's (sequence, POC)."""

  def __init__(self):
    self.sps: dict[int, Sps] = {}
    self.pps: dict[int, Pps] = {}
    self.sequence = -1
    self.prev_tid0_poc = 0
    self.first = True

  def display_key(self, access_unit: bytes) -> tuple[int, int] | None:
    """(coded video sequence, POC) of the picture in this access unit; None when it holds none
    or its headers cannot be read (damaged)."""
    key = None
    for nal in nal_units(access_unit):
      if len(nal) < 3:
        continue
      kind, tid = (nal[0] >> 1) & 0x3F, (nal[1] & 0x7) - 1
      try:
        r = BitReader(rbsp(nal[2:]))
        if kind == NAL_SPS:
          sps_id, sps = parse_sps(r)
          self.sps[sps_id] = sps
        elif kind == NAL_PPS:
          pps_id, pps = parse_pps(r)
          self.pps[pps_id] = pps
        elif kind < 32 and key is None:
          key = self._slice(r, kind, tid)
      except (IndexError, ValueError, KeyError):
        continue
    return key

  def _slice(self, r: BitReader, kind: int, tid: int) -> tuple[int, int] | None:
    if not r.u(1):  # not the picture's first slice segment
      return None
    if kind in IRAP:
      r.u(1)  # no_output_of_prior_pics_flag
    pps = self.pps[r.ue()]
    sps = self.sps[pps.sps_id]
    r.u(pps.extra_slice_header_bits)
    r.ue()  # slice_type
    if pps.output_flag_present:
      r.u(1)
    if sps.separate_colour_plane:
      r.u(2)
    new_sequence = kind in (IDR_W_RADL, IDR_N_LP) or kind in BLA or (kind in IRAP and self.first)
    if kind in (IDR_W_RADL, IDR_N_LP):
      poc = 0
    else:
      lsb, max_lsb = r.u(sps.log2_max_poc_lsb), 1 << sps.log2_max_poc_lsb
      if new_sequence:
        msb = 0
      else:
        prev_lsb, prev_msb = self.prev_tid0_poc & (max_lsb - 1), self.prev_tid0_poc - (self.prev_tid0_poc & (max_lsb - 1))
        if lsb < prev_lsb and prev_lsb - lsb >= max_lsb // 2:
          msb = prev_msb + max_lsb
        elif lsb > prev_lsb and lsb - prev_lsb > max_lsb // 2:
          msb = prev_msb - max_lsb
        else:
          msb = prev_msb
      poc = msb + lsb
    if new_sequence:
      self.sequence += 1
    self.first = False
    sub_layer_non_reference = kind <= 14 and kind % 2 == 0
    if tid == 0 and kind not in RADL_RASL and not sub_layer_non_reference:
      self.prev_tid0_poc = poc
    return self.sequence, poc


def display_order(access_units: list[bytes]) -> list[int | None]:
  """For each access unit in decode order: its picture's frame number in display order (None
  for units without a readable picture). Numbers come from the POC itself, not from ranking the
  pictures found, so a picture whose headers are damaged costs only its own number."""
  counter = PocCounter()
  keys = [counter.display_key(au) for au in access_units]
  pocs: dict[int, list[int]] = {}
  for k in keys:
    if k is not None:
      pocs.setdefault(k[0], []).append(k[1])
  offsets, steps, first, end = {}, {}, {}, 0
  for seq in sorted(pocs):
    values = pocs[seq]
    first[seq] = min(values)
    steps[seq] = math.gcd(*(v - first[seq] for v in values)) or 1  # encoders count by 1 (some by 2)
    offsets[seq] = end
    end += (max(values) - first[seq]) // steps[seq] + 1
  return [None if k is None else offsets[k[0]] + (k[1] - first[k[0]]) // steps[k[0]] for k in keys]
