"""Campaign files: validation on load (file, field, fix named), sweeps, criteria safety, slugs."""
from __future__ import annotations

import textwrap

import pytest

from tools.campaign import criteria as crit
from tools.campaign.spec import CampaignError, load_campaign, parse_campaign, slug
from tools.cli import main


def write(tmp_path, text, name="c.toml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


GOOD = """
    [campaign]
    name = "t"
    [defaults]
    duration = 1.0
    mil = true
    criteria = ["max_slip < lambda_max"]
    [[scenario]]
    id = "dry"
    runway = "dry"
    [[scenario]]
    id = "icy-heavy"
    runway = "icy"
    plant = { m = 700.0 }
"""


def test_good_file_loads(tmp_path):
    camp = load_campaign(write(tmp_path, GOOD))
    assert [s.id for s in camp.scenarios] == ["dry", "icy-heavy"]
    icy = camp.scenarios[1].values
    assert icy["plant"] == {"m": 700.0} and icy["duration"] == 1.0 and icy["abs"] == "blf"


@pytest.mark.parametrize("bad, names", [
    ("runwya = \"dry\"", ["scenario[0] 'dry'", "'runwya'", "did you mean 'runway'"]),
    ("speed = \"fast\"", ["scenario[0] 'dry'", "'speed'", "wrong type", "number"]),
    ("runway = \"wet_asfalt\"", ["'runway'", "unknown runway 'wet_asfalt'", "wet_asphalt"]),
    ("runway = \"dry,400:snowy\"", ["'runway'", "unknown runway 'snowy'", "snow"]),
    ("abs = \"blf2\"", ["'abs'", "use one of blf, pid"]),
    ("mil = 1", ["'mil'", "true/false"]),
    ("duration = -1.0", ["'duration'", "out of range"]),
    ("plant = { mass = 700 }", ["'plant'", "mass"]),
    ("criteria = [\"max_slp < lambda_max\"]", ["criteria[0]", "'max_slp'", "did you mean 'max_slip'"]),
    ("criteria = [\"__import__('os').system('true')\"]", ["criteria[0]", "not allowed"]),
    ("abs_calibration = { blf = { k1 = -5.0 } }", ["calibration", "blf.k1"]),
])
def test_bad_field_is_refused_naming_file_field_and_fix(tmp_path, bad, names):
    p = write(tmp_path, f"""
        [[scenario]]
        id = "dry"
        {bad}
    """)
    with pytest.raises(CampaignError) as exc:
        load_campaign(p)
    msg = str(exc.value)
    assert str(p) in msg
    for n in names:
        assert n in msg, msg


def test_cli_refuses_bad_file_before_running(tmp_path, capsys):
    p = write(tmp_path, """
        [defaults]
        mil = true
        [[scenario]]
        id = "a"
        runway = "icy"
        [[scenario]]
        id = "b"
        speeed = 50
    """)
    out = tmp_path / "out"
    assert main(["campaign", str(p), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(p) in err and "'speeed'" in err and "did you mean 'speed'" in err
    assert not out.exists()     # nothing ran


def test_top_level_typos(tmp_path):
    with pytest.raises(CampaignError, match=r"unknown field 'scenarios'.*did you mean 'scenario'"):
        load_campaign(write(tmp_path, "[[scenarios]]\nid = 'x'\n[campaign]\nname='x'\n"))
    with pytest.raises(CampaignError, match="two brackets"):
        load_campaign(write(tmp_path, "[scenario]\nid = 'x'\n"))
    with pytest.raises(CampaignError, match="used twice"):
        load_campaign(write(tmp_path, "[[scenario]]\nid = 'x'\n[[scenario]]\nid = 'x'\n"))
    with pytest.raises(CampaignError, match="not valid TOML"):
        load_campaign(write(tmp_path, "[[scenario]\n"))
    with pytest.raises(CampaignError, match="does not exist"):
        load_campaign(tmp_path / "nope.toml")


def test_single_scenario_file(tmp_path):
    camp = load_campaign(write(tmp_path, "runway = 'icy'\nspeed = 40.0\n", name="icy40.toml"))
    assert camp.scenarios[0].id == "icy40" and camp.scenarios[0].values["speed"] == 40.0


def test_grid_and_monte_carlo_sweeps(tmp_path):
    p = write(tmp_path, """
        [defaults]
        duration = 1.0
        [[sweep]]
        id = "g"
        speed = 50.0
        grid = { runway = ["dry", "icy"], "plant.m" = [600.0, 700.0] }
        [[sweep]]
        id = "mc"
        runway = [[0, "dry"], [300, "icy"]]
        [sweep.monte_carlo]
        n = 5
        seed = 7
        dispersions = { "plant.m" = { dist = "normal", mean = 650.0, std = 20.0 }, speed = { dist = "uniform", low = 40.0, high = 60.0 }, abs = { dist = "choice", values = ["blf", "pid"] } }
    """)
    camp = load_campaign(p)
    ids = [s.id for s in camp.scenarios]
    assert ids[:4] == ["g/runway=dry,plant.m=600", "g/runway=dry,plant.m=700",
                       "g/runway=icy,plant.m=600", "g/runway=icy,plant.m=700"]
    assert camp.scenarios[1].values["plant"] == {"m": 700.0} and camp.scenarios[1].values["speed"] == 50.0
    mc = camp.scenarios[4:]
    assert [s.id for s in mc] == [f"mc/mc={j:03d}" for j in range(5)]
    assert all(40 <= s.values["speed"] <= 60 and s.values["abs"] in ("blf", "pid") for s in mc)
    assert len({s.values["plant"]["m"] for s in mc}) == 5
    assert mc[0].values["runway"] == [[0, "dry"], [300, "icy"]]
    again = load_campaign(p)      # draws are reproducible
    assert [s.values for s in again.scenarios] == [s.values for s in camp.scenarios]


def test_bad_sweeps(tmp_path):
    with pytest.raises(CampaignError, match=r"cannot sweep 'sped'.*did you mean 'speed'"):
        load_campaign(write(tmp_path, "[[sweep]]\nid='s'\ngrid = { sped = [1.0] }\n"))
    with pytest.raises(CampaignError, match="dist = one of uniform, normal, choice"):
        load_campaign(write(tmp_path, "[[sweep]]\nid='s'\nmonte_carlo = { n = 2, dispersions = { speed = { dist = 'gauss' } } }\n"))
    with pytest.raises(CampaignError, match=r"sweep\[0\] 's' point 's/runway=dryy': field 'runway': unknown runway 'dryy'"):
        load_campaign(write(tmp_path, "[[sweep]]\nid='s'\ngrid = { runway = ['dry', 'dryy'] }\n"))


def test_seeds_replicate(tmp_path):
    camp = load_campaign(write(tmp_path, "[[scenario]]\nid='a'\nseeds=[1, 2]\n"))
    assert [(s.id, s.values["seed"]) for s in camp.scenarios] == [("a/seed=1", 1), ("a/seed=2", 2)]


def test_slug_is_stable_and_distinct():
    assert slug("abs/runway=dry,abs=blf") == slug("abs/runway=dry,abs=blf")
    assert slug("A/b") != slug("a/b")
    assert "/" not in slug("x/y") and len(slug("z" * 300)) < 80


def test_criteria_safe_evaluation():
    env = {"max_slip": 0.05, "lambda_max": 0.07, "stop_distance_m": None}
    assert crit.evaluate("max_slip < lambda_max", env)
    assert crit.evaluate("not (max_slip >= lambda_max) and 0 < max_slip * 2 <= 0.1", env)
    assert crit.evaluate("abs(max_slip - 0.06) < 0.02 or max(1, 2) == 3", env)
    with pytest.raises(crit.MissingMetric):
        crit.evaluate("stop_distance_m < 1000", env)
    for bad in ("max_slip.__class__", "open('x')", "[1][0]", "'a' < 'b'", "lambda: 1", "x if y else z",
                "max_slip < 1; 1", "__import__('os')"):
        with pytest.raises(crit.CriterionError):
            crit.parse(bad)


def test_parse_campaign_from_dict():
    camp = parse_campaign({"scenario": [{"id": "x", "mode": "ema-bench", "signal": "triangle", "low": 20.0,
                                         "high": 100.0, "ema": "pftsmc"}]})
    assert camp.scenarios[0].values["signal"] == "triangle"
    with pytest.raises(CampaignError, match="'high' = 10.0 must be above 'low'"):
        parse_campaign({"scenario": [{"id": "x", "mode": "ema-bench", "low": 20.0, "high": 10.0}]})


def test_shipped_campaign_files_are_valid():
    from pathlib import Path

    files = sorted((Path(__file__).resolve().parents[1] / "campaigns").glob("*.toml"))
    assert files
    for f in files:
        assert load_campaign(f).scenarios, f


FAULTY = """
    [[scenario]]
    id = "lost"
    duration = 1.0
    faults = [{ type = "drop", message = "WHEEL_SPEED", start = 0.5, end = 0.8 }]
    criteria = ["frames_lost == 0", "detection_latency_ms <= 10", "rejected_mac >= 0", "fault_max_slip < lambda_max"]
"""


def test_faults_field_loads_and_reaches_the_run_config(tmp_path):
    from tools.campaign.worker import build_run_config

    camp = load_campaign(write(tmp_path, FAULTY))
    sc = camp.scenarios[0]
    assert sc.values["faults"][0]["message"] == "WHEEL_SPEED"
    assert parse_campaign({"scenario": [{"id": "x"}]}).scenarios[0].values["faults"] == []
    sc.values["seed"] = 7
    cfg, start_server = build_run_config(sc, tmp_path / "run")
    assert start_server and cfg.seed == 7
    assert cfg.faults == [{"type": "drop", "message": "WHEEL_SPEED", "start": 0.5, "end": 0.8, "probability": 1.0}]


@pytest.mark.parametrize("bad, names", [
    ('faults = [{ type = "explode" }]', ["scenario[0] 'x'", "field 'faults'[0]", "'explode'", "use one of"]),
    ('faults = [{ type = "drop", message = "NOPE" }]', ["field 'faults'[0]", "message = 'NOPE'", "WHEEL_SPEED"]),
    ('faults = [{ type = "drop", message = "WHEEL_SPEED", probabilty = 0.5 }]', ["unknown field", "probability"]),
    ('faults = { type = "drop" }', ["'faults'", "wrong type", "list"]),
    ('mil = true\nfaults = [{ type = "kill", node = "ema", start = 1.0 }]', ["field 'faults'", "mil = false"]),
])
def test_bad_faults_are_refused_naming_file_scenario_field_and_fix(tmp_path, bad, names):
    p = write(tmp_path, '[[scenario]]\nid = "x"\n' + bad + "\n")
    with pytest.raises(CampaignError) as exc:
        load_campaign(p)
    msg = str(exc.value)
    assert str(p) in msg
    for n in names:
        assert n in msg, msg


def test_fault_campaign_is_a_campaign_with_frames_lost_checked_everywhere():
    from pathlib import Path

    camp = load_campaign(Path(__file__).resolve().parents[1] / "campaigns" / "faults.toml")
    assert len(camp.scenarios) >= 16
    from tools.faults import INTRUDER_TYPES

    for sc in camp.scenarios:
        # every row checks the ECUs' fault memories; a row without faults drives the UDS server (its tester)
        assert sc.values["fault_memory"] is not None, sc.id
        if not sc.values["faults"]:
            assert sc.values["diag"] and not sc.values["mil"], sc.id
            continue
        intruder = all(f["type"] in INTRUDER_TYPES for f in sc.values["faults"])
        # the intruder rows in one process (their counts repeat on every run); every other row as processes
        assert sc.values["mil"] == intruder, sc.id
        assert "frames_lost == 0" in sc.values["criteria"], sc.id


def test_ema_calibration_base_selects_the_paper_gains_and_sweeps():
    """ema_calibration = { base = "paper" } starts from calibration/ema-paper.toml; the base sweeps like any
    dotted calibration key, overrides still apply on top, and an unknown base is refused naming the choices."""
    from tools.campaign.spec import ema_calibration
    camp = parse_campaign({"sweep": [{"id": "cal", "grid": {"ema_calibration.base": ["default", "paper"]}}],
                           "defaults": {"mode": "ema-bench", "ema": "pftsmc"}})
    k2 = {sc.id: ema_calibration(sc.values)["pftsmc"]["k2"] for sc in camp.scenarios}
    assert sorted(k2.values()) == [10.0, 200.0]
    over = parse_campaign({"scenario": [{"id": "x", "mode": "ema-bench", "ema": "pftsmc",
                                         "ema_calibration": {"base": "paper", "pftsmc": {"k2": 50.0}}}]})
    cal = ema_calibration(over.scenarios[0].values)
    assert cal["pftsmc"]["k2"] == 50.0 and cal["pftsmc"]["tau1"] == 6.0 and "base" not in cal
    with pytest.raises(CampaignError, match="'default', 'paper'"):
        parse_campaign({"scenario": [{"id": "x", "mode": "ema-bench", "ema_calibration": {"base": "tuned"}}]})
