"""Campaign calibration steps ([[scenario.calibrate]]: at, ecu, set): a scripted XCP master on the plant's clock;
a lockstep row that calibrates mid-stop runs byte-identical twice; bad steps are refused on load."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tools.campaign.spec import CampaignError, parse_campaign

CAMPAIGN = """
[[scenario]]
id = "calibrate-mid-stop"
duration = 9.0
[[scenario.calibrate]]
at = 8.2
ecu = "abs"
set = { "blf.k1" = 10000.0 }
[[scenario.calibrate]]
at = 8.5
ecu = "ema"
set = { pftsmc = { k2 = 150.0, tau1 = 8.0 } }
"""


def run_campaign(tmp_path: Path, name: str) -> Path:
    file = tmp_path / "calibrate.toml"
    file.write_text(CAMPAIGN)
    out = tmp_path / name
    proc = subprocess.run([sys.executable, "-m", "tools", "campaign", str(file), "--out", str(out), "-q"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (folder,) = (out / "scenarios").iterdir()
    return folder


@pytest.mark.hil
def test_a_row_that_calibrates_mid_stop_is_byte_identical_twice(tmp_path):
    first, second = run_campaign(tmp_path, "one"), run_campaign(tmp_path, "two")
    log = (first / "bus.log").read_bytes()
    assert log == (second / "bus.log").read_bytes()
    assert b" 600#F0" in log and b" 602#F0" in log, "no DOWNLOAD on the bus"
    summary = json.loads((first / "summary.json").read_text())
    changes = [(c["ecu"], c["name"], c["old"], c["new"], c["who"]) for c in summary["calibration_changes"]]
    assert changes == [("abs", "blf.k1", 60.0, 10000.0, "campaign"), ("ema", "pftsmc.k2", 200.0, 150.0, "campaign"),
                       ("ema", "pftsmc.tau1", 6.0, 8.0, "campaign")]
    ticks = [c["tick"] for c in summary["calibration_changes"]]
    assert 8200 <= ticks[0] < 8300 and 8500 <= ticks[1] < 8600, ticks
    assert summary["calibration_changes"] == json.loads((second / "summary.json").read_text())["calibration_changes"]
    saved = (first / "calibration-ema.toml").read_text()
    assert "k2 = 150.0" in saved and "tau1 = 8.0" in saved


@pytest.mark.parametrize("step, message", [
    ('at = 1.0\necu = "abs"\nset = { "blf.k9" = 1.0 }', "no characteristic 'blf.k9'"),
    ('at = 1.0\necu = "abs"\nset = { period_us = 1000 }', "read-only"),
    ('at = 1.0\necu = "abs"\nset = { "blf.k1" = 2e4 }', "outside its limits"),
    ('at = 20.0\necu = "abs"\nset = { "blf.k1" = 1.0 }', "below the duration"),
    ('at = 1.0\necu = "uds"\nset = { "blf.k1" = 1.0 }', "ecu = 'uds'"),
    ('at = 1.0\necu = "abs"\nset = { "runways.dry.lambda_max" = 0.1 }', "outside its limits"),
])
def test_bad_steps_are_refused_on_load(step, message):
    text = f'[[scenario]]\nid = "x"\nduration = 10.0\n[[scenario.calibrate]]\n{step}\n'
    from tools.tomlio import loads_toml       # tomllib, or tomli on Python 3.10

    with pytest.raises(CampaignError, match=message):
        parse_campaign(loads_toml(text), "c.toml")
