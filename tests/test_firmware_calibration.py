"""Calibration files load and validate; bad values are rejected in one sentence naming the key."""
from pathlib import Path

import pytest

from firmware.abs import make_abs
from firmware.calibration import CalibrationError
from firmware.ema import make_ema
from tools.closedloop import load_calibration


@pytest.mark.parametrize("variant", ["blf", "pid"])
@pytest.mark.parametrize("runway", ["dry", "icy"])
def test_abs_calibration_loads(variant, runway):
    ctl = make_abs(load_calibration("abs", overrides={"variant": variant, "runway": runway}))
    assert ctl.variant == variant and ctl.runway == runway and ctl.period_us == 2000


PAPER_EMA = Path(__file__).resolve().parents[1] / "calibration" / "ema-paper.toml"


@pytest.mark.parametrize("path", [None, PAPER_EMA], ids=["default", "paper"])
@pytest.mark.parametrize("variant", ["pftsmc-fuzzy", "pftsmc", "pid", "pid-discrete"])
def test_ema_calibration_loads(variant, path):
    ctl = make_ema(load_calibration("ema", path, overrides={"variant": variant}))
    assert ctl.variant == variant and ctl.period_us == 1000


def test_paper_ema_calibration_has_the_published_gains():
    """Section 4: alpha = beta = 2, l = 3, n0/m0 = 3/5, k2* = 10, tau1* = 6, tau2 = 18, n/m = 5/7; Eq 38's two
    stages. The default differs from it only in the gains tuned for this plant (docs/firmware.md)."""
    paper, default = load_calibration("ema", PAPER_EMA), load_calibration("ema")
    assert paper["pftsmc"] == {"alpha": 2.0, "beta": 2.0, "l": 3, "n0": 3, "m0": 5, "k2": 10.0, "tau1": 6.0,
                               "tau2": 18.0, "n": 5, "m": 7, "z2_eps_kg": 0.05}
    eq38 = {"kp_rise": 18.0, "ki_rise": 0.2, "kd_rise": 0.5, "kp_fall": 12.0, "ki_fall": 0.13, "kd_fall": 0.2}
    assert paper["pid"] == eq38 and default["pid"] == eq38
    assert {k: paper["pid_discrete"][k] for k in eq38} == eq38
    differs = {(t, k) for t in paper if isinstance(paper[t], dict) for k in paper[t] if paper[t][k] != default[t].get(k)}
    assert differs == {("pftsmc", "k2"), ("fuzzy", "z2_range_kg"), ("fuzzy", "dz2_range_kg_s"), ("fuzzy", "dk2_min"),
                       ("fuzzy", "dk2_max")} | {("pid_discrete", k) for k in eq38}


@pytest.mark.parametrize("over,key", [
    ({"variant": "lqr"}, "variant"),
    ({"runway": "mud"}, "runway"),
    ({"blf": {"k1": -1.0}}, "blf.k1"),
    ({"blf": {"k1": "sixty"}}, "blf.k1"),
    ({"vehicle": {"kb_nm_per_kg": 0.0}}, "vehicle.kb_nm_per_kg"),
    ({"runways": {"dry": {"lambda_max": 0.15}}}, "runways.dry.lambda_max"),
    ({"period_us": 2000.5}, "period_us"),
    ({"logic": {"enabled": 1}}, "logic.enabled"),
])
def test_abs_bad_values_name_the_key(over, key):
    with pytest.raises(CalibrationError) as ei:
        make_abs(load_calibration("abs", overrides=over))
    msg = str(ei.value)
    assert f"'{key}'" in msg and "\n" not in msg


def test_abs_missing_key():
    cal = load_calibration("abs")
    del cal["blf"]["k1"]
    with pytest.raises(CalibrationError, match="'blf.k1' is missing"):
        make_abs(cal)


@pytest.mark.parametrize("over,key", [
    ({"variant": "smc"}, "variant"),
    ({"pftsmc": {"n0": 4}}, "pftsmc.n0/m0"),
    ({"pftsmc": {"m": 3}}, "pftsmc.n/m"),
    ({"pftsmc": {"tau2": -18.0}}, "pftsmc.tau2"),
    ({"limits": {"current_max_a": 40.0}}, "limits.current_max_a"),
    ({"differentiator": {"kind": "filter", "wn_rad_s": 1e6}}, "differentiator.wn_rad_s"),
    ({"differentiator": {"wo_rad_s": 1e6}}, "differentiator.wo_rad_s"),
    ({"differentiator": {"order": 5}}, "differentiator.order"),
    ({"differentiator": {"kind": "levant"}}, "differentiator.kind"),
    ({"fuzzy": {"dk2_min": 0.0}}, "fuzzy.dk2_min"),
    ({"fuzzy": {"dtau1_max": 0.5}}, "fuzzy.dtau1_max"),
    ({"fuzzy": {"rules": ["BB"]}}, "fuzzy.rules"),
    ({"pftsmc": {"alpha": 200.0}}, "pftsmc.alpha"),
    ({"pid_discrete": {"d_filter_hz": 0.0}, "variant": "pid-discrete"}, "pid_discrete.d_filter_hz"),
    ({"pid_discrete": {"kd_ref_weight": 2.0}, "variant": "pid-discrete"}, "pid_discrete.kd_ref_weight"),
    ({"fuzzy": {"z2_range_kg": 0.0}}, "fuzzy.z2_range_kg"),
    ({"pid": {"kp_rise": -18.0}, "variant": "pid"}, "pid.kp_rise"),
])
def test_ema_bad_values_name_the_key(over, key):
    with pytest.raises(CalibrationError) as ei:
        make_ema(load_calibration("ema", overrides=over))
    msg = str(ei.value)
    assert f"'{key}'" in msg and "\n" not in msg


def test_calibration_error_is_a_cli_user_error():
    from tools.cli import user_error_types
    assert CalibrationError in user_error_types()
