"""controlsd's step as cereal messages: one fill function per message, from the step's CarControl
(opendbc's, the one controlsd builds and the car controller turns into CAN), the actuators the car
controller applied and the engagement state (controlsd.py stamps and sends them)."""
from __future__ import annotations

from typing import Any

from runtime.lib.controls import Alert


def fill_car_control(out: Any, cc: Any, applied: Any) -> None:
  """cereal's carControl: the step's CarControl, its torque the one the car controller applied."""
  out.enabled, out.latActive, out.longActive = cc.enabled, cc.latActive, cc.longActive
  out.leftBlinker, out.rightBlinker = cc.leftBlinker, cc.rightBlinker
  a = out.init("actuators")
  a.accel, a.torque, a.curvature = cc.actuators.accel, applied.torque, cc.actuators.curvature
  a.longControlState = str(cc.actuators.longControlState)
  hud = out.init("hudControl")
  hud.setSpeed, hud.leadVisible, hud.visualAlert = cc.hudControl.setSpeed, cc.hudControl.leadVisible, str(cc.hudControl.visualAlert)


def fill_controls_state(st: Any, cc: Any) -> None:
  st.desiredCurvature, st.curvature = cc.actuators.curvature, cc.actuators.curvature
  st.longControlState = str(cc.actuators.longControlState)


def fill_selfdrive_state(sd: Any, state: str, cc: Any, alerts: list[Alert]) -> None:
  """The engagement state and the alert shown: a critical one first, then one that disengages."""
  sd.state, sd.enabled, sd.active = state, cc.enabled, cc.latActive
  if alerts:
    top = max(alerts, key=lambda al: (al.status == "critical", al.disengage))
    sd.alertText1, sd.alertText2, sd.alertType, sd.alertStatus = top.text1, top.text2, top.name, top.status
