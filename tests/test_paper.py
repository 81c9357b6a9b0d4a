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
    assert sorted(v) == ["fig10/pid", "fig10/proposed", "fig11/pid", "fig11/proposed",
                         "fig8/pid", "fig8/pid-discrete", "fig8/pid-discrete-paper-gains", "fig8/proposed",
                         "fig8/proposed-paper-gains", "fig9/fuzzy", "fig9/fuzzy-paper-gains", "fig9/no-fuzzy",
                         "fig9/no-fuzzy-paper-gains"]
    assert (v["fig8/pid"]["signal"], v["fig8/pid"]["freq"], v["fig8/pid"]["low"], v["fig8/pid"]["high"]) == ("sine", 2.0, 70.0, 150.0)
    assert (v["fig8/pid"]["ema"], v["fig8/proposed"]["ema"]) == ("pid", "pftsmc-fuzzy")
    assert (v["fig9/fuzzy"]["signal"], v["fig9/fuzzy"]["low"], v["fig9/fuzzy"]["high"]) == ("triangle", 20.0, 100.0)
    assert (v["fig9/no-fuzzy"]["ema"], v["fig9/fuzzy"]["ema"]) == ("pftsmc", "pftsmc-fuzzy")
    # the EMA claims rest on the paper's gains: each is also run with calibration/ema-paper.toml
    from tools.campaign.spec import ema_calibration
    for sid in v:
        paper = sid.endswith("-paper-gains")
        assert (v[sid]["ema_calibration"] == {"base": "paper"}) == paper
        if sid.startswith(("fig8", "fig9")):
            assert ema_calibration(v[sid])["pftsmc"]["k2"] == (10.0 if paper else 200.0)
    for fig, runway in (("fig10", "dry"), ("fig11", "icy")):
        assert v[f"{fig}/pid"]["runway"] == runway and v[f"{fig}/pid"]["speed"] == 72.0
        assert v[f"{fig}/pid"]["duration"] is None                     # to standstill
        assert (v[f"{fig}/pid"]["abs"], v[f"{fig}/proposed"]["abs"]) == ("pid", "blf")
        assert v[f"{fig}/pid"]["mil"] is False                          # the real multi-process bench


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
