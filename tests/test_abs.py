"""ABS controller: touchdown protection, low-speed cut-out, pilot limit, failsafe, slip reference, BLF law."""
import math

import pytest
from hypothesis import given, settings, strategies as st

from firmware import signal_formats as sf
from firmware.abs import (ANTISKID, FAILSAFE_PILOT, LOW_SPEED_PASSTHROUGH, OFF, TOUCHDOWN_WAIT, make_abs)
from tools.closedloop import encode, load_calibration

R = 0.18


def ctl_for(variant="blf", runway="dry", **over):
    return make_abs(load_calibration("abs", overrides={"variant": variant, "runway": runway, **over}))


def inp(v=50.0, slip=0.0, wow=1, pilot=300.0, valid=None, ema_flt=0, slip2=None, ema=None):
    w1 = v * (1 - slip) / R
    w2 = v * (1 - (slip if slip2 is None else slip2)) / R
    return {"WHEEL_SPEED": {"Omega1": encode(w1, sf.WHEEL_SPEED_OMEGA1), "Omega2": encode(w2, sf.WHEEL_SPEED_OMEGA2)},
            "AIRCRAFT_SPEED": {"Vx": encode(v, sf.AIRCRAFT_SPEED_VX), "WeightOnWheels": wow},
            "PILOT_BRAKE": {"PilotDemand": encode(pilot, sf.PILOT_BRAKE_PILOT_DEMAND)},
            "EMA_STATUS": {"PressureFb": 0, "MotorCurrent": 0, "FltCmdTimeout": ema_flt, "FltMotorFb": 0,
                           "FltOverCurrent": 0, "FltOverPressure": 0, **(ema or {})},
            "valid": {"WHEEL_SPEED": True, "AIRCRAFT_SPEED": True, "PILOT_BRAKE": True, "EMA_STATUS": True, **(valid or {})}}


def p_kg(out):
    return out["PRESSURE_CMD"]["PressureCmd"] / 16


def run(ctl, n, **kw):
    s = ctl.init()
    out = None
    for _ in range(n):
        s, out = ctl.step(s, inp(**kw))
    return s, out


@pytest.mark.parametrize("variant", ["blf", "pid"])
def test_no_pressure_before_weight_on_wheels(variant):
    s, out = run(ctl_for(variant), 200, v=70.0, wow=0, pilot=400.0)
    assert out["ABS_STATUS"]["Mode"] == TOUCHDOWN_WAIT and p_kg(out) == 0


@pytest.mark.parametrize("variant", ["blf", "pid"])
def test_no_pressure_before_spin_up(variant):
    # weight on wheels but the wheels still at rest (touchdown instant)
    s, out = run(ctl_for(variant), 200, v=55.0, slip=1.0, wow=1, pilot=400.0)
    assert out["ABS_STATUS"]["Mode"] == TOUCHDOWN_WAIT and p_kg(out) == 0


def test_antiskid_after_confirmed_touchdown():
    ctl = ctl_for()
    s = ctl.init()
    modes = []
    for _ in range(30):
        s, out = ctl.step(s, inp(v=50.0, slip=0.0))
        modes.append(out["ABS_STATUS"]["Mode"])
    n = modes.index(ANTISKID)
    assert n == 9          # 20 ms of steady weight on wheels at 2 ms (10th sample)
    assert all(m == TOUCHDOWN_WAIT for m in modes[:n])


def test_bounce_returns_to_touchdown_wait():
    ctl = ctl_for()
    s, _ = run(ctl, 30, v=50.0)
    s, out = ctl.step(s, inp(v=50.0, wow=0))
    assert out["ABS_STATUS"]["Mode"] == TOUCHDOWN_WAIT and p_kg(out) == 0


def test_low_speed_passthrough_with_hysteresis():
    ctl = ctl_for()
    s, _ = run(ctl, 30, v=20.0)
    s, out = ctl.step(s, inp(v=3.9, pilot=123.0))
    assert out["ABS_STATUS"]["Mode"] == LOW_SPEED_PASSTHROUGH and p_kg(out) == 123.0
    s, out = ctl.step(s, inp(v=4.5, pilot=123.0))
    assert out["ABS_STATUS"]["Mode"] == LOW_SPEED_PASSTHROUGH
    s, out = ctl.step(s, inp(v=5.2, pilot=123.0))
    assert out["ABS_STATUS"]["Mode"] == ANTISKID


@pytest.mark.parametrize("bad,flag", [("WHEEL_SPEED", "FltWheelSpeed"), ("AIRCRAFT_SPEED", "FltAircraftSpeed")])
def test_failsafe_pilot_passthrough(bad, flag):
    ctl = ctl_for()
    s, _ = run(ctl, 30, v=40.0)
    s, out = ctl.step(s, inp(v=40.0, pilot=77.0, valid={bad: False}))
    assert out["ABS_STATUS"]["Mode"] == FAILSAFE_PILOT and out["ABS_STATUS"][flag] == 1 and p_kg(out) == 77.0
    # recovery: back through touchdown confirmation into antiskid
    for _ in range(15):
        s, out = ctl.step(s, inp(v=40.0, pilot=77.0))
    assert out["ABS_STATUS"]["Mode"] == ANTISKID and out["ABS_STATUS"][flag] == 0


def test_pilot_invalid_holds_last_demand_and_flags():
    ctl = ctl_for()
    s, _ = run(ctl, 15, v=3.0, pilot=50.0)
    s, out = ctl.step(s, inp(v=3.0, pilot=999.0, valid={"PILOT_BRAKE": False}))
    assert out["ABS_STATUS"]["FltPilot"] == 1 and p_kg(out) == 50.0


def test_ema_fault_reported_and_status_invalid_flagged():
    ctl = ctl_for()
    s = ctl.init()
    s, out = ctl.step(s, inp(ema_flt=1))
    assert out["ABS_STATUS"]["FltEmaReported"] == 1
    s, out = ctl.step(s, inp(valid={"EMA_STATUS": False}))
    assert out["ABS_STATUS"]["FltEmaStatus"] == 1


EMA_FAULTS = [({"valid": {"EMA_STATUS": False}}, "FltEmaStatus")] + \
    [({"ema": {bit: 1}}, "FltEmaReported") for bit in ("FltOverCurrent", "FltOverPressure", "FltCmdTimeout", "FltMotorFb")]
EMA_REC_N = 25          # logic.ema_recovery_ms = 50 ms at 2 ms


@pytest.mark.parametrize("variant", ["blf", "pid"])
@pytest.mark.parametrize("fault,flag", EMA_FAULTS)
def test_ema_fault_falls_back_to_pilot_and_recovers_after_50ms(variant, fault, flag):
    ctl = ctl_for(variant)
    assert ctl._ema_rec_n == EMA_REC_N
    s, out = run(ctl, 30, v=40.0, pilot=300.0)
    for _ in range(5):
        s, out = ctl.step(s, inp(v=40.0, slip=0.3, pilot=300.0))
    assert out["ABS_STATUS"]["Mode"] == ANTISKID and p_kg(out) < 300.0      # modulating (slip above lambda_max)
    # detection: the first sample that sees the fault (0 ms after the ABS receives it)
    for _ in range(10):
        s, out = ctl.step(s, inp(v=40.0, slip=0.3, pilot=300.0, **fault))
        st_ = out["ABS_STATUS"]
        assert st_["Mode"] == FAILSAFE_PILOT and st_[flag] == 1 and p_kg(out) == 300.0   # unmodulated pilot
    # recovery: inputs good again -> flags clear at once, FAILSAFE_PILOT held for 50 ms (25 samples)
    for k in range(EMA_REC_N):
        s, out = ctl.step(s, inp(v=40.0, slip=0.0, pilot=300.0))
        assert out["ABS_STATUS"]["FltEmaStatus"] == 0 and out["ABS_STATUS"]["FltEmaReported"] == 0
        if k < EMA_REC_N - 1:
            assert out["ABS_STATUS"]["Mode"] == FAILSAFE_PILOT and p_kg(out) == 300.0
    assert out["ABS_STATUS"]["Mode"] == ANTISKID          # 25th good sample = 50 ms


def test_ema_recovery_restarts_on_a_glitch_and_follows_the_calibration():
    ctl = ctl_for(logic={"ema_recovery_ms": 10})          # 5 samples
    s, _ = run(ctl, 30, v=40.0)
    s, out = ctl.step(s, inp(v=40.0, ema={"FltOverCurrent": 1}))
    assert out["ABS_STATUS"]["Mode"] == FAILSAFE_PILOT
    modes = []
    for k in range(12):
        bad = k == 3                                      # a single bad sample inside the recovery window
        s, out = ctl.step(s, inp(v=40.0, valid={"EMA_STATUS": not bad}))
        modes.append(out["ABS_STATUS"]["Mode"])
    assert modes[:8] == [FAILSAFE_PILOT] * 8 and modes[8] == ANTISKID   # 5 good samples after the glitch


def test_ema_fault_with_wheel_speed_lost_stays_failsafe():
    ctl = ctl_for()
    s, _ = run(ctl, 30, v=40.0)
    s, out = ctl.step(s, inp(v=40.0, pilot=90.0, valid={"EMA_STATUS": False, "WHEEL_SPEED": False}))
    assert out["ABS_STATUS"]["Mode"] == FAILSAFE_PILOT and p_kg(out) == 90.0
    assert out["ABS_STATUS"]["FltEmaStatus"] == 1 and out["ABS_STATUS"]["FltWheelSpeed"] == 1


def test_ema_fault_while_disabled_stays_off():
    ctl = ctl_for(logic={"enabled": False})
    s, out = run(ctl, 3, v=60.0, pilot=88.0, ema={"FltOverPressure": 1})
    assert out["ABS_STATUS"]["Mode"] == OFF and p_kg(out) == 88.0 and out["ABS_STATUS"]["FltEmaReported"] == 1


def test_disabled_is_off_passthrough():
    ctl = ctl_for(logic={"enabled": False})
    s, out = run(ctl, 3, v=60.0, wow=0, pilot=88.0)
    assert out["ABS_STATUS"]["Mode"] == OFF and p_kg(out) == 88.0


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(["blf", "pid"]), st.sampled_from(["dry", "icy"]),
       st.lists(st.tuples(st.floats(0, 80), st.floats(-0.2, 1.0), st.integers(0, 1), st.floats(0, 500)), min_size=1, max_size=60))
def test_never_above_pilot_demand(variant, runway, seq):
    ctl = ctl_for(variant, runway)
    s = ctl.init()
    for v, slip, wow, pilot in seq:
        i = inp(v=v, slip=slip, wow=wow, pilot=pilot)
        s, out = ctl.step(s, i)
        assert out["PRESSURE_CMD"]["PressureCmd"] <= i["PILOT_BRAKE"]["PilotDemand"]


@pytest.mark.parametrize("runway,lam_star", [("dry", 0.161), ("icy", 0.054)])
def test_time_varying_reference_starts_at_slip_and_is_smooth(runway, lam_star):
    ctl = ctl_for(runway=runway)
    s = ctl.init()
    refs = []
    for k in range(1000):
        s, out = ctl.step(s, inp(v=50.0, slip=0.01))
        if out["ABS_STATUS"]["Mode"] == ANTISKID:
            refs.append(out["ABS_STATUS"]["SlipRef"] / 65536)
    assert abs(refs[0] - 0.01) < 0.002                       # z1(0) = 0 < q_b
    assert abs(refs[-1] - lam_star) < 1e-4
    dt = 0.002
    d1 = [(b - a) / dt for a, b in zip(refs, refs[1:])]
    d2 = [(b - a) / dt for a, b in zip(d1, d1[1:])]
    wn = load_calibration("abs")["blf"]["ref_wn_rad_s"]
    assert max(d1) <= (lam_star - 0.01) * wn / math.e * 1.05 + 0.01   # bounded first derivative
    assert min(d1) >= -0.01                                            # no overshoot
    assert max(abs(x) for x in d2) <= (lam_star - 0.01) * wn * wn * 1.1 + 5.0


@pytest.mark.parametrize("runway", ["dry", "icy"])
def test_blf_pressure_falls_as_slip_approaches_lambda_max(runway):
    cal = load_calibration("abs", overrides={"runway": runway})
    rw = cal["runways"][runway]
    ctl = make_abs(cal)
    s, _ = run(ctl, 15, v=40.0, slip=0.0)                     # touchdown confirmed, wheels spun up
    for _ in range(1000):                                      # reference settled at lambda*
        s, _ = ctl.step(s, inp(v=40.0, slip=rw["lambda_ref"]))
    ps = []
    for frac in (-0.5, 0.0, 0.5, 0.9):
        lam = rw["lambda_ref"] + frac * (rw["lambda_max"] - rw["lambda_ref"])
        st_copy = type(s)()
        for a in type(s).__slots__:
            setattr(st_copy, a, getattr(s, a))
        _, out = ctl.step(st_copy, inp(v=40.0, slip=lam, pilot=2000.0))
        ps.append(p_kg(out))
    assert ps[0] > ps[1] > 0 and ps[1] >= ps[2] >= ps[3] and ps[1] > ps[3]
    assert ps[3] < ps[1] * 0.8


def test_blf_command_is_model_balance_at_zero_error():
    """At z1 = 0 and a settled reference, p* of Eq 17 is the pressure balancing the on-board model (-f1)."""
    from design_models.abs import AbsDesign
    cal = load_calibration("abs")
    ctl = make_abs(cal)
    s, out = run(ctl, 15, v=30.0, slip=0.0, pilot=2000.0)
    for _ in range(1000):
        s, out = ctl.step(s, inp(v=30.0, slip=0.161, pilot=2000.0))
    assert out["ABS_STATUS"]["Mode"] == ANTISKID
    d = AbsDesign(cal)
    w = 30.0 * (1 - 0.161) / R
    lam_meas = out["ABS_STATUS"]["Slip"] / 65536
    expect = d.f1_pressure(d.init(), lam_meas, 30.0, w) - (lam_meas - 0.161) / (0.039**2 - (lam_meas - 0.161) ** 2)
    assert abs(p_kg(out) - expect) < 0.5


@pytest.mark.parametrize("variant", ["blf", "pid"])
def test_power_up_without_speeds_keeps_the_brakes_off(variant):
    """At start the wheel and aircraft speeds may not have arrived yet (in the air, before the first frames):
    no pressure during logic.power_up_ms = 500 ms, and none after it either while weight on wheels is unknown
    and no wheel has spun up (touchdown protection holds in every mode)."""
    ctl = ctl_for(variant)
    s = ctl.init()
    modes, pressures = [], []
    for _ in range(600):                                   # 1.2 s at 2 ms
        s, out = ctl.step(s, inp(v=70.0, wow=0, pilot=150.0, valid={"WHEEL_SPEED": False, "AIRCRAFT_SPEED": False}))
        modes.append(out["ABS_STATUS"]["Mode"])
        pressures.append(p_kg(out))
    assert set(modes) == {TOUCHDOWN_WAIT} and max(pressures) == 0
    assert out["ABS_STATUS"]["FltWheelSpeed"] == 1 and out["ABS_STATUS"]["FltAircraftSpeed"] == 1


def test_power_up_on_the_ground_without_wheel_speed_brakes_after_the_touchdown_time_out():
    ctl = ctl_for()
    n_td = ctl._td_n                                       # touchdown_timeout_ms at 2 ms
    s = ctl.init()
    pressures = []
    for _ in range(n_td + 20):
        s, out = ctl.step(s, inp(v=0.0, wow=1, pilot=150.0, valid={"WHEEL_SPEED": False}))
        pressures.append(p_kg(out))
    first = pressures.index(150.0)
    assert max(pressures[:first]) == 0 and out["ABS_STATUS"]["Mode"] == FAILSAFE_PILOT
    assert first == ctl._wow_n + n_td - 2                  # WOW confirmed, then the time-out (0-based sample)


def test_power_up_ends_once_the_speeds_were_heard():
    ctl = ctl_for()
    s, _ = run(ctl, 15, v=40.0, wow=1)                     # on the ground, wheels turning: power-up is over
    s, out = ctl.step(s, inp(v=40.0, wow=1, pilot=150.0, valid={"WHEEL_SPEED": False}))
    assert out["ABS_STATUS"]["Mode"] == FAILSAFE_PILOT and p_kg(out) == 150.0


# ----------------------------------------------------------------------------- touchdown protection, every mode
AIR_LOSSES = [({"valid": {"WHEEL_SPEED": False}}, "FltWheelSpeed"),
              ({"valid": {"AIRCRAFT_SPEED": False}}, "FltAircraftSpeed"),
              ({"valid": {"EMA_STATUS": False}}, "FltEmaStatus"),
              ({"ema": {"FltCmdTimeout": 1}}, "FltEmaReported"),
              ({"ema": {"FltOverCurrent": 1}}, "FltEmaReported")]


@pytest.mark.parametrize("variant", ["blf", "pid"])
@pytest.mark.parametrize("fault,flag", AIR_LOSSES)
def test_no_pressure_in_the_air_whatever_input_is_lost(variant, fault, flag):
    """The issue-10 case: a failure in the air used to put the full pedal on the wheels (FAILSAFE_PILOT)."""
    ctl = ctl_for(variant)
    s, _ = run(ctl, 50, v=70.0, wow=0, pilot=150.0)         # airborne, all inputs valid
    for _ in range(1000):                                   # 2 s of the failure, still airborne
        s, out = ctl.step(s, inp(v=70.0, wow=0, pilot=150.0, **fault))
        assert p_kg(out) == 0 and out["ABS_STATUS"]["Mode"] == TOUCHDOWN_WAIT and out["ABS_STATUS"][flag] == 1
    for _ in range(15):                                     # input back: still no pressure in the air
        s, out = ctl.step(s, inp(v=70.0, wow=0, pilot=150.0))
        assert p_kg(out) == 0
    for _ in range(15):                                     # touchdown, wheels spinning: slip control
        s, out = ctl.step(s, inp(v=55.0, wow=1, pilot=150.0))
    assert out["ABS_STATUS"]["Mode"] == ANTISKID


@pytest.mark.parametrize("fault", [{"valid": {"EMA_STATUS": False}}, {"ema": {"FltMotorFb": 1}}])
def test_ema_failure_through_touchdown_releases_the_pilot_once_the_wheels_spun_up(fault):
    ctl = ctl_for()
    s, _ = run(ctl, 5, v=60.0, wow=0, pilot=150.0)          # power-up over (every input heard once)
    for _ in range(50):
        s, out = ctl.step(s, inp(v=60.0, wow=0, pilot=150.0, **fault))
        assert p_kg(out) == 0
    modes = []
    for k in range(30):                                     # touchdown on wheels at rest, spinning up after 10 ms
        s, out = ctl.step(s, inp(v=55.0, wow=1, slip=1.0 if k < 5 else 0.05, pilot=150.0, **fault))
        modes.append(out["ABS_STATUS"]["Mode"])
        if modes[-1] != FAILSAFE_PILOT:
            assert p_kg(out) == 0
    n = modes.index(FAILSAFE_PILOT)
    assert n == ctl._wow_n - 1 and p_kg(out) == 150.0       # WOW confirmed and spun up: unmodulated pilot


def test_wheel_speed_lost_through_touchdown_waits_for_the_touchdown_time_out():
    ctl = ctl_for()
    s, _ = run(ctl, 50, v=60.0, wow=0, pilot=150.0, valid={"WHEEL_SPEED": False})
    pressures = []
    for _ in range(ctl._wow_n + ctl._td_n + 10):
        s, out = ctl.step(s, inp(v=55.0, wow=1, pilot=150.0, valid={"WHEEL_SPEED": False}))
        pressures.append(p_kg(out))
    first = pressures.index(150.0)
    assert max(pressures[:first]) == 0 and first == ctl._wow_n + ctl._td_n - 2
    assert out["ABS_STATUS"]["Mode"] == FAILSAFE_PILOT
    assert ctl._td_n == 4000                                # touchdown_timeout_ms = 8 s (docs/firmware.md)


def test_wheel_speed_lost_after_spin_up_keeps_pilot_braking():
    """Spin-up seen before the loss: the protection is not re-armed (only a valid WOW = 0 re-arms it)."""
    ctl = ctl_for()
    s, _ = run(ctl, 20, v=50.0, wow=1)
    s, out = ctl.step(s, inp(v=50.0, pilot=99.0, valid={"WHEEL_SPEED": False}))
    assert out["ABS_STATUS"]["Mode"] == FAILSAFE_PILOT and p_kg(out) == 99.0
    s, out = ctl.step(s, inp(v=50.0, wow=0, pilot=99.0, valid={"WHEEL_SPEED": False}))   # bounce
    assert out["ABS_STATUS"]["Mode"] == TOUCHDOWN_WAIT and p_kg(out) == 0


def test_aircraft_speed_lost_on_the_ground_holds_the_ground_state():
    ctl = ctl_for()
    s, _ = run(ctl, 20, v=50.0, wow=1)
    for _ in range(500):
        s, out = ctl.step(s, inp(v=50.0, wow=0, pilot=120.0, valid={"AIRCRAFT_SPEED": False}))
        assert out["ABS_STATUS"]["Mode"] == FAILSAFE_PILOT and p_kg(out) == 120.0


def test_both_speeds_lost_hold_the_ground_state_from_before_the_loss():
    both = {"WHEEL_SPEED": False, "AIRCRAFT_SPEED": False}
    ctl = ctl_for()
    s, _ = run(ctl, 20, v=50.0, wow=1)                      # on the ground, spun up
    s, out = ctl.step(s, inp(v=50.0, pilot=110.0, valid=both))
    assert out["ABS_STATUS"]["Mode"] == FAILSAFE_PILOT and p_kg(out) == 110.0
    s, _ = run(ctl, 20, v=60.0, wow=0)                      # in the air: nothing to lift the protection
    for k in range(100):                                    # a wheel spin-up no one can see
        s, out = ctl.step(s, inp(v=60.0, slip=1.0 - 0.01 * k, pilot=110.0, valid=both))
        assert out["ABS_STATUS"]["Mode"] == TOUCHDOWN_WAIT and p_kg(out) == 0


def test_aircraft_speed_lost_in_the_air_brakes_only_after_a_wheel_spin_up():
    """WOW unknown: a rise of the slower wheel by logic.spinup_rise_mps (5 m/s) is the touchdown. Wheels
    already turning in the air (the paper's pre-spun wheels) never rise, so the brakes stay off."""
    ctl = ctl_for()
    lost = {"AIRCRAFT_SPEED": False}
    s, _ = run(ctl, 50, v=60.0, wow=0, pilot=150.0)
    for k in range(1000):                                   # coasting wheels spin down slowly: no pressure
        s, out = ctl.step(s, inp(v=60.0 - 0.002 * k, wow=0, pilot=150.0, valid=lost))
        assert p_kg(out) == 0 and out["ABS_STATUS"]["Mode"] == TOUCHDOWN_WAIT
    ctl2 = ctl_for()
    s, _ = run(ctl2, 50, v=60.0, slip=1.0, wow=0, pilot=150.0)   # wheels at rest in the air (a real aircraft)
    pressures = []
    for w_mps in [0.0] * 10 + [2.0, 4.0, 4.9, 5.2, 8.0, 20.0]:  # runway spins the wheels up
        s, out = ctl2.step(s, inp(v=60.0, slip=1 - w_mps / 60.0, wow=0, pilot=150.0, valid=lost))
        pressures.append(p_kg(out))
    assert pressures[:13] == [0.0] * 13 and pressures[13:] == [150.0] * 3
    assert out["ABS_STATUS"]["Mode"] == FAILSAFE_PILOT


def test_anti_skid_off_has_no_touchdown_protection():
    """logic.enabled = false is the anti-skid switched off: pilot braking, no protection (practice)."""
    ctl = ctl_for(logic={"enabled": False})
    s, out = run(ctl, 3, v=70.0, wow=0, pilot=60.0, valid={"EMA_STATUS": False})
    assert out["ABS_STATUS"]["Mode"] == OFF and p_kg(out) == 60.0


# ----------------------------------------------------------------------------- slip targets, barrier schedule
def test_slip_targets_set_in_a_step_move_the_reference_and_the_barrier():
    """The one input of the slip law's targets (for an online friction-peak estimator, issue 11)."""
    ctl = ctl_for(runway="dry")
    s, _ = run(ctl, 15, v=40.0)
    ctl.set_slip_targets(s, round(0.12 * 2**28), round(0.15 * 2**28))
    for _ in range(1500):
        s, out = ctl.step(s, inp(v=40.0, slip=0.12))
    assert abs(out["ABS_STATUS"]["SlipRef"] / 65536 - 0.12) < 1e-4
    assert abs(s.qb2 / 2**32 - 0.03 ** 2) < 1e-9 and abs(s.dmin / 2**32 - 0.05 * 0.03 ** 2) < 1e-9
    assert all(isinstance(getattr(s, a), int) for a in ("lam_star", "qb2", "dmin"))


def _blf_pressure(ctl, v, z1_frac, lam_star=0.161, qb=0.039):
    s, _ = run(ctl, 15, v=v, slip=0.0)
    for _ in range(1500):
        s, _ = ctl.step(s, inp(v=v, slip=lam_star))
    lam = lam_star + z1_frac * qb
    st_copy = type(s)()
    for a in type(s).__slots__:
        setattr(st_copy, a, getattr(s, a))
    _, out = ctl.step(st_copy, inp(v=v, slip=lam, pilot=4000.0))
    return p_kg(out), lam - s.lam_r / 2**28


@pytest.mark.parametrize("v", [8.0, 15.0, 29.0, 45.0])
def test_barrier_term_is_scheduled_with_speed_below_v_sched(v):
    """p_paper - p_scheduled = (1 - min(1, Vx/30)) z1/(q_b^2 - z1^2): only the barrier term changes."""
    sched, paper = ctl_for(), ctl_for(blf={"barrier_v_sched_mps": 0.0, "barrier_rate_max_rad_s": 0.0})
    assert sched.speed_scheduled and not paper.speed_scheduled
    p_s, z1 = _blf_pressure(sched, v, 0.5)
    p_p, _ = _blf_pressure(paper, v, 0.5)
    barrier = z1 / (0.039 ** 2 - z1 ** 2)
    assert abs((p_s - p_p) - (1 - min(1.0, v / 30.0)) * barrier) < 0.2


@pytest.mark.parametrize("v", [8.0, 29.0, 45.0, 72.0])
def test_barrier_loop_gain_is_capped_on_a_narrow_barrier(v):
    """Icy (q_b = 0.016): the barrier term's loop gain k_b r / (Vx I_w q_b^2) is held at barrier_rate_max_rad_s
    (32 rad/s) at every speed, where the speed schedule alone leaves 187 rad/s below 30 m/s; on dry (q_b =
    0.039) the cap is above the schedule (31.6 rad/s at 30 m/s) and changes nothing (previous test)."""
    capped = ctl_for(runway="icy", blf={"barrier_v_sched_mps": 0.0})
    paper = ctl_for(runway="icy", blf={"barrier_v_sched_mps": 0.0, "barrier_rate_max_rad_s": 0.0})
    assert capped.speed_scheduled and not paper.speed_scheduled
    p_c, z1 = _blf_pressure(capped, v, -0.5, lam_star=0.054, qb=0.016)   # below: p > 0 in both
    p_p, _ = _blf_pressure(paper, v, -0.5, lam_star=0.054, qb=0.016)
    barrier = z1 / (0.016 ** 2 - z1 ** 2)
    factor = v * 0.016 ** 2 * 0.3 * load_calibration("abs")["blf"]["barrier_rate_max_rad_s"] / (2.4 * 0.18)
    assert factor < 1
    # 4 %: the wheel-speed LSB is 3.5e-4 of slip at 8 m/s, and the barrier's slope at z1 = -q_b/2 is 8700 kg
    assert abs((p_c - p_p) - (1 - factor) * barrier) < 0.04 * abs(barrier)
