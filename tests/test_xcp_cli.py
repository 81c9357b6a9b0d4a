"""`abs-hil xcp` as a user runs it: against a live run on the default bus (write a characteristic, record by DAQ to
CSV in simulated time, a refused value as one sentence), and user errors before anything connects."""
from __future__ import annotations

import csv
import json
import subprocess
import sys

import pytest


def abs_hil(*args, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tools", *map(str, args)], capture_output=True, text=True,
                          timeout=300, **kw)


@pytest.mark.parametrize("args, message", [
    (["xcp", "read", "blf.k9", "--bus-socket", "/tmp/x"], "no measurement or characteristic 'blf.k9'"),
    (["xcp", "read", "ABS_STATUS.Slip"], "give the run's bus"),
    (["xcp", "write", "blf.k1", "fast", "--bus-socket", "/tmp/x"], "blf.k1 takes a number"),
    (["xcp", "write", "ABS_STATUS.Slip", "1", "--bus-socket", "/tmp/x"], "only characteristics can be written"),
    (["xcp", "record", "ABS_STATUS.Slip", "--out", "/nonexistent/x.csv", "--bus-socket", "/tmp/x"],
     "does not exist"),
    (["a2l", "--ecu", "abs", "--out", "/nonexistent/abs.a2l"], "does not exist"),
])
def test_user_errors_are_one_sentence(args, message):
    proc = abs_hil(*args)
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_without_pyxcp_the_command_says_which_extra_to_install(tmp_path):
    """The core install (the README's first command) has no pyxcp: one sentence naming the xcp extra."""
    blocker = tmp_path / "sitecustomize.py"          # makes `import pyxcp` fail in the command's process
    blocker.write_text("import sys\nsys.modules['pyxcp'] = None\n")
    import os

    env = {**os.environ, "PYTHONPATH": f"{tmp_path}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    proc = abs_hil("xcp", "read", "ABS_STATUS.Slip", "--bus-socket", str(tmp_path / "bus.sock"), env=env)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        "abs-hil xcp: error: abs-hil xcp needs pyxcp, the XCP master: install it with pip install 'abs-hil[xcp]' "
        "(in a checkout: pip install -e '.[xcp]')"], proc.stderr


@pytest.mark.hil
def test_write_and_record_against_a_live_run(tmp_path):
    sock = tmp_path / "bus.sock"
    run = subprocess.Popen([sys.executable, "-m", "tools", "run", "--duration", "20", "--bus-socket", str(sock),
                            "--out", str(tmp_path / "run"), "-q"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True)
    try:
        wrote = abs_hil("xcp", "write", "blf.k1", "45", "--bus-socket", sock)
        refused = abs_hil("xcp", "write", "blf.k1", "2e4", "--bus-socket", sock)
        recorded = abs_hil("xcp", "record", "ABS_STATUS.Mode", "state.lam_r", "blf.k1", "--duration", "1", "--out",
                           tmp_path / "daq.csv", "--bus-socket", sock)
    finally:
        _, err = run.communicate(timeout=300)
    assert run.returncode == 0, err
    assert wrote.returncode == 0 and "blf.k1: 60.0 -> 45.0" in wrote.stdout, wrote.stderr
    assert refused.returncode == 2 and "refused it: ERR_OUT_OF_RANGE (0x22)" in refused.stderr, refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1, refused.stderr
    assert recorded.returncode == 0, recorded.stderr
    with open(tmp_path / "daq.csv") as f:
        rows = list(csv.DictReader(f))
    t = [float(r["t_s"]) for r in rows]
    assert all(abs(b - a - 0.002) < 1e-9 for a, b in zip(t, t[1:])), "not every ABS task in simulated time"
    assert abs(t[-1] - t[0] - 1.0) < 1e-9 and t[0] > 0, (t[0], t[-1])
    assert {r["blf.k1"] for r in rows} == {"45.0"}
    changes = json.loads((tmp_path / "run" / "summary.json").read_text())["calibration_changes"]
    assert [(c["name"], c["old"], c["new"]) for c in changes] == [("blf.k1", 60.0, 45.0)]
    assert "k1 = 45.0" in (tmp_path / "run" / "calibration-abs.toml").read_text()
