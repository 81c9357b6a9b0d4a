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
    # the paper's figures' runs on the real multi-process bench, the further runs in one process (same frames)
    figure_runs = {f"{f}/{r}" for f, rs in (("fig8", ("pid", "proposed")), ("fig9", ("no-fuzzy", "fuzzy")),
                                            ("fig10", ("pid", "proposed")), ("fig11", ("pid", "proposed"))) for r in rs}
    assert {sid for sid in v if v[sid]["mil"] is False} == figure_runs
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
            assert pid["ema"] == pro["ema"] == "pftsmc-fuzzy" and pro["ema_calibration"] == {}
            # the paper's laws: Eq 17 unscheduled and a fixed-gain PID; the default schedules both
            cal = abs_calibration(pro)
            assert (cal["blf"]["barrier_v_sched_mps"], cal["pid"]["v_sched_mps"]) == ((0.0, 0.0) if sfx else (30.0, 30.0))


@pytest.mark.hil
@pytest.mark.slow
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
    assert "| λmax (calibration) | 0.2 | 0.2 | 0.2 | 0.2 | 0.2: yes |" in table
    assert "| λ* (calibration) | 0.054 | 0.054 | 0.054 | 0.054 | 0.054: yes |" in table
    assert "Quick mode" in table
    summary = json.loads((out / "summary.json").read_text())
    assert summary["counts"]["pass"] == summary["total"] == 19
    # the claims table, from these runs' summary.json: every row names run folders that exist
    rows = json.loads((out / "claims.json").read_text())
    assert {r["id"].split("/")[0] for r in rows} == set(cl.CLAIM_IDS)
    for r in rows:
        assert cl.is_verdict(r["verdict"]) and r["runs"]
        assert all((out / d / "summary.json").is_file() for d in r["runs"])
    md = (out / "claims.md").read_text()
    assert "Quick mode" in md and all(f"| `{r['id']}` |" in md for r in rows)
    assert "| PID, Eq 38 gains | discrete PID, tuned | proposed, tuned |" in table and "copper loss, J" in table
    assert (out / "paper_campaign.toml").exists() and (out / "junit.xml").exists()


def test_reproduction_doc_shows_the_figures():
    doc = (ROOT / "docs" / "reproduction.md").read_text()
    imgs = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", doc)
    assert sorted(Path(i).name for i in imgs) == ["fig10-paper-calibration.png", "fig10.png",
                                                  "fig11-paper-calibration.png", "fig11.png", "fig8.png", "fig9.png"]
    for i in imgs:
        assert (ROOT / "docs" / i).exists(), i
    assert re.search(r"\*\*\d+ s \([\d.]+ min\)\*\*", doc)      # the documented run time


# ----------------------------------------------------------------------------- the claims table
from tools.campaign import claims as cl  # noqa: E402

REQUIRED = {"blf-slip-below-lambda-max-dry", "blf-slip-below-lambda-max-icy", "pid-exceeds-lambda-max-icy",
            "pftsmc-tracks-sine-better-than-pid", "fuzzy-reduces-chattering", "blf-stop-distance-near-ideal-dry",
            "blf-stop-time-near-ideal-dry", "blf-stop-distance-near-ideal-icy", "blf-stop-time-near-ideal-icy"}


def _metrics_where_every_claim_holds() -> dict:
    """Synthetic campaign metrics: every case of every claim holds."""
    m = {}
    for fig, runway in (("fig10", "dry"), ("fig11", "icy")):
        lam = cl.PAPER[runway]["lambda_max"]
        for sfx in ("", "-paper-calibration"):
            # the whole-stop time is 3 % over the ideal (the pilot alone below the cut-out): not the claim's metric
            m[f"{fig}/proposed{sfx}"] = {"max_slip_active": 0.9 * lam, "max_slip_above_10ms": 0.8 * lam,
                                         "time_above_lambda_max_active_s": 0.0, "distance_vs_ideal": 0.002,
                                         "time_vs_ideal": 0.03, "time_vs_ideal_active": 0.0001}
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
    assert REQUIRED <= set(cl.CLAIM_IDS)
    ids = {s.id for s in parse_campaign(paper_campaign_data(), "paper").scenarios}
    assert cl.runs_needed() <= ids                         # every claim is backed by runs the campaign makes
    rows = cl.evaluate({})
    assert [r["id"] for r in rows] == list(cl.CLAIM_IDS)   # no run, no split: one row per claim
    for c in rows:
        assert c["scenarios"] and c["runs"] == []           # no run folders given
        assert all(o["holds"] is None and o["run_status"] == {r: "missing" for r in o["scenarios"]}
                   for o in c["cases"])
        assert c["verdict"] == "does not hold" and c["ours"] is None   # no run, no backing


def test_claims_json_schema():
    m = _metrics_where_every_claim_holds()
    m["fig11/proposed-paper-calibration"]["max_slip_active"] = 0.264        # one claim splits into two rows
    dirs = {sid: f"scenarios/{sid.replace('/', '-')}-0123abcd" for sid in m}
    rows = json.loads(json.dumps(cl.evaluate(m, {sid: "pass" for sid in m}, dirs)))
    assert len({r["id"] for r in rows}) == len(rows)
    for r in rows:
        assert {"id", "claim", "metric", "ours", "paper", "verdict", "runs"} <= set(r)
        assert isinstance(r["claim"], str) and 0 < len(r["claim"]) < 160 and isinstance(r["metric"], str)
        assert isinstance(r["ours"], float)
        assert r["paper"] is None or isinstance(r["paper"], float)
        assert cl.is_verdict(r["verdict"])
        assert r["runs"] and all(d in dirs.values() for d in r["runs"])
        assert r["runs"] == [dirs[s] for s in r["scenarios"]]
    by_id = {r["id"]: r for r in rows}
    assert by_id["blf-slip-below-lambda-max-dry"]["paper"] == 0.2            # the paper's λmax, §4.2
    assert by_id["pftsmc-tracks-sine-better-than-pid"]["paper"] is None      # the paper gives no number
    assert by_id["pftsmc-tracks-sine-better-than-pid"]["compared_with"] == 1.0
    # both rows where the paper's calibration and the default differ, each on its own run
    paper, default = (by_id[f"blf-slip-below-lambda-max-icy/{c}"] for c in ("paper-calibration", "default-calibration"))
    assert (paper["verdict"], paper["ours"], paper["runs"]) == (
        "does not hold", 0.264, [dirs["fig11/proposed-paper-calibration"]])
    assert default["verdict"] == "holds with " + cl.DEFAULT_BLF and default["runs"] == [dirs["fig11/proposed"]]
    assert "blf-slip-below-lambda-max-icy" not in by_id


def test_claim_verdicts_follow_the_metrics():
    m = _metrics_where_every_claim_holds()
    assert set(_verdicts(m).values()) == {"holds"}
    assert set(_verdicts(m)) == set(cl.CLAIM_IDS)
    # the paper's BLF limit-cycles on ice, the default keeps the slip: two rows
    m["fig11/proposed-paper-calibration"]["max_slip_active"] = 0.264
    v = _verdicts(m)
    assert v["blf-slip-below-lambda-max-icy/default-calibration"] == "holds with " + cl.DEFAULT_BLF
    assert v["blf-slip-below-lambda-max-icy/paper-calibration"] == "does not hold"
    assert v["blf-slip-below-lambda-max-dry"] == "holds"
    m["fig11/proposed"]["max_slip_active"] = 0.07              # at the limit is not below it: one row again
    assert _verdicts(m)["blf-slip-below-lambda-max-icy"] == "does not hold"
    # the PID "exceeds" at the limit, not below it
    m["fig11/pid"]["max_slip_active"], m["fig11/pid-paper-calibration"]["max_slip_active"] = 0.07, 0.0699
    v = _verdicts(m)
    assert v["pid-exceeds-lambda-max-icy/default-calibration"] == (
        "holds with the default calibration (speed-scheduled PID)")
    assert v["pid-exceeds-lambda-max-icy/paper-calibration"] == "does not hold"
    m["fig11/pid"]["max_slip_active"] = 0.05
    assert _verdicts(m)["pid-exceeds-lambda-max-icy"] == "does not hold"
    # the PFTSMC loses to the PID: does not hold with either gains
    m["fig8/proposed"]["pressure_rms_error_kg"] = m["fig8/proposed-paper-gains"]["pressure_rms_error_kg"] = 1.2
    assert _verdicts(m)["pftsmc-tracks-sine-better-than-pid"] == "does not hold"


def test_claim_comparisons_need_more_than_the_margin():
    m = _metrics_where_every_claim_holds()
    m["fig9/fuzzy"]["chattering_p_kg"] = 0.02 * (1 - 0.5 * cl.MARGIN)        # 0.5 %: no finding
    m["fig9/fuzzy-switching"]["chattering_p_kg"] = 0.02 * 6                   # much worse
    v = _verdicts(m)
    assert v["fuzzy-reduces-chattering/paper-gains"] == "holds with the paper's gains (k2 = 10)"
    assert v["fuzzy-reduces-chattering/default-gains"] == v["fuzzy-reduces-chattering/switching-dominated"] == (
        "does not hold")
    m["fig9/fuzzy"]["chattering_p_kg"] = 0.02 * (1 - 2 * cl.MARGIN)
    assert _verdicts(m)["fuzzy-reduces-chattering/default-gains"] == "holds with the default gains (k2 = 200)"
    # phase lag compares magnitudes: leading by 3 ms is not a smaller delay than lagging by 2 ms
    m["fig8/proposed"]["phase_lag_ms"], m["fig8/proposed-paper-gains"]["phase_lag_ms"] = -3.0, 1.0
    v = _verdicts(m)
    assert v["pftsmc-smaller-phase-lag-than-pid/paper-gains"] == "holds with the paper's gains (k2 = 10)"
    assert v["pftsmc-smaller-phase-lag-than-pid/default-gains"] == "does not hold"
    m["fig8/proposed-paper-gains"]["pressure_rms_error_kg"] = 1.18
    assert _verdicts(m)["pftsmc-tracks-sine-better-than-pid/default-gains"] == "holds with the default gains (k2 = 200)"


def test_stop_claims_use_the_abs_range_time_and_need_a_stop():
    m = _metrics_where_every_claim_holds()
    assert _verdicts(m)["blf-stop-time-near-ideal-dry"] == "holds"             # whole-stop time 3 % over: shown only
    m["fig10/proposed"]["time_vs_ideal_active"] = 1.5 * cl.STOP_TOLERANCE
    v = _verdicts(m)
    assert v["blf-stop-time-near-ideal-dry/paper-calibration"] == "holds with " + cl.PAPER_BLF
    assert v["blf-stop-distance-near-ideal-dry"] == "holds"
    del m["fig10/proposed-paper-calibration"]["distance_vs_ideal"]            # no stop: not backed
    c = next(c for c in cl.evaluate(m, {"fig10/proposed-paper-calibration": "error"})
             if c["id"] == "blf-stop-distance-near-ideal-dry/paper-calibration")
    assert c["verdict"] == "does not hold" and c["ours"] is None
    assert c["cases"][0]["holds"] is None and "no distance_vs_ideal" in c["cases"][0]["evidence"]
    assert c["cases"][0]["run_status"] == {"fig10/proposed-paper-calibration": "error"}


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


def _fake_campaign(metrics: dict):
    """A stand-in for the campaign runner: writes each scenario's run folder with a summary.json holding the
    given campaign metrics (as the worker does), no simulation."""
    from tools.campaign.report import campaign_summary
    from tools.campaign.worker import scenario_dir

    def run_campaign(camp, out, **_):
        blocks = []
        for sc in camp.scenarios:
            d = scenario_dir(out, sc)
            d.mkdir(parents=True)
            block = {"id": sc.id, "slug": sc.slug, "status": "pass", "metrics": metrics.get(sc.id, {}),
                     "criteria": [], "complete": True}
            (d / "summary.json").write_text(json.dumps({"campaign": block}))
            blocks.append(block)
        return campaign_summary(camp, blocks, kept=[], interrupted=False, wall_s=0.0, workers=1, scheduler=None)
    return run_campaign


def test_paper_writes_claims_from_the_run_folders(tmp_path, monkeypatch):
    from tools.campaign import paper, runner

    m = _metrics_where_every_claim_holds()
    m["fig11/proposed-paper-calibration"]["max_slip_active"] = 0.264
    monkeypatch.setattr(runner, "run_campaign", _fake_campaign(m))
    out = tmp_path / "paper"
    summary = paper.run_paper(out, workers=1, progress=False)
    rows = json.loads((out / "claims.json").read_text())
    assert rows == json.loads(json.dumps(summary["claims"]))
    v = {r["id"]: r["verdict"] for r in rows}
    assert v["blf-slip-below-lambda-max-icy/paper-calibration"] == "does not hold"
    assert v["blf-slip-below-lambda-max-dry"] == "holds"
    for r in rows:                                           # every verdict names run folders that exist in OUT
        assert r["runs"] and all((out / d / "summary.json").is_file() for d in r["runs"])
    md = (out / "claims.md").read_text()
    assert "| `blf-slip-below-lambda-max-icy/paper-calibration` |" in md and "**does not hold**" in md
    # a run folder whose summary.json is gone backs nothing: its claims do not hold
    gone = next(r for r in rows if r["id"] == "blf-slip-below-lambda-max-dry")["runs"]
    for d in gone:
        (out / d / "summary.json").unlink()
    again = {r["id"]: r for r in cl.write(out, {r["scenarios"][i]: d for r in rows for i, d in enumerate(r["runs"])})}
    assert again["blf-slip-below-lambda-max-dry"]["verdict"] == "does not hold"
    assert again["blf-slip-below-lambda-max-dry"]["runs"] == []


def test_reproduction_doc_shows_the_claims_table_of_a_run():
    """docs/reproduction.md's claims table is claims.md of the stored run's claims.json, whose verdicts follow from
    the values it carries (no hand-edited verdict)."""
    stored = json.loads((ROOT / "docs" / "reports" / "paper-claims.json").read_text())
    again = cl.evaluate(cl.metrics_of(stored))
    assert [(c["id"], c["verdict"], c["ours"]) for c in again] == [(c["id"], c["verdict"], c["ours"]) for c in stored]
    assert {c["id"].split("/")[0] for c in stored} == set(cl.CLAIM_IDS)
    doc = (ROOT / "docs" / "reproduction.md").read_text()
    for line in cl.claims_md(stored).splitlines():
        if line.startswith("| `"):
            assert line in doc, line[:80]
