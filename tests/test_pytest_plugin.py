"""The `hil` pytest fixture: a HIL test as a pytest function, logs kept and named in the failure report."""
from __future__ import annotations

import pytest

pytest_plugins = ["pytester"]
pytestmark = pytest.mark.hil

TESTS = '''
def test_icy_ok(hil):
    r = hil.run(runway="icy", speed=40.0, duration=0.5)
    assert r.max_slip_above_10ms < 0.07
    assert r.max_slip == r.max_slip_above_10ms          # the old name, kept for one release
    assert r.lambda_max == 0.07 and r.dir.exists() and (r.dir / "bus.log").exists()

def test_icy_too_strict(hil):
    r = hil.run(id="strict", runway="icy", speed=40.0, duration=0.5, criteria=["max_slip < 0.001"])
    assert r.passed

def test_bad_field(hil):
    hil.run(runwya="icy")
'''


def test_hil_fixture(pytester):
    pytester.makepyfile(test_inner=TESTS)
    out = pytester.path / "runs"
    result = pytester.runpytest("--hil-mil", f"--hil-out={out}", "-p", "no:cacheprovider")
    result.assert_outcomes(passed=1, failed=2)
    text = result.stdout.str()
    assert "abs-hil runs (logs kept)" in text
    strict_dirs = list((out / "test_inner.py-test_icy_too_strict" / "scenarios").glob("strict-*"))
    assert len(strict_dirs) == 1 and (strict_dirs[0] / "plant.csv").exists()
    assert str(strict_dirs[0]) in text
    assert "criterion failed: max_slip < 0.001" in text
    assert "unknown field 'runwya'; did you mean 'runway'" in text
    ok_dirs = list((out / "test_inner.py-test_icy_ok" / "scenarios").glob("run1-*"))
    assert ok_dirs and (ok_dirs[0] / "summary.json").exists()    # kept for passing tests too
