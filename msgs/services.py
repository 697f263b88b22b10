"""The services table: the single source of truth for every message on the bus.

Each service is one ZeroMQ socket carrying Events whose union field has the service's name.
Rates checked by SubMaster, endpoints, and the report's expected rates all derive from here.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Service:
  frequency: float  # Hz the publisher aims for; 0 = event driven, no rate check
  logged: bool = True


SERVICES: dict[str, Service] = {
  # camerad
  "roadCameraState": Service(20.),
  "cameraReplayState": Service(1.),
  "liveCalibration": Service(4.),
  # models
  "modelV2Supercombo": Service(20.),
  "deepdivePlan": Service(20.),
  "cameraOdometry": Service(20.),
  # planmerger
  "modelV2": Service(20.),
  # controlsd
  "carState": Service(100.),
  "carControl": Service(100.),
  "controlsState": Service(100.),
  "sendcan": Service(100.),
  # pandad
  "can": Service(100.),
  "pandaStates": Service(10.),
  # manager
  "managerState": Service(2.),
}
