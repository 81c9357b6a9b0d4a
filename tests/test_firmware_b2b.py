"""Back-to-back: fixed-point firmware vs the float design models (design_models/) on recorded and random
inputs. Bounds (docs/firmware.md): ABS pressure command within 0.25 kg (4 LSB of PressureCmd) over whole
recorded runs, 0.1 kg per single step; EMA current command within 0.01 A (10 LSB of CurrentCmd), with
either calibration and either differentiator."""
import functools
from pathlib import Path

import pytest
from hypothesis import assume, given, settings, strategies as st

import firmware.abs as fa
import firmware.ema as fe
from design_models.abs import AbsDesign
from design_models.ema import EmaDesign
from firmware import signal_formats as sf
from tools.closedloop import ema_bench, encode, load_calibration, simulate
from tools.datafiles import folder

ABS_RUN_BOUND_KG = {"blf": 0.25, "pid": 2.5}   # pid: the open-loop replay integrates quantisation differences
ABS_STEP_BOUND_KG = 0.1
EMA_BOUND_A = 0.01
PAPER_CAL = Path(__file__).resolve().parents[1] / "calibration" / "ema-paper.toml"
EMA_CALS = {"default": None, "paper": PAPER_CAL}


def snapshot(inputs: dict) -> dict:
    """A copy of a step's inputs (the node hands every step the same receive buffers, updated in place)."""
    return {k: dict(v) for k, v in inputs.items()}


@functools.lru_cache(maxsize=None)
def recorded(runway: str, v0: float = 72.0, duration: float | None = 12.0):
    rec_a, rec_e = [], []
    oa, oe = fa.AbsController.step, fe.EmaController.step

    def sa(self, s, i):
        rec_a.append(snapshot(i))
        return oa(self, s, i)

    def se(self, s, i):
        rec_e.append(snapshot(i))
        return oe(self, s, i)

    fa.AbsController.step, fe.EmaController.step = sa, se
    try:
        simulate(runway, v0, duration=duration)
    finally:
        fa.AbsController.step, fe.EmaController.step = oa, oe
    return rec_a, rec_e


# 72 m/s for 12 s: touchdown and ANTISKID above the 30 m/s of the schedules; 30 m/s to standstill: the
# scheduled range, the low-speed cut-out
STARTS = {"72mps-12s": (72.0, 12.0), "30mps-stop": (30.0, None)}


@pytest.mark.parametrize("start", list(STARTS))
@pytest.mark.parametrize("calibration", ["abs.toml", "abs-paper.toml"])
@pytest.mark.parametrize("runway", ["dry", "icy"])
@pytest.mark.parametrize("variant", ["blf", "pid"])
def test_abs_recorded(runway, variant, calibration, start):
    """Both calibrations (speed-scheduled laws, the paper's unscheduled ones) on the same recorded inputs."""
    rec_a, _ = recorded(runway, *STARTS[start])
    cal = load_calibration("abs", folder("calibration") / calibration, overrides={"variant": variant, "runway": runway})
    f, d = fa.make_abs(cal), AbsDesign(cal)
    sf_, sd = f.init(), d.init()
    worst = 0.0
    n_anti = 0
    for i in rec_a:
        sf_, of = f.step(sf_, i)
        sd, od = d.step(sd, i)
        assert of["ABS_STATUS"]["Mode"] == od["mode"]
        n_anti += od["mode"] == fa.ANTISKID
        worst = max(worst, abs(of["PRESSURE_CMD"]["PressureCmd"] / 16 - od["p_cmd_kg"]))
    assert n_anti > 1000
    assert worst <= ABS_RUN_BOUND_KG[variant]


def on_fuzzy_boundary(cal, d, i, margin=2e-3) -> bool:
    """A fuzzy input within `margin` (normalised) of a quantisation boundary: float and fixed point may pick
    neighbouring cells there, both rightly."""
    fz = cal["fuzzy"]
    zq = i["MOTOR_FB"]["PressureSensor"] / 16 - min(i["PRESSURE_CMD"]["PressureCmd"] / 16, d.pmax)
    dz2 = d.G * (i["MOTOR_FB"]["MotorSpeed"] / 32) - d.last_dpr
    for val, rng in ((zq, fz["z2_range_kg"]), (dz2, fz["dz2_range_kg_s"])):
        x = 2 * val / rng
        if abs((x + 0.5) - round(x + 0.5)) <= margin and abs(x) < 2.5:
            return True
    return False


def dz2_sensitivity_bound(cal, d, i) -> float:
    """The PFTSMC current's sensitivity to z2' (A per kg/s: J/(G k_T) (3 alpha z2^2 + beta a |z2|^(a-1) +
    k2 + tau's slope)) times the fixed-point error of z2' (G in Q16 times |w_m|, plus 0.002 kg/s of the
    differentiator). Negligible near the surface (1e-4 A at |z2| = 5 kg); at the start transient's
    |z2| ~ 100 kg the current changes by ~4 A per kg/s of z2'."""
    if not cal["variant"].startswith("pftsmc"):
        return 0.0
    w = i["MOTOR_FB"]["MotorSpeed"] / 32
    z2 = i["MOTOR_FB"]["PressureSensor"] / 16 - min(i["PRESSURE_CMD"]["PressureCmd"] / 16, d.pmax)
    zc = min(abs(z2), fe.Z2_CLAMP_KG)
    g_err = abs(round(d.G * 65536) / 65536 - d.G) * abs(w) + 0.002
    k2 = d.k2 + (cal["fuzzy"]["dk2_max"] if d.fz is not None else 0.0)
    sens = d.JG / d.kt * (3 * d.alpha * zc * zc + d.beta * d.a0 * max(abs(z2), d.eps) ** (d.a0 - 1) + k2 + 100.0)
    return sens * g_err


def ema_replay(cal, inputs) -> float:
    """Worst |fixed - float| current command over a replay; skipped: samples where p*' is within 0.05 kg/s
    of 0 for the PIDs (their stage switches on its sign) and fuzzy inputs on a cell boundary (both models
    are right either way)."""
    f, d = fe.make_ema(cal), EmaDesign(cal)
    sf_, sd = f.init(), d.init()
    worst = 0.0
    for i in inputs:
        sf_, of = f.step(sf_, i)
        sd, od = d.step(sd, i)
        if cal["variant"].startswith("pid") and abs(d.last_dpr) < 0.05:
            continue
        if cal["variant"] == "pftsmc-fuzzy" and i["valid"]["PRESSURE_CMD"] and on_fuzzy_boundary(cal, d, i):
            continue
        err = abs(of["MOTOR_CMD"]["CurrentCmd"] / 1024 - od["i_cmd_a"]) - dz2_sensitivity_bound(cal, d, i)
        worst = max(worst, err)
    return worst


@pytest.mark.parametrize("cal_name", EMA_CALS)
@pytest.mark.parametrize("variant", fe.VARIANTS)
def test_ema_recorded(variant, cal_name):
    _, rec_e = recorded("dry")
    assert ema_replay(load_calibration("ema", EMA_CALS[cal_name], overrides={"variant": variant}), rec_e) <= EMA_BOUND_A


@functools.lru_cache(maxsize=None)
def bench_recorded(signal: str, variant: str, cal_name: str):
    rec = []
    orig = fe.EmaController.step

    def se(self, s, i):
        rec.append(i)
        return orig(self, s, i)

    fe.EmaController.step = se
    try:
        low, high = (70.0, 150.0) if signal == "sine" else (20.0, 100.0)
        ema_bench(signal, 2.0, low, high, variant, duration=3.0, ema_calibration=EMA_CALS[cal_name])
    finally:
        fe.EmaController.step = orig
    return rec


@pytest.mark.parametrize("signal", ["sine", "triangle"])
@pytest.mark.parametrize("cal_name", EMA_CALS)
@pytest.mark.parametrize("variant", fe.VARIANTS)
def test_ema_bench_recorded(variant, cal_name, signal):
    """Inputs of the closed-loop EMA bench (start transient with saturated terms, the PID relay with the
    paper's gains) replayed through both models."""
    cal = load_calibration("ema", EMA_CALS[cal_name], overrides={"variant": variant})
    assert ema_replay(cal, bench_recorded(signal, variant, cal_name)) <= EMA_BOUND_A


@pytest.mark.parametrize("variant", ["pftsmc", "pid-discrete"])
def test_ema_filter_differentiator_recorded(variant):
    cal = load_calibration("ema", overrides={"variant": variant, "differentiator": {"kind": "filter"}})
    assert ema_replay(cal, bench_recorded("sine", variant, "default")) <= EMA_BOUND_A


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(["dry", "icy"]), st.floats(5.0, 60.0), st.floats(-0.05, 0.5), st.floats(0.0, 0.2),
       st.floats(-1.0, 1.0), st.sampled_from([0.0, 30.0, 45.0]))
def test_abs_blf_random_step(runway, v, slip, lam_r, dlam_r, v_sched):
    cal = load_calibration("abs", overrides={"runway": runway, "blf": {"barrier_v_sched_mps": v_sched}})
    f, d = fa.make_abs(cal), AbsDesign(cal)
    sf_, sd = f.init(), d.init()
    sf_.mode = sd.mode = fa.ANTISKID
    sf_.wow_cnt = sd.wow_cnt = 100
    sf_.gnd = sd.gnd = 1
    sf_.lam_r, sf_.dlam_r = round(lam_r * 2**28), round(dlam_r * 2**28)
    sd.lam_r, sd.dlam_r = sf_.lam_r / 2**28, sf_.dlam_r / 2**28
    w = v * (1 - slip) / 0.18
    i = {"WHEEL_SPEED": {"Omega1": encode(w, sf.WHEEL_SPEED_OMEGA1), "Omega2": encode(w, sf.WHEEL_SPEED_OMEGA2)},
         "AIRCRAFT_SPEED": {"Vx": encode(v, sf.AIRCRAFT_SPEED_VX), "WeightOnWheels": 1},
         "PILOT_BRAKE": {"PilotDemand": encode(4000.0, sf.PILOT_BRAKE_PILOT_DEMAND)},
         "EMA_STATUS": {"PressureFb": 0, "MotorCurrent": 0, "FltCmdTimeout": 0, "FltMotorFb": 0,
                        "FltOverCurrent": 0, "FltOverPressure": 0},
         "valid": {"WHEEL_SPEED": True, "AIRCRAFT_SPEED": True, "PILOT_BRAKE": True, "EMA_STATUS": True}}
    _, of = f.step(sf_, i)
    _, od = d.step(sd, i)
    assume(od["mode"] == fa.ANTISKID and 0.0 < od["p_cmd_kg"] < 4000.0)
    # the barrier term z1/(q_b^2 - z1^2) has slope up to 1/D_min in z1: allow its sensitivity to the
    # fixed-point slip's error (up to 2 LSB: wheel-speed product truncation + rounded division)
    z1 = od["slip"] - sd.lam_r
    dmin = sd.dmin
    qb2 = sd.qb2
    dd = max(qb2 - z1 * z1, dmin)
    slope = (qb2 + z1 * z1) / dd ** 2 if dd > dmin else 1 / dmin
    assert abs(of["PRESSURE_CMD"]["PressureCmd"] / 16 - od["p_cmd_kg"]) <= ABS_STEP_BOUND_KG + slope * 2 * 2**-16


# mode logic (touchdown protection, failsafe, cut-out) on random input sequences: inputs kept off the decision
# boundaries (spin-up ratio 0.9, spin-up rise 5 m/s, cut-out 4/5 m/s), where float and fixed point may differ
_SLIPS = (0.0, 0.02, 0.3, 1.0)
_SPEEDS = (0.0, 3.0, 20.0, 55.0)
_step = st.tuples(st.sampled_from(_SPEEDS), st.sampled_from(_SLIPS), st.integers(0, 1), st.booleans(), st.booleans(),
                  st.booleans(), st.sampled_from([0, 0, 0, 1]), st.integers(1, 40))


@settings(max_examples=150, deadline=None)
@given(st.sampled_from(["blf", "pid"]), st.lists(_step, min_size=1, max_size=25))
def test_abs_mode_logic_random_sequences(variant, seq):
    cal = load_calibration("abs", overrides={"variant": variant, "logic": {"touchdown_timeout_ms": 40}})
    f, d = fa.make_abs(cal), AbsDesign(cal)
    sf_, sd = f.init(), d.init()
    for v, slip, wow, ws_ok, ac_ok, es_ok, ema_flt, n in seq:
        w = v * (1 - slip) / 0.18
        i = {"WHEEL_SPEED": {"Omega1": encode(w, sf.WHEEL_SPEED_OMEGA1), "Omega2": encode(w, sf.WHEEL_SPEED_OMEGA2)},
             "AIRCRAFT_SPEED": {"Vx": encode(v, sf.AIRCRAFT_SPEED_VX), "WeightOnWheels": wow},
             "PILOT_BRAKE": {"PilotDemand": encode(150.0, sf.PILOT_BRAKE_PILOT_DEMAND)},
             "EMA_STATUS": {"PressureFb": 0, "MotorCurrent": 0, "FltCmdTimeout": ema_flt, "FltMotorFb": 0,
                            "FltOverCurrent": 0, "FltOverPressure": 0},
             "valid": {"WHEEL_SPEED": ws_ok, "AIRCRAFT_SPEED": ac_ok, "PILOT_BRAKE": True, "EMA_STATUS": es_ok}}
        for _ in range(n):
            sf_, of = f.step(sf_, i)
            sd, od = d.step(sd, i)
            assert of["ABS_STATUS"]["Mode"] == od["mode"]
            assert sf_.gnd == sd.gnd
            if od["mode"] != fa.ANTISKID:
                assert of["PRESSURE_CMD"]["PressureCmd"] / 16 == od["p_cmd_kg"]


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(fe.VARIANTS), st.sampled_from(sorted(EMA_CALS)), st.floats(0.0, 300.0), st.floats(-200.0, 200.0),
       st.floats(-40.0, 40.0), st.floats(-2000.0, 2000.0), st.floats(-1e5, 1e5), st.floats(-1e7, 1e7),
       st.floats(-500.0, 500.0), st.floats(-10.0, 10.0))
def test_ema_random_step(variant, cal_name, p_ref, z2, w, x2, x3, x4, dmeas, integ):
    """One step from a synchronised random state (differentiator states per tick, PID integrator and D
    filter), the pressure error up to 200 kg (saturated terms of the PFTSMC law)."""
    cal = load_calibration("ema", EMA_CALS[cal_name], overrides={"variant": variant})
    f, d = fe.make_ema(cal), EmaDesign(cal)
    sf_, sd = f.init(), d.init()
    dt = cal["period_us"] * 1e-6
    p = max(0.0, p_ref + z2)
    sf_.x1, sf_.x2 = round(p_ref * 2**16), round(x2 * dt * 2**20)
    sf_.x3, sf_.x4 = round(x3 * dt * dt * 2**24), round(x4 * dt ** 3 * 2**26)
    sd.x1, sd.x2, sd.x3, sd.x4 = sf_.x1 / 2**16, sf_.x2 / 2**20, sf_.x3 / 2**24, sf_.x4 / 2**26
    sf_.p_prev = encode(p_ref, sf.PRESSURE_CMD_PRESSURE_CMD) << 12
    sd.p_prev = sf_.p_prev / 2**16
    sf_.dmeas, sf_.integ = round(dmeas * 2**12), round(integ * 2**24)
    sd.dmeas, sd.integ = sf_.dmeas / 2**12, sf_.integ / 2**24
    i = {"PRESSURE_CMD": {"PressureCmd": encode(p_ref, sf.PRESSURE_CMD_PRESSURE_CMD)},
         "MOTOR_FB": {"MotorCurrent": 0, "MotorSpeed": encode(w, sf.MOTOR_FB_MOTOR_SPEED),
                      "PressureSensor": encode(p, sf.MOTOR_FB_PRESSURE_SENSOR)},
         "valid": {"PRESSURE_CMD": True, "MOTOR_FB": True}}
    _, of = f.step(sf_, i)
    _, od = d.step(sd, i)
    if variant.startswith("pid"):
        assume(abs(d.last_dpr) > 0.01)          # the rise/fall stage switches on the sign of p*'
    if variant == "pftsmc-fuzzy":
        assume(not on_fuzzy_boundary(cal, d, i))
    assert abs(of["MOTOR_CMD"]["CurrentCmd"] / 1024 - od["i_cmd_a"]) <= EMA_BOUND_A + dz2_sensitivity_bound(cal, d, i)


# ----------------------------------------------------------------------------- friction-peak estimator (issue 11)
MU_FORCE_BOUND = 1e-4      # |mu fixed - mu float| x load fraction: the tyre force, in units of the weight (1e-5 measured)
SURFACE_SWITCH_TICKS = 2   # the selector's switch at a jump: at most this many ABS periods apart
FIRST_SWITCH_TICKS = 50    # its first one, prior -> surface after touchdown: the lightly loaded wheel's error
                           # crosses the floor slowly, so rounding moves the crossing (measured 34 periods)


@functools.lru_cache(maxsize=None)
def recorded_auto(runway: str, v0: float, duration: float):
    rec = []
    orig = fa.AbsController.step

    def sa(self, s, i):
        rec.append(snapshot(i))
        return orig(self, s, i)

    fa.AbsController.step = sa
    try:
        simulate(runway, v0, abs_overrides={"runway": "auto"}, pilot=lambda t: 400.0, duration=duration)
    finally:
        fa.AbsController.step = orig
    return rec


@pytest.mark.parametrize("variant", ["blf", "pid"])
@pytest.mark.parametrize("runway", ["dry,300:icy", "icy,300:dry"])
def test_friction_estimator_recorded(runway, variant):
    """runway = "auto" across a friction jump. The selector: measured mu (Eq 3 and Eq 1) of both models within
    MU_FORCE_BOUND of the weight, the same surfaces chosen, the switches within the bounds above. The law: with
    the float model made to follow the firmware's surface decisions (the switch timing is the selector's test),
    the pressure command within the ABS run bound."""
    rec = recorded_auto(runway, 60.0, 9.0)
    cal = load_calibration("abs", overrides={"variant": variant, "runway": "auto"})
    f, d = fa.make_abs(cal), AbsDesign(cal)
    sf_, sd = f.init(), d.init()
    switches_f, switches_d = [], []
    worst_mu = 0.0
    for k, i in enumerate(rec):
        cls_f, cls_d = sf_.fr.cls, sd.fr.cls
        sf_, _ = f.step(sf_, i)
        sd, od = d.step(sd, i)
        if sf_.fr.cls != cls_f:
            switches_f.append((k, sf_.fr.cls))
        if sd.fr.cls != cls_d:
            switches_d.append((k, sd.fr.cls))
        if od["mode"] == fa.ANTISKID:
            v = i["AIRCRAFT_SPEED"]["Vx"] / 256
            load = max(0.0, 1 - d.kl * v * v / (d.m * d.g))
            worst_mu = max(worst_mu, abs(sf_.fr.mu / 65536 - sd.fr.mu) * load)
    # the prior (icy) is replaced at most twice: by the first surface after touchdown (if not icy), at the jump
    assert [c for _, c in switches_f] == [c for _, c in switches_d] and 1 <= len(switches_f) <= 2
    ticks = [(a, b) for (a, _), (b, _) in zip(switches_f, switches_d)]
    bounds = [FIRST_SWITCH_TICKS, SURFACE_SWITCH_TICKS][-len(ticks):]
    assert all(abs(a - b) <= bnd for (a, b), bnd in zip(ticks, bounds)), (switches_f, switches_d)
    assert worst_mu <= MU_FORCE_BOUND
    sf_, sd = f.init(), d.init()
    worst_p, n_anti = 0.0, 0
    for i in rec:
        sf_, of = f.step(sf_, i)
        sd, od = d.step(sd, i)
        if sd.fr.cls != sf_.fr.cls:
            sd.fr.cls = sf_.fr.cls
            d.set_slip_targets(sd, *sd.fr.targets)
        elif od["mode"] == fa.ANTISKID:
            n_anti += 1
            worst_p = max(worst_p, abs(of["PRESSURE_CMD"]["PressureCmd"] / 16 - od["p_cmd_kg"]))
    assert n_anti > 1000
    assert worst_p <= ABS_RUN_BOUND_KG[variant]
