"""The two ABS calibrations (docs/firmware.md "Calibrations"): calibration/abs.toml (speed-scheduled laws) and
calibration/abs-paper.toml (the paper's unscheduled laws), selectable from `abs-hil run` and from a campaign,
and the in-process measurements the firmware doc's table claims (slip bounds, stop distance)."""
from __future__ import annotations

import pytest

from firmware.abs import make_abs
from tools.abs_table import calibration, slip_metrics
from tools.campaign.spec import CampaignError, abs_calibration, parse_campaign
from tools.closedloop import load_calibration
from tools.datafiles import folder

PAPER = "calibration/abs-paper.toml"


def test_paper_calibration_is_the_default_but_the_schedules():
    """Only the paper-specified laws differ: unscheduled barrier (Eq 17, k1 = 60) and a fixed-gain PID."""
    default, paper = calibration("default"), calibration("paper")
    assert paper["blf"]["k1"] == 60.0 and paper["blf"]["barrier_v_sched_mps"] == 0.0
    assert paper["pid"]["v_sched_mps"] == 0.0 and default["blf"]["barrier_v_sched_mps"] > 0
    for section in ("vehicle", "runways", "logic"):
        assert paper[section] == default[section], section
    for variant in ("blf", "pid"):
        assert make_abs({**default, "variant": variant}).speed_scheduled
        assert not make_abs({**paper, "variant": variant}).speed_scheduled


def test_campaign_selects_the_paper_calibration_file_and_merges_overrides():
    camp = parse_campaign({"scenario": [
        {"id": "paper", "abs_calibration_file": PAPER, "abs_calibration": {"blf": {"k1": 61.0}}},
        {"id": "default"}]})
    paper, default = (abs_calibration(sc.values) for sc in camp.scenarios)
    assert paper["blf"]["barrier_v_sched_mps"] == 0.0 and paper["blf"]["k1"] == 61.0
    assert default["blf"]["barrier_v_sched_mps"] == load_calibration("abs")["blf"]["barrier_v_sched_mps"]
    assert not make_abs(paper).speed_scheduled and make_abs(default).speed_scheduled


def test_campaign_refuses_a_missing_calibration_file_naming_the_field():
    with pytest.raises(CampaignError, match="abs_calibration_file.*no such file"):
        parse_campaign({"scenario": [{"id": "x", "abs_calibration_file": "calibration/nope.toml"}]})


def _max_slip_above(run_dir, v_min):
    from tools.campaign.metrics import read_columns

    p = read_columns(run_dir / "plant.csv", ["v_x", "slip", "slip2"])
    return max(max(a, b) for a, b, v in zip(p["slip"], p["slip2"], p["v_x"]) if v > v_min)


@pytest.mark.slow
def test_run_option_selects_the_paper_law(tmp_path, abs_hil):
    """`abs-hil run --abs-calibration calibration/abs-paper.toml`: on ice from 12 m/s the unscheduled barrier
    limit-cycles above lambda_max (0.07) below 10 m/s; the default's scheduled law does not."""
    slips = {}
    for name, path in (("default", folder("calibration") / "abs.toml"), ("paper", folder("calibration") / "abs-paper.toml")):
        out = tmp_path / name
        r = abs_hil("run", "--mil", "--runway", "icy", "--speed", "12", "--abs-calibration", path, "--out", out,
                    timeout=300)
        assert r.returncode == 0, r.stdout + r.stderr
        slips[name] = _max_slip_above(out, 4.0)
    assert slips["default"] < 0.07 < slips["paper"]


# ----------------------------------------------------------------------------- the firmware doc's claims
@pytest.mark.slow
@pytest.mark.parametrize("v0", [30.0, 50.0, 72.0])
@pytest.mark.parametrize("runway,bound", [("dry", 0.2), ("icy", 0.07)])
def test_default_blf_keeps_slip_under_lambda_max_over_the_whole_range(runway, bound, v0):
    r = slip_metrics(runway, v0, "blf", calibration("default"))
    assert r["max_slip_4"] <= bound and r["t_above_max_4"] == 0.0
    assert r["dist_ratio"] <= 1.02
    assert r["overflows"] == 0


@pytest.mark.slow
@pytest.mark.parametrize("runway", ["dry", "icy"])
def test_default_pid_keeps_slip_under_lambda_max(runway):
    r = slip_metrics(runway, 72.0, "pid", calibration("default"))
    assert r["t_above_max_4"] == 0.0


@pytest.mark.slow
def test_paper_blf_exceeds_lambda_max_on_ice_below_10mps_only():
    """Why the default schedules the barrier: the paper's law holds lambda_max above 10 m/s, not below."""
    r = slip_metrics("icy", 50.0, "blf", calibration("paper"))
    assert r["max_slip_10"] < 0.07 < r["max_slip_4"] and r["t_above_max_4"] > 0.3
