"""Diagnostics in whole runs: a lockstep run with the scripted tester (segmented requests and responses, a BIT,
an ECU reset) gives the same bus.log twice as processes and once in MIL; the fault memory reaches the next run
through --nvm-from; the run's bus carries no diagnostic frame unless a tester asks (tests/test_reference_log.py
holds the whole log)."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tools.diag.tester import parse_steps
from tools.mil import inprocess_buses
from tools.scenario import RunConfig, local_buses

pytestmark = pytest.mark.hil
REPO = Path(__file__).resolve().parents[1]
STEPS = parse_steps([
    {"at": 0.05, "ecu": "all", "request": "10 03"},
    {"at": 0.7, "ecu": "ema", "request": "19 02 FF"},                               # segmented response
    {"at": 0.8, "ecu": "abs", "request": "22 F1 87 F1 8C F1 95 F8 04 01 01 01 02 01 03 01 05"},   # both ways
    {"at": 2.4, "ecu": "ema", "request": "10 03"},
    {"at": 2.41, "ecu": "ema", "request": "31 01 02 01", "expect": "71 01 02 01 00"},
    {"at": 2.8, "ecu": "ema", "request": "11 01", "expect": "51 01"},
    {"at": 2.9, "ecu": "ema", "request": "19 02 08", "expect": "59 02 FF C1 21 87"},
])


def run_with_tester(out: Path, mil: bool) -> dict:
    from tools.runs import run

    cfg = RunConfig(out=str(out), speed=5.0, duration=3.0, diag=STEPS, tick_timeout_s=5.0,
                    buses=inprocess_buses() if mil else local_buses(""),
                    faults=[{"type": "drop", "message": "PRESSURE_CMD", "start": 0.3, "end": 0.6}])
    cfg.validate()
    return run(cfg, start_server=not mil)


def test_a_run_with_the_scripted_tester_is_byte_identical_run_to_run_and_in_mil(tmp_path):
    first = run_with_tester(tmp_path / "a", mil=False)
    assert first["deadline_misses"] == 0 and not first["failure"], first.get("failure")
    exchanges = json.loads((tmp_path / "a" / "diag.json").read_text())
    assert all(ex["passed"] for ex in exchanges), [ex for ex in exchanges if not ex["passed"]]
    assert len(bytes.fromhex(exchanges[1]["responses"][0]["response"])) > 7 and \
        len(bytes.fromhex(exchanges[2]["responses"][0]["response"])) > 7
    ema = json.loads((tmp_path / "a" / "node-ema.json").read_text())["diag"]
    assert ema["resets"] == 1 and ema["operation_cycles"] == 2
    run_with_tester(tmp_path / "b", mil=False)
    run_with_tester(tmp_path / "c", mil=True)
    log = (tmp_path / "a" / "bus.log").read_bytes()
    assert (tmp_path / "b" / "bus.log").read_bytes() == log
    assert (tmp_path / "c" / "bus.log").read_bytes() == log
    assert b" 748#" in log and b" 741#" in log


def abs_hil(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "tools", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)


def test_the_fault_memory_survives_into_the_next_run(tmp_path):
    faults = tmp_path / "loss.toml"
    faults.write_text('[[faults]]\ntype = "drop"\nmessage = "EMA_STATUS"\nstart = 0.5\nend = 0.8\n')
    one = abs_hil("run", "--mil", "--speed", "40", "--duration", "1.0", "--faults", faults, "--out", tmp_path / "one",
                  "-q")
    assert one.returncode == 0, one.stderr
    first = json.loads((tmp_path / "one" / "nvm-abs.json").read_text())
    assert first["stored"] == ["U1140-87"] and first["cycles"] == 1
    two = abs_hil("run", "--mil", "--speed", "40", "--duration", "0.5", "--nvm-from", tmp_path / "one", "--out",
                  tmp_path / "two", "-q")
    assert two.returncode == 0, two.stderr
    second = json.loads((tmp_path / "two" / "nvm-abs.json").read_text())
    assert second["stored"] == ["U1140-87"] and second["cycles"] == 2
    entry = next(e for e in second["fault_memory"]["events"] if e["dtc"] == "U1140-87")
    assert int(entry["status"], 16) & 0x0C == 0x0C and entry["snapshot"] == next(
        e for e in first["fault_memory"]["events"] if e["dtc"] == "U1140-87")["snapshot"]
    # the same folder in and out: read before --overwrite empties it
    again = abs_hil("run", "--mil", "--speed", "40", "--duration", "0.5", "--nvm-from", tmp_path / "two", "--out",
                    tmp_path / "two", "--overwrite", "-q")
    assert again.returncode == 0, again.stderr
    assert json.loads((tmp_path / "two" / "nvm-abs.json").read_text())["cycles"] == 3


def test_bad_nvm_folders_are_refused_in_one_line(tmp_path):
    (tmp_path / "empty").mkdir()
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "nvm-abs.json").write_text("{not json")
    for folder, words in ((tmp_path / "none", "no such folder"), (tmp_path / "empty", "no nvm-abs.json"),
                          (bad, "is not JSON")):
        done = abs_hil("run", "--mil", "--duration", "0.2", "--nvm-from", folder, "--out", tmp_path / "x")
        assert done.returncode == 2 and words in done.stderr, done.stderr
        assert len(done.stderr.strip().splitlines()) == 1 and not (tmp_path / "x").exists()


def test_a_restart_is_lockstep_and_keeps_the_fault_memory(tmp_path):
    """A `restart` fault: the plant holds time until the new process has joined (no missed deadline, the node
    never given up), the run is byte-identical twice, and the restarted EMA still stores what it stored before."""
    from tools.runs import run

    logs = []
    for name in ("a", "b"):
        cfg = RunConfig(out=str(tmp_path / name), speed=40.0, duration=1.5, tick_timeout_s=5.0,
                        buses=local_buses(""),
                        faults=[{"type": "drop", "message": "PRESSURE_CMD", "start": 0.5, "end": 0.8},
                                {"type": "restart", "node": "ema", "start": 1.2}])
        cfg.validate()
        summary = run(cfg, start_server=True)
        assert summary["deadline_misses"] == 0 and not summary["failure"], summary.get("failure")
        plant = json.loads((tmp_path / name / "node-plant.json").read_text())
        assert plant["lost_nodes"] == []
        nvm = json.loads((tmp_path / name / "nvm-ema.json").read_text())
        assert nvm["stored"] == ["U0121-87"] and nvm["cycles"] == 2
        logs.append((tmp_path / name / "bus.log").read_bytes())
    assert logs[0] == logs[1]
