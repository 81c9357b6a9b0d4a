"""Pure metric functions on traces (sequences sampled at a constant period unless a time column is given).

Definitions (docs/firmware.md repeats them):

* ``rms_error_kg`` / ``max_error_kg``: RMS / max of |actual - reference|.
* ``phase_lag_ms``: the lag (ms) maximising the cross-correlation of the mean-removed reference (a fixed
  window trimmed by the maximum lag at both ends) with the shifted actual (positive: the actual lags),
  refined by a parabola through the three best lags. Undefined (nan, null in summary.json) when the maximum is
  at the window's edge (no lag within +-200 ms explains the actual: a braking run's command is no tracking
  signal) or the reference is constant (nothing to lag), never the window's limit.
* ``chattering_index``: RMS of the second difference x[k+1] - 2 x[k] + x[k-1] of a signal sampled at the
  1 ms base tick, in the signal's unit. A smooth 2 Hz, 40 kg-amplitude sine has 0.006 kg; a 1 kg
  sample-to-sample alternation has 4 kg. Applied to the actual pressure (kg) and the current command (A).
* ``rms_current_a``: RMS of the true motor current (A; plant.csv ``i_motor``), the effort the tracking costs.
* ``copper_loss_j``: winding heat R * sum(i^2) * dt over the window (J), R the plant's stator resistance.
* ``corner_mask`` / ``chattering_index_excl_corners``: the chattering index over the samples farther than
  ``window`` samples from a corner of the reference, a corner being a sample where the reference's second
  difference at its own update period P (r[k] - 2 r[k-P] + r[k-2P]) exceeds ``threshold`` (default 3 LSB of
  PressureCmd, 0.1875 kg: a smooth reference's quantisation gives at most 2 LSB; a 2 Hz 70-150 kg sine
  has 0.025 kg and never triggers it, each corner of a 2 Hz 20-100 kg triangle 1.28 kg). It measures
  chattering that the reference does not explain; the corners' transients are excluded.
* ``stop_metrics``: time and distance where v crosses v_stop (linear interpolation).
* ``max_slip_above`` / ``time_above``: over samples with v > v_min.
* ``mu_utilisation``: mean(mu) / mu* over samples with weight on wheels and v > v_min.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np


def rms_error_kg(ref: Sequence[float], act: Sequence[float]) -> float:
    e = np.asarray(act, float) - np.asarray(ref, float)
    return float(np.sqrt(np.mean(e * e))) if e.size else math.nan


def max_error_kg(ref: Sequence[float], act: Sequence[float]) -> float:
    e = np.abs(np.asarray(act, float) - np.asarray(ref, float))
    return float(e.max()) if e.size else math.nan


def phase_lag_ms(ref: Sequence[float], act: Sequence[float], dt: float, max_lag_ms: float = 200.0) -> float:
    r = np.asarray(ref, float)
    a = np.asarray(act, float)
    r = r - r.mean()
    a = a - a.mean()
    n = len(r)
    kmax = min((n - 2) // 3, int(round(max_lag_ms * 1e-3 / dt)))
    if kmax < 1:
        return math.nan
    lags = np.arange(-kmax, kmax + 1)
    if np.ptp(np.asarray(ref, float)[kmax: n - kmax]) == 0:
        return math.nan                     # a constant reference: no lag to find
    rw = r[kmax: n - kmax]                  # one fixed window of the reference against shifted actuals
    c = np.array([np.dot(rw, a[kmax + k: n - kmax + k]) for k in lags])
    i = int(np.argmax(c))
    if i in (0, len(c) - 1):
        return math.nan                     # the peak is the window's limit, not a lag
    frac = 0.0
    y0, y1, y2 = c[i - 1], c[i], c[i + 1]
    den = y0 - 2 * y1 + y2
    if den != 0:
        frac = 0.5 * (y0 - y2) / den
    return float((lags[i] + frac) * dt * 1e3)


def chattering_index(x: Sequence[float]) -> float:
    v = np.asarray(x, float)
    if v.size < 3:
        return math.nan
    d2 = v[2:] - 2 * v[1:-1] + v[:-2]
    return float(np.sqrt(np.mean(d2 * d2)))


def rms_current_a(current: Sequence[float]) -> float:
    i = np.asarray(current, float)
    return float(np.sqrt(np.mean(i * i))) if i.size else math.nan


def copper_loss_j(current: Sequence[float], r_ohm: float, dt: float) -> float:
    i = np.asarray(current, float)
    return float(r_ohm * np.sum(i * i) * dt)


def corner_mask(ref: Sequence[float], period: int = 2, threshold: float = 0.1875, window: int = 20) -> np.ndarray:
    """True at samples within `window` samples of a corner of the reference (module docstring)."""
    r = np.asarray(ref, float)
    n = r.size
    corner = np.zeros(n, bool)
    if n > 2 * period:
        d2 = r[2 * period:] - 2 * r[period:-period] + r[:-2 * period]
        corner[period: n - period] = np.abs(d2) > threshold      # centred on the middle sample
    if not corner.any():
        return corner
    near = np.convolve(corner.astype(float), np.ones(2 * window + 1), mode="same") > 0
    return near


def chattering_index_excl_corners(x: Sequence[float], ref: Sequence[float], period: int = 2,
                                  threshold: float = 0.1875, window: int = 20) -> float:
    v = np.asarray(x, float)
    if v.size < 3:
        return math.nan
    d2 = v[2:] - 2 * v[1:-1] + v[:-2]
    keep = ~corner_mask(ref, period, threshold, window)[1:-1]
    return float(np.sqrt(np.mean(d2[keep] ** 2))) if keep.any() else math.nan


def tracking_metrics(t: Sequence[float], ref: Sequence[float], act: Sequence[float],
                     cmd: Sequence[float], dt: float, current: Sequence[float] | None = None,
                     r_ohm: float | None = None) -> dict:
    """The EMA bench metrics; rms_current_a and copper_loss_j of the true motor current `current` (of the
    command when it is not given; copper loss only with the winding resistance r_ohm)."""
    cur = cmd if current is None else current
    return {
        "rms_error_kg": rms_error_kg(ref, act),
        "max_error_kg": max_error_kg(ref, act),
        "phase_lag_ms": phase_lag_ms(ref, act, dt),
        "chattering_p_kg": chattering_index(act),
        "chattering_i_a": chattering_index(cmd),
        "chattering_i_excl_corners_a": chattering_index_excl_corners(cmd, ref, window=int(round(0.02 / dt))),
        "rms_current_a": rms_current_a(cur),
        "copper_loss_j": copper_loss_j(cur, r_ohm, dt) if r_ohm is not None else math.nan,
    }


def stop_metrics(t: Sequence[float], v: Sequence[float], x: Sequence[float], v_stop: float = 0.5) -> dict:
    for k in range(1, len(v)):
        if v[k] < v_stop <= v[k - 1]:
            f = (v[k - 1] - v_stop) / (v[k - 1] - v[k])
            return {"stop_time_s": t[k - 1] + f * (t[k] - t[k - 1]),
                    "stop_distance_m": x[k - 1] + f * (x[k] - x[k - 1])}
    return {"stop_time_s": None, "stop_distance_m": None}


def max_slip_above(slip: Sequence[float], v: Sequence[float], v_min: float) -> float:
    vals = [s for s, vv in zip(slip, v) if vv > v_min]
    return max(vals) if vals else math.nan


def time_above(t: Sequence[float], slip: Sequence[float], limit: float, v: Sequence[float], v_min: float) -> float:
    tot = 0.0
    for k in range(1, len(t)):
        if v[k] > v_min and slip[k] >= limit:
            tot += t[k] - t[k - 1]
    return tot


def mu_utilisation(mu: Sequence[float], wow: Sequence[int], mu_star: float, v: Sequence[float], v_min: float) -> float:
    vals = [m for m, w, vv in zip(mu, wow, v) if w and vv > v_min]
    return (sum(vals) / len(vals) / mu_star) if vals and mu_star > 0 else math.nan
