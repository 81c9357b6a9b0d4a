"""Issue 18's Must-show on the default bus: udsoncan's Client over can-isotp's NotifierBasedCanStack (the client as
its users set it up, tests/diag_client.py, on a python-can bus of its own) talks to a live `abs-hil run`: session
control, F195, the documented DTC confirmed after an injected EMA_STATUS loss, cleared, wrong keys (0x35, then
0x36), the BIT refused while rolling (0x22) and passed at standstill. The same exchange runs in the VM on vcan0
(tests/test_vcan.py)."""
from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from diag_client import check

pytestmark = pytest.mark.hil
HERE = Path(__file__).resolve().parent
LOSS = "[[faults]]\ntype = \"drop\"\nmessage = \"EMA_STATUS\"\nstart = 0.5\nend = 1.0\n"


def test_udsoncan_client_against_a_live_run(tmp_path):
    faults = tmp_path / "loss.toml"
    faults.write_text(LOSS)
    sock = tmp_path / "bus.sock"
    run = subprocess.Popen([sys.executable, "-m", "tools", "run", "--speed", "8", "--duration", "60", "--faults",
                            str(faults), "--bus-socket", str(sock), "--out", str(tmp_path / "run"), "-q"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    results_path = tmp_path / "results.json"
    try:
        client = subprocess.run([sys.executable, str(HERE / "diag_client.py"), str(results_path), "-i",
                                 "abs_hil_local", "-c", "brake", "--bus-kwargs", f"socket={sock}"],
                                capture_output=True, text=True, timeout=600)
    finally:
        run.send_signal(signal.SIGINT)
        _, run_err = run.communicate(timeout=120)
    results = json.loads(results_path.read_text())
    check(results)
    assert "Traceback" not in client.stderr + run_err, client.stderr + run_err
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    codes = {n["name"]: n["exit_code"] for n in summary["nodes"]}
    assert all(code in (0, 3) for code in codes.values()), codes          # stopped by the signal, not crashed
    nvm = json.loads((tmp_path / "run" / "nvm-abs.json").read_text())
    assert nvm["stored"] == [], "the clear did not reach the ABS's NVM"
    assert nvm["security"]["locked_out"] == 1
