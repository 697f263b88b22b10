@0xe9a4c3d2b1f08765;

# dualpilot's own messages. They travel in cereal's reserved custom slots (Event.customReserved0..9,
# ordinals 107-116), which mainline cereal keeps empty for forks: an openpilot reader sees an empty
# struct there and skips it. Struct ids are our own, not cereal's reserved ones, so a process may
# load cereal's schema beside ours (the wire format carries no ids).

using Log = import "log.capnp";

# camerad's replay progress; `done` is the end-of-drive announcement.
struct CameraReplayState {
  framesSent @0 :UInt32;
  framesSkipped @1 :UInt32;   # undecodable frames; their frameIds stay unused
  decodeErrors @2 :List(Text);
  lockstepTimeouts @3 :UInt32;
  done @4 :Bool;
  lastFrameId @5 :UInt32;
  lockstep @6 :Bool;
  speed @7 :Float32;
  schedule @8 :FrameSchedule;
}

# Which frames the models are offered when they cannot keep up (runtime/lib/frame_schedule.py).
enum FrameSchedule {
  paired @0;  # a frame once every model answered the last: both skip to the same frames
  paper @1;   # every frame: each model takes its own newest (the paper's deployment)
}

# Where a frame's pixels are in the frame transport (msgs/visionipc.py): published with every
# roadCameraState, as VisionIPC's own socket announces each buffer in openpilot.
struct FrameBuffer {
  frameId @0 :UInt32;
  timestampEof @1 :UInt64;
  bufferIndex @2 :UInt32;
  bufferSequence @3 :UInt64;  # seqlock value of the buffer after the write; a reader compares it
  width @4 :UInt32;
  height @5 :UInt32;
  stride @6 :UInt32;
  driveTime @7 :Float64;      # s, the frame's timestamp in the logged drive
}

# What running a model on a frame cost and what it chose, beside its cereal output.
struct ModelRun {
  frameId @0 :UInt32;
  preprocessTime @1 :Float32; # s, frame read + warp + input build (part of modelExecutionTime)
  standIn @2 :Bool;           # the model file carries stand-in weights
  planProb @3 :Float32;       # probability of the chosen plan hypothesis
  executionBudget @4 :Float32;  # s preprocessing + run are padded to (a device's model time, --model-ms); 0: none
}

# OP-Deepdive SequencePlanningNetwork output, all hypotheses.
struct DeepdivePlan {
  frameId @0 :UInt32;
  frameAge @1 :UInt32;
  frameDropPerc @2 :Float32;
  timestampEof @3 :UInt64;
  modelExecutionTime @4 :Float32;  # s, the frame's preparation and the run, as openpilot's modeld measures it
  preprocessTime @5 :Float32;      # s, the preparation alone
  trajectories @6 :List(Trajectory);
  bestIndex @7 :UInt8;
  t @8 :List(Float32);             # s, the time of each point (T_IDXS)
  standIn @9 :Bool;
  executionBudget @10 :Float32;    # s a run is padded to (a device's model time, --model-ms); 0: none
  weights @11 :Text;               # where trained weights came from, as the model file says; empty: not said

  struct Trajectory {
    prob @0 :Float32;              # softmax over the 5 class logits
    x @1 :List(Float32);           # m, forward (exp of the raw output)
    y @2 :List(Float32);           # m, lateral (sinh of the raw output)
    z @3 :List(Float32);           # m, vertical (raw)
  }
}

# How planmerger built the modelV2 of the same frameId (published right after it).
struct PlanProvenance {
  source @0 :PlanSource;
  supercomboFrameId @1 :UInt32;
  deepdiveFrameId @2 :UInt32;   # frame of the OP-Deepdive plan used (valid when source is deepdive*)
  planAgeNs @3 :UInt64;         # now - timestampEof of the frame the plan was computed from
  mode @4 :Mode;
  # running counts of each merge path since planmerger started
  countSameFrame @5 :UInt32;
  countNewest @6 :UInt32;
  countFallback @7 :UInt32;
  countSupercomboOnly @8 :UInt32;
  countNoPlan @9 :UInt32;
  waitNs @10 :UInt64;           # how long the merger waited for the matching OP-Deepdive plan
  supercomboLogMonoTime @11 :UInt64;
  deepdiveLogMonoTime @12 :UInt64;
  frameId @13 :UInt32;          # the merged modelV2's frameId

  enum PlanSource {
    deepdiveSameFrame @0;     # OP-Deepdive plan of the same frame (the paper's scheme, done right)
    deepdiveNewest @1;        # same-frame plan late: newest OP-Deepdive plan within the max age
    supercomboFallback @2;    # no usable OP-Deepdive plan: Supercombo's own plan
    supercombo @3;            # supercombo mode: nothing was merged
    noPlan @4;                # deepdive mode, no usable OP-Deepdive plan: modelV2 is sent invalid, without a plan
  }

  enum Mode {
    dual @0;
    supercombo @1;
    deepdive @2;
  }
}

# What one controlsd step acted on and what it cost, beside cereal's carControl / controlsState.
struct ControlsTrace {
  modelFrameId @0 :UInt32;      # frameId of the modelV2 acted on
  modelMonoTime @1 :UInt64;     # its logMonoTime, for latency chains
  canMonoTime @2 :UInt64;       # logMonoTime of the newest `can` parsed
  cumLagMs @3 :Float32;
  loopTimeMs @4 :Float32;       # how long this 100 Hz step took, its CAN parse to its logs made
  desire @5 :UInt8;             # openpilot's Desire: 0 none, 3 laneChangeLeft, 4 laneChangeRight
  laneChangeState @6 :Log.LaneChangeState;
  desiredAccel @7 :Float32;     # m/s^2
  forwardCollisionWarning @8 :Bool;
  malformedMessages @9 :UInt32;  # can / modelV2 frames that were not whole, in-bounds Events
  alerts @10 :List(Text);       # every alert of this step (selfdriveState shows only the top one)
  sendcanMonoTime @11 :UInt64;  # logMonoTime of this step's sendcan: latency chains join on it
}

# pandad's counters beside cereal's pandaStates.
struct PandaDebug {
  rxCount @0 :UInt64;
  txCount @1 :UInt64;
  canSendErrs @2 :UInt32;
  canRxErrs @3 :UInt32;
  sendcanStale @4 :UInt32;
  busChannel @5 :Text;
  blockedAddresses @6 :List(UInt32);
  malformedMessages @7 :UInt32;   # sendcan / carControl frames that were not whole, in-bounds Events
  relayMalfunction @8 :Bool;      # a stock ECU's message seen where the harness should have cut it off
  heartbeatEngagedMismatches @9 :UInt32;
}

# Lockstep only: what pandad did with one 10 ms step's commands, once they are on the bus (the
# simulator reads exactly `sent` frames off the bus for the step, with no quiet time to guess).
struct PandaStep {
  stepMonoTime @0 :UInt64;  # the step's `can` time
  sent @1 :UInt32;          # frames the safety let onto the bus
  refused @2 :UInt32;       # frames it refused
}

# The manager's per-process accounting beside cereal's managerState.
struct ProcessStats {
  processes @0 :List(Process);

  struct Process {
    name @0 :Text;
    restarts @1 :UInt32;
    cpuSeconds @2 :Float32;  # user + system CPU time used so far (all its runs)
    hangs @3 :UInt32;        # times the manager found it hung (silent or stopped) and killed it
    memoryBytes @4 :UInt64;  # its resident set size at the last sample
    openFiles @5 :UInt32;    # its open file descriptors at the last sample
  }
}

# When each frame of the `can` event with the same logMonoTime arrived from the bus (the kernel's
# receive time, on the monotonic clock) or went onto it (an echo), in the same order: cereal's
# CanData has no per-frame time.
struct CanRecvTimes {
  recvMonoTime @0 :List(UInt64);
}

# The closed-loop simulator's car (tools/sim), once per 10 ms step: where it is on the road, what
# it did, and the truth an oracle model answers with (the lane centre ahead, device frame).
struct SimState {
  frameId @0 :UInt32;           # the newest camera frame, rendered at or before this step
  t @1 :Float64;                # s of simulated time
  x @2 :Float64;                # m, world (east)
  y @3 :Float64;                # m, world (north)
  yaw @4 :Float64;              # rad, counter-clockwise from east
  speed @5 :Float32;            # m/s
  laneOffset @6 :Float32;       # m from the lane centre, left positive
  headingError @7 :Float32;     # rad, the car's heading minus the road's
  distance @8 :Float64;         # m along the road
  planX @9 :List(Float32);      # the lane centre ahead at the plan's times (T_IDXS), device frame
  planY @10 :List(Float32);
  laneCenterY @11 :List(Float32);  # the lane centre's y at X_IDXS, device frame (right positive)
  laneWidth @12 :Float32;
  steeringAngleDeg @13 :Float32;
  steerTorque @14 :Float32;     # the EPS's torque command, -1..1 of its maximum, as the car received it
  latAccel @15 :Float32;        # m/s^2, left positive
  accel @16 :Float32;           # m/s^2
  curvature @17 :Float32;       # 1/m, left positive
  commandsMissing @18 :UInt32;  # steps whose steering command never reached the car (refused by the panda)
  roadCurvature @19 :Float32;   # 1/m at the car's place on the road
}
