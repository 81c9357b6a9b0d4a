"""The README's commands, run as written in a fresh clone (ABS_HIL_README=1; .ci/run sets it).

Every ```sh block of README.md is run as one bash script (set -e) in a clone of this repository, in README
order, with this environment's `python` and `abs-hil` first on PATH, and must exit 0 and leave the outputs it
promises (OUTPUTS below: a block without an entry fails the test, so a new README command needs one). Not run:
the README's test command (it is this suite) and the native SocketCAN block (root and a kernel with CAN;
tests/test_vcan.py runs its `abs-hil run -i socketcan` and candump in the VM), the VM block (tests/test_vcan.py
boots its VM through that same `abs-hil vm` command) and `bench_bus.py` (6.5 min of timing; tests/test_benchmarks.py
runs its --quick); the can-utils block (log2asc) is skipped with the reason where can-utils is not installed (the
README marks it optional with its install command). The ```python block (the pytest fixture example) runs as a
test file of its own. `test_first_install_*` checks what the README's first command installs: a fresh venv
with `pip install -e .` only (no extras) runs the commands that need plots.

Runs about 5 minutes on the 2-core CI machine (the paper campaign, the fault campaign and the icy stop are
most of it).
"""
from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"

pytestmark = [pytest.mark.readme, pytest.mark.slow,
              pytest.mark.skipif(not os.environ.get("ABS_HIL_README"),
                                 reason="the README's commands take ~5 min: set ABS_HIL_README=1 (CI does)")]

# first line of each ```sh block -> the files (relative to the clone) it must leave, and text its output must hold
OUTPUTS: dict[str, tuple[list[str], list[str]]] = {
    "pip install -e . && abs-hil run --runway dry --out runs/dry": (
        ["runs/dry/bus.log", "runs/dry/plant.csv", "runs/dry/signals.csv", "runs/dry/summary.json"],
        ["stopped at", "max slip above 10 m/s"]),
    "abs-hil run --runway icy --out runs/icy": (
        ["runs/icy/summary.json", "runs/bench-sine/pid/summary.json", "runs/bench-sine/pftsmc/summary.json",
         "runs/plant-dry.csv"], ["rms_error_kg", "brake"]),
    "abs-hil run --duration 5 --bus-socket /tmp/abs-run.sock --out runs/observed & run=$!": (
        ["runs/observed/bus.log", "runs/observed-live.log"], ["Connected to LocalBus", "is over"]),
    "abs-hil a2l --ecu abs --out runs/abs.a2l": (
        ["runs/abs.a2l", "runs/xcp/summary.json", "runs/xcp/calibration-abs.toml", "runs/xcp-slip.csv"],
        ["blf.k1: 60.0 -> 45.0", "samples of 2 measurement(s)"]),
    "abs-hil bus-server /tmp/abs-hil.sock & server=$!": (
        ["runs/hand/bus.log", "runs/hand/plant.csv", "runs/hand/node-abs.json", "runs/hand/node-ema.json"],
        ["default bus serving on /tmp/abs-hil.sock", '"name": "plant"']),
    "python -m can.player -i virtual --ignore-timestamps runs/dry/bus.log": (
        ["runs/dry/decoded.txt", "runs/dry/plot.png", "runs/dry/bus-logconvert.blf"], []),
    "log2asc -I runs/dry/bus.log -O runs/dry/bus-can-utils.asc brake actuator": (
        ["runs/dry/bus-can-utils.asc"], []),
    "abs-hil paper --out runs/paper": (
        ["runs/paper/fig8.png", "runs/paper/fig9.png", "runs/paper/fig10.png", "runs/paper/fig11.png",
         "runs/paper/table.md", "runs/faults/report.md", "runs/faults/junit.xml", "runs/fuzz/bus.log"],
        ["paper: 19 runs", "campaign faults", "-> OK"]),
    "python benchmarks/bench_plant.py": ([], ["plant steps/s", "us/step"]),
    "abs-hil run --speed 8 --duration 30 --bus-socket /tmp/abs-diag.sock --out runs/diag -q & run=$!": (
        ["runs/diag/nvm-abs.json", "runs/diag/nvm-ema.json"],
        ["F195 software_version: EMA-FW 01.00.00", "0101 ABS_STATUS.Mode", "0 DTC(s) with status & 0x08"]),
}
# blocks that need a program pip does not install: skipped with the reason where it is missing (CI installs it)
NEEDS = {"log2asc -I runs/dry/bus.log -O runs/dry/bus-can-utils.asc brake actuator":
         ("log2asc", "can-utils is not installed (the README marks it optional: sudo apt-get install -y can-utils; "
                     ".ci/setup-vcan.sh installs it)")}
NOT_RUN = {
    "pip install -e '.[test]' && python -m pytest -q -rs": "the README's test command: this suite",
    "sudo modprobe vcan": "root and a kernel with CAN; tests/test_vcan.py runs these commands in the VM",
    # a second VM boot (~4 min) for what the first already runs: tests/test_vcan.py boots through `abs-hil vm`
    # itself and runs `abs-hil run -i socketcan -c vcan0` (and candump) in it
    "abs-hil vm --rwdir runs --timeout 1200 -- abs-hil run -i socketcan -c vcan0 --duration 1 --out runs/vm":
        "tests/test_vcan.py boots the VM with this command and runs abs-hil run on vcan0 in it",
    # ~6.5 min of timing (a 60 s real-time run, the paper's campaign): tests/test_benchmarks.py runs its --quick
    "python benchmarks/bench_bus.py": "tests/test_benchmarks.py runs it with --quick (the same steps, shorter)",
}


def sh_blocks(text: str, lang: str = "sh") -> list[str]:
    return [m.group(1).strip() for m in re.finditer(rf"```{lang}\n(.*?)```", text, re.S)]


def test_every_sh_block_is_run_or_says_why_not():
    for block in sh_blocks(README.read_text()):
        first = block.splitlines()[0]
        assert first in OUTPUTS or first in NOT_RUN, f"README block without a check in tests/test_readme.py: {first}"


@pytest.fixture(scope="module")
def clone(tmp_path_factory) -> Path:
    """A fresh clone of this repository (its committed files), or a copy where it is not a git checkout."""
    dest = tmp_path_factory.mktemp("readme") / "abs-hil"
    if (ROOT / ".git").exists() and shutil.which("git"):
        subprocess.run(["git", "clone", "-q", str(ROOT), str(dest)], check=True, timeout=300)
    else:
        shutil.copytree(ROOT, dest, ignore=shutil.ignore_patterns("runs", ".hil-runs", ".vm", "__pycache__", ".git"))
    return dest


def run_block(clone: Path, script: str, timeout: float, env: dict | None = None) -> subprocess.CompletedProcess:
    """The block in a session of its own, its output in files: a block that fails while a process it started in
    the background still runs (a bus server) fails at once, and that process goes with it."""
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
           **(env or {})}
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(["bash", "-e", "-c", script], cwd=clone, env=env, stdout=out, stderr=err,
                                text=True, start_new_session=True)
        try:
            proc.wait(timeout=timeout)
        finally:
            end_session(proc.pid)
            proc.wait()
        out.seek(0)
        err.seek(0)
        return subprocess.CompletedProcess(proc.args, proc.returncode, out.read(), err.read())


def end_session(pgid: int, grace_s: float = 3.0) -> None:
    """What a block's session still runs is asked to stop (SIGTERM, as the block's own `kill` does), then killed
    after `grace_s`: a SIGKILL at once would cut short a server's exit that the block's last line began (the bus
    server's socket would stay behind in /tmp)."""
    for sig, wait_s in ((signal.SIGTERM, grace_s), (signal.SIGKILL, 0.0)):
        try:
            os.killpg(pgid, sig)
        except ProcessLookupError:
            return
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            try:
                os.killpg(pgid, 0)
            except ProcessLookupError:
                return
            time.sleep(0.05)


def check_block(clone: Path, first: str, script: str, timeout: float = 3600) -> None:
    sockets = [Path(m) for m in re.findall(r"/tmp/[\w.-]+\.sock", script)]
    new_sockets = [s for s in sockets if not s.exists()]
    proc = run_block(clone, script, timeout)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"README block `{first}` exited {proc.returncode}:\n{out[-3000:]}"
    assert "Traceback" not in out, out[-3000:]
    left = [str(s) for s in new_sockets if s.exists()]
    assert not left, f"README block `{first}` left its socket(s) behind: {left}"
    files, texts = OUTPUTS[first]
    missing = [f for f in files if not (clone / f).is_file() or not (clone / f).stat().st_size]
    assert not missing, f"README block `{first}` left no {missing}:\n{out[-2000:]}"
    for text in texts:
        assert text in out, f"README block `{first}`: no {text!r} in its output:\n{out[-2000:]}"


def blocks_in_order() -> list[tuple[str, str]]:
    out = []
    for block in sh_blocks(README.read_text()):
        first = block.splitlines()[0]
        if first in OUTPUTS:
            out.append((first, block))
    return out


def test_readme_sh_blocks_run_as_written(clone):
    skipped = []
    for first, block in blocks_in_order():
        script = block
        if first.startswith("pip install -e . && "):
            script = block[len("pip install -e . && "):]      # installed already: the rest as written
        if first in NEEDS and shutil.which(NEEDS[first][0]) is None:
            skipped.append(f"{first}: {NEEDS[first][1]}")
            continue
        check_block(clone, first, script)
    if skipped:
        pytest.skip("; ".join(skipped))


def test_readme_pytest_example_passes(clone):
    (example,) = sh_blocks(README.read_text(), "python")
    path = clone / "test_readme_example.py"
    path.write_text(example + "\n")
    proc = run_block(clone, f"python -m pytest -q -p no:cacheprovider {path.name}", 900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]
    assert "1 passed" in proc.stdout


def test_first_install_has_what_the_commands_need(clone, tmp_path):
    """The README's first command installs the project without extras; the commands that draw (paper, campaign
    reports, cantools plot) must work with that alone."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    py = venv / "bin" / "python"
    pip = subprocess.run([str(py), "-m", "pip", "install", "-q", "-e", str(clone)], capture_output=True, text=True,
                         timeout=1800)
    assert pip.returncode == 0, pip.stdout[-2000:] + pip.stderr[-2000:]
    env = {"PATH": f"{venv / 'bin'}{os.pathsep}{os.environ.get('PATH', '')}"}
    script = ("abs-hil paper --quick --mil --out runs/first-install-paper\n"
              "abs-hil run --duration 8 --mil --out runs/first-install-run\n"
              "python -m cantools plot dbc/abs_hil.dbc 'WHEEL_SPEED.Omega1' -o runs/first-install-run/plot.png "
              "< runs/first-install-run/bus.log\n")
    proc = subprocess.run(["bash", "-e", "-c", script], cwd=clone, env={**os.environ, **env}, capture_output=True,
                          text=True, timeout=1800)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    for f in ("runs/first-install-paper/fig10.png", "runs/first-install-paper/table.md",
              "runs/first-install-run/plot.png"):
        assert (clone / f).is_file(), f
