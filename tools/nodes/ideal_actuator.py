"""The EMA bypassed (tools.closedloop.simulate(ema_in_loop=False)): an ideal actuator in the EMA's place.

The plant applies the last valid PRESSURE_CMD at the brake from the next tick on (as MOTOR_CMD would act),
and this node, bench equipment rather than firmware, reports that pressure back in EMA_STATUS with no
fault bits, so the ABS sees a healthy actuator that follows its command exactly."""
from __future__ import annotations


class IdealActuator:
    def init(self) -> list:
        return [0]

    def step(self, state: list, inputs: dict):
        if inputs["valid"]["PRESSURE_CMD"]:
            state[0] = inputs["PRESSURE_CMD"]["PressureCmd"]     # same Q format as EMA_STATUS.PressureFb
        return state, {"EMA_STATUS": {"PressureFb": state[0], "MotorCurrent": 0}}
