"""The fleet (issue 20): per-wheel differences in the plant, the ideal stop they allow, the select-high slip of the
ABS, space-filling designs, the qualification report, and the ABS's runway when it is told none."""
from __future__ import annotations

import base64
import html.parser
import json
import textwrap
from pathlib import Path

import pytest

from firmware import signal_formats as sf
from firmware.abs import ANTISKID, make_abs
from plant_sim import Plant, load_config
from plant_sim.ideal import ideal_stop, ideal_stop_numeric
from tools.closedloop import encode, load_calibration, simulate

PNG = b"\x89PNG\r\n\x1a\n"


# ----------------------------------------------------------------------------- plant
def test_per_wheel_radius_and_tachometer_bias_show_in_truth_and_sensors():
    """Wheel 2 with a 3 % larger tyre turns 3 % slower at the same peripheral speed (free rolling: slip 0 on both);
    its tachometer reading 1 % high shows in the sensor, not in the truth."""
    cfg = load_config(overrides={"wheels": {"2": {"r": 0.18 * 1.03, "omega_bias": 0.01}}})
    p = Plant(cfg, v0=30.0)
    assert p.omega[1] == pytest.approx(p.omega[0] / 1.03) and p.slip == pytest.approx([0.0, 0.0], abs=1e-12)
    om = p.read_sensors()[0]
    assert om[1] == pytest.approx(p.omega[1] * 1.01, abs=2 ** -6) and om[0] == pytest.approx(p.omega[0], abs=2 ** -6)


def test_tachometer_noise_is_relative_and_seeded():
    cfg = load_config(overrides={"wheels": {"1": {"omega_noise": 0.01}}})
    a, b = Plant(cfg, v0=40.0, seed=3), Plant(cfg, v0=40.0, seed=3)
    reads = []
    for _ in range(400):
        a.step(1e-3)
        b.step(1e-3)
        reads.append(a.read_sensors()[0])
        assert reads[-1] == b.read_sensors()[0]
    rel = [w1 / (a.v_x / 0.18) - 1 for w1, _ in reads[-300:]]
    sd = (sum(x * x for x in rel) / len(rel)) ** 0.5
    assert 0.007 < sd < 0.013 and all(w2 == pytest.approx(a.omega[1], abs=0.05) for _, w2 in reads[-1:])


def test_runway_scales_move_the_peak_and_its_bound():
    cfg = load_config(runway="dry,300:icy", overrides={"runway": {"mu_star_scale": 1.1, "lambda_star_scale": 0.8}})
    dry, icy = cfg.runway.segments
    assert (dry.lambda_star, dry.mu_star) == (pytest.approx(0.161 * 0.8, rel=1e-3), pytest.approx(0.746 * 1.1, rel=1e-3))
    assert (dry.lambda_max, icy.lambda_max) == (pytest.approx(0.16), pytest.approx(0.056))
    again = load_config(runway="icy", overrides={"runway": {"lambda_star_scale": 0.8}})    # a named runway keeps them
    assert again.runway.segments[0].lambda_max == pytest.approx(0.056)


def test_ideal_with_split_mu_and_unequal_tyres_is_what_one_brake_pressure_allows():
    """One EMA brakes both wheels: the weaker wheel (mu x 0.8) at its peak, the other at the same brake torque."""
    split = load_config(overrides={"wheels": {"2": {"mu_scale": 0.8}}})
    assert ideal_stop(split, 40.0)[1] == pytest.approx(ideal_stop_numeric(split, 40.0)[1], rel=1e-3)
    base = ideal_stop(load_config(), 40.0)[1]
    both_weak = ideal_stop(load_config(overrides={"wheels": {"1": {"mu_scale": 0.8}, "2": {"mu_scale": 0.8}}}), 40.0)[1]
    assert base < ideal_stop(split, 40.0)[1] == pytest.approx(both_weak, rel=1e-9)
    tyres = load_config(overrides={"wheels": {"2": {"r": 0.18 * 1.03}}})
    assert ideal_stop(tyres, 40.0)[1] > base


# ----------------------------------------------------------------------------- select-high slip
def _inputs(v, w1, w2, p_kg=30.0):
    return {"WHEEL_SPEED": {"Omega1": encode(w1, sf.WHEEL_SPEED_OMEGA1), "Omega2": encode(w2, sf.WHEEL_SPEED_OMEGA2)},
            "AIRCRAFT_SPEED": {"Vx": encode(v, sf.AIRCRAFT_SPEED_VX), "WeightOnWheels": 1},
            "PILOT_BRAKE": {"PilotDemand": encode(150.0, sf.PILOT_BRAKE_PILOT_DEMAND)},
            "EMA_STATUS": {"PressureFb": encode(p_kg, sf.EMA_STATUS_PRESSURE_FB), "MotorCurrent": 0,
                           "FltCmdTimeout": 0, "FltMotorFb": 0, "FltOverCurrent": 0, "FltOverPressure": 0},
            "valid": {"WHEEL_SPEED": True, "AIRCRAFT_SPEED": True, "PILOT_BRAKE": True, "EMA_STATUS": True}}


@pytest.mark.parametrize("runway", ["icy", "auto"])
@pytest.mark.parametrize("slower", [1, 2])
def test_the_slip_the_abs_controls_is_the_slower_wheels(runway, slower):
    """Select-high: of two wheels at slips 0.02 and 0.06 the ABS reports and controls 0.06, whichever wheel it is."""
    ctl = make_abs(load_calibration("abs", overrides={"runway": runway}))
    st = ctl.init()
    v = 20.0
    fast, slow = v * (1 - 0.02) / 0.18, v * (1 - 0.06) / 0.18
    w1, w2 = (slow, fast) if slower == 1 else (fast, slow)
    for _ in range(40):                                     # free rolling first (the auto ABS learns its wheels)
        st, out = ctl.step(st, _inputs(v, v / 0.18, v / 0.18, 0.0))
    st.mode, st.gnd, st.wow_cnt = ANTISKID, 1, 100
    for _ in range(10):
        st, out = ctl.step(st, _inputs(v, w1, w2))
    assert out["ABS_STATUS"]["Slip"] / 2 ** sf.ABS_STATUS_SLIP[2] == pytest.approx(0.06, abs=2e-3)


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="known limit (docs/firmware.md, fleet): the weak wheel sits at 0.064-0.074 "
                   "between 6 and 30 m/s and reaches 0.115 at 4.2 m/s; the BLF's f1 assumes the nominal mu on both")
def test_split_mu_keeps_the_weaker_wheel_under_the_bound():
    """Icy, wheel 2 on a strip with 70 % of the grip: the ABS holds the wheel that slips more under lambda_max (a
    select-low ABS lets that wheel run past its peak while the other is held, issue 20's mutant)."""
    r = simulate("icy", 30.0, plant_overrides={"wheels": {"2": {"mu_scale": 0.7}}}, pilot=lambda t: 150.0)
    assert r.metrics["max_slip_active"] < 0.07
    assert max(r.trace["slip2"][k] for k in range(len(r.trace["t"])) if r.trace["v_x"][k] > 4.0) < 0.07


# ----------------------------------------------------------------------------- rolling-radius learning
LEARN = {"runway": "auto", "logic": {"radius_learn_ms": 40}}


def _roll(ctl, st, v, w1, w2, n, p_kg=0.0, wow=1):
    for _ in range(n):
        inputs = _inputs(v, w1, w2, p_kg)
        inputs["AIRCRAFT_SPEED"]["WeightOnWheels"] = wow
        st, out = ctl.step(st, inputs)
    return st, out


def test_free_rolling_before_the_brake_learns_each_wheels_effective_radius():
    """Wheel 1 a tyre 3 % larger, wheel 2 a tachometer reading 1 % high: each wheel's radius in use is the one that
    makes its free-rolling peripheral speed the aircraft's, and the slip the ABS reads once it brakes is the truth's
    (here 0.05 on both wheels) instead of 0.05 +- 0.03."""
    ctl = make_abs(load_calibration("abs", overrides=LEARN))
    st = ctl.init()
    v, r1, r2 = 40.0, 0.18 * 1.03, 0.18
    st, out = _roll(ctl, st, v, v / r1, 1.01 * v / r2, 30)
    assert out["ABS_STATUS"]["Mode"] == ANTISKID and st.rl == -1            # learned, then closed at the brake
    assert st.r1 / 2 ** 24 == pytest.approx(r1, rel=2e-4) and st.r2 / 2 ** 24 == pytest.approx(r2 / 1.01, rel=2e-4)
    st, out = _roll(ctl, st, v, v * 0.95 / r1, 1.01 * v * 0.95 / r2, 5, p_kg=30.0)
    assert out["ABS_STATUS"]["Slip"] / 2 ** sf.ABS_STATUS_SLIP[2] == pytest.approx(0.05, abs=1e-3)


@pytest.mark.parametrize("case", ["off", "in the air", "braked", "slipping"])
def test_nothing_is_learned_from_a_wheel_that_does_not_roll_freely(case):
    """Off by default; a start in the air (its wheels spin up at touchdown); pressure fed back; a wheel 8 % slower
    than the aircraft (beyond the 6 % tolerance): the nominal radius stays on both wheels."""
    ctl = make_abs(load_calibration("abs", overrides={"runway": "auto"} if case == "off" else LEARN))
    st = ctl.init()
    v = 40.0
    w1, w2 = v / (0.18 * 1.03), v / 0.18
    if case == "in the air":
        st, _ = _roll(ctl, st, v, w1, w2, 3, wow=0)
    elif case == "slipping":
        w2 = 0.92 * v / 0.18
    st, _ = _roll(ctl, st, v, w1, w2, 30, p_kg=5.0 if case == "braked" else 0.0)
    assert st.r1 == st.r2 == ctl._r24 and st.rl == -1


@pytest.mark.slow
def test_a_learned_radius_keeps_the_slip_on_ice_under_its_bound():
    """Icy from 40 m/s, both tyres 3 % smaller than the on-board model's: with the nominal radius the ABS reads
    3 % less slip than there is and the wheels run past lambda_max 0.07; with the radius learned from the
    free-rolling samples before the brake it holds them under it (docs/firmware.md, "Rolling radius")."""
    small = {"wheels": {"1": {"r": 0.18 * 0.97}, "2": {"r": 0.18 * 0.97}}}
    results = {}
    for learn in (False, True):
        abs_cal = {"runway": "icy", **({"logic": {"radius_learn_ms": 40}} if learn else {})}
        r = simulate("icy", 40.0, plant_overrides=small, abs_overrides=abs_cal, pilot=lambda t: 150.0)
        results[learn] = r.metrics["max_slip_active"]
    assert results[False] > 0.07 > results[True], results


# ----------------------------------------------------------------------------- designs and the report
DESIGN = """
    [campaign]
    name = "design"
    [defaults]
    mil = true
    record = "light"
    duration = 0.3
    criteria = ["deadline_misses == 0", "max_slip_all_speeds < 0.5"]
    [[sweep]]
    id = "d"
    [sweep.design]
    method = "lhs"
    n = 4
    seed = 5
    [sweep.design.factors]
    speed = { set = { speed = [30.0, 50.0] } }
    cg = { set = { "plant.a" = [1.89, 2.31], "plant.b" = [1.81, 1.39] } }
    surface = { choice = { runway = ["dry", "icy"] } }
    split = { share = 0.5, set = { "plant.wheels.2.mu_scale" = [0.7, 1.0] } }
    jump = { jump = { share = 1.0, to = ["dry", "icy"], at = [0.2, 0.6] } }
"""


def test_a_design_is_space_filling_reproducible_and_recorded(tmp_path):
    from tools.campaign.spec import load_campaign

    path = tmp_path / "d.toml"
    path.write_text(textwrap.dedent(DESIGN))
    a, b = load_campaign(path), load_campaign(path)
    assert [s.values for s in a.scenarios] == [s.values for s in b.scenarios]
    speeds = sorted(s.values["speed"] for s in a.scenarios)
    assert all(30 + 5 * k <= x < 30 + 5 * (k + 1) for k, x in enumerate(speeds))     # one point per stratum
    for s in a.scenarios:
        v, d = s.values, s.values["design"]
        assert v["plant"]["a"] + v["plant"]["b"] == pytest.approx(3.7) and d["plant.a"] == v["plant"]["a"]
        first, rest = v["runway"].split(",")
        assert rest.split(":")[1] != first and d["jump.to"] == rest.split(":")[1]


class _Images(html.parser.HTMLParser):
    def __init__(self):
        super().__init__()
        self.src: list[str] = []

    def handle_starttag(self, tag, attrs):
        if tag == "img":
            self.src.append(dict(attrs)["src"])


@pytest.mark.hil
def test_report_html_references_only_png_images_that_exist(tmp_path):
    from tools.campaign.runner import run_campaign
    from tools.campaign.spec import load_campaign

    path = tmp_path / "d.toml"
    path.write_text(textwrap.dedent(DESIGN))
    summary = run_campaign(load_campaign(path), tmp_path / "out", workers=2, progress=False)
    assert summary["counts"]["error"] == 0
    page = (tmp_path / "out" / "report.html").read_text()
    parser = _Images()
    parser.feed(page)
    assert any("sensitivity-speed" in s for s in parser.src) and any("sensitivity-wheels-2-mu_scale" in s
                                                                     for s in parser.src)
    for src in parser.src:
        if src.startswith("data:image/png;base64,"):
            data = base64.b64decode(src.split(",", 1)[1])
        else:
            file = tmp_path / "out" / src
            assert file.is_file(), src
            data = file.read_bytes()
        assert data.startswith(PNG), src
    assert "Pass rate" in page and "worst runs" in page


# ----------------------------------------------------------------------------- the ABS's runway when told none
def test_a_runway_of_several_surfaces_makes_the_abs_estimate_it():
    from tools.nodes.build import abs_runway, abs_runway_line
    from tools.scenario import RunConfig

    cal = load_calibration("abs")
    assert abs_runway(RunConfig(runway="dry"), cal) == "dry"
    assert abs_runway(RunConfig(runway="dry,300:icy"), cal) == "auto"
    assert abs_runway(RunConfig(runway="dry,300:icy", abs_runway="dry"), cal) == "dry"
    assert "auto" in abs_runway_line(RunConfig(runway="dry,300:icy")) and "2 surfaces" in abs_runway_line(
        RunConfig(runway="dry,300:icy"))
    assert abs_runway_line(RunConfig(runway="icy")) == "ABS runway icy (known)"


def test_run_line_says_which_runway_the_abs_used(abs_hil, tmp_path):
    proc = abs_hil("run", "--runway", "dry,100:icy", "--speed", "30", "--duration", "0.2", "--mil", "--out",
                   tmp_path / "r", "-q")
    assert proc.returncode == 0, proc.stderr
    assert "ABS runway auto (estimated online" in proc.stdout
    assert json.loads((tmp_path / "r" / "summary.json").read_text())["abs_runway"].startswith("ABS runway auto")


def test_a_heavier_wheel_spins_down_slower_in_the_air():
    """Airborne (72 m/s, lift above the weight: no load), only the axle friction acts: d omega/dt = -B_w omega / I_w,
    so log(omega(t)/omega(0)) is inversely proportional to each wheel's own inertia."""
    cfg = load_config(overrides={"wheels": {"1": {"I_w": 0.24}, "2": {"I_w": 0.36}}})
    p = Plant(cfg, v0=72.0)
    w0 = list(p.omega)
    for _ in range(500):
        p.step(1e-3)
    assert p.n_b == 0.0
    import math

    decay = [math.log(w / w_0) for w, w_0 in zip(p.omega, w0)]
    assert decay[0] / decay[1] == pytest.approx(0.36 / 0.24, rel=1e-3)
    assert decay[0] == pytest.approx(-cfg.B_w / 0.24 * 0.5, rel=1e-3)


# ----------------------------------------------------------------------------- the fleet's own design
FLEET = Path(__file__).resolve().parents[1] / "campaigns"
RANGES = {"speed": (30.0, 72.0), "plant.m": (487.5, 812.5), "plant.a": (1.89, 2.31), "plant.h": (1.2, 1.8),
          "plant.C_L": (0.561, 0.759), "plant.k_T": (0.27, 0.33), "plant.B_v": (0.018, 0.022),
          "plant.runway.mu_star_scale": (0.8, 1.2), "plant.runway.lambda_star_scale": (0.8, 1.2),
          **{f"plant.wheels.{k}.{f}": lim for k in (1, 2) for f, lim in
             (("r", (0.1746, 0.1854)), ("I_w", (0.24, 0.36)), ("omega_bias", (-0.01, 0.01)),
              ("omega_noise", (0.0, 0.0033)))}}


@pytest.fixture(scope="module")
def fleet():
    from tools.campaign.spec import load_campaign

    return load_campaign(FLEET / "fleet.toml")


def test_the_fleet_is_500_space_filling_landings_over_the_issues_ranges(fleet):
    sc = fleet.scenarios
    assert len(sc) >= 500
    n = len(sc)
    for key, (lo, hi) in RANGES.items():
        xs = sorted(s.values["design"][key] for s in sc)
        assert lo <= xs[0] and xs[-1] <= hi, key
        # Latin hypercube: every one of the n equal strata of each factor holds one point (the k-th smallest value
        # is in stratum k, give or take the 6 significant digits a value is stored with at a stratum's edge)
        assert all(abs((x - lo) / (hi - lo) * n - (k + 0.5)) <= 0.55 for k, x in enumerate(xs)), key
    for s in sc:
        v = s.values
        assert v["plant"]["a"] + v["plant"]["b"] == pytest.approx(3.7)             # the CG moves, the wheelbase stays
        assert v["plant"]["k_emf"] / v["plant"]["k_T"] == pytest.approx(0.5 / 0.3, rel=1e-4)   # one motor constant
        assert v["abs_calibration"]["runway"] == "auto"
    surfaces = [s.values["runway"].split(",")[0] for s in sc]
    assert {x: surfaces.count(x) for x in set(surfaces)} == pytest.approx({"dry": n / 3, "wet": n / 3, "icy": n / 3},
                                                                           abs=1)
    jumps = [tuple(s.values["runway"].replace(":", ",").split(",")[::2]) for s in sc if "," in s.values["runway"]]
    assert len(jumps) == pytest.approx(0.3 * n, abs=2)
    assert ("dry", "icy") in jumps and ("icy", "dry") in jumps                 # both directions
    split = [s for s in sc if any(s.values["plant"].get("wheels", {}).get(k, {}).get("mu_scale", 1.0) != 1.0
                                  for k in ("1", "2", 1, 2))]
    assert 0.1 * n <= len(split) <= 0.25 * n


def test_the_nominal_fleet_is_the_same_design_with_the_abs_told_the_surface(fleet):
    from tools.campaign.spec import abs_calibration, load_campaign

    nominal = load_campaign(FLEET / "fleet-nominal.toml")
    assert [s.id for s in nominal.scenarios] == [s.id for s in fleet.scenarios]
    for a, b in zip(fleet.scenarios[::25], nominal.scenarios[::25]):
        for key in ("speed", "runway", "plant", "seed", "criteria"):
            assert a.values[key] == b.values[key], (a.id, key)
        first = b.values["runway"].split(",")[0]
        cal = abs_calibration(b.values)
        assert cal["runway"] == first and first in cal["runways"]      # the nominal table, not the dispersed one
        assert abs_calibration(a.values)["runway"] == "auto"


def test_a_criterions_margin_is_its_distance_to_failing():
    from tools.campaign.criteria import margin

    assert margin("max_slip <= lambda_max", {"max_slip": 0.06, "lambda_max": 0.07}) == pytest.approx((0.01, 1 / 7))
    assert margin("max_slip <= lambda_max", {"max_slip": 0.08, "lambda_max": 0.07})[0] == pytest.approx(-0.01)
    assert margin("wheel_lock_time_s == 0", {"wheel_lock_time_s": 0.0}) == (0.0, None)
    assert margin("wheel_lock_time_s == 0", {"wheel_lock_time_s": 0.2})[0] == pytest.approx(-0.2)
    # a conjunction: its smaller relative margin
    assert margin("a <= 2 and b >= 1", {"a": 1.9, "b": 3.0}) == pytest.approx((0.1, 0.05))
