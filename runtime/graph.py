"""The service graph: what each process of a run reads and publishes, written once.

Each daemon opens its sockets from its own entry here. The process table asks the same entries
for a run's configuration. From there come how many readers a drive process waits for on each
output, the services that answer a frame, process replay's inputs and outputs, and the table in
docs/architecture.md (`python -m runtime.process_config` prints it).
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass

from msgs.services import SERVICES

FRAMES = "roadCameraBuffer"  # where a frame is in the ring: its readers must all be there before the first


@dataclass(frozen=True)
class Ports:
  inputs: tuple[str, ...] = ()
  outputs: tuple[str, ...] = ()


LOGGED = tuple(s for s, svc in SERVICES.items() if svc.logged)


def camerad(logged_can: bool = False, answers: tuple[str, ...] = ()) -> Ports:
  """`logged_can`: it also publishes the drive's logged CAN. `answers`: the model outputs it waits
  for (lockstep, or the paired schedule)."""
  return Ports(answers, ("roadCameraBuffer", "roadCameraState", "cameraReplayState", "liveCalibration",
                         *(("can",) if logged_can else ())))


def simulator(lockstep: bool = True, answers: tuple[str, ...] = ()) -> Ports:
  """The closed loop's drive process (tools/sim), in camerad's place. Lockstep, it sends the car's
  CAN as `can` and reads pandad's pandaStep; realtime, the car's CAN goes onto the bus."""
  return Ports((*answers, *(("pandaStep",) if lockstep else ())),
               ("roadCameraBuffer", "roadCameraState", "cameraReplayState", "simState", *(("can",) if lockstep else ())))


@dataclass(frozen=True)
class ModelServices:
  output: str  # its plan
  record: str  # the service whose messages carry its weights' text and standIn flag


MODEL_SERVICES = {"supercombo": ModelServices("modelV2Supercombo", "supercomboRun"),
                  "deepdive": ModelServices("deepdivePlan", "deepdivePlan")}


def modeld_supercombo(oracle: bool = False) -> Ports:
  return Ports(("roadCameraBuffer", "liveCalibration", "controlsTrace", *(("simState",) if oracle else ())),
               ("modelV2Supercombo", "supercomboRun", "cameraOdometry"))


def modeld_deepdive(oracle: bool = False) -> Ports:
  return Ports(("roadCameraBuffer", "liveCalibration", *(("simState",) if oracle else ())), ("deepdivePlan",))


def planmerger() -> Ports:
  return Ports(("modelV2Supercombo", "deepdivePlan"), ("modelV2", "planProvenance"))


def controlsd(lockstep: bool = False) -> Ports:
  """Lockstep, it also reads the frames' announcements: a frame's plan is due at its EOF plus the
  model latency, and a step waits for the plans due by its time."""
  return Ports(("can", "modelV2", *(("roadCameraState",) if lockstep else ())),
               ("carState", "carControl", "controlsState", "selfdriveState", "controlsTrace", "sendcan"))


def pandad(lockstep: bool = False) -> Ports:
  """Live, it publishes what the bus carried; lockstep, it reads the drive's CAN from `can` and says
  in pandaStep what each step put onto the bus."""
  return Ports(("sendcan", "carControl", *(("can",) if lockstep else ())),
               ("pandaStates", "pandaDebug", *(("pandaStep",) if lockstep else ("can", "canRecvTimes"))))


def loggerd(published: tuple[str, ...] = ()) -> Ports:
  """Every logged service that the run publishes (`published`; none given: every logged one). A
  subscription to a service nobody publishes costs a failed connect every 10 ms."""
  return Ports(tuple(s for s in LOGGED if s in published) if published else LOGGED, ())


def can_replay() -> Ports:
  """It plays the drive's CAN onto the bus itself, not through a service."""
  return Ports()


def manager() -> Ports:
  """Besides these, the manager listens to the service each process `publishes` (liveness)."""
  return Ports((), ("managerState", "processStats"))


def readers(ports: dict[str, Ports]) -> dict[str, int]:
  """How many of these processes read each service."""
  out: dict[str, int] = {}
  for p in ports.values():
    for s in p.inputs:
      out[s] = out.get(s, 0) + 1
  return out


def format_readers(counts: dict[str, int], outputs: tuple[str, ...]) -> str:
  """A drive process's `--readers`: SERVICE=N for each of its outputs, comma-separated."""
  return ",".join(f"{s}={counts.get(s, 0)}" for s in outputs)


def services_arg(text: str) -> tuple[str, ...]:
  """A comma-separated list of services (an argparse type): an unknown one is refused."""
  names = tuple(filter(None, text.split(",")))
  if unknown := [s for s in names if s not in SERVICES]:
    raise argparse.ArgumentTypeError(f"{', '.join(unknown)}: not in msgs/services.py")
  return names


def readers_arg(text: str) -> dict[str, int]:
  """`--readers` back (an argparse type): an unknown service or a count that is not a number is refused."""
  out: dict[str, int] = {}
  for item in filter(None, text.split(",")):
    service, _, n = item.partition("=")
    if service not in SERVICES or not n.isdigit():
      raise argparse.ArgumentTypeError(f"{item!r} is not SERVICE=COUNT with a service of msgs/services.py")
    out[service] = int(n)
  return out
