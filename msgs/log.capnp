@0xb7d1f3e2a4c60915;

# The contract between dualpilot's processes. Struct and field names follow cereal's log.capnp
# and car.capnp where a payload exists there, so openpilot people feel at home; what is ours
# (DeepdivePlan, PlanProvenance, CameraReplayState) is marked as such.
# The union field of an Event is named after its service in msgs/services.py.

struct Event {
  logMonoTime @0 :UInt64;  # ns, time.monotonic_ns() of the publisher when it built the message
  valid @1 :Bool = true;

  union {
    roadCameraState @2 :FrameData;
    modelV2Supercombo @3 :ModelDataV2;
    deepdivePlan @4 :DeepdivePlan;
    modelV2 @5 :ModelDataV2;
    cameraOdometry @6 :CameraOdometry;
    liveCalibration @7 :LiveCalibrationData;
    carState @8 :CarState;
    carControl @9 :CarControl;
    controlsState @10 :ControlsState;
    can @11 :List(CanData);
    sendcan @12 :List(CanData);
    pandaStates @13 :List(PandaState);
    managerState @14 :ManagerState;
    cameraReplayState @15 :CameraReplayState;
  }
}

# --- camera -------------------------------------------------------------------------------------

struct FrameData {
  frameId @0 :UInt32;
  timestampSof @1 :UInt64;    # ns, start of frame (the drive's clock mapped onto monotonic time)
  timestampEof @2 :UInt64;    # ns, end of frame: the moment the frame is in its buffer
  # where the pixels are: the VisionIPC-like frame transport (msgs/visionipc.py)
  bufferIndex @3 :UInt32;
  bufferSequence @4 :UInt64;  # seqlock value of the buffer after the write; a reader compares it
  width @5 :UInt32;
  height @6 :UInt32;
  stride @7 :UInt32;
  driveTime @8 :Float64;      # s, the frame's timestamp in the logged drive
}

# ours: camerad's replay progress; `done` is the end-of-drive announcement.
struct CameraReplayState {
  framesSent @0 :UInt32;
  framesSkipped @1 :UInt32;   # undecodable frames; their frameIds stay unused
  decodeErrors @2 :List(Text);
  lockstepTimeouts @3 :UInt32;
  done @4 :Bool;
  lastFrameId @5 :UInt32;
  lockstep @6 :Bool;
  speed @7 :Float32;
}

struct LiveCalibrationData {
  calStatus @0 :Int8;
  validBlocks @1 :Int32;
  rpyCalib @2 :List(Float32);  # rad, device frame -> camera mount roll, pitch, yaw
  height @3 :List(Float32);    # m, camera above the road
}

# --- models -------------------------------------------------------------------------------------

struct XYZTData {
  x @0 :List(Float32);
  y @1 :List(Float32);
  z @2 :List(Float32);
  t @3 :List(Float32);
  xStd @4 :List(Float32);
  yStd @5 :List(Float32);
  zStd @6 :List(Float32);
}

struct ModelDataV2 {
  frameId @0 :UInt32;
  frameAge @1 :UInt32;
  frameDropPerc @2 :Float32;
  timestampEof @3 :UInt64;
  modelExecutionTime @4 :Float32;  # s

  position @5 :XYZTData;
  orientation @6 :XYZTData;
  velocity @7 :XYZTData;
  orientationRate @8 :XYZTData;
  acceleration @9 :XYZTData;

  laneLines @10 :List(XYZTData);
  laneLineProbs @11 :List(Float32);
  laneLineStds @12 :List(Float32);
  roadEdges @13 :List(XYZTData);
  roadEdgeStds @14 :List(Float32);
  leadsV3 @15 :List(LeadDataV3);
  meta @16 :MetaData;
  confidence @17 :Float32;  # probability of the chosen plan hypothesis

  # ours: where the plan of this message came from (set by planmerger on modelV2)
  provenance @18 :PlanProvenance;
  preprocessTime @19 :Float32;  # s, frame read + warp + input build
  standIn @20 :Bool;            # the model file carries stand-in weights

  struct LeadDataV3 {
    prob @0 :Float32;
    probTime @1 :Float32;
    t @2 :List(Float32);
    x @3 :List(Float32);
    xStd @4 :List(Float32);
    y @5 :List(Float32);
    yStd @6 :List(Float32);
    v @7 :List(Float32);
    vStd @8 :List(Float32);
    a @9 :List(Float32);
    aStd @10 :List(Float32);
  }

  struct MetaData {
    engagedProb @0 :Float32;
    desirePrediction @1 :List(Float32);
    desireState @2 :List(Float32);
    disengagePredictions @3 :DisengagePredictions;
    hardBrakePredicted @4 :Bool;
  }

  struct DisengagePredictions {
    t @0 :List(Float32);
    brakeDisengageProbs @1 :List(Float32);
    gasDisengageProbs @2 :List(Float32);
    steerOverrideProbs @3 :List(Float32);
    brake3MetersPerSecondSquaredProbs @4 :List(Float32);
    brake4MetersPerSecondSquaredProbs @5 :List(Float32);
    brake5MetersPerSecondSquaredProbs @6 :List(Float32);
  }
}

# ours: how planmerger built a merged modelV2.
struct PlanProvenance {
  source @0 :PlanSource;
  supercomboFrameId @1 :UInt32;
  deepdiveFrameId @2 :UInt32;   # frame of the OP-Deepdive plan used (valid when source is deepdive*)
  planAgeNs @3 :UInt64;         # now - timestampEof of the frame the plan was computed from
  mode @4 :Text;                # dual | supercombo | deepdive
  # running counts of each merge path since planmerger started
  countSameFrame @5 :UInt32;
  countNewest @6 :UInt32;
  countFallback @7 :UInt32;
  countSupercomboOnly @8 :UInt32;
  countNoPlan @12 :UInt32;
  waitNs @9 :UInt64;            # how long the merger waited for the matching OP-Deepdive plan
  supercomboLogMonoTime @10 :UInt64;
  deepdiveLogMonoTime @11 :UInt64;

  enum PlanSource {
    deepdiveSameFrame @0;     # OP-Deepdive plan of the same frame (the paper's scheme, done right)
    deepdiveNewest @1;        # same-frame plan late: newest OP-Deepdive plan within the max age
    supercomboFallback @2;    # no usable OP-Deepdive plan: Supercombo's own plan
    supercombo @3;            # supercombo mode: nothing was merged
    noPlan @4;                # deepdive mode, no usable OP-Deepdive plan: modelV2 is sent invalid, without a plan
  }
}

# ours: OP-Deepdive SequencePlanningNetwork output, all hypotheses.
struct DeepdivePlan {
  frameId @0 :UInt32;
  frameAge @1 :UInt32;
  frameDropPerc @2 :Float32;
  timestampEof @3 :UInt64;
  modelExecutionTime @4 :Float32;  # s
  preprocessTime @5 :Float32;      # s
  trajectories @6 :List(Trajectory);
  bestIndex @7 :UInt8;
  t @8 :List(Float32);             # s, the time of each point (T_IDXS)
  standIn @9 :Bool;

  struct Trajectory {
    prob @0 :Float32;              # softmax over the 5 class logits
    x @1 :List(Float32);           # m, forward (exp of the raw output)
    y @2 :List(Float32);           # m, lateral (sinh of the raw output)
    z @3 :List(Float32);           # m, vertical (raw)
  }
}

struct CameraOdometry {
  frameId @0 :UInt32;
  timestampEof @1 :UInt64;
  trans @2 :List(Float32);
  rot @3 :List(Float32);
  transStd @4 :List(Float32);
  rotStd @5 :List(Float32);
}

# --- car ----------------------------------------------------------------------------------------

struct CanData {
  address @0 :UInt32;
  busTime @1 :UInt16;
  dat @2 :Data;
  src @3 :UInt8;          # bus; 128 + bus for a frame pandad sent (its echo)
  recvMonoTime @4 :UInt64; # ours: ns, when pandad took the frame off the bus (or put it on)
}

struct CarState {
  vEgo @0 :Float32;
  aEgo @1 :Float32;
  vEgoRaw @2 :Float32;
  yawRate @3 :Float32;
  standstill @4 :Bool;
  steeringAngleDeg @5 :Float32;
  steeringRateDeg @6 :Float32;
  steeringTorque @7 :Float32;
  steeringPressed @8 :Bool;
  gas @9 :Float32;
  gasPressed @10 :Bool;
  brake @11 :Float32;
  brakePressed @12 :Bool;
  cruiseState @13 :CruiseState;
  leftBlinker @14 :Bool;
  rightBlinker @15 :Bool;
  canValid @16 :Bool;
  canTimeout @17 :Bool;
  canMonoTime @18 :UInt64;  # logMonoTime of the newest `can` message parsed

  struct CruiseState {
    enabled @0 :Bool;
    available @1 :Bool;
    speed @2 :Float32;
    standstill @3 :Bool;
  }
}

struct CarControl {
  enabled @0 :Bool;
  latActive @1 :Bool;
  longActive @2 :Bool;
  actuators @3 :Actuators;
  leftBlinker @4 :Bool;
  rightBlinker @5 :Bool;
  hudControl @6 :HUDControl;
  modelMonoTime @7 :UInt64;  # ours: logMonoTime of the modelV2 acted on, for latency chains
  modelFrameId @8 :UInt32;

  struct Actuators {
    accel @0 :Float32;            # m/s^2
    torque @1 :Float32;           # normalised steering torque, -1..1
    steeringAngleDeg @2 :Float32;
    curvature @3 :Float32;        # 1/m
    longControlState @4 :LongControlState;
  }

  enum LongControlState {
    off @0;
    pid @1;
    stopping @2;
    starting @3;
  }

  struct HUDControl {
    setSpeed @0 :Float32;
    leadVisible @1 :Bool;
    visualAlert @2 :Text;
    audibleAlert @3 :Text;
  }
}

struct ControlsState {
  state @0 :OpenpilotState;
  enabled @1 :Bool;
  active @2 :Bool;
  curvature @3 :Float32;
  desiredCurvature @4 :Float32;
  desiredAccel @5 :Float32;
  alertText1 @6 :Text;
  alertText2 @7 :Text;
  alertType @8 :Text;
  alertStatus @9 :AlertStatus;
  forwardCollisionWarning @10 :Bool;
  laneChangeState @11 :LaneChangeState;
  modelFrameId @12 :UInt32;     # frameId of the modelV2 acted on
  modelMonoTime @13 :UInt64;
  planSource @14 :PlanProvenance.PlanSource;
  cumLagMs @15 :Float32;
  loopTimeMs @17 :Float32;      # how long this 100 Hz step took, CAN parse to sendcan
  desire @16 :UInt8;            # openpilot's Desire: 0 none, 3 laneChangeLeft, 4 laneChangeRight
  malformedMessages @18 :UInt32;  # can / modelV2 frames that were not whole, in-bounds Events

  enum OpenpilotState {
    disabled @0;
    preEnabled @1;
    enabled @2;
    softDisabling @3;
    overriding @4;
  }

  enum AlertStatus {
    normal @0;
    userPrompt @1;
    critical @2;
  }

  enum LaneChangeState {
    off @0;
    preLaneChange @1;
    laneChangeStarting @2;
    laneChangeFinishing @3;
  }
}

struct PandaState {
  controlsAllowed @0 :Bool;
  safetyModel @1 :SafetyModel;    # the mode the panda runs now (SILENT after a lost heartbeat)
  safetyTxBlocked @2 :UInt32;
  safetyRxInvalid @3 :UInt32;
  rxCount @4 :UInt64;
  txCount @5 :UInt64;
  canSendErrs @6 :UInt32;
  canRxErrs @7 :UInt32;
  heartbeatLost @8 :Bool;
  sendcanStale @9 :UInt32;
  busChannel @10 :Text;
  blockedAddresses @11 :List(UInt32);
  malformedMessages @12 :UInt32;  # sendcan / carControl frames that were not whole, in-bounds Events
  safetyParam @13 :UInt16;
  relayMalfunction @14 :Bool;      # a stock ECU's message seen where the harness should have cut it off
  safetyRxChecksInvalid @15 :Bool; # a checked message lags, or fails its checksum / counter / quality flag
  heartbeatEngagedMismatches @16 :UInt32;

  # cereal's CarParams.SafetyModel: the firmware's SAFETY_* numbers
  enum SafetyModel {
    silent @0;
    hondaNidec @1;
    toyota @2;
    elm327 @3;
    gm @4;
    hondaBoschGiraffe @5;
    ford @6;
    cadillac @7;
    hyundai @8;
    chrysler @9;
    tesla @10;
    subaru @11;
    gmPassive @12;
    mazda @13;
    nissan @14;
    volkswagen @15;
    toyotaIpas @16;
    allOutput @17;
    gmAscm @18;
    noOutput @19;
    hondaBosch @20;
    volkswagenPq @21;
    subaruPreglobal @22;
    hyundaiLegacy @23;
    hyundaiCommunity @24;
    volkswagenMlb @25;
    hongqi @26;
    body @27;
    hyundaiCanfd @28;
    volkswagenMqbEvo @29;
    chryslerCusw @30;
    psa @31;
    fcaGiorgio @32;
    rivian @33;
    volkswagenMeb @34;
  }
}

# --- manager ------------------------------------------------------------------------------------

struct ManagerState {
  processes @0 :List(ProcessState);

  struct ProcessState {
    name @0 :Text;
    pid @1 :Int32;
    running @2 :Bool;
    exitCode @3 :Int32;
    restarts @4 :UInt32;
    cpuSeconds @5 :Float32;  # user + system CPU time used so far (all its runs)
    hangs @6 :UInt32;        # times the manager found it hung (silent or stopped) and killed it
  }
}
