"""`dualpilot view RUN [--drive SEGMENT] [--out FILE.rrd] [--spawn]`: a run in Rerun (the extra
`view`, rerun-sdk).

As openpilot's tools/rerun does, every service is flattened to scalars, one entity per field
(`/carState/vEgo`, `/modelV2/position/x/3`), on the log's monotonic clock (the `logMonoTime`
timeline, in seconds). What dualpilot adds, per camera frame (also on a `frameId` timeline):
- the road camera's frames as NV12 images (`/roadCamera`), picked by the log's frameIds from the
  route's fcamera.hevc, the `--drive` segment's video, or a `dualpilot sim` run's road;
- both models' plans and the merged one drawn on each frame and in a bird's-eye view
  (`/roadCamera/<plan>`, `/birdseye/<plan>`); a plan a model did not make for the frame is cleared;
- the latency of each hop, ms after the frame's EOF (`/latency/<hop>`, the report's own figures),
  and whether each model dropped the frame (`/dropped/<model>`, 1 when dropped);
- controlsd's alerts as a text log (`/alerts`, when they change).
A blueprint opens on that layout, each service's own plot in a tab.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from common.frames import DriveError
from common.paths import ROUTE_CAMERA, route_segments
from msgs.logreader import read_log
from runtime.lib.camera import FULL_H, FULL_W, project_device_points
from runtime.lib.route import open_drive
from tools.eval import plan_points
from tools.lib.argtypes import run_folder
from tools.lib.latency import frame_latencies
from tools.render import COLORS, on_road
from tools.sim.view import is_sim_run, logged_frames

TIMELINE, FRAME_TIMELINE = "logMonoTime", "frameId"
CAMERA, BIRDSEYE, LATENCY, DROPPED, ALERTS = "/roadCamera", "/birdseye", "/latency", "/dropped", "/alerts"
PLANS = {"modelV2Supercombo": "supercombo", "deepdivePlan": "deepdive", "modelV2": "merged"}
MODELS = {"modelV2Supercombo": "supercombo", "deepdivePlan": "deepdive"}
INSTALL = "pip install 'dualpilot[view]'"


def add_arguments(p: argparse.ArgumentParser) -> None:
  p.add_argument("dir", type=run_folder, help="a run's output folder, or one of its route's segment folders")
  p.add_argument("--drive", type=Path, default=None,
                 help="the drive whose video the run replayed (default: the route's own fcamera.hevc)")
  p.add_argument("--out", type=Path, default=None, help="the .rrd to write (default: DIR/run.rrd)")
  p.add_argument("--spawn", action="store_true", help="open the Rerun viewer on it (needs a display)")


def scalars(value: Any, key: str) -> Iterator[tuple[str, float]]:
  """Every number of a message as (entity path, value), as openpilot's tools/rerun flattens it:
  struct fields by name, list items by index; text, bytes and enums are not plotted."""
  if isinstance(value, bool | int | float):
    yield key, float(value)
  elif isinstance(value, dict):
    for k, v in value.items():
      yield from scalars(v, f"{key}/{k}")
  elif isinstance(value, list):
    for i, v in enumerate(value):
      yield from scalars(v, f"{key}/{i}")


def service_columns(events: list[Any]) -> dict[str, tuple[list[int], list[float]]]:
  """Per entity path, the times (ns) and values of every field of every event."""
  columns: dict[str, tuple[list[int], list[float]]] = defaultdict(lambda: ([], []))
  for ev in events:
    which = ev.which()
    payload = getattr(ev, which)
    data = [p.to_dict() for p in payload] if hasattr(payload, "__len__") and not hasattr(payload, "to_dict") else payload.to_dict()
    for path, v in scalars(data, f"/{which}"):
      times, values = columns[path]
      times.append(ev.logMonoTime)
      values.append(v)
  return columns


def frame_source(run_dir: Path, drive: Path | None) -> tuple[Iterator | None, str]:
  """(frameId, y, uv) of the run's camera frames, and where they come from (or why there are none)."""
  if drive is not None:
    return ((f.index, f.y, f.uv) for f in open_drive(drive).frames() if f.y is not None), f"{drive}'s video"
  if is_sim_run(run_dir):
    return ((fid, y, uv) for fid, y, uv, _, _ in logged_frames(run_dir)), "the simulator's road"
  video = next((s / ROUTE_CAMERA for s in route_segments(run_dir) if (s / ROUTE_CAMERA).is_file()), None)
  if video is None:
    return None, f"no {ROUTE_CAMERA} in the run's route: give --drive to see the frames"
  from common.video import decode_nv12
  return ((f.index, f.y, f.uv) for f in decode_nv12(video) if f.y is not None), str(video)


def image_points(pts: np.ndarray) -> np.ndarray:
  """A plan's points on the camera image, where they are ahead of the car and in view."""
  uv = project_device_points(on_road(pts))
  good = np.isfinite(uv).all(axis=1) & (pts[:, 0] > 2.0)
  return uv[good]


def blueprint(services: list[str]):
  import rerun.blueprint as rrb
  per_service = [rrb.TimeSeriesView(name=s, origin=f"/{s}") for s in services]
  return rrb.Blueprint(
    rrb.Horizontal(
      rrb.Vertical(rrb.Spatial2DView(name="road camera and plans", origin=CAMERA),
                   rrb.Horizontal(rrb.Spatial2DView(name="bird's-eye (m; forward is up)", origin=BIRDSEYE),
                                  rrb.TextLogView(name="alerts", origin=ALERTS)), row_shares=[2, 1]),
      rrb.Vertical(rrb.TimeSeriesView(name="latency per hop (ms after EOF)", origin=LATENCY),
                   rrb.TimeSeriesView(name="dropped by each model", origin=DROPPED),
                   rrb.TimeSeriesView(name="control outputs", origin="/carControl/actuators"),
                   rrb.Tabs(*per_service, name="services")),
      column_shares=[3, 2]),
    rrb.TimePanel(state="expanded", timeline=FRAME_TIMELINE))


class Viewer:
  """One run's recording: what is logged where (see the module's docstring)."""

  def __init__(self, events: list[Any]):
    import rerun as rr
    self.rr = rr
    self.rec = rr.RecordingStream("dualpilot")
    self.events = events
    self.by = defaultdict(list)
    for ev in events:
      self.by[ev.which()].append(ev)
    self.cam = {e.roadCameraState.frameId: e.logMonoTime for e in self.by["roadCameraState"]}
    self.eof = {e.roadCameraState.frameId: e.roadCameraState.timestampEof for e in self.by["roadCameraState"]}

  def at(self, t_ns: int, fid: int | None = None) -> None:
    self.rec.set_time(TIMELINE, duration=np.timedelta64(t_ns, "ns"))
    if fid is not None:
      self.rec.set_time(FRAME_TIMELINE, sequence=fid)

  def columns(self, path: str, times: list[int], values: list[float], frames: list[int] | None = None) -> None:
    rr = self.rr
    indexes = [rr.TimeColumn(TIMELINE, duration=np.asarray(times, "timedelta64[ns]"))]
    if frames is not None:
      indexes.append(rr.TimeColumn(FRAME_TIMELINE, sequence=frames))
    self.rec.send_columns(path, indexes=indexes, columns=rr.Scalars.columns(scalars=np.asarray(values, np.float64)))

  def services(self) -> None:
    for path, (times, values) in service_columns(self.events).items():
      self.columns(path, times, values)

  def latency(self) -> None:
    """Each hop's latency at its frame's camera time: the values the report's percentiles are of."""
    lat = frame_latencies(self.by, self.eof)
    for hop, values in lat.hops.items():
      if values:
        frames = lat.frame_ids[hop]
        self.columns(f"{LATENCY}/{hop}", [self.cam[f] for f in frames], values, frames)
    for service, model in MODELS.items():
      if self.by[service]:
        done = {getattr(e, service).frameId for e in self.by[service]}
        fids = sorted(self.cam)
        self.columns(f"{DROPPED}/{model}", [self.cam[f] for f in fids], [float(f not in done) for f in fids], fids)

  def alerts(self) -> None:
    shown = None
    for e in self.by["controlsTrace"]:
      now = sorted(e.controlsTrace.alerts)
      if now != shown:
        self.at(e.logMonoTime)
        self.rec.log(ALERTS, self.rr.TextLog(", ".join(now) or "no alerts", level="WARN" if now else "INFO"))
        shown = now

  def plans(self) -> None:
    """Each plan at its frame's camera time, on the image and in the bird's-eye view; cleared on
    the frames it is missing from, so that an old plan is never shown for a new frame."""
    rr = self.rr
    made: dict[str, dict[int, np.ndarray]] = defaultdict(dict)
    for service, name in PLANS.items():
      for e in self.by[service]:
        if (pts := plan_points(e)) is not None:
          made[name][getattr(e, service).frameId] = pts
    for fid, t in sorted(self.cam.items()):
      self.at(t, fid)
      for name in made:
        color = COLORS[name][::-1]  # render's colours are BGR
        pts = made[name].get(fid)
        if pts is None:
          self.rec.log(f"{CAMERA}/{name}", rr.Clear(recursive=False))
          self.rec.log(f"{BIRDSEYE}/{name}", rr.Clear(recursive=False))
          continue
        self.rec.log(f"{CAMERA}/{name}", rr.LineStrips2D([image_points(pts)], colors=[color], radii=[2.0]))
        self.rec.log(f"{BIRDSEYE}/{name}", rr.LineStrips2D([np.stack([pts[:, 1], -pts[:, 0]], 1)], colors=[color],
                                                            labels=[name], radii=[0.15]))

  def frames(self, source: Iterator) -> int:
    """The logged frames as NV12 images; frames the log does not name are skipped."""
    rr = self.rr
    shown, last = 0, max(self.cam)
    for fid, y, uv in source:
      if fid > last:
        break
      if fid not in self.cam:
        continue
      self.at(self.cam[fid], fid)
      nv12 = np.concatenate([y.reshape(-1), uv.reshape(-1)]).tobytes()
      self.rec.log(CAMERA, rr.Image(bytes=nv12, width=FULL_W, height=FULL_H, pixel_format=rr.PixelFormat.NV12))
      shown += 1
    return shown


def view(run_dir: Path, out: Path, drive: Path | None = None) -> str:
  """Write the run's .rrd; returns one line on what went in."""
  events = list(read_log(run_dir))
  viewer = Viewer(events)
  if not viewer.cam:
    raise DriveError(f"{run_dir}: the log has no roadCameraState: the drive never played")
  services = sorted(viewer.by)
  viewer.rec.save(out, default_blueprint=blueprint(services))
  viewer.services()
  viewer.latency()
  viewer.alerts()
  viewer.plans()
  source, where = frame_source(run_dir, drive)
  shown = viewer.frames(source) if source is not None else 0
  viewer.rec.flush()
  viewer.rec.disconnect()
  frames = f"{shown} of {len(viewer.cam)} camera frames from {where}" if source is not None else where
  return f"view: {out}: {len(events)} events of {len(services)} services, {frames}"


def has_display() -> bool:
  return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) or sys.platform == "darwin"


def run(args: argparse.Namespace) -> int:
  try:
    import rerun  # noqa: F401
  except ImportError:
    print(f"view: needs rerun-sdk, the extra `view`: {INSTALL}", file=sys.stderr)
    return 1
  out = args.out or args.dir / "run.rrd"
  print(view(args.dir, out, args.drive), file=sys.stderr)
  if not args.spawn:
    print(f"view: open it with `rerun {out}`", file=sys.stderr)
  elif not has_display():
    print(f"view: no display here ($DISPLAY and $WAYLAND_DISPLAY are unset): copy {out} where there is one and "
          f"open it with `rerun {out.name}`", file=sys.stderr)
  else:
    subprocess.Popen([sys.executable, "-m", "rerun", str(out)], start_new_session=True)
  return 0
