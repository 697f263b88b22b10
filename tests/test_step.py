"""One step, two drivers (runtime/lib/step.py): a daemon's step run in this process, with no
socket and no clock, gives what the real process gave; the lockstep driver gives each input at its
own drive time, in whatever order two publishers' messages arrive."""
from __future__ import annotations

from itertools import groupby
from pathlib import Path

import pytest

from msgs.logreader import read_log
from msgs.messaging import decode_event
from runtime.planmerger import PlanMerger
from tests.test_planmerger import dd_msg, sc_msg
from tools.lib.logdiff import diff_events

REFS = Path(__file__).resolve().parent / "data" / "replay"


def as_read(messages):
  """What a subscriber reads of the step's messages."""
  return [decode_event(msg.to_bytes()) for _, msg in messages]


def step_through(step, events):
  """The lockstep driver's order without its sockets: each time's inputs together, at that time."""
  out = []
  for stamp, same in groupby(events, key=lambda e: e.logMonoTime):
    out += as_read(step.step(list(same), stamp))
  return out


def test_the_merger_step_in_this_process_gives_the_reference_outputs():
  events = list(read_log(REFS / "planmerger"))
  merger = PlanMerger("dual", 0.030, 0.2)  # the default wait: in lockstep every plan comes, late or not
  inputs = [e for e in events if e.which() in merger.ports.inputs]
  expected = [e for e in events if e.which() in merger.ports.outputs]
  assert len(expected) > 20
  assert diff_events(expected, step_through(merger, inputs)) == []


def plan(service: str, frame_id: int, stamp: int):
  msg = (sc_msg if service == "modelV2Supercombo" else dd_msg)(frame_id)
  msg.logMonoTime = stamp
  return decode_event(msg.to_bytes())


def test_a_frames_output_that_comes_after_the_next_frames_is_merged_at_its_own_time():
  """Supercombo's output of frame 2 before OP-Deepdive's plan of frame 1 (two publishers: either
  order can arrive) gives the merged outputs, stamps and all, that the frames' order gives."""
  t = [1_000_000_000 + 50_000_000 * k for k in range(3)]
  in_order = [plan("modelV2Supercombo", 1, t[1]), plan("deepdivePlan", 1, t[1]),
              plan("modelV2Supercombo", 2, t[2]), plan("deepdivePlan", 2, t[2])]
  crossed = [in_order[0], in_order[2], in_order[1], in_order[3]]
  outs = []
  for events in (in_order, crossed):
    merger = PlanMerger("dual", 0.030, 0.2)
    outs.append([(e.which(), e.logMonoTime, getattr(e, e.which()).frameId if e.which() == "modelV2" else None)
                 for e in as_read([m for ev in events for m in merger.step([ev], ev.logMonoTime)])])
  assert outs[0] == outs[1]
  assert outs[0][::2] == [("modelV2", t[1], 1), ("modelV2", t[2], 2)]


def test_an_input_that_wakes_nothing_waits_in_its_socket_for_the_next_wake_up():
  """Live controlsd wakes for a plan, not for the CAN (runtime/controlsd.py): the CAN is taken at
  the next wake-up. Real ZeroMQ sockets: a `can` ends no wait, and comes with the modelV2 that does."""
  import time

  from msgs.messaging import PubMaster, new_message
  from runtime.graph import Ports
  from runtime.lib.step import Inputs

  inputs = Inputs(Ports(("can", "modelV2")), wakes=("modelV2",))
  pm = PubMaster(["can", "modelV2"])
  assert pm.wait_for_subscriber("can", 10) and pm.wait_for_subscriber("modelV2", 10)
  pm.send("can", new_message("can", 0))
  t0 = time.monotonic()
  got = inputs.receive(300)
  assert time.monotonic() - t0 >= 0.25  # the wait ran to its end: the CAN did not end it
  assert [e.which() for e in got] == ["can"]  # and was taken when it ended
  pm.send("can", new_message("can", 0))
  assert inputs.queued.poll(5000)  # it is there, unread, before the plan is sent
  pm.send("modelV2", new_message("modelV2"))
  got = inputs.receive(5000)
  assert sorted(e.which() for e in got) == ["can", "modelV2"]
  assert Inputs(Ports(("can", "modelV2"))).queued is None  # by default every input wakes


LAST_BURST = """
from msgs.messaging import PubMaster, new_message
from runtime.graph import Ports
from runtime.lib.step import Inputs, drive_source

class LastBurst:  # a source whose one step sends a burst and ends the drive, as camerad's last does
  ports, malformed, finished = Ports((), ("can",)), 0, False
  def waiting_for(self): return []
  def give_up(self): pass
  def deadline_ns(self): return 1
  def step(self, events, now_ns):
    self.finished = True
    return [("can", new_message("can", 20_000)) for _ in range(40)]

pm = PubMaster(["can"])
assert pm.wait_for_subscriber("can", 10)
drive_source("test", LastBurst(), Inputs(LastBurst.ports), pm, LOCKSTEP, 5.0)
"""


@pytest.mark.parametrize("driver", ["lockstep", "live"])
def test_a_source_that_ends_delivers_what_it_sent_last(spawn, driver):
  """A source's last messages reach a slow reader though it exits at once: its sockets are closed
  with a drain (ZeroMQ drops what is queued at a close without one). The reader here takes one
  message at a time and the 40 of ~0.8 MB cannot fit in the sockets' buffers, so most of them
  are still queued in the source when it ends."""
  import time

  import zmq

  from msgs.messaging import context, endpoint

  sub = context().socket(zmq.SUB)
  sub.setsockopt(zmq.RCVHWM, 1)
  sub.setsockopt(zmq.RCVBUF, 4096)
  sub.setsockopt(zmq.SUBSCRIBE, b"")
  sub.connect(endpoint("can"))
  p = spawn(f"LOCKSTEP = {driver == 'lockstep'}\n{LAST_BURST}")
  try:
    assert sub.poll(30_000), "the source never sent"
    time.sleep(0.5)  # it has sent the burst by now: without the drain it would be gone with it
    got = 0
    while got < 40 and sub.poll(2000):
      sub.recv()
      got += 1
    assert got == 40
    assert p.wait(10) == 0
  finally:
    sub.close(linger=0)
