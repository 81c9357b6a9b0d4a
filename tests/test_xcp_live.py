"""pyxcp, the real master, on its own python-can bus instance, against a live lockstep run on the default bus
(issue 19's "Must show"): SHORT_UPLOAD equals ABS_STATUS of the same task; a DAQ list of 5 measurements at the
ABS task's event over 10 s of simulated time delivers every sample in order with simulated-time stamps; a
DOWNLOAD of the BLF gain k1 mid-braking changes the slip trace and is in calibration_changes; an out-of-limit
and a read-only DOWNLOAD are refused with the standard's error codes; a wrong key leaves CAL/PAG locked.
The same session runs on vcan0 in tests/test_vcan.py."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

import xcp_checks as checks
from xcp_master_scenario import DAQ_S, DURATION_S, K1_NEW

pytestmark = [pytest.mark.hil, pytest.mark.slow]
SCENARIO = Path(__file__).with_name("xcp_master_scenario.py")


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("xcp-live")
    proc = subprocess.run([sys.executable, str(SCENARIO), str(out)], capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """The same run without a master (in one process: its frames are those of the run as processes)."""
    out = tmp_path_factory.mktemp("xcp-reference") / "run"
    proc = subprocess.run([sys.executable, "-m", "tools", "run", "--mil", "--duration", str(DURATION_S), "--out",
                           str(out), "-q"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return out


def test_short_upload_equals_abs_status_of_the_same_task(session):
    res = checks.load(session)
    checks.check_short_uploads(res, checks.log_frames(session / "run" / "bus.log"))


def test_daq_list_delivers_every_sample_in_simulated_time(session):
    res = checks.load(session)
    checks.check_daq(res, checks.log_frames(session / "run" / "bus.log"), DAQ_S)


def test_download_of_k1_mid_braking_changes_the_slip_and_is_logged(session, reference):
    res = checks.load(session)
    checks.check_calibration(res, session / "run", reference, K1_NEW)
    log = (session / "run" / "node-abs.stderr.log").read_text()
    assert "blf.k1 60.0 -> 10000.0 (xcp)" in log, log[-2000:]
    saved = (session / "run" / "calibration-abs.toml").read_text()
    assert "k1 = 10000.0" in saved


def test_refused_downloads_and_a_wrong_key(session):
    checks.check_refusals(checks.load(session), K1_NEW)
