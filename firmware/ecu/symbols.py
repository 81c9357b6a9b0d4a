"""The symbol table of each ECU, in one place: what a tester (UDS ReadDataByIdentifier), a measurement and
calibration master (XCP UPLOAD, DAQ) and the A2L see of the firmware, each at a fixed address of an emulated
memory map.

A `Measurement` is a value the firmware holds after each of its tasks: a signal it sent (its raw integer in the
DBC's format, from the generated signal formats) or a variable of its state (its Q format). `read(m, state,
outputs)` takes its raw integer from the controller's state object and its last outputs (message -> signal ->
raw), as an ECU's RAM holds them; nothing here runs in a control step.

Addresses: measurements from MEASUREMENT_BASE, in table order, each aligned to its size, so that adding one at
the end never moves another.

A `Characteristic` is a calibration value: a numeric key of the ECU's calibration (dotted, e.g. "blf.k1"), in the
calibration area from CALIBRATION_BASE (also in table order, aligned, so a new key goes at the end). Its type is
fixed here (float32 for numbers, int32 for integers, one byte for flags); its limits are not: they are the ones
the calibration's validation (firmware.calibration.Cal, run by make_abs/make_ema) checks, recorded while the
make-time conversion validates a calibration (`symbol_table(ecu, calibration, make)`), so that the validation
stays their one source. The calibration area has two pages at the same addresses: the reference page (the
calibration as loaded, read-only) and the working page (RAM, what a master downloads to).
"""
from __future__ import annotations

from dataclasses import dataclass

from firmware import signal_formats as sf
from firmware.calibration import make_time

MEASUREMENT_BASE = 0x0001_0000        # RAM: the measurement area
CALIBRATION_BASE = 0x0002_0000        # the calibration area (working page in RAM, reference page in flash)
INFO_BASE = 0x0000_F000               # read-only strings the slave points the MTA at (GET_ID, event names)
CAL_TYPES = {"num": ("FLOAT32_IEEE", 4), "integer": ("SLONG", 4), "flag": ("UBYTE", 1)}


@dataclass(frozen=True)
class Measurement:
    name: str              # e.g. "ABS_STATUS.Slip", "state.lam_r"
    address: int
    size: int              # bytes: 1, 2 or 4
    signed: bool
    frac: int              # physical = raw * 2**-frac (a Q format; 0 for enumerations and counts)
    unit: str
    lo: float              # physical range
    hi: float
    source: tuple          # ("out", message, signal) | ("state", attribute[, sub-attribute]) | ("in", message, signal)
    description: str = ""

    @make_time
    def physical(self, raw: int) -> float:
        return raw / (1 << self.frac) if self.frac >= 0 else raw * (1 << -self.frac)


@dataclass(frozen=True)
class Characteristic:
    name: str              # the calibration key, e.g. "blf.k1"
    address: int
    kind: str              # "num" (float32) | "integer" (int32) | "flag" (one byte, 0/1): CAL_TYPES
    size: int
    lo: float              # limits of the validation (lo_open/hi_open: the end itself is refused)
    hi: float
    lo_open: bool
    hi_open: bool
    value: object          # its value in the calibration the limits were recorded with (the reference page)
    unit: str
    read_only: bool        # fixed when the node is built (e.g. the task period its schedule comes from)


class SymbolTable:
    """One ECU's measurements by name; with a calibration also its characteristics (`calibration`, by key)."""

    def __init__(self, ecu: str, measurements: list[Measurement],
                 characteristics: list[Characteristic] | None = None) -> None:
        self.ecu = ecu
        self.measurements = measurements
        self.by_name = {m.name: m for m in measurements}
        if len(self.by_name) != len(measurements):
            raise ValueError(f"{ecu}: a measurement name is used twice")
        self.characteristics = characteristics or []
        self.calibration = {c.name: c for c in self.characteristics}

    def __getitem__(self, name: str) -> Measurement:
        return self.by_name[name]


def read(m: Measurement, state, outputs: dict, inputs: dict | None = None) -> int:
    """The measurement's raw integer now (0 for an output not yet sent; a received signal from `inputs`, the
    ECU's receive buffers: message -> signal -> raw)."""
    src = m.source
    if src[0] == "out":
        return outputs.get(src[1], {}).get(src[2], 0)
    if src[0] == "in":
        return (inputs or {}).get(src[1], {}).get(src[2], 0)
    value = getattr(state, src[1])
    for attr in src[2:]:
        value = getattr(value, attr)
    return int(value)


class _Layout:
    """Measurements at consecutive aligned addresses from MEASUREMENT_BASE."""

    def __init__(self) -> None:
        self.items: list[Measurement] = []
        self.next = MEASUREMENT_BASE

    def add(self, name: str, size: int, signed: bool, frac: int, unit: str, lo: float, hi: float, source: tuple,
            description: str = "") -> None:
        self.next = (self.next + size - 1) // size * size
        self.items.append(Measurement(name, self.next, size, signed, frac, unit, lo, hi, source, description))
        self.next += size

    @make_time
    def signal(self, message: str, signal: str, unit: str, description: str = "") -> None:
        """A signal the ECU sends, in its DBC format."""
        bits, signed, frac, raw_lo, raw_hi = getattr(sf, f"{message}_{snake(signal)}".upper())
        size = 1 if bits <= 8 else 2 if bits <= 16 else 4
        self.add(f"{message}.{signal}", size, signed, frac, unit, raw_lo / (1 << frac), raw_hi / (1 << frac),
                 ("out", message, signal), description)

    @make_time
    def state(self, path: str, size: int, signed: bool, frac: int, unit: str, description: str,
              lo: float | None = None, hi: float | None = None) -> None:
        """A variable of the controller's state ("lam_r", "fr.mu_f") in Q(frac); range its type's unless given."""
        bits = 8 * size
        full_lo, full_hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signed else (0, (1 << bits) - 1)
        scale = 2.0 ** -frac
        self.add(f"state.{path}", size, signed, frac, unit, full_lo * scale if lo is None else lo,
                 full_hi * scale if hi is None else hi, ("state", *path.split(".")), description)

    @make_time
    def received(self, message: str, signal: str, unit: str, description: str = "") -> None:
        """A signal the ECU receives, in its DBC format, as its receive buffer holds it (UDS live values and
        snapshots)."""
        self.signal(message, signal, unit, description)
        m = self.items[-1]
        self.items[-1] = Measurement(m.name, m.address, m.size, m.signed, m.frac, m.unit, m.lo, m.hi,
                                     ("in", message, signal), m.description)


def snake(name: str) -> str:
    """A DBC signal name as the generated constants spell it (MotorSpeed -> motor_speed, DLC -> dlc)."""
    out = []
    for i, ch in enumerate(name):
        if ch.isupper() and i and (not name[i - 1].isupper() or (i + 1 < len(name) and name[i + 1].islower())):
            out.append("_")
        out.append(ch)
    return "".join(out)


@make_time
def _abs_measurements() -> list[Measurement]:
    t = _Layout()
    t.signal("PRESSURE_CMD", "PressureCmd", "kg", "brake pressure command p*")
    t.signal("ABS_STATUS", "Mode", "", "ABS mode (0 TOUCHDOWN_WAIT, 1 ANTISKID, 2 LOW_SPEED_PASSTHROUGH, "
                                       "3 FAILSAFE_PILOT, 4 OFF)")
    t.signal("ABS_STATUS", "Slip", "", "select-high slip estimate")
    t.signal("ABS_STATUS", "SlipRef", "", "slip reference")
    for name in ("FltWheelSpeed", "FltAircraftSpeed", "FltEmaStatus", "FltPilot", "FltEmaReported"):
        t.signal("ABS_STATUS", name, "", f"fault flag {name}")
    t.signal("ABS_FRICTION", "Surface", "", "surface model in use")
    t.signal("ABS_FRICTION", "LambdaStarEst", "", "estimated optimal slip")
    t.signal("ABS_FRICTION", "LambdaMaxEst", "", "slip bound in use")
    t.signal("ABS_FRICTION", "MuStarEst", "", "estimated peak adhesion")
    t.signal("ABS_FRICTION", "Confidence", "", "confidence of the estimate, 0..15")
    # the state (docs/firmware.md "Q formats", ABS)
    t.state("mode", 1, False, 0, "", "mode the last step chose (ABS_STATUS.Mode values)", 0, 4)
    t.state("lam_r", 4, True, 28, "", "slip reference lambda_r")
    t.state("dlam_r", 4, True, 28, "1/s", "rate of the slip reference")
    t.state("lam_star", 4, True, 28, "", "slip target lambda* in use (end value of the reference)")
    t.state("qb2", 4, False, 32, "", "q_b^2 = (lambda_max - lambda*)^2")
    t.state("dmin", 4, False, 32, "", "floor of q_b^2 - z1^2")
    t.state("bgain", 4, True, 24, "s/m", "barrier loop-gain cap per m/s of Vx (0: no cap)")
    t.state("integ", 4, True, 16, "kg", "PID integrator")
    t.state("e_f", 4, True, 16, "", "PID filtered slip error (D term)")
    t.state("pilot", 2, False, 4, "kg", "last valid pilot demand")
    t.state("wow_cnt", 4, True, 0, "samples", "consecutive weight-on-wheels samples")
    t.state("td_cnt", 4, True, 0, "samples", "samples since weight on wheels was confirmed")
    t.state("gnd", 1, False, 0, "", "1: on the ground and spun up (touchdown protection lifted)", 0, 1)
    t.state("w_low", 4, True, 16, "m/s", "lowest wheel peripheral speed while WOW is unknown")
    t.state("ema_ok", 4, True, 0, "samples", "consecutive samples with a healthy EMA_STATUS")
    t.state("power_up", 4, True, 0, "samples", "samples since start without every input valid (-1: done)")
    t.state("ovf", 4, True, 0, "", "count of saturation events")
    t.state("fr.cls", 1, False, 0, "", "surface model in use (index into the [runways] bank)")
    t.state("fr.known", 1, False, 0, "", "1: the evidence confirmed a surface", 0, 1)
    t.state("fr.n", 4, True, 0, "samples", "gated estimator samples seen")
    t.state("fr.mu", 4, True, 16, "", "last measured adhesion mu")
    t.state("fr.mu_f", 4, True, 16, "", "low-passed measured mu")
    t.state("fr.mu_star", 4, True, 16, "", "peak adhesion estimate mu*")
    t.state("fr.conf", 1, False, 0, "", "confidence 0..15", 0, 15)
    # received (diagnostics: live values, snapshots)
    t.received("AIRCRAFT_SPEED", "Vx", "m/s", "aircraft speed received")
    t.received("AIRCRAFT_SPEED", "WeightOnWheels", "", "weight on wheels received")
    t.received("WHEEL_SPEED", "Omega1", "rad/s", "wheel speed 1 received")
    t.received("WHEEL_SPEED", "Omega2", "rad/s", "wheel speed 2 received")
    # rolling-radius learning (added last: the addresses above stay)
    t.state("r1", 4, True, 24, "m", "effective radius of wheel 1 in use (nominal until learned)")
    t.state("r2", 4, True, 24, "m", "effective radius of wheel 2 in use (nominal until learned)")
    t.state("rl", 4, True, 0, "samples", "free-rolling samples learned from (-1: learning closed)")
    t.state("rl_v", 4, True, 16, "m/s", "sum of the aircraft speed over those samples")
    t.state("rl_w1", 4, True, 16, "m/s", "sum of wheel 1's nominal peripheral speed over those samples")
    t.state("rl_w2", 4, True, 16, "m/s", "sum of wheel 2's nominal peripheral speed over those samples")
    return t.items


@make_time
def _ema_measurements() -> list[Measurement]:
    t = _Layout()
    t.signal("MOTOR_CMD", "CurrentCmd", "A", "motor current command")
    t.signal("MOTOR_CMD", "DriveEnable", "", "motor drive enable")
    t.signal("EMA_STATUS", "PressureFb", "kg", "brake pressure feedback")
    t.signal("EMA_STATUS", "MotorCurrent", "A", "measured motor current")
    for name in ("FltCmdTimeout", "FltMotorFb", "FltOverCurrent", "FltOverPressure"):
        t.signal("EMA_STATUS", name, "", f"fault flag {name}")
    # the state (docs/firmware.md "Q formats", EMA; the differentiator's formats are the tracking kind's, the
    # default: with kind "filter" x2 and x3 are kg/s Q12 and kg/s^2 Q8)
    t.state("p_ref", 4, True, 16, "kg", "pressure command p* in use")
    t.state("p_prev", 4, True, 16, "kg", "previous p* (the differentiator's input is the 2-sample mean)")
    t.state("pr_hat", 4, True, 16, "kg", "the differentiator's estimate of p*")
    t.state("x1", 4, True, 16, "kg", "differentiator state 1: p*")
    t.state("x2", 4, True, 20, "kg/tick", "differentiator state 2: first derivative of p* times dt")
    t.state("x3", 4, True, 24, "kg/tick^2", "differentiator state 3: second derivative of p* times dt^2")
    t.state("x4", 4, True, 26, "kg/tick^3", "differentiator state 4: third derivative of p* times dt^3")
    t.state("k2", 4, True, 16, "1/s", "k2 in use (after the fuzzy corrector)")
    t.state("tau1", 4, True, 16, "", "tau1 in use (after the fuzzy corrector)")
    t.state("integ", 4, True, 24, "A", "PID integrator")
    t.state("dmeas", 4, True, 12, "kg/s", "pid-discrete: low-passed measured pressure rate")
    t.state("oc_cnt", 4, True, 0, "samples", "consecutive samples above the over-current limit")
    t.state("oc_latch", 1, False, 0, "", "1: over-current latched, drive disabled", 0, 1)
    t.state("oc_hold", 4, True, 0, "samples", "steps spent latched")
    t.state("power_up", 4, True, 0, "samples", "steps since start without a valid command (-1: done)")
    t.state("ovf", 4, True, 0, "", "count of saturation events")
    # received (diagnostics: live values, snapshots)
    t.received("PRESSURE_CMD", "PressureCmd", "kg", "pressure command received")
    t.received("AIRCRAFT_SPEED", "Vx", "m/s", "aircraft speed received")
    t.received("AIRCRAFT_SPEED", "WeightOnWheels", "", "weight on wheels received")
    return t.items


# The calibration area, in address order (a new key goes at the end): (key, kind) of every number the
# validation checks (tests/test_symbols.py holds the two lists equal).
N, I, F = "num", "integer", "flag"
_ABS_KEYS = (
    ("period_us", I), ("vehicle.mass_kg", N), ("vehicle.g_mps2", N), ("vehicle.a_m", N), ("vehicle.b_m", N),
    ("vehicle.h_m", N), ("vehicle.n_back_wheels", I), ("vehicle.wheel_radius_m", N),
    ("vehicle.wheel_inertia_kgm2", N), ("vehicle.axle_friction_nms", N), ("vehicle.kb_nm_per_kg", N),
    ("vehicle.lift_coeff", N), ("vehicle.air_density_kgm3", N), ("vehicle.lift_area_m2", N),
    ("vehicle.drag_coeff", N), ("vehicle.drag_area_m2", N), ("vehicle.residual_thrust_n", N),
    ("runways.dry.lambda_ref", N), ("runways.dry.lambda_max", N), ("runways.dry.c1", N), ("runways.dry.c2", N),
    ("runways.dry.c3", N), ("runways.icy.lambda_ref", N), ("runways.icy.lambda_max", N), ("runways.icy.c1", N),
    ("runways.icy.c2", N), ("runways.icy.c3", N), ("estimator.mu_filter_ms", N), ("estimator.select_filter_ms", N),
    ("estimator.switch_ratio", N), ("estimator.error_floor", N), ("estimator.slip_gate", N),
    ("estimator.confirm_ms", N), ("blf.barrier_floor", N), ("blf.k1", N), ("blf.barrier_v_sched_mps", N),
    ("blf.barrier_rate_max_rad_s", N), ("blf.ref_wn_rad_s", N), ("logic.enabled", F), ("logic.wow_confirm_ms", I),
    ("logic.spinup_ratio", N), ("logic.touchdown_timeout_ms", I), ("logic.spinup_rise_mps", N),
    ("logic.ema_recovery_ms", I), ("logic.power_up_ms", I), ("logic.v_cutout_mps", N),
    ("logic.v_cutout_hyst_mps", N), ("pid.ref_wn_rad_s", N), ("pid.kp_kg", N), ("pid.ki_kg_s", N),
    ("pid.kd_kg_s", N), ("pid.d_filter_hz", N), ("pid.v_sched_mps", N),
    ("logic.radius_learn_ms", I), ("logic.radius_learn_min_ms", I), ("logic.radius_learn_tolerance", N),
)
_EMA_KEYS = (
    ("period_us", I), ("ema.g_mps2", N), ("ema.disc_stiffness_npm", N), ("ema.screw_lead_m", N),
    ("ema.gear_ratio", N), ("ema.motor_inertia_kgm2", N), ("ema.viscous_damping_nms", N),
    ("ema.torque_constant_nm_per_a", N), ("limits.current_max_a", N), ("limits.over_current_a", N),
    ("limits.over_current_ms", I), ("limits.over_current_retry_ms", I), ("limits.pressure_max_kg", N),
    ("limits.power_up_ms", I), ("limits.cmd_timeout_ramp_kg_s", N), ("differentiator.order", I),
    ("differentiator.wo_rad_s", N), ("pftsmc.alpha", N), ("pftsmc.beta", N), ("pftsmc.l", I), ("pftsmc.n0", I),
    ("pftsmc.m0", I), ("pftsmc.n", I), ("pftsmc.m", I), ("pftsmc.k2", N), ("pftsmc.tau1", N), ("pftsmc.tau2", N),
    ("pftsmc.z2_eps_kg", N), ("fuzzy.z2_range_kg", N), ("fuzzy.dz2_range_kg_s", N), ("fuzzy.sigma_in", N),
    ("fuzzy.sigma_out", N), ("fuzzy.dk2_min", N), ("fuzzy.dk2_max", N), ("fuzzy.dtau1_min", N),
    ("fuzzy.dtau1_max", N), ("pid.kp_rise", N), ("pid.ki_rise", N), ("pid.kd_rise", N), ("pid.kp_fall", N),
    ("pid.ki_fall", N), ("pid.kd_fall", N), ("pid_discrete.kp_rise", N), ("pid_discrete.ki_rise", N),
    ("pid_discrete.kd_rise", N), ("pid_discrete.kp_fall", N), ("pid_discrete.ki_fall", N),
    ("pid_discrete.kd_fall", N), ("pid_discrete.d_filter_hz", N), ("pid_discrete.kd_ref_weight", N),
    ("differentiator.wn_rad_s", N),
)
CALIBRATION_KEYS = {"abs": _ABS_KEYS, "ema": _EMA_KEYS}
# Fixed when the node is built: the task period (its schedule and the DBC cycles are checked once) and the
# differentiator's order (the layout of its state)
READ_ONLY = {"abs": frozenset({"period_us"}), "ema": frozenset({"period_us", "differentiator.order"})}
# the settings a calibration is validated with, so that every variant's keys are recorded
VARIANTS = {"abs": [{"variant": v} for v in ("blf", "pid")],
            "ema": [{"variant": v} for v in ("pftsmc-fuzzy", "pftsmc", "pid", "pid-discrete")]
            + [{"differentiator": {"kind": "filter"}}]}
_UNITS = (("_kgm2", "kg m^2"), ("_kg_s", "kg/s"), ("_kg", "kg"), ("_mps2", "m/s^2"), ("_mps", "m/s"),
          ("_ms", "ms"), ("_us", "us"), ("_rad_s", "rad/s"), ("_hz", "Hz"), ("_nms", "N m s"),
          ("_nm_per_kg", "N m/kg"), ("_nm_per_a", "N m/A"), ("_npm", "N/m"), ("_m2", "m^2"), ("_m", "m"),
          ("_n", "N"), ("_a", "A"), ("_kgm3", "kg/m^3"))


@make_time
def _unit(key: str) -> str:
    leaf = key.rsplit(".", 1)[-1]
    return next((unit for suffix, unit in sorted(_UNITS, key=lambda u: -len(u[0])) if leaf.endswith(suffix)), "")


@make_time
def record_checks(ecu: str, calibration: dict, make) -> dict:
    """Every numeric key the validation checks when `make` (make_abs / make_ema) converts `calibration` with
    each of the ECU's variants: {key: firmware.calibration.Check} (the variant's own keys included)."""
    from firmware.calibration import recording_checks

    found: dict = {}
    for setting in VARIANTS[ecu]:
        cal = dict(calibration)
        for key, value in setting.items():
            cal[key] = {**cal.get(key, {}), **value} if isinstance(value, dict) else value
        with recording_checks() as checks:
            make(cal)
        for name, check in checks.items():
            found.setdefault(name, check)
    return found


@make_time
def _characteristics(ecu: str, checks: dict) -> list[Characteristic]:
    out = []
    address = CALIBRATION_BASE
    for key, kind in CALIBRATION_KEYS[ecu]:
        size = CAL_TYPES[kind][1]
        address = (address + size - 1) // size * size
        c = checks.get(key)
        if c is None:            # a key this calibration's validation does not read (e.g. the filter's wn)
            lo, hi, lo_open, hi_open, value = (0, 1, False, False, False) if kind == F else (None, None, False, False,
                                                                                              None)
        else:
            lo, hi, lo_open, hi_open, value = c.lo, c.hi, c.lo_open, c.hi_open, c.value
        if kind != F:
            top = 3.4e38 if kind == N else (1 << 31) - 1
            lo = -top if lo is None else lo
            hi = top if hi is None else hi
        out.append(Characteristic(key, address, kind, size, float(lo), float(hi), lo_open, hi_open, value,
                                  _unit(key), key in READ_ONLY[ecu]))
        address += size
    return out


def symbol_table(ecu: str, calibration: dict | None = None, make=None) -> SymbolTable:
    """The symbol table of "abs" or "ema": its measurements; with a calibration dict and the ECU's make function
    (make_abs / make_ema) also its characteristics, with the limits that validation checks."""
    if ecu == "abs":
        measurements = _abs_measurements()
    elif ecu == "ema":
        measurements = _ema_measurements()
    else:
        raise ValueError(f"unknown ECU {ecu!r}: abs or ema")
    chars = _characteristics(ecu, record_checks(ecu, calibration, make)) if calibration is not None else None
    return SymbolTable(ecu, measurements, chars)


TEN_MS_TICKS = 10


def xcp_events(ecu: str, period_ticks: int, tick_ms: int = 1) -> list[tuple[str, int]]:
    """The ECU's XCP event channels, (name, period in base ticks): its control task, and 10 ms."""
    return [(f"{ecu.upper()} task {period_ticks * tick_ms} ms", period_ticks), ("10 ms", TEN_MS_TICKS // tick_ms)]
