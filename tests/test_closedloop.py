"""System level, in process (tools/closedloop.py): BLF ABS from 72 m/s to standstill on dry and icy runways."""
import math

import pytest

from tools import metrics
from tools.closedloop import ema_bench, reference_signal, simulate


@pytest.fixture(scope="module", params=["dry", "icy"])
def blf_run(request):
    return simulate(runway=request.param, v0=72.0, abs_variant="blf", ema_variant="pftsmc-fuzzy", record_every=2)


@pytest.mark.slow
def test_blf_slip_below_lambda_max_above_10mps(blf_run):
    m = blf_run.metrics
    assert m["max_slip_above_10mps"] < m["lambda_max"]
    assert m["time_above_lambda_max_s"] == 0.0


@pytest.mark.slow
def test_blf_stop_within_3_percent_of_ideal(blf_run):
    m = blf_run.metrics
    assert m["stop_distance_m"] is not None and math.isfinite(m["ideal_stop_distance_m"])
    assert abs(m["distance_vs_ideal"]) <= 0.03
    assert m["mu_utilisation"] > 0.95


@pytest.mark.slow
def test_touchdown_wait_until_wheels_loaded(blf_run):
    tr = blf_run.trace
    for wow, p, mode in zip(tr["wow"], tr["p_cmd"], tr["mode"]):
        if not wow:
            assert p == 0.0
    assert tr["mode"][0] == 0 and 1 in tr["mode"]


@pytest.mark.slow
def test_pid_abs_runs_to_standstill():
    r = simulate(runway="icy", abs_variant="pid", ema_variant="pftsmc", record_every=5)
    assert r.metrics["stop_distance_m"] is not None


def test_direct_pressure_mode_short():
    r = simulate(runway="dry", v0=40.0, duration=2.0, ema_in_loop=False)
    assert len(r.trace["t"]) == 2001 and max(r.trace["p_cmd"]) > 0


@pytest.mark.parametrize("variant", ["pid", "pid-discrete", "pftsmc", "pftsmc-fuzzy"])
def test_ema_bench_tracks_sine(variant):
    r = ema_bench("sine", 2, 70, 150, variant, duration=2.0)
    assert r.metrics["rms_error_kg"] < 10.0
    assert -1.5 < r.metrics["phase_lag_ms"] < 50      # may lead the 2 ms staircase by up to half its period


def test_metrics_definitions():
    dt = 1e-3
    t = [k * dt for k in range(2000)]
    ref = [math.sin(2 * math.pi * 2 * x) for x in t]
    act = [math.sin(2 * math.pi * 2 * (x - 0.010)) for x in t]
    assert abs(metrics.phase_lag_ms(ref, act, dt) - 10.0) < 0.2
    assert metrics.rms_error_kg(ref, ref) == 0.0
    assert metrics.chattering_index(ref) < 1e-3
    alt = [(-1) ** k for k in range(100)]
    assert abs(metrics.chattering_index(alt) - 4.0) < 1e-9
    sm = metrics.stop_metrics([0, 1, 2], [2.0, 1.0, 0.0], [0, 1.5, 2.0], v_stop=0.5)
    assert abs(sm["stop_time_s"] - 1.5) < 1e-9 and abs(sm["stop_distance_m"] - 1.75) < 1e-9
    assert metrics.max_slip_above([0.1, 0.5, 0.2], [20, 5, 11], 10.0) == 0.2
    tri = reference_signal("triangle", 2, 20, 100)
    assert tri(0.0) == 20 and abs(tri(0.25) - 100) < 1e-9
