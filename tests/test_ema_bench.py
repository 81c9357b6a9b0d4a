"""The EMA bench in process (tools.closedloop.ema_bench, the paper's §4.1 bench without the bus): the
effort metrics, the default calibration against the PIDs, the paper's gains, and the fuzzy corrector.
The same numbers over the bus: tests/test_ema_bench_cli.py; the table: docs/firmware.md."""
import math
from pathlib import Path

import numpy as np
import pytest

from tools import metrics
from tools.closedloop import ema_bench

PAPER_CAL = Path(__file__).resolve().parents[1] / "calibration" / "ema-paper.toml"
DELAY_1 = {"sensors.pressure.delay": 1}


def sine(variant, **kw):
    return ema_bench("sine", 2, 70, 150, variant, duration=5, **kw).metrics


# ----------------------------------------------------------------------------- metric definitions
def test_effort_metrics_definitions():
    dt = 1e-3
    i = np.full(1000, 2.0)
    assert metrics.rms_current_a(i) == 2.0
    assert abs(metrics.copper_loss_j(i, 2.1, dt) - 2.1 * 4.0 * 1.0) < 1e-12      # R i^2 t
    t = np.arange(2000) * dt
    tri = np.floor(16 * (20 + 80 * np.abs(((t * 2) % 1.0) * 2 - 1))[::2].repeat(2)[:2000] + 0.5) / 16
    mask = metrics.corner_mask(tri, window=20)
    corners = np.flatnonzero(np.abs(np.diff(np.sign(np.diff(tri[::2])))) > 0) * 2
    assert 0.1 < mask.mean() < 0.25 and all(mask[c] for c in corners)   # +-20 ms around each corner
    smooth = np.floor(16 * (110 + 40 * np.sin(2 * np.pi * 2 * t[::2])) + 0.5).repeat(2) / 16
    assert not metrics.corner_mask(smooth).any()                           # a sine has no corner
    inner = metrics.corner_mask(tri, window=18)
    chat = np.where(inner, (-1.0) ** np.arange(2000), 0.0)                 # chattering only at the corners
    assert metrics.chattering_index(chat) > 1.0 and metrics.chattering_index_excl_corners(chat, tri) == 0.0


def test_bench_copper_loss_is_r_times_integral_of_i_squared():
    r = ema_bench("sine", 2, 70, 150, "pftsmc", duration=2)
    i = np.array(r.trace["i"][1000:])
    assert abs(r.metrics["copper_loss_j"] - 2.1 * np.sum(i * i) * 1e-3) < 1e-9
    assert abs(r.metrics["rms_current_a"] - math.sqrt(np.mean(i * i))) < 1e-12


# ----------------------------------------------------------------------------- default calibration
def test_default_pftsmc_fuzzy_tracks_within_half_a_kg_and_beats_the_pids():
    smc, pid, pidd = sine("pftsmc-fuzzy"), sine("pid"), sine("pid-discrete")
    assert smc["rms_error_kg"] <= 0.5 and smc["chattering_i_a"] <= 0.3
    assert smc["rms_error_kg"] < pid["rms_error_kg"] and smc["rms_error_kg"] < pidd["rms_error_kg"]
    assert smc["max_error_kg"] < pid["max_error_kg"]
    # the paper's PID gains relay: the effort metrics see it
    assert pid["chattering_i_a"] > 10.0 and pid["copper_loss_j"] > 5 * smc["copper_loss_j"]
    assert pidd["chattering_i_a"] <= 0.3 and pidd["copper_loss_j"] < 1.2 * smc["copper_loss_j"]


def test_default_pftsmc_fuzzy_beats_the_pid_with_a_tick_of_pressure_sensor_delay():
    smc, pid = sine("pftsmc-fuzzy", plant_overrides=DELAY_1), sine("pid", plant_overrides=DELAY_1)
    assert smc["rms_error_kg"] < pid["rms_error_kg"] and smc["rms_error_kg"] <= 0.5
    assert smc["chattering_i_a"] <= 0.3


# ----------------------------------------------------------------------------- the paper's gains
def test_paper_gains_reproduce_the_weak_reaching_law():
    """k2* = 10 /s (kg units) leaves a lag of milliseconds: the published gains track the sine worse than
    the paper's own PID does here (the claim of Fig 8 does not hold with them); k2 = 200 fixes it."""
    paper = sine("pftsmc", ema_calibration=PAPER_CAL)
    default = sine("pftsmc")
    pid = sine("pid", ema_calibration=PAPER_CAL)
    assert paper["rms_error_kg"] > pid["rms_error_kg"] > default["rms_error_kg"]
    assert paper["phase_lag_ms"] > 2.0 > abs(default["phase_lag_ms"])
    assert paper["chattering_i_a"] < 0.1


# ----------------------------------------------------------------------------- fuzzy corrector
SWITCHING = {"pftsmc": {"tau2": 1500.0}, "fuzzy": {"dtau1_max": 3000.0}}


def table1_tau_swapped():
    from firmware.ema.fuzzy import RULES, rules_text
    return [" ".join(c[0] + {"S": "B", "B": "S", "M": "M"}[c[1]] for c in r.split()) for r in rules_text(RULES)]


@pytest.mark.parametrize("signal, low, high", [("sine", 70, 150), ("triangle", 20, 100)])
def test_table1_as_published_increases_chattering_where_the_switching_term_matters(signal, low, high):
    """tau2 = 1500 (the switching term tau sig(s2)^(5/7) dominates k2 s2) and Delta tau1 up to 3000: Table 1
    puts Delta tau1 = B in the z2 = ZE column, where the state sits, and the chattering grows several
    times over the controller without the corrector; as much as a fixed gain at the same mean does."""
    def run(variant, over):
        r = ema_bench(signal, 2, low, high, variant, duration=3, ema_overrides=over)
        return r.metrics, float(np.mean(r.trace["tau1"][1000:]))
    base, _ = run("pftsmc", SWITCHING)
    fz, tau_mean = run("pftsmc-fuzzy", SWITCHING)
    same_mean, _ = run("pftsmc", {**SWITCHING, "pftsmc": {"tau2": 1500.0, "tau1": tau_mean}})
    key = "chattering_i_excl_corners_a"
    assert fz[key] > 3 * base[key]
    assert abs(fz[key] - same_mean[key]) < 0.25 * same_mean[key]
    swapped, _ = run("pftsmc-fuzzy", {**SWITCHING, "fuzzy": {"dtau1_max": 3000.0, "rules": table1_tau_swapped()}})
    assert base[key] < swapped[key] < fz[key]       # smaller tau labels near the surface: less, never below base
