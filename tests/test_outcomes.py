"""Outcomes that say what happened (issue 17): an interrupted run's line says so; a plant that lost its controllers
says so and exits non-zero; a metric undefined for a run is null, never a boundary value; a real-time run whose
host stalled lists the stalls and marks the FAILSAFE episode that followed one."""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tools import hoststall, metrics

REPO = Path(__file__).resolve().parents[1]


def start(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "tools", *args], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "ABS_HIL_PROGRESS": "0"})


@pytest.mark.parametrize("mode", [["--mil"], []], ids=["mil", "processes"])
def test_an_interrupted_run_says_so(tmp_path, mode):
    out = tmp_path / "run"
    proc = start("run", *mode, "--out", str(out))
    deadline = time.monotonic() + 60
    while not (out / "bus.log").exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(1.5)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert stdout.startswith("interrupted at ") and "not a finished run" in stdout.splitlines()[0], stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] and 0 < summary["sim_time_s"] < 29, summary["sim_time_s"]


def test_a_plant_that_lost_its_controllers_says_so_and_fails(tmp_path, bus_server):
    """The plant started alone (or before the controllers): it runs on without them, and says so."""
    out = tmp_path / "hand"
    proc = start("node", "plant", "-i", "abs_hil_local", "--bus-kwargs", f"socket={bus_server.path}",
                 "--duration", "0.5", "--out", str(out))
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 1, (stdout, stderr)
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and "plant: lost abs and ema" in lines[0] and "controller nodes first" in lines[0], stderr
    assert json.loads((out / "node-plant.json").read_text())["lost_nodes"] == ["abs", "ema"]


def test_a_hand_started_plant_waits_for_controllers_that_come_after_it(tmp_path, bus_server):
    """The README's hand start with the plant first: its time starts once both controllers have joined the bus
    server (its roster), so none of them misses a deadline however long they take to start (here 3 s later)."""
    bus = ("-i", "abs_hil_local", "--bus-kwargs", f"socket={bus_server.path}")
    plant = start("node", "plant", *bus, "--duration", "0.3", "--out", str(tmp_path / "plant"))
    time.sleep(3.0)
    controllers = [start("node", role, *bus, "--out", str(tmp_path / role)) for role in ("ema", "abs")]
    stdout, stderr = plant.communicate(timeout=120)
    for proc in controllers:
        proc.communicate(timeout=60)
    assert plant.returncode == 0, (stdout, stderr)
    stats = json.loads((tmp_path / "plant" / "node-plant.json").read_text())
    assert stats["deadline_misses"] == 0 and stats["lost_nodes"] == [], stats
    assert all(p.returncode == 0 for p in controllers)


def test_phase_lag_is_undefined_at_the_window_edge_and_for_a_constant_reference():
    dt = 0.001
    t = np.arange(0, 3, dt)
    ref = np.sin(2 * math.pi * 0.5 * t)
    assert abs(metrics.phase_lag_ms(ref, np.sin(2 * math.pi * 0.5 * (t - 0.05)), dt) - 50.0) < 0.5
    ramp = np.minimum(t, 1.0)                         # a braking-like command: no lag within the window explains it
    assert math.isnan(metrics.phase_lag_ms(ramp, np.minimum(t - 0.35, 1.0), dt))
    assert math.isnan(metrics.phase_lag_ms(np.full_like(t, 60.0), ref, dt))


def test_braking_run_has_no_phase_lag_but_a_tracking_error(abs_hil, tmp_path):
    proc = abs_hil("run", "--mil", "--speed", "40", "--duration", "3", "--out", tmp_path / "r")
    assert proc.returncode == 0, proc.stderr
    m = json.loads((tmp_path / "r" / "summary.json").read_text())["metrics"]
    assert m["phase_lag_ms"] is None, m["phase_lag_ms"]
    assert 0 < m["pressure_rms_error_kg"] < 50


def test_host_stalls_are_grouped_and_mark_the_failsafe_that_follows():
    late = [0.0001] * 100 + [0.0082, 0.0075, 0.0066, 0.0009] + [0.0001] * 100 + [0.0025]
    stalls = hoststall.plant_stalls(late, 0.001)
    assert stalls == [{"node": "plant", "t_s": 0.1, "length_ms": 8.2, "kind": "late tick"},
                      {"node": "plant", "t_s": 0.204, "length_ms": 2.5, "kind": "late tick"}]
    episodes = [{"t_s": 0.115, "v_mps": 0.0, "duration_s": 0.053}, {"t_s": 0.150, "v_mps": 30.0, "duration_s": 0.05}]
    marked = hoststall.mark(episodes, stalls, e2e_window_cycles=10)          # window 20 ms after the stall's end
    assert marked[0]["after_host_stall"] == stalls[0] and marked[1]["after_host_stall"] is None
    text = hoststall.line({"host_stalls": stalls, "failsafe_episodes": marked})
    assert "host stalls 2 (longest: plant late 8.2 ms at 0.1 s)" in text
    assert "FAILSAFE_PILOT 0.053 s from 0.115 s at standstill after a host stall (plant late 8.2 ms)" in text
    assert "FAILSAFE_PILOT 0.05 s from 0.15 s at 30 m/s not after a host stall" in text


@pytest.mark.slow
def test_a_realtime_run_whose_ema_was_stalled_says_the_host_caused_its_failsafe(tmp_path):
    """The EMA process held (SIGSTOP) for 30 ms while braking in real time: its silence is listed, the ABS's
    FAILSAFE_PILOT that follows is marked as the host's, in summary.json and on the run's line. About 10 s."""
    psutil = pytest.importorskip("psutil")
    out = tmp_path / "rt"
    proc = start("run", "--realtime", "--speed", "40", "--duration", "6", "--out", str(out))
    nodes: dict = {}
    deadline = time.monotonic() + 60
    while len(nodes) < 2 and time.monotonic() < deadline:     # the EMA, then the plant (started last)
        for child in psutil.Process(proc.pid).children(recursive=True):
            try:
                role = child.cmdline()[-2]
            except (psutil.Error, IndexError):
                continue
            if role in ("ema", "plant"):
                nodes.setdefault(role, child)
        time.sleep(0.05)
    ema = nodes.get("ema")
    time.sleep(2.0)                   # the plant has imported, built its node and runs: about 1 s simulated
    try:
        ema.send_signal(signal.SIGSTOP)
        time.sleep(0.03)
        ema.send_signal(signal.SIGCONT)
    except (psutil.Error, AttributeError):
        pytest.fail(f"no EMA process to stall: {proc.communicate(timeout=60)}")
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr
    summary = json.loads((out / "summary.json").read_text())
    silent = [s for s in summary["host_stalls"] if s["node"] == "ema" and s["kind"] == "silent"]
    assert silent and max(s["length_ms"] for s in silent) >= 25, summary["host_stalls"]
    # the FAILSAFE that follows the held EMA is the host's (on a loaded machine other stalls may come first: each
    # marked with its own node)
    held = max(silent, key=lambda s: s["length_ms"])
    marked = [e for e in summary["failsafe_episodes"] if e["after_host_stall"]]
    assert any(e["after_host_stall"] == held for e in marked), (held, summary["failsafe_episodes"])
    assert "after a host stall (ema silent" in stdout and "the machine, not the bench" in stdout, stdout
