@0xd4c1b7a9e3f20586;

# cereal's car structs (the same layout as opendbc's car.capnp and cereal's), written out field by
# field up to the highest ordinal dualpilot uses. Cap'n Proto places a field by its ordinal and every
# lower one, so each lower ordinal is declared with cereal's type; `*Unused` fields are ones we never
# set or read (AnyPointer stands for any pointer type, UInt16 for an enum we do not use).
# Not imported from opendbc: its car.capnp and cereal's share one file id, and opendbc loads its copy
# by absolute path, so a second import of it from here aborts the process ("Duplicate ID").
# tests/test_cereal_schema.py proves every slot equal to cereal's.

struct CarState {
  errorsDEPRECATED @0 :AnyPointer;
  vEgo @1 :Float32;             # m/s
  wheelSpeedsUnused @2 :AnyPointer;
  gas @3 :Float32;
  gasPressed @4 :Bool;
  brake @5 :Float32;
  brakePressed @6 :Bool;
  steeringAngleDeg @7 :Float32;
  steeringTorque @8 :Float32;
  steeringPressed @9 :Bool;
  cruiseState @10 :CruiseState;
  buttonEventsUnused @11 :AnyPointer;
  canMonoTimesDEPRECATED @12 :AnyPointer;
  eventsDEPRECATED @13 :AnyPointer;
  gearShifterUnused @14 :UInt16;
  steeringRateDeg @15 :Float32;
  aEgo @16 :Float32;            # m/s^2
  vEgoRaw @17 :Float32;
  standstill @18 :Bool;
  brakeLightsDEPRECATED @19 :Bool;
  leftBlinker @20 :Bool;
  rightBlinker @21 :Bool;
  yawRate @22 :Float32;         # rad/s
  genericToggleUnused @23 :Bool;
  doorOpenUnused @24 :Bool;
  seatbeltUnlatchedUnused @25 :Bool;
  canValid @26 :Bool;           # every required message present, on time, checksums right
  steeringTorqueEpsUnused @27 :Float32;
  clutchPressedUnused @28 :Bool;
  steeringRateLimitedDEPRECATED @29 :Bool;
  stockAebUnused @30 :Bool;
  stockFcwUnused @31 :Bool;
  espDisabledUnused @32 :Bool;
  leftBlindspotUnused @33 :Bool;
  rightBlindspotUnused @34 :Bool;
  steerFaultTemporaryUnused @35 :Bool;
  steerFaultPermanentUnused @36 :Bool;
  steeringAngleOffsetDegUnused @37 :Float32;
  brakeHoldActiveUnused @38 :Bool;
  parkingBrakeUnused @39 :Bool;
  canTimeout @40 :Bool;         # a required message stopped coming

  struct CruiseState {
    enabled @0 :Bool;
    speed @1 :Float32;          # m/s
    available @2 :Bool;
    speedOffsetUnused @3 :Float32;
    standstill @4 :Bool;
  }
}

struct CarControl {
  enabled @0 :Bool;
  gasDEPRECATED @1 :Float32;
  brakeDEPRECATED @2 :Float32;
  steeringTorqueDEPRECATED @3 :Float32;
  cruiseControlUnused @4 :AnyPointer;
  hudControl @5 :HUDControl;
  actuators @6 :Actuators;
  activeDEPRECATED @7 :Bool;
  rollDEPRECATED @8 :Float32;
  pitchDEPRECATED @9 :Float32;
  actuatorsOutputDEPRECATED @10 :AnyPointer;
  latActive @11 :Bool;
  longActive @12 :Bool;
  orientationNEDUnused @13 :AnyPointer;
  angularVelocityUnused @14 :AnyPointer;
  leftBlinker @15 :Bool;
  rightBlinker @16 :Bool;

  struct Actuators {
    gasUnused @0 :Float32;
    brakeUnused @1 :Float32;
    torque @2 :Float32;           # normalised steering torque, -1..1 (cereal 0.8.x: `steer`)
    steeringAngleDeg @3 :Float32;
    accel @4 :Float32;            # m/s^2
    longControlState @5 :LongControlState;
    speedUnused @6 :Float32;
    curvature @7 :Float32;        # 1/m

    enum LongControlState {
      off @0;
      pid @1;
      stopping @2;
      starting @3;
    }
  }

  struct HUDControl {
    speedVisibleUnused @0 :Bool;
    setSpeed @1 :Float32;         # m/s
    lanesVisibleUnused @2 :Bool;
    leadVisible @3 :Bool;
    visualAlert @4 :VisualAlert;
    audibleAlert @5 :AudibleAlert;

    enum VisualAlert {
      none @0;
      fcw @1;
      steerRequired @2;
      brakePressed @3;
      wrongGear @4;
      seatbeltUnbuckled @5;
      speedTooHigh @6;
      ldw @7;
    }

    enum AudibleAlert {
      none @0;
      engage @1;
      disengage @2;
      refuse @3;
      warningSoft @4;
      warningImmediate @5;
      prompt @6;
      promptRepeat @7;
      promptDistracted @8;
    }
  }
}

# Only the identity: a route's logged carParams names its car.
struct CarParams {
  brand @0 :Text;
  carFingerprint @1 :Text;

  # the panda firmware's SAFETY_* numbers (opendbc's list, a superset of cereal 0.1.5's)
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
