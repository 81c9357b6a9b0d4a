"""`benchmarks/bench_bus.py --quick`, the README's bus benchmark in its short form (the README test leaves the
6.5-minute full one out): every step runs and prints its numbers. Nothing here judges a speed (benchmarks print
figures, tests do not time them): only that the figures are there and mean something."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = [pytest.mark.slow, pytest.mark.hil]


def number(text: str) -> float:
    return float(text.replace(",", ""))


def test_bench_bus_quick_prints_every_step():
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_bus.py"), "--quick"], cwd=ROOT,
                          capture_output=True, text=True, timeout=900)
    out = proc.stdout
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "Traceback" not in out + proc.stderr
    rates = [number(r) for r in re.findall(r"([\d,]+) round trips/s", out) + re.findall(r"([\d,]+)/s \(", out)]
    assert len(rates) == 3 and min(rates) > 0, out
    sep, mil = (number(m) for m in re.findall(r"([\d,]+) ticks/s", out)[:2])
    assert sep > 0 and mil > 0
    # a tick is 1 ms: the real-time factor printed beside each rate is ticks/s / 1000
    factors = [float(f) for f in re.findall(r"ticks/s = ([\d.]+)x", out)]
    assert factors == pytest.approx([sep / 1000, mil / 1000], abs=0.006)
    e2e = re.search(r"\(10\.0 s simulated\) end to end: separate processes ([\d.]+) s \(loop ([\d.]+) s\), "
                    r"--mil ([\d.]+) s \(loop ([\d.]+) s\)", out)
    assert e2e, out
    wall_sep, loop_sep, wall_mil, loop_mil = (float(g) for g in e2e.groups())
    assert 0 < loop_sep <= wall_sep and 0 < loop_mil <= wall_mil         # the loop is part of the run's wall time
    jitter = re.search(r"tick jitter p50 ([\d.]+) ms, p99 ([\d.]+) ms, max ([\d.]+) ms; missed deadlines (\d+)", out)
    assert jitter, out
    p50, p99, worst, _ = (float(g) for g in jitter.groups())
    assert p50 <= p99 <= worst
    nodes = dict(re.findall(r"(plant|abs|ema) [\d.]+ us CPU/tick, ([\d.]+) MiB", out))
    assert set(nodes) == {"plant", "abs", "ema"} and all(float(v) > 0 for v in nodes.values()), out
