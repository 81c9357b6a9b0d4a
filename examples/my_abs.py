"""An ABS control law of your own, for `abs-hil node abs --abs-law examples/my_abs.py:MyAbs` (README: replace
a node with your own) or `abs-hil run --abs-law examples/my_abs.py:MyAbs`.

The node's runner does everything else: it decodes and checks the frames (E2E, SecOC), calls `step` on the
ABS's schedule (every 2 ms) with the latest valid signals as raw integers, and encodes and sends what it
returns. Inputs and outputs are those of docs/contracts.md; the scales are the DBC's (dbc/abs_hil.dbc).

This law: the pilot's demand while the wheels carry load, released while the wheel is more than 20 %
slower than the aircraft (a crude slip limiter: replace it with yours).
"""

OMEGA_SCALE = 1 / 64          # WHEEL_SPEED.Omega1: rad/s per bit
VX_SCALE = 1 / 256            # AIRCRAFT_SPEED.Vx: m/s per bit
WHEEL_RADIUS_M = 0.18         # the plant's default wheel (plant_sim/config.py: r)
SLIP_LIMIT = 0.2


class MyAbs:
    def init(self):
        return {"steps": 0}

    def step(self, state, inputs):
        valid = inputs["valid"]
        pilot = inputs["PILOT_BRAKE"].get("PilotDemand", 0) if valid["PILOT_BRAKE"] else 0
        loaded = valid["AIRCRAFT_SPEED"] and inputs["AIRCRAFT_SPEED"].get("WeightOnWheels", 0)
        vx = inputs["AIRCRAFT_SPEED"].get("Vx", 0) * VX_SCALE
        wheel = inputs["WHEEL_SPEED"].get("Omega1", 0) * OMEGA_SCALE * WHEEL_RADIUS_M
        slip = (vx - wheel) / vx if vx > 1.0 and valid["WHEEL_SPEED"] else 0.0
        command = (0 if slip > SLIP_LIMIT else pilot) if loaded else 0
        state["steps"] += 1
        return state, {"PRESSURE_CMD": {"PressureCmd": command},
                       "ABS_STATUS": {"Mode": 1 if loaded else 0, "Slip": 0, "SlipRef": 0}}
