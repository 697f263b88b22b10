"""Car identification from a drive's CAN with opendbc's own CAN fingerprints, or a comma2k19
dongle id checked against the CAN, and its one-line answer when neither can tell."""
import shutil
import subprocess
import sys

import pytest
from opendbc.car.gm.fingerprints import FINGERPRINTS
from opendbc.car.gm.values import CAR

from car.fingerprint import identify
from car.interface import CarError
from common.can import CanFrame
from tests.conftest import REPO


def traffic(fingerprint: dict[int, int], seconds: float = 1.5) -> list[CanFrame]:
  """Every message of a fingerprint at 100 Hz on bus 0, as a car would send it."""
  return [CanFrame(a, b"\0" * n, 0, k * 10_000_000) for k in range(int(seconds * 100)) for a, n in sorted(fingerprint.items())]


def test_can_built_from_a_platforms_fingerprint_is_that_platform():
  assert identify(traffic(FINGERPRINTS[CAR.CHEVROLET_VOLT][0])) == "CHEVROLET_VOLT"
  assert identify(traffic(FINGERPRINTS[CAR.CADILLAC_ATS][0])) == "CADILLAC_ATS"


def test_can_that_fits_several_platforms_asks_for_the_car_in_one_line():
  volt, volt19 = FINGERPRINTS[CAR.CHEVROLET_VOLT][0], FINGERPRINTS[CAR.CHEVROLET_VOLT_2019][0]
  shared = {a: n for a, n in volt.items() if volt19.get(a) == n}
  assert len(shared) > 50  # what both Volts send, with the same lengths: either could be it
  with pytest.raises(CarError, match="name the car with --car"):
    identify(traffic(shared))


def test_a_drive_without_a_car_file_is_never_run_as_a_default_car(tmp_path, synth_drive_10s):
  """The example's RAV4 CAN: opendbc has no CAN fingerprint for Toyotas (they are told by
  firmware versions), so `--car auto` asks for --car instead of running it as another car."""
  seg = tmp_path / "nocar"
  shutil.copytree(synth_drive_10s, seg)
  (seg / "CAR").unlink()
  r = subprocess.run([sys.executable, "-m", "tools.cli", "run", "--drive", str(seg), "--out", str(tmp_path / "o")],
                     cwd=REPO, capture_output=True, text=True, timeout=120)
  lines = r.stderr.strip().splitlines()
  assert r.returncode == 1 and len(lines) == 1 and "name the car with --car" in lines[0] and "Traceback" not in r.stderr


def frames_of(segment) -> list[CanFrame]:
  from msgs.can_logs import read_can_log
  return list(read_can_log(segment))


def test_the_example_segment_without_a_car_file_is_the_rav4(example_segment, tmp_path):
  """comma2k19's example names no car; its dongle id is the dataset's RAV4, and its CAN is a
  RAV4's. synth-drive --from carries that car into the drive it writes."""
  from tools.synth_drive import synth_drive
  assert not (example_segment / "CAR").exists()
  assert identify(frames_of(example_segment), str(example_segment)) == "TOYOTA_RAV4"
  drive = synth_drive(example_segment, tmp_path / "drive", seconds=1.0, progress=False)
  assert drive.car == "TOYOTA_RAV4"


def test_a_dongle_id_whose_can_is_another_cars_is_refused_in_one_line(tmp_path):
  """The dongle id names the RAV4, but the CAN is a GM's that its fingerprint cannot single out:
  the RAV4's CarState cannot read it, so the dataset's word is not taken."""
  volt, volt19 = FINGERPRINTS[CAR.CHEVROLET_VOLT][0], FINGERPRINTS[CAR.CHEVROLET_VOLT_2019][0]
  seg = tmp_path / "b0c9d2329ad1606b|2018-08-02--08-34-47" / "40"
  seg.mkdir(parents=True)
  with pytest.raises(CarError, match="its CAN is not that car's") as e:
    identify(traffic({a: n for a, n in volt.items() if volt19.get(a) == n}, 3.0), str(seg))
  assert "\n" not in str(e.value)
