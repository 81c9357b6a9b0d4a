"""EMA controller: singularity handling at z2 -> 0, the reference differentiator, the fuzzy corrector
(Eq 29-30), the discrete PID, faults, and a closed loop on a simple EMA model (Eq 21 with an ideal current
loop; independent of plant_sim)."""
import math
from pathlib import Path

import numpy as np
import pytest

from design_models.ema import fuzzy_infer
from firmware import signal_formats as sf
from firmware.calibration import CalibrationError
from firmware.ema import make_ema, tracking_gains
from firmware.ema.fuzzy import RULES, B, M, S, parse_rules, rules_text
from tools.closedloop import decode, encode, load_calibration

PAPER_CAL = Path(__file__).resolve().parents[1] / "calibration" / "ema-paper.toml"

G_KG = 5e6 * 0.003 / (2 * math.pi * 21 * 9.8)     # kg per motor rad


def ctl_for(variant="pftsmc-fuzzy", **over):
    return make_ema(load_calibration("ema", overrides={"variant": variant, **over}))


def inp(p_ref, p, w=0.0, valid_cmd=True, valid_fb=True, cur=0.0):
    return {"PRESSURE_CMD": {"PressureCmd": encode(p_ref, sf.PRESSURE_CMD_PRESSURE_CMD)},
            "MOTOR_FB": {"MotorCurrent": encode(cur, sf.MOTOR_FB_MOTOR_CURRENT), "MotorSpeed": encode(w, sf.MOTOR_FB_MOTOR_SPEED),
                         "PressureSensor": encode(p, sf.MOTOR_FB_PRESSURE_SENSOR)},
            "valid": {"PRESSURE_CMD": valid_cmd, "MOTOR_FB": valid_fb}}


def amps(out):
    return decode(out["MOTOR_CMD"]["CurrentCmd"], sf.MOTOR_CMD_CURRENT_CMD)


def settled(ctl, p_ref, n=400):
    s = ctl.init()
    for _ in range(n):
        s, _ = ctl.step(s, inp(p_ref, p_ref))
    return s


def copy_state(s):
    c = type(s)()
    for a in type(s).__slots__:
        setattr(c, a, getattr(s, a))
    return c


@pytest.mark.parametrize("variant", ["pftsmc-fuzzy", "pftsmc"])
@pytest.mark.parametrize("w", [0.0, 2.0, -2.0])
def test_command_bounded_and_continuous_as_z2_to_zero(variant, w):
    """beta d/dt sig(z2)^(3/5) = beta 3/5 |z2|^(-2/5) z2' is singular at z2 = 0: with |z2| floored at eps the
    command stays bounded and changes by less than a small step between neighbouring sensor LSBs."""
    ctl = ctl_for(variant)
    base = settled(ctl, 100.0)
    cmds = []
    for k in range(-40, 41):                  # z2 from -2.5 kg to +2.5 kg in 1/16 kg (sensor LSB)
        s = copy_state(base)
        _, out = ctl.step(s, inp(100.0, 100.0 + k / 16, w=w))
        cmds.append(amps(out))
    lim = ctl._imax10 / 1024
    assert all(abs(c) < lim for c in cmds[30:51])      # not saturated near z2 = 0
    jumps = [abs(b - a) for a, b in zip(cmds, cmds[1:])]
    mid = jumps[35:45]
    assert max(mid) < 0.2, mid                  # no spike at z2 = 0


def test_singular_term_floor_matches_design_bound():
    ctl = ctl_for("pftsmc")
    eps = 0.05
    assert abs(ctl._geps16 / 65536 - eps ** (-0.4)) < 1e-3 * eps ** (-0.4)


@pytest.mark.parametrize("path", [None, PAPER_CAL], ids=["default", "paper"])
def test_fuzzy_table_matches_float_inference(path):
    cal = load_calibration("ema", path)
    ctl = make_ema(cal)
    f = cal["fuzzy"]
    for i_dz in range(5):
        for i_z in range(5):
            dk, dt = fuzzy_infer((i_z - 2) / 2, (i_dz - 2) / 2, f["sigma_in"], f["sigma_out"])
            q = ctl.fuzzy_table_q16[i_dz][i_z]
            assert abs(q[0] / 65536 - dk) < 2e-4 and abs(q[1] / 65536 - dt) < 2e-4


def test_fuzzy_rules_follow_table1():
    """Centre cell (ZE, ZE) = MB: Delta k2 ~ 0 (M), Delta tau1 > 0 (B); corner (NB, NB) = BB; (PB z2, NB z2') = BS."""
    ctl = ctl_for()
    t = ctl.fuzzy_table_q16
    assert RULES[2][2] == (M, B) and RULES[0][0] == (B, B) and RULES[0][4] == (B, S)
    assert rules_text(RULES)[0] == "BB SM MB SM BS" and rules_text(RULES)[2] == "BM SM MB SM BM"
    assert ctl.fuzzy_rules == RULES                      # no rules in the calibration: Table 1 as published
    assert abs(t[2][2][0]) < 0.1 * 65536 and t[2][2][1] > 0.5 * 65536
    assert t[0][0][0] > 0.5 * 65536 and t[0][0][1] > 0.5 * 65536
    assert t[0][4][1] < -0.5 * 65536


@pytest.mark.parametrize("path", [None, PAPER_CAL], ids=["default", "paper"])
def test_fuzzy_increments_satisfy_eq30(path):
    """Eq 30: k2 = k2* + Delta k2 and tau1 = tau1* + Delta tau1 with Delta >= rho > 0: the output universe
    {-1 (S), 0 (M), 1 (B)} maps onto [rho, Delta_max], so every cell raises both gains by at least rho."""
    cal = load_calibration("ema", path)
    ctl = make_ema(cal)
    f, s = cal["fuzzy"], cal["pftsmc"]
    lo_k, hi_k = s["k2"] + f["dk2_min"], s["k2"] + f["dk2_max"]
    lo_t, hi_t = s["tau1"] + f["dtau1_min"], s["tau1"] + f["dtau1_max"]
    for row, crow in zip(ctl._fuzzy, ctl.fuzzy_table_q16):
        for (k2, tau1), (uk, ut) in zip(row, crow):
            assert lo_k - 1e-4 <= k2 / 65536 <= hi_k + 1e-4 and lo_t - 1e-4 <= tau1 / 65536 <= hi_t + 1e-4
            # linear in the centroid: S -> rho, B -> Delta_max
            assert abs(k2 / 65536 - (lo_k + (uk / 65536 + 1) / 2 * (hi_k - lo_k))) < 1e-3
            assert abs(tau1 / 65536 - (lo_t + (ut / 65536 + 1) / 2 * (hi_t - lo_t))) < 1e-3
    assert f["dk2_min"] > 0 and f["dtau1_min"] > 0


def test_fuzzy_rules_from_calibration_change_the_table_and_bad_ones_are_refused():
    swapped = [" ".join(c[0] + {"S": "B", "B": "S", "M": "M"}[c[1]] for c in r.split()) for r in rules_text(RULES)]
    ctl = ctl_for(fuzzy={"rules": swapped})
    assert rules_text(ctl.fuzzy_rules) == swapped
    t0, t1 = ctl_for().fuzzy_table_q16, ctl.fuzzy_table_q16
    assert t1[2][2][1] < -0.5 * 65536 < 0.5 * 65536 < t0[2][2][1]       # ZE/ZE: tau label B -> S
    assert [c[0] for r in t1 for c in r] == [c[0] for r in t0 for c in r]  # k2 labels kept
    for bad in (["BB"] * 5, swapped[:4], [r.replace("B", "X") for r in swapped]):
        with pytest.raises(CalibrationError, match="fuzzy.rules"):
            ctl_for(fuzzy={"rules": bad})
    assert parse_rules(None) == RULES


def test_command_timeout_ramps_reference_to_zero():
    ctl = ctl_for()
    s = settled(ctl, 100.0)
    refs = []
    for _ in range(300):
        s, out = ctl.step(s, inp(999.0, 100.0, valid_cmd=False))
        assert out["EMA_STATUS"]["FltCmdTimeout"] == 1
        refs.append(s.p_ref / 65536)
    assert abs(refs[0] - 99.5) < 1e-3 and refs[199] == 0.0        # 500 kg/s
    assert all(b <= a for a, b in zip(refs, refs[1:]))


def test_motor_feedback_lost_disables_drive():
    ctl = ctl_for()
    s = settled(ctl, 100.0)
    s, out = ctl.step(s, inp(100.0, 50.0, valid_fb=False))
    assert out["MOTOR_CMD"] == {"CurrentCmd": 0, "DriveEnable": 0} and out["EMA_STATUS"]["FltMotorFb"] == 1


def test_over_pressure_flag_and_command_clamp():
    ctl = ctl_for()
    s, out = ctl.step(settled(ctl, 100.0), inp(100.0, 2500.0))
    assert out["EMA_STATUS"]["FltOverPressure"] == 1 and out["MOTOR_CMD"]["DriveEnable"] == 1
    s, out = ctl.step(s, inp(100.0, 1999.0))
    assert out["EMA_STATUS"]["FltOverPressure"] == 0
    # p* is clamped to pressure_max_kg = 2000 kg: a higher command gives the same output
    base = settled(ctl, 1990.0)
    _, o_hi = ctl.step(copy_state(base), inp(3000.0, 1990.0))
    _, o_max = ctl.step(copy_state(base), inp(2000.0, 1990.0))
    assert o_hi["MOTOR_CMD"] == o_max["MOTOR_CMD"]


OC_N = 20               # limits.over_current_ms = 20 ms at 1 ms


@pytest.mark.parametrize("variant", ["pftsmc-fuzzy", "pftsmc", "pid", "pid-discrete"])
@pytest.mark.parametrize("cur", [13.0, -13.0])
def test_persistent_over_current_disables_drive_and_latches(variant, cur):
    ctl = ctl_for(variant)
    assert ctl._oc_n == OC_N
    s = settled(ctl, 100.0)
    for k in range(OC_N):
        s, out = ctl.step(s, inp(100.0, 100.0, cur=cur))
        if k < OC_N - 1:        # not yet persistent: reported 0, the drive keeps running
            assert out["EMA_STATUS"]["FltOverCurrent"] == 0 and out["MOTOR_CMD"]["DriveEnable"] == 1
    # detected on the 20th consecutive sample above 12 A (20 ms): drive off, current command 0
    assert out["EMA_STATUS"]["FltOverCurrent"] == 1 and out["MOTOR_CMD"] == {"CurrentCmd": 0, "DriveEnable": 0}
    # latched while a pressure is commanded, even with the current back to 0
    for _ in range(200):
        s, out = ctl.step(s, inp(100.0, 100.0, cur=0.0))
        assert out["EMA_STATUS"]["FltOverCurrent"] == 1 and out["MOTOR_CMD"] == {"CurrentCmd": 0, "DriveEnable": 0}
    assert s.integ == 0
    # recovery: the command goes to 0 (pedal released) -> released in that sample, the drive runs again
    s, out = ctl.step(s, inp(0.0, 100.0, cur=0.0))
    assert out["EMA_STATUS"]["FltOverCurrent"] == 0 and out["MOTOR_CMD"]["DriveEnable"] == 1
    s, out = ctl.step(s, inp(100.0, 100.0, cur=0.0))
    assert out["EMA_STATUS"]["FltOverCurrent"] == 0 and out["MOTOR_CMD"]["DriveEnable"] == 1


def test_over_current_not_released_while_still_over_and_released_by_timeout_ramp():
    ctl = ctl_for()
    s = settled(ctl, 10.0)
    for _ in range(OC_N):
        s, out = ctl.step(s, inp(10.0, 10.0, cur=15.0))
    assert out["EMA_STATUS"]["FltOverCurrent"] == 1
    s, out = ctl.step(s, inp(0.0, 10.0, cur=15.0))         # command 0 but current still above the limit
    assert out["EMA_STATUS"]["FltOverCurrent"] == 1 and out["MOTOR_CMD"]["DriveEnable"] == 0
    # PRESSURE_CMD lost: the timeout ramp (500 kg/s) takes p* from 10 kg to 0 in 20 ms, which releases it
    s = settled(ctl, 10.0)
    for _ in range(OC_N):
        s, out = ctl.step(s, inp(10.0, 10.0, cur=15.0))
    flags = []
    for _ in range(25):
        s, out = ctl.step(s, inp(10.0, 10.0, cur=0.0, valid_cmd=False))
        flags.append(out["EMA_STATUS"]["FltOverCurrent"])
    assert flags[:19] == [1] * 19 and flags[19:] == [0] * 6


def test_over_current_transients_and_the_limit_itself_are_not_latched():
    ctl = ctl_for()
    s = settled(ctl, 100.0)
    for k in range(200):
        cur = 0.0 if k % OC_N == OC_N - 1 else 13.0        # 19 samples over, 1 below, repeated
        s, out = ctl.step(s, inp(100.0, 100.0, cur=cur))
        assert out["EMA_STATUS"]["FltOverCurrent"] == 0 and out["MOTOR_CMD"]["DriveEnable"] == 1
    for _ in range(100):
        s, out = ctl.step(s, inp(100.0, 100.0, cur=12.0))   # at the limit: not above it
        assert out["EMA_STATUS"]["FltOverCurrent"] == 0
    ctl5 = ctl_for(limits={"over_current_ms": 5})
    s = settled(ctl5, 100.0)
    seen = []
    for _ in range(6):
        s, out = ctl5.step(s, inp(100.0, 100.0, cur=13.0))
        seen.append(out["EMA_STATUS"]["FltOverCurrent"])
    assert seen == [0, 0, 0, 0, 1, 1]


class SimpleEma:
    """Eq 21 in kg with an ideal current loop: p = G theta (contact from 0), J w' = -B_v w + k_T i - K_L p."""

    def __init__(self):
        self.th = 0.0
        self.w = 0.0
        self.J, self.bv, self.kt = 2e-4, 0.02, 0.3
        self.kl = 0.003 * 9.8 / (2 * math.pi * 21)

    @property
    def p(self):
        return max(0.0, G_KG * self.th)

    def step(self, dt, i):
        n = 20
        h = dt / n
        for _ in range(n):
            a = (-self.bv * self.w + self.kt * i - self.kl * self.p) / self.J
            self.w += a * h
            self.th += self.w * h


def step_response(ctl, n=1500):
    s = ctl.init()
    plant = SimpleEma()
    ps, cmds = [], []
    i = 0.0
    for k in range(n):
        ref = 0.0 if k < 100 else 100.0
        s, out = ctl.step(s, inp(ref, plant.p, w=plant.w))
        plant.step(1e-3, i)
        i = amps(out)                 # one sample of delay, as on the bus
        ps.append(plant.p)
        cmds.append(i)
    return ps, cmds


@pytest.mark.parametrize("variant", ["pftsmc-fuzzy", "pftsmc", "pid-discrete"])
@pytest.mark.parametrize("path", [None, PAPER_CAL], ids=["default", "paper"])
def test_step_response_on_simple_model(variant, path):
    if variant == "pid-discrete" and path is not None:
        pytest.skip("the paper's gains relay (test_paper_pid_gains_relay_at_1ms)")
    ctl = make_ema(load_calibration("ema", path, overrides={"variant": variant}))
    ps, cmds = step_response(ctl)
    assert abs(ps[-1] - 100.0) < 1.0
    assert max(ps) < 130.0
    tail = np.array(cmds[-300:])
    assert np.abs(np.diff(tail)).max() < 1.0              # settled: no current limit cycle


@pytest.mark.parametrize("variant", ["pid", "pid-discrete"])
def test_paper_pid_gains_relay_at_1ms(variant):
    """Eq 38's D gain as published: Kd G k_T / J * dt = 0.5 * 11.6 * 0.3 / 2e-4 * 1e-3 = 8.7 > 2, so the
    velocity loop it closes is unstable in discrete time at 1 ms: the command bangs between the current
    limits (with or without the practitioner's D filter); the tuned discrete PID settles."""
    cal = load_calibration("ema", PAPER_CAL, overrides={"variant": variant})
    e = cal["ema"]
    g = e["disc_stiffness_npm"] * e["screw_lead_m"] / (2 * math.pi * e["gear_ratio"] * e["g_mps2"])
    loop = cal["pid"]["kd_rise"] * g * e["torque_constant_nm_per_a"] / e["motor_inertia_kgm2"] * cal["period_us"] * 1e-6
    assert 8.5 < loop < 9.0
    _, cmds = step_response(make_ema(cal))
    tail = np.array(cmds[-300:])
    assert np.mean(np.abs(tail) > 9.9) > 0.3 and np.abs(np.diff(tail)).max() > 15.0
    _, tuned = step_response(ctl_for("pid-discrete"))
    assert np.abs(np.diff(tuned[-300:])).max() < 1.0


def test_over_current_trip_is_retried_so_a_held_pedal_never_loses_braking_for_good():
    ctl = ctl_for()
    retry = ctl._oc_retry_n
    assert retry == 500                                   # limits.over_current_retry_ms = 500 ms at 1 ms
    s = settled(ctl, 100.0)
    for _ in range(OC_N):
        s, out = ctl.step(s, inp(100.0, 100.0, cur=15.0))
    assert out["MOTOR_CMD"]["DriveEnable"] == 0
    enabled = []
    for _ in range(retry + OC_N + 5):                     # the "short" persists: 15 A measured throughout
        s, out = ctl.step(s, inp(100.0, 100.0, cur=15.0))
        enabled.append(out["MOTOR_CMD"]["DriveEnable"])
    first_on = enabled.index(1)
    assert first_on == retry - 1                          # the drive is retried after 500 ms latched ...
    assert enabled[first_on:first_on + OC_N] == [1] * OC_N
    assert enabled[first_on + OC_N] == 0                  # ... and trips again after 20 ms over the limit


def test_no_command_yet_at_power_up_is_not_a_timeout_for_500_ms():
    ctl = ctl_for()
    s = ctl.init()
    flags = []
    for _ in range(502):
        s, out = ctl.step(s, inp(0.0, 0.0, cur=0.0, valid_cmd=False))
        flags.append(out["EMA_STATUS"]["FltCmdTimeout"])
    assert flags[:499] == [0] * 499 and flags[-1] == 1       # limits.power_up_ms = 500 at 1 ms
    s = ctl.init()
    s, out = ctl.step(s, inp(50.0, 0.0, cur=0.0))             # a command arrived: power-up is over
    s, out = ctl.step(s, inp(50.0, 0.0, cur=0.0, valid_cmd=False))
    assert out["EMA_STATUS"]["FltCmdTimeout"] == 1


# ----------------------------------------------------------------------------- reference differentiator
@pytest.mark.parametrize("order", [3, 4])
def test_tracking_gains_place_every_pole_at_exp_minus_wo_dt(order):
    """The closed-form gains make the observer's error dynamics (I - L C) A have the characteristic
    polynomial (z - exp(-wo dt))^order."""
    wo, dt = 200.0, 1e-3
    g = np.array(tracking_gains(order, wo, dt)[:order])
    a = np.array([[1.0 / math.factorial(j - i) if j >= i else 0.0 for j in range(order)] for i in range(order)])
    c = np.zeros((1, order))
    c[0, 0] = 1.0
    m = (np.eye(order) - np.outer(g, c)) @ a
    assert np.allclose(np.poly(m), np.poly([math.exp(-wo * dt)] * order), atol=1e-12)


def derivatives(ctl, ref, n, frame=2):
    """The controller's differentiator on ref(t) sent as PressureCmd every `frame` ms (held between)."""
    s = ctl.init()
    prev = None
    out = []
    for k in range(n):
        if k % frame == 0:
            raw = encode(ref(k * 1e-3), sf.PRESSURE_CMD_PRESSURE_CMD)
        p16 = raw << 12
        prev = p16 if prev is None else prev
        _, v, a = ctl._diff(s, (p16 + prev) >> 1)
        prev = p16
        out.append((v / 4096, a / 256))
    return np.array(out)


def test_differentiator_is_exact_on_ramps_and_parabolas():
    """An observer of an integrator chain has no lag on the polynomials it models: a ramp's slope and a
    parabola's curvature come out exact (up to the reference's 1/16 kg quantisation)."""
    ctl = ctl_for("pftsmc")
    d = derivatives(ctl, lambda t: 50.0 + 200.0 * t, 1000)
    assert abs(d[300:, 0].mean() - 200.0) < 0.05 and abs(d[300:, 0] - 200.0).max() < 15.0
    assert abs(d[300:, 1].mean()) < 50.0
    d = derivatives(ctl, lambda t: 20.0 + 500.0 * t * t, 1000)
    t = np.arange(1000) * 1e-3
    err = d[300:, 0] - 1000.0 * t[300:]
    assert abs(err.mean()) < 0.1 and abs(err).max() < 20.0       # p*' = 1000 t: < 0.1 ms of lag
    assert abs(d[300:, 1].mean() - 1000.0) < 10.0


def fit_sine(x, t, f):
    X = np.vstack([np.sin(2 * np.pi * f * t), np.cos(2 * np.pi * f * t), np.ones_like(t)]).T
    c, *_ = np.linalg.lstsq(X, x, rcond=None)
    return math.hypot(c[0], c[1]), math.atan2(c[1], c[0])


@pytest.mark.parametrize("kind, v_lag_ms, a_lag_ms", [("tracking", (-0.3, 0.2), (-0.5, 1.0)),
                                                      ("filter", (7.5, 8.5), (8.0, 9.0))])
def test_differentiator_lag_on_the_bench_sine(kind, v_lag_ms, a_lag_ms):
    """2 Hz 70-150 kg sine in 2 ms frames (docs/firmware.md): the tracking differentiator's p*' has no
    measurable lag and < 0.5 % gain error, its p*'' < 1 ms of lag; the (s + wn)^3 filter lags ~8 ms."""
    ctl = ctl_for("pftsmc", differentiator={"kind": kind})
    f = 2.0
    d = derivatives(ctl, lambda t: 110.0 + 40.0 * math.sin(2 * math.pi * f * t), 3000)
    t = np.arange(3000)[1000:] * 1e-3
    w = 2 * math.pi * f
    for col, ideal_amp, ph0, (lo, hi), gain_tol in ((0, 40 * w, math.pi / 2, v_lag_ms, 0.005),
                                                   (1, 40 * w * w, math.pi, a_lag_ms, 0.03)):
        amp, ph = fit_sine(d[1000:, col], t, f)
        lag = ((ph0 - ph + math.pi) % (2 * math.pi) - math.pi) / w * 1e3
        assert lo < lag < hi
        if kind == "tracking":
            assert abs(amp / ideal_amp - 1) < gain_tol


# ----------------------------------------------------------------------------- discrete PID
def test_discrete_pid_has_no_derivative_kick_with_d_on_measurement():
    """A 1 kg step of p* with the pressure held: with c = 0 (D on the measured rate only) the command is
    P + I of the reconstructed reference's error; with c = 1 the reference rate adds a kick."""
    def first_ms(c):
        ctl = ctl_for("pid-discrete", pid_discrete={"kd_ref_weight": c})
        s = settled(ctl, 50.0)
        cmds = []
        for _ in range(20):
            s, out = ctl.step(s, inp(51.0, 50.0))
            e = (s.pr_hat - (50 << 16)) / 65536
            cmds.append((amps(out), ctl._pid[0][0] / 65536 * e + s.integ / 2**24))
        return cmds
    no_kick = first_ms(0.0)
    for cmd, p_plus_i in no_kick:
        assert abs(cmd - p_plus_i) < 0.01
    kick = first_ms(1.0)
    assert max(k[0] - n[0] for k, n in zip(kick[:3], no_kick[:3])) > 2.0


def test_discrete_pid_integrator_does_not_wind_up_in_saturation():
    """2 s at the current limit (pressure held 150 kg below p*; D on measurement only, so that the
    differentiator's response to the step does not kick the command out of saturation): the discrete
    PID's integrator may not integrate the output beyond the limit and stays at 0; the paper's PID,
    clamped only at the current limit, winds up to it (10 A to unwind once p* comes back)."""
    def integ_after_saturation(ctl):
        s = settled(ctl, 50.0)
        s.integ = 0                  # (settled() integrated the differentiator's start transient open loop)
        for _ in range(2000):
            s, out = ctl.step(s, inp(200.0, 50.0))
            assert amps(out) == 10.0
        return s.integ / 2**24
    assert integ_after_saturation(ctl_for("pid-discrete", pid_discrete={"kd_ref_weight": 0.0})) == 0.0
    assert integ_after_saturation(ctl_for("pid")) == 10.0
