"""Initiated built-in tests (SAE AIR1739 style), started by a tester (UDS RoutineControl 0x0201): pure integer
steps on the ECU's inputs and outputs, one per control step, before the control law runs.

Both run only at standstill with weight on wheels (`preconditions`); what they check:

- ABS, sensor plausibility: for `ABS_SAMPLES` steps every input valid, the aircraft and both wheels at rest
  (|omega1 - omega2| small), weight on wheels, the EMA healthy (no fault bit) and its pressure feedback near
  the ABS's own command.
- EMA, apply and release: the EMA takes the test profile instead of PRESSURE_CMD: `EMA_TEST_KG` for
  `EMA_PHASE_MS`, then 0 for `EMA_PHASE_MS`; the feedback must reach the test force within `EMA_TOL_KG` at the
  end of the first phase and fall below `EMA_RELEASED_KG` at the end of the second, with no fault bit.

A test that loses its preconditions (the aircraft moves, weight off wheels) fails. The routine's status
record: result (0 passed, 1 failed, 2 running), the failed checks (bit mask, below), then ECU-specific values.
"""
from __future__ import annotations

from firmware import signal_formats as sf
from firmware.calibration import make_time

IDLE, RUNNING, DONE = 0, 1, 2
PASSED, FAILED, IN_PROGRESS = 0, 1, 2
ROUTINE_ID = 0x0201

# failed checks (bit mask of the status record)
CHK_INPUT = 0x01          # an input not valid
CHK_MOVING = 0x02         # aircraft speed or a wheel speed not at rest, or weight off wheels
CHK_WHEELS = 0x04         # the two wheel speeds disagree
CHK_EMA = 0x08            # an EMA fault bit (or, at the EMA, a fault of its own)
CHK_FEEDBACK = 0x10       # the pressure feedback does not follow the command
CHK_RELEASE = 0x20        # EMA: the force does not go when released

ABS_TEST_MS = 50
EMA_PHASE_MS = 150


@make_time
def _thresholds() -> tuple[int, ...]:
    def raw(fmt: tuple, physical: float) -> int:
        return int(round(physical * (1 << fmt[2])))

    return (raw(sf.AIRCRAFT_SPEED_VX, 0.2),             # m/s: the aircraft at rest
            raw(sf.WHEEL_SPEED_OMEGA1, 0.5),            # rad/s: a wheel at rest
            raw(sf.WHEEL_SPEED_OMEGA1, 0.5),            # rad/s between the two wheels
            raw(sf.EMA_STATUS_PRESSURE_FB, 10.0),       # kg: feedback vs command (ABS)
            raw(sf.PRESSURE_CMD_PRESSURE_CMD, 80.0),    # kg: the EMA's test force
            raw(sf.MOTOR_FB_PRESSURE_SENSOR, 8.0),      # kg: ... reached within this
            raw(sf.MOTOR_FB_PRESSURE_SENSOR, 5.0))      # kg: released below this


VX_STILL, W_STILL, W_DIFF, P_TOL, EMA_TEST_KG, EMA_TOL_KG, EMA_RELEASED_KG = _thresholds()


class BitState:
    __slots__ = ("phase", "n", "mask", "value1", "value2", "result", "runs")

    def __init__(self) -> None:
        self.phase = IDLE
        self.n = 0
        self.mask = 0
        self.value1 = 0
        self.value2 = 0
        self.result = IN_PROGRESS
        self.runs = 0


def at_rest(inputs) -> bool:
    """Standstill with weight on wheels, as the aircraft's speed sensor (INS) says."""
    ac = inputs["AIRCRAFT_SPEED"]
    return inputs["valid"]["AIRCRAFT_SPEED"] and ac["WeightOnWheels"] == 1 and ac["Vx"] <= VX_STILL


class Bit:
    """What both tests share: start, preconditions, the status record."""

    def __init__(self, step_ms: int) -> None:
        self.step_ms = step_ms

    def init(self) -> BitState:
        return BitState()

    def preconditions(self, inputs) -> bool:
        return at_rest(inputs)

    def start(self, st: BitState) -> None:
        st.phase, st.n, st.mask, st.value1, st.value2, st.result = RUNNING, 0, 0, 0, 0, IN_PROGRESS
        st.runs += 1

    def finish(self, st: BitState) -> None:
        st.phase = DONE
        st.result = PASSED if st.mask == 0 else FAILED

    def record(self, st: BitState) -> bytes:
        """Routine status record: result, failed checks, then two 16-bit values (raw, big-endian)."""
        result = st.result if st.phase == DONE else IN_PROGRESS
        return bytes((result, st.mask)) + (st.value1 & 0xFFFF).to_bytes(2, "big") \
            + (st.value2 & 0xFFFF).to_bytes(2, "big")


class AbsBit(Bit):
    """Sensor plausibility for ABS_TEST_MS. value1: the largest wheel speed seen (raw), value2: the largest
    |PressureFb - PressureCmd| (raw kg, Q4)."""

    def __init__(self, step_ms: int) -> None:
        super().__init__(step_ms)
        self.samples = max(1, ABS_TEST_MS // step_ms)

    def preconditions(self, inputs) -> bool:
        ws = inputs["WHEEL_SPEED"]
        return at_rest(inputs) and inputs["valid"]["WHEEL_SPEED"] and ws["Omega1"] <= W_STILL \
            and ws["Omega2"] <= W_STILL

    def step(self, st: BitState, inputs, outputs):
        valid = inputs["valid"]
        if not (valid["WHEEL_SPEED"] and valid["AIRCRAFT_SPEED"] and valid["EMA_STATUS"]
                and valid["PILOT_BRAKE"]):
            st.mask |= CHK_INPUT
        ws, es = inputs["WHEEL_SPEED"], inputs["EMA_STATUS"]
        w1, w2 = ws["Omega1"], ws["Omega2"]
        if not at_rest(inputs) or w1 > W_STILL or w2 > W_STILL:
            st.mask |= CHK_MOVING
        if w1 - w2 > W_DIFF or w2 - w1 > W_DIFF:
            st.mask |= CHK_WHEELS
        if es["FltCmdTimeout"] | es["FltMotorFb"] | es["FltOverCurrent"] | es["FltOverPressure"]:
            st.mask |= CHK_EMA
        cmd = outputs.get("PRESSURE_CMD", {}).get("PressureCmd", 0)
        err = es["PressureFb"] - cmd
        if err < 0:
            err = -err
        if err > P_TOL:
            st.mask |= CHK_FEEDBACK
        if w1 > st.value1 or w2 > st.value1:
            st.value1 = w1 if w1 > w2 else w2
        if err > st.value2:
            st.value2 = err
        st.n += 1
        if st.n >= self.samples:
            self.finish(st)
        return None


class EmaBit(Bit):
    """Apply EMA_TEST_KG, then release; returns the pressure command the EMA takes instead of PRESSURE_CMD.
    value1: the feedback at the end of the apply phase, value2: at the end of the release (raw kg, Q4)."""

    def __init__(self, step_ms: int) -> None:
        super().__init__(step_ms)
        self.phase_steps = max(1, EMA_PHASE_MS // step_ms)

    def step(self, st: BitState, inputs, outputs):
        fb = inputs["MOTOR_FB"]["PressureSensor"]
        status = outputs.get("EMA_STATUS", {})
        if status.get("FltOverCurrent", 0) | status.get("FltOverPressure", 0) | status.get("FltMotorFb", 0):
            st.mask |= CHK_EMA
        if not inputs["valid"]["MOTOR_FB"]:
            st.mask |= CHK_INPUT
        if not at_rest(inputs):
            st.mask |= CHK_MOVING
        n = st.n
        st.n = n + 1
        if n == self.phase_steps:                   # end of the apply phase (the last step's feedback)
            st.value1 = fb
            err = fb - EMA_TEST_KG
            if err > EMA_TOL_KG or -err > EMA_TOL_KG:
                st.mask |= CHK_FEEDBACK
        if n < self.phase_steps:
            return EMA_TEST_KG
        if n < 2 * self.phase_steps:
            return 0
        st.value2 = fb
        if fb > EMA_RELEASED_KG:
            st.mask |= CHK_RELEASE
        self.finish(st)
        return None
