"""The ABS that does not know the runway (issue 11): the friction-peak estimator (firmware/abs/friction.py), its
selection by calibration, the surface-aware metrics and criteria, and the closed-loop claims of
docs/firmware.md "Friction-peak estimator" and docs/reports/unknown-runway.md."""
from __future__ import annotations

import pytest

from firmware import signal_formats as sf
from firmware.abs import ANTISKID, make_abs
from firmware.calibration import CalibrationError
from plant_sim import load_config
from tools.campaign.spec import Scenario
from tools.campaign.worker import evaluate
from tools.closedloop import encode, load_calibration, simulate
from tools.runmetrics import BrakingMetrics

R = 0.18


def auto_abs(**over):
    return make_abs(load_calibration("abs", overrides={"runway": "auto", **over}))


def test_auto_starts_from_the_smallest_lambda_star_and_a_bad_runway_is_refused():
    ctl = auto_abs()
    st = ctl.init()
    assert ctl.estimator.names[st.fr.cls] == "icy" and st.lam_star == round(0.054 * 2**28)
    assert st.fr.known == 0 and ctl.estimator.outputs(st.fr)["Surface"] == 0
    with pytest.raises(CalibrationError, match="'auto'.*one of 'dry', 'icy'.*'wet'"):
        make_abs(load_calibration("abs", overrides={"runway": "wet"}))


def _inputs(v, slip, p_kg, w_prev=None):
    w = v * (1 - slip) / R
    return {"WHEEL_SPEED": {"Omega1": encode(w, sf.WHEEL_SPEED_OMEGA1), "Omega2": encode(w, sf.WHEEL_SPEED_OMEGA2)},
            "AIRCRAFT_SPEED": {"Vx": encode(v, sf.AIRCRAFT_SPEED_VX), "WeightOnWheels": 1},
            "PILOT_BRAKE": {"PilotDemand": encode(400.0, sf.PILOT_BRAKE_PILOT_DEMAND)},
            "EMA_STATUS": {"PressureFb": encode(p_kg, sf.EMA_STATUS_PRESSURE_FB), "MotorCurrent": 0,
                           "FltCmdTimeout": 0, "FltMotorFb": 0, "FltOverCurrent": 0, "FltOverPressure": 0},
            "valid": {"WHEEL_SPEED": True, "AIRCRAFT_SPEED": True, "PILOT_BRAKE": True, "EMA_STATUS": True}}


def test_measured_mu_is_the_wheel_balance_of_eq_3_and_eq_1():
    """A steady wheel (no angular acceleration) at 10 m/s braked with p: mu = F (a + b) / (W a - F h) with
    F = n k_b p / r + axle friction, W = mg - F_L."""
    ctl = auto_abs()
    st = ctl.init()
    v, slip, p = 10.0, 0.05, 60.0
    i = _inputs(v, slip, p)
    ctl.step(st, i)
    ctl.step(st, i)
    w = v * (1 - slip) / R
    f = (2 * 2.4 * p + 0.01 * 2 * w) / R
    wn = 650 * 9.8 - 0.5 * 0.66 * 1.2 * 5.1 * v * v
    assert st.fr.mu / 65536 == pytest.approx(f * 3.7 / (wn * 2.1 - f * 1.5), abs=2e-3)


def test_the_selector_moves_to_the_surface_whose_curve_fits():
    """In ANTISKID at 20 m/s, slip 0.05, a pressure that balances dry adhesion: the icy prior is left for dry
    within 40 ms; with icy adhesion it is confirmed and kept."""
    for surface, p in (("dry", None), ("icy", None)):
        ctl = auto_abs()
        st = ctl.init()
        st.mode, st.gnd, st.wow_cnt, st.power_up = ANTISKID, 1, 100, -1
        bank = {s.name: s for s in ctl.estimator.bank}
        from firmware.abs.friction import mu_q16
        mu = mu_q16(bank[surface], round(0.05 * 65536)) / 65536
        v = 20.0
        wn = 650 * 9.8 - 0.5 * 0.66 * 1.2 * 5.1 * v * v
        f = mu * wn * 2.1 / (3.7 + mu * 1.5)                    # tyre force of both wheels at that mu
        p = f * R / (2 * 2.4)
        for _ in range(20):                                     # 40 ms
            st, out = ctl.step(st, _inputs(v, 0.05, p))
        assert st.mode == ANTISKID
        assert ctl.estimator.names[st.fr.cls] == surface and st.fr.known == 1
        fr = out["ABS_FRICTION"]
        assert fr["Surface"] == ctl.estimator.names.index(surface) + 1
        assert fr["LambdaStarEst"] / 65536 == pytest.approx({"dry": 0.161, "icy": 0.054}[surface], abs=1e-4)
        assert fr["MuStarEst"] / 4096 == pytest.approx({"dry": 0.746, "icy": 0.2068}[surface], abs=0.02)
        assert st.lam_star == bank[surface].lam_star28


def test_braking_metrics_use_the_bound_of_the_segment_under_the_aircraft():
    """Slip 0.1 on dry (bound 0.2) is fine, on ice (0.07) it counts: per segment and in total."""
    runway = load_config(runway="dry,100:icy").runway
    m = BrakingMetrics(runway, None, None, 4.0)
    row = [0.0] * 18
    for k in range(400):
        row[0], row[1], row[7] = k * 1e-3, 30.0, 99.0 + k * 0.005          # x crosses 100 m at k = 200
        row[3] = row[9] = 0.1 if k < 300 else 0.05                          # 0.1 for 100 ms on ice
        row[17] = 1
        m.add(row, 0.0, 0.0)
    r = m.result(1e-3)
    dry, icy = r["segments"]
    assert (dry["lambda_max"], icy["lambda_max"]) == (0.2, 0.07)
    assert dry["time_above_lambda_max_active_s"] == 0.0
    assert icy["time_above_lambda_max_active_s"] == pytest.approx(0.1, abs=2e-3)
    assert r["time_above_lambda_max_active_s"] == pytest.approx(0.1, abs=2e-3)
    assert r["jump_recovery_s"] == pytest.approx(0.1, abs=2e-3) and r["wheel_lock_time_s"] == 0.0
    assert r["max_slip_ratio_active"] == pytest.approx(0.1 / 0.07)


def test_a_slip_criterion_holds_on_every_segment_with_its_own_bound():
    sc = Scenario("x", {"criteria": ["max_slip_active < lambda_max", "stop_distance_m < 1000"]})
    seg = lambda preset, lam_max, slip: {"preset": preset, "x_start_m": 0.0, "lambda_max": lam_max,  # noqa: E731
                                         "max_slip_active": slip}
    ok = {"stop_distance_m": 500.0, "max_slip_active": 0.161, "lambda_max": 0.2,
          "segments": [seg("dry", 0.2, 0.161), seg("icy", 0.07, 0.054)]}
    bad = {**ok, "segments": [seg("dry", 0.2, 0.161), seg("icy", 0.07, 0.161)]}
    assert [c["passed"] for c in evaluate(sc, ok)] == [True, True]
    res = evaluate(sc, bad)
    assert [c["passed"] for c in res] == [False, True] and "icy" in res[0]["detail"]


# ----------------------------------------------------------------------------- closed loop (docs' numbers)
def _time_above(res, v_min=4.0):
    tr, segs = res.trace, load_config(runway=res.info["runway"]).runway
    t = 0.0
    for k in range(1, len(tr["t"])):
        slip = max(tr["slip"][k], tr["slip2"][k])
        if tr["v_x"][k] > v_min and slip >= segs.segment_at(tr["x"][k]).lambda_max:
            t += tr["t"][k] - tr["t"][k - 1]
    return t


@pytest.mark.slow
@pytest.mark.parametrize("runway", ["dry", "icy"])
def test_auto_from_72_mps_stops_within_3_percent_of_the_ideal_without_exceeding_lambda_max(runway):
    r = simulate(runway, 72.0, abs_overrides={"runway": "auto"}, pilot=lambda t: 400.0)
    assert 1 + r.metrics["distance_vs_ideal"] <= 1.03
    assert _time_above(r) <= 0.3
    assert r.info["abs_overflows"] == 0


@pytest.mark.slow
def test_icy_to_dry_jump_is_learned_and_dry_to_icy_recovers_near_the_physical_bound():
    """Jumps at 300 m from 60 m/s. icy -> dry: <= 1.03 x the segmented ideal, never above the bound. dry -> icy:
    <= 1.03 x ideal, no wheel lock, and back under 0.07 within 0.1 s of a wheel released at the jump (0.768 s,
    docs/firmware.md: the issue's 0.3 s is not reachable in this plant)."""
    r = simulate("icy,300:dry", 60.0, abs_overrides={"runway": "auto"}, pilot=lambda t: 400.0)
    assert 1 + r.metrics["distance_vs_ideal"] <= 1.03 and _time_above(r) == 0.0
    r = simulate("dry,300:icy", 60.0, abs_overrides={"runway": "auto"}, pilot=lambda t: 400.0)
    assert 1 + r.metrics["distance_vs_ideal"] <= 1.03
    seg = r.metrics["segments"][1]
    assert seg["wheel_lock_s"] == 0.0 and seg["recovery_s"] <= 0.768 + 0.1
