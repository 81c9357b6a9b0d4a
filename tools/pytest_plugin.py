"""pytest plugin (entry point ``abs_hil``): the ``hil`` fixture runs scenarios on the bench from a test.

    def test_icy(hil):
        r = hil.run(runway="icy", speed=40, duration=3)
        assert r.max_slip_above_10ms < 0.07

``hil.run(**fields)`` takes the fields of a campaign scenario (docs/campaigns.md: runway, speed, duration,
abs, ema, pilot_kg, mode, signal, plant={...}, abs_calibration={...}, criteria=[...], mil, ...), validates
them like a campaign file, runs the scenario on its own isolated bus (separate processes; ``mil=True`` or
``--hil-mil`` for one process) and returns a :class:`HilRun` whose attributes are the campaign metrics
(tools/campaign/metrics.py). Every run's folder (bus.log, plant.csv, signals.csv, summary.json) is kept under
``--hil-out`` (default ``.hil-runs/``), one folder per test, and a failing test's report names them.
"""
from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest

RUNS_KEY = "abs_hil_runs"


def pytest_addoption(parser):
    group = parser.getgroup("abs-hil", "abs-hil HIL bench")
    group.addoption("--hil-out", default=None, metavar="DIR",
                    help="folder for the runs of the hil fixture (default: .hil-runs under the rootdir)")
    group.addoption("--hil-mil", action="store_true", default=False,
                    help="hil fixture: run every node in one process (model in the loop) unless a test says mil=")


def pytest_configure(config):
    config.addinivalue_line("markers", "hil: multi-process closed-loop runs over a real python-can bus")


class HilRunError(AssertionError):
    """The run itself failed (a node died, set-up error): not a criterion, the bench."""


class HilRun:
    """One finished run: metrics as attributes (``r.max_slip_above_10ms``), ``r.dir`` its folder, ``r.status``
    ('pass'/'fail' by its criteria), ``r.criteria``, ``r.summary`` (summary.json)."""

    def __init__(self, block: dict, run_dir: Path):
        self.block = block
        self.dir = run_dir
        self.metrics: dict = dict(block.get("metrics") or {})
        self.status: str = block["status"]
        self.criteria: list = block.get("criteria") or []
        self.failure = block.get("failure")

    @property
    def summary(self) -> dict:
        import json

        return json.loads((self.dir / "summary.json").read_text())

    @property
    def passed(self) -> bool:
        return self.status == "pass"

    def column(self, name: str, file: str = "plant.csv") -> list[float]:
        from tools.campaign.metrics import read_columns

        return read_columns(self.dir / file, [name])[name]

    def __getattr__(self, name: str):
        metrics = self.__dict__.get("metrics", {})
        if name in metrics:
            return metrics[name]
        from tools.campaign.metrics import names

        if name in names():
            return None
        raise AttributeError(f"HilRun has no metric '{name}'; metrics: {', '.join(sorted(metrics))}")

    def __repr__(self) -> str:
        return f"HilRun({self.block['id']!r}, {self.status}, dir={str(self.dir)!r})"


class Hil:
    def __init__(self, base: Path, mil_default: bool):
        self.base = base
        self.mil_default = mil_default
        self.runs: list[HilRun] = []
        self.started: list[Path] = []

    def run(self, **fields) -> HilRun:
        from tools.campaign.spec import parse_campaign
        from tools.campaign.worker import execute, scenario_dir

        n = len(self.started) + 1
        sid = str(fields.pop("id", f"run{n}"))
        fields.setdefault("mil", self.mil_default)
        camp = parse_campaign({"scenario": [{"id": sid, **fields}]}, path=f"hil.run({sid})")
        sc = camp.scenarios[0]
        run_dir = scenario_dir(self.base, sc)
        self.started.append(run_dir)
        block = execute(sc, self.base)
        if block.get("failure") == "interrupted":
            raise KeyboardInterrupt
        run = HilRun(block, run_dir)
        self.runs.append(run)
        if block["status"] == "error":
            raise HilRunError(f"HIL run {sid} failed: {str(block.get('failure')).splitlines()[0]}; "
                              f"logs in {run_dir}")
        return run


def _test_folder(item) -> str:
    return re.sub(r"[^A-Za-z0-9._=-]+", "-", item.nodeid).strip("-")[:150]


@pytest.fixture
def hil(request) -> Hil:
    """Run HIL scenarios from a test: ``r = hil.run(runway="icy"); assert r.max_slip_above_10ms < 0.07``."""
    config = request.config
    root = Path(config.getoption("--hil-out") or Path(config.rootpath) / ".hil-runs")
    base = root / _test_folder(request.node)
    shutil.rmtree(base, ignore_errors=True)
    h = Hil(base, bool(config.getoption("--hil-mil")))
    request.node.stash[_RUNS] = h
    yield h


_RUNS = pytest.StashKey[Hil]()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    h = item.stash.get(_RUNS, None)
    if h is None or not h.started or not report.failed:
        return
    lines = []
    by_dir = {r.dir: r for r in h.runs}
    for d in h.started:
        r = by_dir.get(d)
        files = ", ".join(p.name for p in sorted(d.glob("*")) if p.is_file() and p.suffix in (".log", ".csv", ".json")) \
            if d.exists() else "(no folder)"
        head = f"{d}" + (f"  [{r.status}]" if r else "  [did not finish]")
        lines.append(head)
        lines.append(f"    files: {files}")
        if r is not None:
            for c in r.criteria:
                if not c["passed"]:
                    lines.append(f"    criterion failed: {c['expr']} ({c['detail']})")
            if r.failure:
                lines.append(f"    failure: {str(r.failure).splitlines()[0]}")
    report.sections.append(("abs-hil runs (logs kept)", "\n".join(lines)))
