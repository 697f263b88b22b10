"""Training drives for OP-Deepdive: comma2k19-layout segments rendered on the simulator's roads.

Each drive is one car on one road (generated curves and S-bends, or straight) at one speed, or with
`speed_change` at a speed that changes every few seconds, in one `Look` (lane width, paint, asphalt,
light, grain). Most drives start off the lane centre and yawed, and return to the centre along a
minimum-jerk path: the car's own future path is then the way back, so a model trained open-loop on
these labels learns to recover, not only to hold the centre it always saw. The poses are written as
comma2k19's global_pose (ECEF, device -> ECEF quaternions), so the labels come from global_pose as
for any comma2k19 segment; the CAN and the drive clock are the bundled drive's, so a drive also runs
through the whole stack.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.comma2k19 import Segment
from common.poses import flat_poses
from common.video import HevcWriter
from runtime.lib.camera import FULL_H, FULL_W
from tools.lib.synth import Look
from tools.sim.road import Road, curvy, return_path, straight
from tools.sim.view import centre_ahead, picture, renderer_for

FPS = 20
KICK_DEGREES = 2.5  # the largest nudge off the car's heading
DEFAULT_LOOK_SHARE = 0.25  # drives in the closed loop's own look; the rest in a random one
ACCEL_MAX = 2.0  # m/s^2: the firmest change of speed a drive makes (brisk, not an emergency)
MIN_SPEED = 5.0  # m/s: the slowest a changing speed goes
MIN_RADII = (250.0, 700.0)  # m: the range of R, a road's smallest bend radius (its bends are R to 3R)


@dataclass(frozen=True)
class DriveSpec:
  seed: int
  seconds: float
  speed: float          # m/s
  min_radius: float     # m; 0: a straight road
  start_s: float        # m along the road where the drive starts
  offset: float         # m left of the lane centre at the start
  heading: float        # rad off the road's direction at the start (left positive)
  return_s: float       # s the car takes back to the centre
  wander: float = 0.0   # m: the spread (std) of the car's wandering in its lane; 0 holds the centre
  wander_rate: float = 1.0  # rad/s: how fast the wandering turns back (its natural frequency)
  kick_every: float = 0.0   # s between the nudges that turn the car off its path, on average; 0: none
  return_min: float = 1.5   # s: the quickest way back to the centre (after the start and each nudge) ...
  return_max: float = 3.5   # ... and the slowest
  jump_every: float = 0.0   # s between the moves that put the car elsewhere in its lane, on average; 0: none
  jump_offset: float = 0.0  # m: the furthest off centre a move puts it ...
  jump_heading: float = 0.0  # rad: ... and off the road's heading
  speed_change: float = 0.0  # m/s: how far either side of `speed` its changes go; 0 keeps it

  @classmethod
  def random(cls, seed: int, seconds: float, recover: float = 0.75, speed: float | None = None,
             max_offset: float = 1.3, max_heading: float = 4.0, wander: float = 0.0,
             kick_every: float = 0.0, returns: tuple[float, float] = (1.5, 3.5), jump_every: float = 0.0,
             speed_change: float = 0.0, radii: tuple[float, float] = MIN_RADII) -> DriveSpec:
    """A drive of this seed: speed 15-33 m/s (unless given), a road whose bends have radii from R
    to 3R, R drawn from `radii` (a straight road one time in seven), and with probability
    `recover` a start up to `max_offset` m off centre and `max_heading` degrees off the road's
    heading, back within `returns` s. With `wander`, the car then drifts about the centre all
    drive long (`wander_path`), turning back within 4-8 s. With `kick_every`, it is nudged off its
    heading that often and each time returns again (`kicks`). With `jump_every`, it is put
    elsewhere in its lane that often, as far off as a start may be, and returns from there
    (`jumps`). With `speed_change`, its speed changes every few seconds (`speed_profile`)."""
    rng = np.random.default_rng(seed)
    off = rng.random() < recover
    drawn = float(rng.uniform(15.0, 33.0))
    return cls(seed=seed, seconds=seconds, speed=drawn if speed is None else float(speed),
               min_radius=0.0 if rng.random() < 1 / 7 else float(rng.uniform(*radii)),
               start_s=float(rng.uniform(0.0, 1500.0)),
               offset=float(rng.uniform(-max_offset, max_offset)) if off else 0.0,
               heading=float(np.radians(rng.uniform(-max_heading, max_heading))) if off else 0.0,
               return_s=float(rng.uniform(*returns)),
               wander=float(wander), wander_rate=float(2 * np.pi / rng.uniform(4.0, 8.0)), kick_every=float(kick_every),
               return_min=float(returns[0]), return_max=float(returns[1]), jump_every=float(jump_every),
               jump_offset=float(max_offset), jump_heading=float(np.radians(max_heading)), speed_change=float(speed_change))

  def road(self, look: Look) -> Road:
    length = self.start_s + (self.speed + self.speed_change) * self.seconds + 500.0
    road = curvy(length, self.min_radius, self.seed) if self.min_radius > 0 else straight(length)
    road.lane_width = look.lane_width
    return road


@dataclass
class Poses:
  x: np.ndarray       # m east on the road plane
  y: np.ndarray       # m north
  yaw: np.ndarray     # rad, counter-clockwise from east
  s: np.ndarray       # m along the road


def wander_path(spec: DriveSpec, n: int) -> np.ndarray:
  """(n,) m left of the centre: a critically damped drift driven by white noise, whose spread is
  `spec.wander`. Where the car goes next is unforeseeable, but on average it turns back to the
  centre from wherever it is: so the labels of such a drive, the car's own future, teach the way
  back from every offset and heading a drive passes through, not only from its start."""
  out = np.zeros(n)
  if spec.wander <= 0 or n == 0:
    return out
  rng = np.random.default_rng([spec.seed, 2])
  w, dt, sub = spec.wander_rate, 1.0 / FPS, 10
  h = dt / sub
  sigma = spec.wander * np.sqrt(4 * w**3)  # the stationary std of y'' = -w^2 y - 2w y' + sigma noise is sigma / sqrt(4 w^3)
  y = v = 0.0
  for k in range(1, n):
    for _ in range(sub):
      v += (-w * w * y - 2 * w * v) * h + sigma * np.sqrt(h) * rng.standard_normal()
      y += v * h
    out[k] = y
  return out


def speed_profile(spec: DriveSpec, t: np.ndarray) -> np.ndarray:
  """m/s at times t (increasing from 0): `spec.speed` throughout, or with `speed_change` a new
  speed every 3-7 s, up to that far either side (at least MIN_SPEED), reached along a
  minimum-jerk curve that keeps within ACCEL_MAX. A model that sees such drives cannot tell
  its speed from the look of the road: it must read it from the motion between its frames."""
  v = np.full(len(t), float(spec.speed))
  if spec.speed_change <= 0 or len(t) == 0:
    return v
  rng = np.random.default_rng([spec.seed, 5])
  start, v0 = 0.0, float(spec.speed)
  while start <= t[-1]:
    span = float(rng.uniform(3.0, 7.0))
    target = max(MIN_SPEED, spec.speed + float(rng.uniform(-1.0, 1.0)) * spec.speed_change)
    most = ACCEL_MAX * span / 1.875  # a minimum-jerk change of dv over T peaks at 1.875 dv / T
    dv = float(np.clip(target - v0, -most, most))
    piece = (t >= start) & (t < start + span)
    tau = (t[piece] - start) / span
    v[piece] = v0 + dv * tau**3 * (10 - 15 * tau + 6 * tau**2)
    start, v0 = start + span, v0 + dv
  return v


def distance(spec: DriveSpec, t: np.ndarray) -> np.ndarray:
  """m along the road at times t (increasing from 0): the speed profile's integral."""
  if spec.speed_change <= 0:
    return spec.start_s + spec.speed * t
  v = speed_profile(spec, t)
  return spec.start_s + np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])


def kicks(spec: DriveSpec, seconds: float) -> list[tuple[float, float, float]]:
  """(time s, heading change rad, s to return) of each nudge: 0.6-1.4 times `kick_every` apart,
  up to KICK_DEGREES either way, back within return_min-return_max s."""
  rng = np.random.default_rng([spec.seed, 3])
  out, t = [], 0.0
  while spec.kick_every > 0:
    t += float(rng.uniform(0.6, 1.4)) * spec.kick_every
    if t >= seconds:
      break
    out.append((t, float(np.radians(rng.uniform(-KICK_DEGREES, KICK_DEGREES))),
                float(rng.uniform(spec.return_min, spec.return_max))))
  return out


def jumps(spec: DriveSpec, seconds: float) -> list[tuple[float, float, float, float]]:
  """(time s, m left of the centre, rad off the road's heading, s to return) of each move that
  puts the car elsewhere in its lane: the view shifts openpilot's training makes of real drives,
  here drawn. Each comes once the car is back from the last one (at least `return_max` s
  later), about `jump_every` s apart, up to `jump_offset` m and `jump_heading` rad either way."""
  rng = np.random.default_rng([spec.seed, 4])
  out, t = [], 0.0
  while spec.jump_every > 0:
    t += max(spec.return_max + 0.25, float(rng.uniform(0.6, 1.4)) * spec.jump_every)
    if t >= seconds - 1.0:  # a piece of path after it, long enough to have a heading
      break
    out.append((t, float(rng.uniform(-spec.jump_offset, spec.jump_offset)),
                float(rng.uniform(-spec.jump_heading, spec.jump_heading)), float(rng.uniform(spec.return_min, spec.return_max))))
  return out


def lateral_path(spec: DriveSpec, t: np.ndarray) -> np.ndarray:
  """m left of the centre at times t (increasing from 0): the minimum-jerk return from the start's
  offset and heading; at each nudge the car's heading turns and a new return starts from where
  it is, and at each jump it starts from where the jump put it; so every frame's label is a way
  back. The labels of a frame before a nudge or a jump hold that too (it comes within their
  10 s), but their first seconds, which the car steers by, do not. A heading's sideways speed
  is the car's speed there times its sine."""
  v = speed_profile(spec, t)
  e = return_path(t, spec.offset, v[0] * np.sin(spec.heading), spec.return_s)
  events = [(tk, "kick", turn, back) for tk, turn, back in kicks(spec, float(t[-1]))]
  events += [(tk, "jump", (left, heading), back) for tk, left, heading, back in jumps(spec, float(t[-1]))]
  for tk, kind, what, back in sorted(events, key=lambda ev: ev[0]):
    k = int(np.searchsorted(t, tk))
    if k == 0 or k >= len(t):
      continue
    if kind == "jump":
      left, heading = what
      e[k:] = return_path(t[k:] - t[k], left, v[k] * np.sin(heading), back)
      continue
    sideways = (e[k - 1] - e[k - 2]) / (t[k - 1] - t[k - 2]) if k > 1 else 0.0
    e[k:] = return_path(t[k:] - t[k - 1], e[k - 1], sideways + v[k - 1] * np.sin(what), back)
  return e


def jump_indices(spec: DriveSpec, t: np.ndarray) -> np.ndarray:
  """Where in `t` each jump lands: the path is continuous only between them."""
  return np.array([int(np.searchsorted(t, tk)) for tk, *_ in jumps(spec, float(t[-1]))], np.int64)


def drive_poses(spec: DriveSpec, road: Road, n: int) -> Poses:
  """The car's pose at each frame: along the road at its speed (`distance`), its offset from the centre the
  minimum-jerk returns (`lateral_path`) plus its wandering; yaw along the path it drives."""
  t = np.arange(n) / FPS
  # the path is drawn finely, so its heading at each frame is its own tangent
  fine_t = np.arange(n * 10 + 1) / (FPS * 10)
  fine_s = distance(spec, fine_t)
  s = fine_s[::10][:n] if spec.speed_change > 0 else distance(spec, t)
  fine_left = lateral_path(spec, fine_t) + np.interp(fine_t, t, wander_path(spec, n))
  x, y = road.points(fine_s, fine_left).T
  # each piece between jumps has its own tangent: a jump is a new place, not a sideways dash
  pieces = np.split(np.arange(len(fine_t)), jump_indices(spec, fine_t))
  yaw = np.unwrap(np.concatenate([np.arctan2(np.gradient(y[p]), np.gradient(x[p])) for p in pieces if len(p)]))
  return Poses(x[::10][:n], y[::10][:n], yaw[::10][:n], s)


def write_poses(out: Path, poses: Poses, times: np.ndarray, ecef0: np.ndarray) -> None:
  positions, orientations = flat_poses(poses.x, poses.y, poses.yaw, ecef0)
  velocities = np.gradient(positions, times, axis=0)
  pose_dir = out / "global_pose"
  pose_dir.mkdir(parents=True, exist_ok=True)
  for name, arr in (("frame_times", times), ("frame_positions", positions), ("frame_orientations", orientations),
                    ("frame_velocities", velocities)):
    with open(pose_dir / name, "wb") as f:
      np.save(f, arr)


def render(out: Path, spec: DriveSpec, road: Road, look: Look, poses: Poses) -> None:
  renderer = renderer_for(road, look)
  writer = HevcWriter(out / "video.hevc", FULL_W, FULL_H)
  try:
    for k in range(len(poses.s)):
      ahead = centre_ahead(road, float(poses.s[k]), float(poses.x[k]), float(poses.y[k]), float(poses.yaw[k]))
      writer.write(picture(renderer, ahead, float(poses.s[k])))
  finally:
    writer.close()


def make_drive(out: Path, seed: int, seconds: float, template: Path, default_look: bool = False,
               spec: DriveSpec | None = None, **options: Any) -> DriveSpec:
  """One training drive into `out` (a comma2k19 segment folder); the spec and look in drive.json.
  A quarter of the drives (all with `default_look`) keep the closed loop's look; `spec` is this
  seed's random one (`DriveSpec.random` with `options`) unless given."""
  from tools.synth_drive import copy_can
  spec = spec or DriveSpec.random(seed, seconds, **options)
  rng = np.random.default_rng([seed, 1])
  look = Look() if default_look or rng.random() < DEFAULT_LOOK_SHARE else Look.random(rng)
  road = spec.road(look)
  src = Segment(template)
  n = int(round(seconds * FPS))
  if n > src.num_pose_frames:
    raise ValueError(f"a drive of {seconds} s is longer than its template {template} ({src.num_pose_frames / FPS:.0f} s)")
  out.mkdir(parents=True, exist_ok=True)
  times = src.frame_times[:n]
  poses = drive_poses(spec, road, n)
  write_poses(out, poses, times, src.positions[0])
  copy_can(template, out, float(times[-1]) + 0.05)
  (out / "drive.json").write_text(json.dumps({"spec": asdict(spec), "look": asdict(look)}, indent=1))
  (out / "road.json").write_text(road.to_json())
  render(out, spec, road, look, poses)
  return spec
