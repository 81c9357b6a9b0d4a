"""`abs-hil paper`: the §4 campaign, four figures laid out like the paper's, table.md; docs show them."""
from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from tools.campaign.paper import paper_campaign_data
from tools.campaign.spec import parse_campaign
from tools.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_paper_campaign_is_the_papers_section_4():
    camp = parse_campaign(paper_campaign_data(), "paper")
    v = {s.id: s.values for s in camp.scenarios}
    assert sorted(v) == ["fig10/pid", "fig10/pid-paper-calibration", "fig10/proposed",
                         "fig10/proposed-paper-calibration", "fig11/pid", "fig11/pid-paper-calibration",
                         "fig11/proposed", "fig11/proposed-paper-calibration",
                         "fig8/pid", "fig8/pid-discrete", "fig8/pid-discrete-paper-gains", "fig8/proposed",
                         "fig8/proposed-paper-gains", "fig9/fuzzy", "fig9/fuzzy-paper-gains", "fig9/fuzzy-switching",
                         "fig9/no-fuzzy", "fig9/no-fuzzy-paper-gains", "fig9/no-fuzzy-switching"]
    assert (v["fig8/pid"]["signal"], v["fig8/pid"]["freq"], v["fig8/pid"]["low"], v["fig8/pid"]["high"]) == ("sine", 2.0, 70.0, 150.0)
    assert (v["fig8/pid"]["ema"], v["fig8/proposed"]["ema"]) == ("pid", "pftsmc-fuzzy")
    assert (v["fig9/fuzzy"]["signal"], v["fig9/fuzzy"]["low"], v["fig9/fuzzy"]["high"]) == ("triangle", 20.0, 100.0)
    assert (v["fig9/no-fuzzy"]["ema"], v["fig9/fuzzy"]["ema"]) == ("pftsmc", "pftsmc-fuzzy")
    # the EMA claims rest on the paper's gains: each is also run with calibration/ema-paper.toml
    from tools.campaign.spec import abs_calibration, ema_calibration
    for sid in v:
        paper = sid.endswith("-paper-gains")
        assert (v[sid]["ema_calibration"].get("base") == "paper") == paper
        if sid.startswith(("fig8", "fig9")):
            ema = ema_calibration(v[sid])
            assert ema["pftsmc"]["k2"] == (10.0 if paper else 200.0)
            # where the switching term matters: it dominates k2 s2 and the corrector may double it
            assert (ema["pftsmc"]["tau2"], ema["fuzzy"]["dtau1_max"]) == (
                (1500.0, 3000.0) if sid.endswith("-switching") else (18.0, 24.0))
    for fig, runway in (("fig10", "dry"), ("fig11", "icy")):
        for sfx in ("", "-paper-calibration"):
            pid, pro = v[f"{fig}/pid{sfx}"], v[f"{fig}/proposed{sfx}"]
            assert pid["runway"] == pro["runway"] == runway and pid["speed"] == pro["speed"] == 72.0
            assert pid["duration"] is None                                 # to standstill
            assert (pid["abs"], pro["abs"]) == ("pid", "blf")
            assert pid["mil"] is False                                      # the real multi-process bench
            assert pid["ema"] == pro["ema"] == "pftsmc-fuzzy" and pro["ema_calibration"] == {}
            # the paper's laws: Eq 17 unscheduled and a fixed-gain PID; the default schedules both
            cal = abs_calibration(pro)
            assert (cal["blf"]["barrier_v_sched_mps"], cal["pid"]["v_sched_mps"]) == ((0.0, 0.0) if sfx else (30.0, 30.0))


@pytest.mark.hil
def test_paper_quick_writes_four_figures_and_table(tmp_path, capsys):
    out = tmp_path / "paper"
    code = main(["paper", "--out", str(out), "--quick", "--mil", "--workers", "2", "--no-progress"])
    text = capsys.readouterr().out
    assert code == 0, text
    for n in (8, 9, 10, 11):
        png = out / f"fig{n}.png"
        assert png.exists() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    table = (out / "table.md").read_text()
    for heading in ("## Fig 8", "## Fig 9", "## Fig 10", "## Fig 11"):
        assert heading in table
    assert "| λmax (calibration) | 0.2 | 0.2 | 0.2 | yes |" in table
    assert "| λ* (calibration) | 0.054 | 0.054 | 0.054 | yes |" in table
    assert "Quick mode" in table
    summary = json.loads((out / "summary.json").read_text())
    assert summary["counts"]["pass"] == 13
    assert "| PID, Eq 38 gains | discrete PID, tuned | proposed, tuned |" in table and "copper loss, J" in table
    assert (out / "paper_campaign.toml").exists() and (out / "junit.xml").exists()


def test_reproduction_doc_shows_the_figures():
    doc = (ROOT / "docs" / "reproduction.md").read_text()
    imgs = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", doc)
    assert sorted(Path(i).name for i in imgs) == ["fig10.png", "fig11.png", "fig8.png", "fig9.png"]
    for i in imgs:
        assert (ROOT / "docs" / i).exists(), i
    assert re.search(r"\*\*\d+ s \([\d.]+ min\)\*\*", doc)      # the documented run time


# ----------------------------------------------------------------------------- the claims table
from tools.campaign import claims as cl  # noqa: E402


def _metrics_where_every_claim_holds() -> dict:
    """Synthetic campaign metrics: every case of every claim holds."""
    m = {}
    for fig, runway in (("fig10", "dry"), ("fig11", "icy")):
        lam = cl.PAPER[runway]["lambda_max"]
        for sfx in ("", "-paper-calibration"):
            m[f"{fig}/proposed{sfx}"] = {"max_slip_active": 0.9 * lam, "max_slip_above_10ms": 0.8 * lam,
                                         "time_above_lambda_max_active_s": 0.0, "distance_vs_ideal": 0.002,
                                         "time_vs_ideal": 0.015}
            m[f"{fig}/pid{sfx}"] = {"max_slip_active": 1.5 * lam, "max_slip_above_10ms": 1.2 * lam}
    m["fig8/pid"] = {"pressure_rms_error_kg": 1.0, "phase_lag_ms": 2.0}
    for sid in ("fig8/proposed", "fig8/proposed-paper-gains"):
        m[sid] = {"pressure_rms_error_kg": 0.5, "phase_lag_ms": -0.5}
    for sfx in ("", "-paper-gains", "-switching"):
        m[f"fig9/no-fuzzy{sfx}"] = {"chattering_p_kg": 0.02, "pressure_rms_error_kg": 1.0}
        m[f"fig9/fuzzy{sfx}"] = {"chattering_p_kg": 0.01, "pressure_rms_error_kg": 0.5}
    return m


def _verdicts(m: dict) -> dict:
    return {c["id"]: c["verdict"] for c in cl.evaluate(m)}


def test_claims_cover_the_issue_and_name_their_runs():
    from tools.campaign.spec import parse_campaign

    assert {"blf-slip-below-lambda-max-dry", "blf-slip-below-lambda-max-icy", "pid-exceeds-lambda-max-icy",
            "pftsmc-tracks-sine-better-than-pid", "fuzzy-reduces-chattering", "blf-stop-near-ideal-dry",
            "blf-stop-near-ideal-icy"} <= set(cl.REQUIRED_IDS)
    ids = {s.id for s in parse_campaign(paper_campaign_data(), "paper").scenarios}
    assert cl.runs_needed() <= ids                         # every claim is backed by runs the campaign makes
    for c in cl.evaluate({}):
        assert c["runs"] and set(c) >= {"id", "claim", "metric", "ours", "paper", "verdict"}
        assert all(o["holds"] is None and o["run_status"] == {r: "missing" for r in o["runs"]} for o in c["ours"])
        assert c["verdict"] == "does not hold"             # no run, no backing


def test_claim_verdicts_follow_the_metrics():
    m = _metrics_where_every_claim_holds()
    assert set(_verdicts(m).values()) == {"holds"}
    # the paper's BLF limit-cycles on ice, the default keeps the slip: holds with the default calibration
    m["fig11/proposed-paper-calibration"]["max_slip_active"] = 0.264
    v = _verdicts(m)
    assert v["blf-slip-below-lambda-max-icy"] == "holds with " + cl.DEFAULT_BLF
    assert v["blf-slip-below-lambda-max-dry"] == "holds"
    m["fig11/proposed"]["max_slip_active"] = 0.07              # at the limit is not below it
    assert _verdicts(m)["blf-slip-below-lambda-max-icy"] == "does not hold"
    # the PID "exceeds" at the limit, not below it
    m["fig11/pid"]["max_slip_active"], m["fig11/pid-paper-calibration"]["max_slip_active"] = 0.07, 0.0699
    assert _verdicts(m)["pid-exceeds-lambda-max-icy"] == "holds with the default calibration (speed-scheduled PID)"


def test_claim_comparisons_need_more_than_the_margin():
    m = _metrics_where_every_claim_holds()
    m["fig9/fuzzy"]["chattering_p_kg"] = 0.02 * (1 - 0.5 * cl.MARGIN)        # 0.5 %: no finding
    m["fig9/fuzzy-switching"]["chattering_p_kg"] = 0.02 * 6                   # much worse
    v = _verdicts(m)
    assert v["fuzzy-reduces-chattering"] == "holds with the paper's gains (k2 = 10)"
    m["fig9/fuzzy"]["chattering_p_kg"] = 0.02 * (1 - 2 * cl.MARGIN)
    assert _verdicts(m)["fuzzy-reduces-chattering"] == (
        "holds with the paper's gains (k2 = 10) and the default gains (k2 = 200)")
    # phase lag compares magnitudes: leading by 3 ms is not a smaller delay than lagging by 2 ms
    m["fig8/proposed"]["phase_lag_ms"], m["fig8/proposed-paper-gains"]["phase_lag_ms"] = -3.0, 1.0
    assert _verdicts(m)["pftsmc-smaller-phase-lag-than-pid"] == "holds with the paper's gains (k2 = 10)"
    m["fig8/proposed-paper-gains"]["pressure_rms_error_kg"] = 1.18
    assert _verdicts(m)["pftsmc-tracks-sine-better-than-pid"] == "holds with the default gains (k2 = 200)"


def test_stop_claim_needs_distance_and_time_and_a_stop():
    m = _metrics_where_every_claim_holds()
    m["fig10/proposed"]["time_vs_ideal"] = 1.5 * cl.STOP_TOLERANCE             # distance fine, time not
    assert _verdicts(m)["blf-stop-near-ideal-dry"] == "holds with " + cl.PAPER_BLF
    del m["fig10/proposed-paper-calibration"]["distance_vs_ideal"]            # no stop: not backed
    c = next(c for c in cl.evaluate(m, {"fig10/proposed-paper-calibration": "error"})
             if c["id"] == "blf-stop-near-ideal-dry")
    assert c["verdict"] == "does not hold"
    assert c["ours"][0]["holds"] is None and "no distance_vs_ideal" in c["ours"][0]["evidence"]
    assert c["ours"][0]["run_status"] == {"fig10/proposed-paper-calibration": "error"}


def test_verdicts_are_from_the_allowed_set_and_survive_a_round_trip():
    m = _metrics_where_every_claim_holds()
    m["fig11/proposed-paper-calibration"]["max_slip_active"] = 0.26
    m["fig9/fuzzy-switching"]["chattering_p_kg"] = 0.1
    claims = cl.evaluate(m)
    assert all(cl.is_verdict(c["verdict"]) for c in claims)
    assert not any(cl.is_verdict(t) for t in ("holds with ", "maybe", "Holds", "does not hold "))
    again = json.loads(json.dumps(claims))
    assert [c["verdict"] for c in cl.evaluate(cl.metrics_of(again))] == [c["verdict"] for c in claims]
    md = cl.claims_md(claims)
    for c in claims:
        assert f"| `{c['id']}` |" in md and f"**{c['verdict']}**" in md
