"""Campaign runner: parallel == one by one, isolated buses, resume after Ctrl-C or a killed worker, reports."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from tools.campaign.runner import finished_result, run_campaign
from tools.campaign.spec import load_campaign

pytestmark = pytest.mark.hil

# wall-clock dependent values differ between runs; everything else must be identical
VOLATILE = {"wall_time_s"}


def write(tmp_path, text, name="c.toml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


EIGHT = """
    [campaign]
    name = "eight"
    [defaults]
    speed = 40.0
    duration = 0.25
    mil = true
    criteria = ["deadline_misses == 0", "frames_rejected == 0"]
    [[sweep]]
    id = "abs"
    grid = { runway = ["dry", "icy"], abs = ["blf", "pid"] }
    [[sweep]]
    id = "ema"
    mode = "ema-bench"
    duration = 1.0
    grid = { ema = ["pid", "pftsmc-fuzzy"], signal = ["sine", "triangle"] }
"""


def stable(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if k not in VOLATILE}


def test_eight_scenarios_on_two_workers_equal_one_by_one(tmp_path):
    """Model in the loop (bit-exact lockstep in one process): parallel and one-by-one metrics are identical."""
    camp = load_campaign(write(tmp_path, EIGHT))
    assert len(camp.scenarios) == 8
    par = run_campaign(camp, tmp_path / "par", workers=2, progress=False)
    assert par["counts"] == {"pass": 8, "fail": 0, "error": 0}, json.dumps(par["scenarios"], indent=1)[:3000]
    one = run_campaign(camp, tmp_path / "seq", workers=1, progress=False)     # one by one
    seq = {r["id"]: r["metrics"] for r in one["scenarios"]}
    for r in par["scenarios"]:
        assert stable(r["metrics"]) == stable(seq[r["id"]]), r["id"]
        assert r["metrics"]["frames_rejected"] == 0        # no cross-talk between the parallel buses
    # a braking run's metrics are there and sane
    dry = next(r for r in par["scenarios"] if r["id"] == "abs/runway=dry,abs=blf")["metrics"]
    assert dry["lambda_max"] == 0.2 and dry["lambda_star"] == pytest.approx(0.161, abs=1e-3) and 0 < dry["max_slip_above_10ms"] < 0.2
    assert dry["max_slip"] == dry["max_slip_above_10ms"]       # the old name, kept for one release
    icy = next(r for r in par["scenarios"] if r["id"] == "abs/runway=icy,abs=pid")["metrics"]
    assert icy["lambda_max"] == 0.07 and icy["mu_star"] == pytest.approx(0.2068, abs=1e-3)
    ema = next(r for r in par["scenarios"] if r["id"] == "ema/ema=pid,signal=sine")["metrics"]
    assert ema["pressure_rms_error_kg"] > 0 and ema["max_slip"] is None
    for f in ("summary.json", "report.md", "report.html", "junit.xml"):
        assert (tmp_path / "par" / f).exists()
    suite = ET.parse(tmp_path / "par" / "junit.xml").getroot()
    assert suite.get("tests") == "8" and suite.get("failures") == "0"


MULTI = """
    [defaults]
    speed = 40.0
    duration = 0.4
    criteria = ["frames_rejected == 0", "deadline_misses == 0"]
    [[scenario]]
    id = "dry"
    runway = "dry"
    [[scenario]]
    id = "icy"
    runway = "icy"
    abs = "pid"
"""


def test_parallel_multiprocess_scenarios_are_isolated(tmp_path):
    """The default: separate processes per scenario, each on its own private default bus. Two at once see no
    foreign frames (a foreign frame would be rejected: counters/CRC) and give the one-by-one results.
    Exactness is not asserted: the multi-process lockstep can order a tick's frames of the two buses
    differently under CPU load (reported to the runtime; MIL is bit-exact, test above)."""
    camp = load_campaign(write(tmp_path, MULTI))
    par = run_campaign(camp, tmp_path / "par", workers=2, progress=False)
    assert par["counts"]["pass"] == 2, par["scenarios"]
    for r in par["scenarios"]:
        run_dir = tmp_path / "par" / r["folder"]
        for f in ("bus.log", "plant.csv", "signals.csv", "summary.json"):
            assert (run_dir / f).exists()
        s = json.loads((run_dir / "summary.json").read_text())
        assert s["process_mode"] == "multi-process" and s["transport"] == "abs_hil_local"
        assert s["runway"] == r["id"] and s["campaign"]["complete"]
    seq = run_campaign(camp, tmp_path / "seq", workers=1, progress=False)
    for a, b in zip(par["scenarios"], seq["scenarios"]):
        for k in ("max_slip", "mu_utilisation", "bus_load_brake", "bus_load_actuator", "lambda_max"):
            assert a["metrics"][k] == pytest.approx(b["metrics"][k], rel=0.01), (a["id"], k)


def test_failing_criterion_gives_nonzero_exit_and_junit_failure(tmp_path):
    from tools.cli import main

    p = write(tmp_path, """
        [defaults]
        mil = true
        speed = 40.0
        duration = 0.5
        [[scenario]]
        id = "ok"
        criteria = ["max_slip_above_10ms < lambda_max"]
        [[scenario]]
        id = "too-strict"
        criteria = ["max_slip_above_10ms < lambda_max / 100", "stop_distance_m < 10"]
    """)
    out = tmp_path / "out"
    assert main(["campaign", str(p), "--out", str(out), "--workers", "2", "--no-progress"]) == 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["counts"] == {"pass": 1, "fail": 1, "error": 0} and summary["exit_code"] == 1
    bad = next(r for r in summary["scenarios"] if r["id"] == "too-strict")
    assert [c["passed"] for c in bad["criteria"]] == [False, False]
    assert "no value" in bad["criteria"][1]["detail"]           # no stop within 0.5 s
    suite = ET.parse(out / "junit.xml").getroot()
    fails = [tc for tc in suite.iter("testcase") if tc.find("failure") is not None]
    assert [tc.get("name") for tc in fails] == ["too-strict"]
    html = (out / "report.html").read_text()
    assert "data:image/png;base64," in html and "too-strict" in html
    assert "too-strict" in (out / "report.md").read_text()


RESUMABLE = """
    [defaults]
    mil = true
    mode = "ema-bench"
    duration = 1.0
    [[sweep]]
    id = "r"
    grid = { freq = [2.0, 3.0, 4.0] }
"""


def _start(p, out, *extra):
    return subprocess.Popen([sys.executable, "-m", "tools", "campaign", str(p), "--out", str(out),
                             "--workers", "1", "--no-progress", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _wait_finished(camp, out, n, timeout=60):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        done = [sc for sc in camp.scenarios if finished_result(out, sc)]
        if len(done) >= n:
            return done
        time.sleep(0.1)
    raise AssertionError(f"{n} scenarios did not finish within {timeout} s")


def _mtimes(camp, out):
    return {sc.id: (out / "scenarios" / sc.slug / "summary.json").stat().st_mtime_ns
            for sc in camp.scenarios if finished_result(out, sc)}


def test_ctrl_c_then_resume_keeps_finished_scenarios(tmp_path):
    p = write(tmp_path, RESUMABLE)
    camp = load_campaign(p)
    out = tmp_path / "out"
    proc = _start(p, out)
    _wait_finished(camp, out, 1)
    time.sleep(0.5)                                 # the second one is running now
    proc.send_signal(signal.SIGINT)                 # Ctrl-C
    text, _ = proc.communicate(timeout=60)
    assert proc.returncode == 130, text
    assert "interrupted" in text
    before = _mtimes(camp, out)
    assert 1 <= len(before) < 3
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] and summary["exit_code"] == 130
    proc = _start(p, out, "--resume")
    text, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, text
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["resumed"]) == set(before)            # not redone...
    after = _mtimes(camp, out)
    assert all(after[k] == v for k, v in before.items())     # ...and not lost
    assert summary["counts"]["pass"] == 3


def _unfinished_worker(psutil, proc, camp, out):
    """A worker of the campaign `proc` whose scenario has not finished: a `python -m tools.campaign.worker TASK`
    child, or a child forked by the campaign's fork server (tools/campaign/forkserver.py; its output goes to the
    worker.log beside its task.json)."""
    for child in psutil.Process(proc.pid).children(recursive=True):
        try:
            cmd = " ".join(child.cmdline())
            if child.status() == psutil.STATUS_ZOMBIE:
                continue
            if "tools.campaign.worker" in cmd:
                task_file = Path(child.cmdline()[-1])
            elif "tools.campaign.forkserver" in cmd and child.ppid() != proc.pid:
                logs = [f.path for f in child.open_files() if f.path.endswith("worker.log")]
                if not logs:
                    continue
                task_file = Path(logs[0]).with_name("task.json")
            else:
                continue
            task = json.loads(task_file.read_text())
        except (psutil.Error, OSError, ValueError):
            continue
        if not finished_result(out, camp.scenarios[[s.id for s in camp.scenarios].index(task["scenario"]["id"])]):
            return child
    return None


def test_killed_worker_then_resume(tmp_path):
    psutil = pytest.importorskip("psutil")
    p = write(tmp_path, RESUMABLE)
    camp = load_campaign(p)
    out = tmp_path / "out"
    proc = _start(p, out)
    _wait_finished(camp, out, 1)
    deadline = time.monotonic() + 30
    killed_pid = None
    while killed_pid is None and time.monotonic() < deadline:
        victim = _unfinished_worker(psutil, proc, camp, out)
        if victim is None:
            time.sleep(0.05)
            continue
        time.sleep(0.1)
        try:
            os.kill(victim.pid, signal.SIGKILL)
            killed_pid = victim.pid
        except ProcessLookupError:           # it finished meanwhile: take another
            continue
    assert killed_pid is not None
    text, _ = proc.communicate(timeout=120)
    assert proc.returncode == 1, text                         # the killed one is an error, the others ran
    summary = json.loads((out / "summary.json").read_text())
    assert summary["counts"] == {"pass": 2, "fail": 0, "error": 1}, summary["counts"]
    killed = next(r for r in summary["scenarios"] if r["status"] == "error")
    assert "worker exited with code -9" in killed["failure"]
    before = _mtimes(camp, out)
    proc = _start(p, out, "--resume")
    text, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, text
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["resumed"]) == set(before) and len(before) == 2
    assert all(_mtimes(camp, out)[k] == v for k, v in before.items())
    assert summary["counts"]["pass"] == 3


def test_resume_reruns_a_changed_scenario(tmp_path):
    p = write(tmp_path, "[defaults]\nmil = true\nmode = 'ema-bench'\nduration = 1.0\n[[scenario]]\nid = 'a'\n")
    out = tmp_path / "out"
    assert run_campaign(load_campaign(p), out, workers=1, progress=False)["exit_code"] == 0
    assert run_campaign(load_campaign(p), out, workers=1, resume=True, progress=False)["resumed"] == ["a"]
    p.write_text(p.read_text().replace("duration = 1.0", "duration = 1.2"))
    again = run_campaign(load_campaign(p), out, workers=1, resume=True, progress=False)
    assert again["resumed"] == [] and again["scenarios"][0]["metrics"]["sim_time_s"] == pytest.approx(1.2)
