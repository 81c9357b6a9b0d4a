"""`abs-hil diag` (udsoncan over can-isotp) against a live run on the default bus, and its user errors."""
from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def abs_hil(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "tools", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)


@pytest.mark.hil
def test_diag_reads_and_clears_the_dtc_of_an_injected_loss(tmp_path):
    faults = tmp_path / "loss.toml"
    faults.write_text('[[faults]]\ntype = "drop"\nmessage = "EMA_STATUS"\nstart = 0.3\nend = 0.8\n')
    sock = tmp_path / "bus.sock"
    run = subprocess.Popen([sys.executable, "-m", "tools", "run", "--speed", "30", "--duration", "120", "--faults",
                            faults, "--bus-socket", sock, "--out", tmp_path / "run", "-q"], cwd=REPO,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while True:               # until the loss is over (the ABS's operating time, from a DID)
            done = abs_hil("diag", "--bus-socket", sock, "read", "0100", "0105")
            if done.returncode == 0 and int(done.stdout.split()[2]) > 1000:
                break
            assert time.monotonic() < deadline, done.stdout + done.stderr
            time.sleep(0.2)
        assert "AIRCRAFT_SPEED.Vx" in done.stdout
        dtc = abs_hil("diag", "--bus-socket", sock, "dtc", "--mask", "0x08")
        assert dtc.returncode == 0, dtc.stderr
        assert "1 DTC(s)" in dtc.stdout and "U1140-87 status 0x2E" in dtc.stdout and "confirmedDTC" in dtc.stdout
        assert "snapshot: operating_time_ms" in dtc.stdout and "occurrences 1" in dtc.stdout
        bit = abs_hil("diag", "--bus-socket", sock, "--ecu", "ema", "bit")
        assert bit.returncode == 1 and "NRC 0x22" in bit.stderr, "rolling: conditions not correct"
        info = abs_hil("diag", "--bus-socket", sock, "--ecu", "ema", "info")
        assert "F195 software_version: EMA-FW 01.00.00" in info.stdout, info.stderr
        assert abs_hil("diag", "--bus-socket", sock, "clear").returncode == 0
        after = abs_hil("diag", "--bus-socket", sock, "dtc", "--mask", "0x08")
        assert "0 DTC(s)" in after.stdout, after.stdout
    finally:
        run.send_signal(signal.SIGINT)
        run.communicate(timeout=60)


def test_diag_user_errors_are_one_line(tmp_path, bus_server):
    cases = [(("dtc",), "no bus given"),
             (("--bus-socket", bus_server.path, "read", "9999"), "has no DID 9999"),
             (("--bus-socket", bus_server.path, "read"), "`read` needs data identifiers"),
             (("--bus-socket", bus_server.path, "dtc", "--mask", "0x1FF"), "give a status mask"),
             (("--bus-socket", bus_server.path, "info", "F195"), "takes no DIDs"),
             (("-i", "nonsense", "dtc"), "unknown CAN interface"),
             (("--bus-socket", bus_server.path, "--wait", "0.5", "dtc"), "no tick frame in 0.5 s")]
    for args, words in cases:
        done = abs_hil("diag", *args)
        assert done.returncode == 2, (args, done.stdout, done.stderr)
        assert words in done.stderr and len(done.stderr.strip().splitlines()) == 1, (args, done.stderr)
