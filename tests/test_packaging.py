"""A wheel that works (issue 17): every package and every data file the commands read is in the distribution, and
a wheel installed into a fresh venv outside the checkout runs the commands."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tools.datafiles import FOLDERS, PACKAGE

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
SETUPTOOLS = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]


def test_every_package_of_the_source_tree_is_listed():
    found = {".".join(p.parent.relative_to(ROOT).parts) for top in ("tools", "firmware", "plant_sim", "design_models")
             for p in (ROOT / top).rglob("__init__.py")}
    data = {f"{PACKAGE}.{name}" for name in FOLDERS}
    assert set(SETUPTOOLS["packages"]) == found | data
    assert SETUPTOOLS["package-dir"] == {f"{PACKAGE}.{name}": name for name in FOLDERS}


def test_every_data_file_matches_a_package_data_pattern():
    for name in FOLDERS:
        patterns = SETUPTOOLS["package-data"][f"{PACKAGE}.{name}"]
        files = [p for p in (ROOT / name).iterdir() if p.is_file() and p.name != "__init__.py"]
        assert files, name
        unmatched = [p.name for p in files if not any(p.match(pat) for pat in patterns)]
        assert not unmatched, f"{name}/: {unmatched} would not be in the wheel"


def test_data_files_are_found_through_the_installed_package():
    from tools.datafiles import data_file, shipped
    from tools.frames import default_dbc

    assert default_dbc().samefile(ROOT / "dbc" / "abs_hil.dbc")         # editable install: the checkout's file
    assert shipped("campaigns/smoke.toml").samefile(ROOT / "campaigns" / "smoke.toml")
    assert shipped("campaigns/nope.toml") is None and shipped("/etc/passwd") is None
    assert data_file("keys/secoc_test_keys.toml").is_file()


@pytest.mark.slow
def test_wheel_installed_outside_the_checkout_runs_the_commands(tmp_path):
    """Builds the wheel (pip, from the local package index), installs it into a fresh venv and runs `abs-hil run`,
    `abs-hil campaign campaigns/smoke.toml` (the shipped campaign: there is no such file where it runs) and
    `abs-hil busload` in an empty folder. About 1-2 minutes."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("ABS_HIL_", "PYTHON"))}
    env["ABS_HIL_PROGRESS"] = "0"

    def run(*cmd, cwd=tmp_path, timeout=900):
        proc = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True,
                              timeout=timeout)
        assert proc.returncode == 0, f"{' '.join(map(str, cmd))} exited {proc.returncode}:\n" \
                                     f"{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}"
        return proc

    run(sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", tmp_path / "dist", ROOT)
    (wheel,) = (tmp_path / "dist").glob("abs_hil-*.whl")
    venv = tmp_path / "venv"
    run(sys.executable, "-m", "venv", venv)
    run(venv / "bin" / "python", "-m", "pip", "install", "-q", wheel)
    work = tmp_path / "elsewhere"
    work.mkdir()
    abs_hil = venv / "bin" / "abs-hil"
    located = run(venv / "bin" / "python", "-c", "import tools, abs_hil_data.dbc as d; print(tools.__file__, d.__file__)",
                  cwd=work)
    assert str(ROOT) not in located.stdout and "site-packages" in located.stdout, located.stdout
    proc = run(abs_hil, "run", "--duration", "1", "--out", "r", cwd=work)
    assert "sim 1.0 s" in proc.stdout and (work / "r" / "bus.log").stat().st_size > 0, proc.stdout
    proc = run(abs_hil, "campaign", "campaigns/smoke.toml", "--out", "c", "--workers", "2", cwd=work)
    assert "using the shipped campaign" in proc.stderr and "4 pass" in proc.stdout, proc.stdout + proc.stderr
    proc = run(abs_hil, "busload", cwd=work)
    assert "brake bus: " in proc.stdout and "0x0A0 PRESSURE_CMD" in proc.stdout, proc.stdout
