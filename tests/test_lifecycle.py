"""Processes never outlive their run: nodes (and a bus server of their own) end when the launcher dies by any signal
(SIGKILL included: tools/lifecycle.py), and the bus's temporary folder goes with them."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

psutil = pytest.importorskip("psutil")

pytestmark = pytest.mark.hil


def _alive(procs) -> list:
    out = []
    for p in procs:
        try:
            if p.is_running() and p.status() != psutil.STATUS_ZOMBIE:
                out.append(p)
        except psutil.NoSuchProcess:
            pass
    return out


def _start(tmp_path: Path, stub_controllers):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env = {**os.environ, "TMPDIR": str(tmp), "ABS_HIL_PROGRESS": "0"}
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "tools", "run", "--duration", "120", "--out", str(out),
                             *stub_controllers], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True)
    launcher = psutil.Process(proc.pid)
    deadline = time.monotonic() + 60
    children = []
    while time.monotonic() < deadline:     # ABS, EMA and the plant (hosting the bus), and time running
        children = launcher.children(recursive=True)
        if len(children) >= 3 and (out / "bus.log").exists() and (out / "bus.log").stat().st_size > 0:
            break
        time.sleep(0.1)
    else:
        proc.kill()
        pytest.fail(f"the run did not start: {proc.stderr.read().decode()[-500:] if proc.poll() is not None else ''}")
    assert list(tmp.glob("abs-hil-bus-*")), "the bus's private folder should exist while it runs"
    return proc, children, tmp


def test_sigkill_of_the_launcher_leaves_no_process_and_no_folder(tmp_path, stub_controllers):
    proc, children, tmp = _start(tmp_path, stub_controllers)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline and (_alive(children) or list(tmp.iterdir())):
        time.sleep(0.05)
    left = _alive(children)
    for p in left:
        p.kill()
    assert not left, f"still running 2 s after SIGKILL of the launcher: {[p.cmdline()[-3:] for p in left]}"
    assert not list(tmp.iterdir()), f"left in the temporary folder: {list(tmp.iterdir())}"


def test_sighup_of_the_launcher_stops_the_run_cleanly(tmp_path, stub_controllers):
    proc, children, tmp = _start(tmp_path, stub_controllers)
    proc.send_signal(signal.SIGHUP)            # a closed terminal
    code = proc.wait(30)
    assert code == 130
    assert not _alive(children)
    assert not list(tmp.iterdir())
    assert b"Traceback" not in proc.stderr.read()
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert {n["name"]: n["exit_code"] for n in summary["nodes"]} == {"plant": 3, "abs": 3, "ema": 3}, \
        "every node ends as stopped (exit 3), none as failed: the bus the plant hosted closed under the others"


@pytest.mark.hil
@pytest.mark.skipif(sys.version_info < (3, 11), reason="PYTHONSAFEPATH needs Python 3.11")
def test_a_tools_folder_in_the_working_folder_is_not_imported_by_the_children(tmp_path):
    """Nodes, the recorder and campaign workers are `python -m tools...` children: they must import this
    installation, not a user's own `tools` package in the folder the command was run from."""
    (tmp_path / "tools").mkdir()
    (tmp_path / "tools" / "__init__.py").write_text('raise SystemExit("the working folder\'s tools was imported")\n')
    launcher = [sys.executable, "-c", "import sys; sys.path.pop(0); from tools.cli import main; sys.exit(main())"]
    for extra in ([], ["--mil"]):
        r = subprocess.run([*launcher, "run", "--duration", "0.2", "--out", str(tmp_path / f"r{len(extra)}"), *extra],
                           cwd=tmp_path, capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stdout + r.stderr
        assert (tmp_path / f"r{len(extra)}" / "bus.log").stat().st_size > 0
