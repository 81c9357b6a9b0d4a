"""A run's metrics, accumulated tick by tick while it runs (no second pass over plant.csv, signals.csv or
bus.log afterwards). The plant node feeds one sample per tick: the truth row of plant.csv and the commands
as the bench's checking receiver accepted them at that tick (the signals.csv row of the same tick).

Definitions are those of docs/campaigns.md (the campaign metric table, tools/campaign/metrics.py):
"braking" samples have weight on wheels and v > 10 m/s; slip is the larger of the two back wheels'.
Scalar metrics are updated in place; the tracking metrics (RMS/max error, phase lag, chattering) need the
whole window, so the three series they use are kept as compact float arrays and evaluated once at the end.
"""
from __future__ import annotations

import math
from array import array

V_MIN_MPS = 10.0            # "braking" and "max slip above 10 m/s": above this speed
V_SLIP_MPS = 0.5            # all-speeds slip maximum: above this speed (slip of a stopped wheel is 0/0)
EMA_SETTLE_S = 1.0          # EMA bench: the first second (start transient) is left out of the tracking metrics

# plant_sim.CSV_COLUMNS indices
_T, _VX, _SLIP, _MU, _P, _X, _SLIP2, _MU2, _I, _WOW = 0, 1, 3, 4, 6, 7, 9, 10, 13, 17


WHEEL_LOCK_SLIP = 0.95     # "wheel lock": slip at or above this
FAILSAFE_MODE = 3          # ABS_STATUS.Mode FAILSAFE_PILOT (DBC value table)


class _Segment:
    """Slip metrics of one runway segment, over the samples with the aircraft on it (plant truth x)."""

    __slots__ = ("x_start", "preset", "lambda_star", "lambda_max", "mu_star", "t_enter", "v_enter", "max_slip_10",
                 "max_slip_active", "time_above_10", "time_above_active", "t_last_above", "lock_s", "t_settled",
                 "max_slip_settled")

    def __init__(self, seg, first: bool) -> None:
        self.x_start, self.preset = seg.x_start, seg.preset
        self.lambda_star, self.lambda_max, self.mu_star = seg.lambda_star, seg.lambda_max, seg.mu_star
        self.t_enter = self.v_enter = None
        self.max_slip_10 = self.max_slip_active = self.max_slip_settled = math.nan
        self.time_above_10 = self.time_above_active = 0.0
        self.t_last_above = None
        # "settled": from the first sample under the surface's bound on (a later segment entered with the slip above
        # its bound, a jump to lower friction, first needs the time a released brake takes); the first segment at once
        self.t_settled = 0.0 if first else None
        self.lock_s = 0.0

    def result(self, dt: float, v_cut) -> dict:
        active = v_cut is not None
        return {"x_start_m": self.x_start, "preset": self.preset, "lambda_star": self.lambda_star,
                "lambda_max": self.lambda_max, "mu_star": self.mu_star, "entered_s": self.t_enter,
                "v_enter_mps": self.v_enter, "max_slip": self.max_slip_10,
                "max_slip_active": self.max_slip_active if active else None,
                "time_above_lambda_max_s": self.time_above_10,
                "time_above_lambda_max_active_s": self.time_above_active if active else None,
                "recovery_s": (0.0 if self.t_last_above is None else self.t_last_above + dt - self.t_enter)
                if active and self.t_enter is not None else None,
                "first_recovery_s": (self.t_settled - self.t_enter if self.t_settled is not None else None)
                if active and self.t_enter is not None else None,
                "max_slip_settled_active": self.max_slip_settled if active else None,
                "wheel_lock_s": self.lock_s if active else None}


class BrakingMetrics:
    """Slip, adhesion and pressure-tracking metrics of a braking run. Slip bounds are those of the runway segment
    under the aircraft (plant truth: RunwaySegment.lambda_max, the design bound of each surface), also per segment."""

    def __init__(self, runway, lambda_star: float | None, lambda_max: float | None, v_cutout: float | None) -> None:
        self.runway = runway                       # plant_sim Runway (the segment under the aircraft)
        # the ABS calibration's runway table (None with runway = "auto"): kept for the report
        self.lambda_star_cal, self.lambda_max_cal, self.v_cutout = lambda_star, lambda_max, v_cutout
        self.max_slip_all = 0.0
        self.max_slip_10 = math.nan
        self.max_slip_active = math.nan
        self.max_ratio_active = math.nan
        self.time_above_10 = 0.0
        self.time_above_active = 0.0
        self.lock_s = 0.0
        self.n_braking = 0
        self.slip_err2 = 0.0
        self.mu_norm_sum = 0.0
        self._t_prev: float | None = None
        self.segments = [_Segment(s, k == 0) for k, s in enumerate(runway.segments)]
        self.failsafe_s = 0.0
        self._seg_x = [s.x_start for s in runway.segments]
        self._seg_k = 0                   # the segment under the aircraft (x only grows: no search per row)
        self.ref, self.act, self.cmd = array("d"), array("d"), array("d")
        self.first_braking: int | None = None
        self.last_braking: int | None = None
        self.airborne_max_p: float | None = None      # touchdown protection: true pressure without weight on wheels
        # where the aircraft first reaches the ABS's cut-out speed (the end of the ABS's range): the first sample
        # at or below it (to 1 tick); compared with the ideal stop to the same speed
        self.cutout_t: float | None = None
        self.cutout_x: float | None = None

    def _segment_at(self, x: float) -> "_Segment":
        k, xs = self._seg_k, self._seg_x
        while k + 1 < len(xs) and x >= xs[k + 1]:
            k += 1
        self._seg_k = k
        return self.segments[k]

    def add(self, row, p_cmd: float, i_cmd: float, abs_mode: float | None = None) -> None:
        t, v = row[_T], row[_VX]
        if not row[_WOW] and (self.airborne_max_p is None or row[_P] > self.airborne_max_p):
            self.airborne_max_p = row[_P]
        slip = row[_SLIP] if row[_SLIP] >= row[_SLIP2] else row[_SLIP2]
        dt = 0.0 if self._t_prev is None else t - self._t_prev
        self._t_prev = t
        seg = self._segment_at(row[_X])
        if seg.t_enter is None:
            seg.t_enter, seg.v_enter = t, v
        lam_max = seg.lambda_max
        if v > V_SLIP_MPS and slip > self.max_slip_all:
            self.max_slip_all = slip
        v_cut = self.v_cutout
        if v_cut is not None and v > v_cut:
            if not slip <= self.max_slip_active:          # also replaces the initial nan
                self.max_slip_active = slip
            if not slip <= seg.max_slip_active:
                seg.max_slip_active = slip
            if not slip / lam_max <= self.max_ratio_active:
                self.max_ratio_active = slip / lam_max
            if slip >= lam_max:
                self.time_above_active += dt
                seg.time_above_active += dt
                seg.t_last_above = t
            elif seg.t_settled is None:
                seg.t_settled = t
            if seg.t_settled is not None and not slip <= seg.max_slip_settled:
                seg.max_slip_settled = slip
            if slip >= WHEEL_LOCK_SLIP:
                self.lock_s += dt
                seg.lock_s += dt
        elif v_cut is not None and self.cutout_t is None:
            self.cutout_t, self.cutout_x = t, row[_X]
        if abs_mode == FAILSAFE_MODE:
            self.failsafe_s += dt
        if v > V_MIN_MPS:
            if not slip <= self.max_slip_10:
                self.max_slip_10 = slip
            if not slip <= seg.max_slip_10:
                seg.max_slip_10 = slip
            if slip >= lam_max:
                self.time_above_10 += dt
                seg.time_above_10 += dt
            if row[_WOW]:
                k = len(self.ref)
                if self.first_braking is None:
                    self.first_braking = k
                self.last_braking = k
                self.n_braking += 1
                self.slip_err2 += (slip - seg.lambda_star) ** 2
                if seg.mu_star > 0:
                    self.mu_norm_sum += 0.5 * (row[_MU] + row[_MU2]) / seg.mu_star
        self.ref.append(p_cmd)
        self.act.append(row[_P])
        self.cmd.append(i_cmd)

    def result(self, dt: float) -> dict:
        active = self.v_cutout is not None
        segs = [s.result(dt, self.v_cutout) for s in self.segments]
        later = [s["recovery_s"] for s in segs[1:] if s["recovery_s"] is not None]
        out = {"max_slip_all_speeds": self.max_slip_all, "max_slip_above_10ms": self.max_slip_10,
               "max_slip_active": self.max_slip_active if active else None,
               "time_above_lambda_max_s": self.time_above_10,
               "time_above_lambda_max_active_s": self.time_above_active if active else None,
               "max_slip_ratio_active": self.max_ratio_active if active else None,
               "wheel_lock_time_s": self.lock_s if active else None,
               "max_slip_settled_active": max((s["max_slip_settled_active"] for s in segs
                                               if s["max_slip_settled_active"] is not None
                                               and math.isfinite(s["max_slip_settled_active"])), default=None)
               if active else None,
               "failsafe_time_s": self.failsafe_s,
               "jump_recovery_s": max(later) if later else None,
               "slip_rms_error": math.sqrt(self.slip_err2 / self.n_braking) if self.n_braking else None,
               "mu_utilisation": self.mu_norm_sum / self.n_braking if self.n_braking else None,
               "airborne_max_pressure_kg": self.airborne_max_p,
               "v_cutout_mps": self.v_cutout, "cutout_time_s": self.cutout_t, "cutout_distance_m": self.cutout_x}
        if self.first_braking is not None:
            window = slice(self.first_braking, self.last_braking + 1)
            out.update(_tracking(self.ref[window], self.act[window], self.cmd[window], dt, prefix="pressure_"))
        out = _finite(out)
        out["segments"] = [_finite(s) for s in segs]
        return out


class BenchMetrics:
    """Pressure tracking of the EMA bench after the settle time (paper §4.1), and its effort (the true motor
    current; copper loss with the winding resistance `r_ohm`)."""

    def __init__(self, settle_s: float = EMA_SETTLE_S, r_ohm: float | None = None) -> None:
        self.settle_s = settle_s
        self.r_ohm = r_ohm
        self.ref, self.act, self.cmd, self.current = array("d"), array("d"), array("d"), array("d")
        self.t_first: float | None = None
        self.t_last: float | None = None

    def add(self, row, p_cmd: float, i_cmd: float, abs_mode: float | None = None) -> None:
        t = row[_T]
        if t < self.settle_s - 1e-9:
            return
        if self.t_first is None:
            self.t_first = t
        self.t_last = t
        self.ref.append(p_cmd)
        self.act.append(row[_P])
        self.cmd.append(i_cmd)
        self.current.append(row[_I])

    def result(self, dt: float) -> dict:
        if len(self.ref) < 3:
            return {"ema_bench": f"too short for metrics: run longer than the settle time ({self.settle_s:g} s)"}
        out = _finite(_tracking(self.ref, self.act, self.cmd, dt, current=self.current, r_ohm=self.r_ohm))
        out["metrics_window_s"] = [self.settle_s, round(self.t_last, 3)]
        return out


def _tracking(ref, act, cmd, dt: float, prefix: str = "", current=None, r_ohm: float | None = None) -> dict:
    """tools.metrics.tracking_metrics over the samples where the command was known (accepted on the bus)."""
    from tools import metrics as tm

    keep = [k for k in range(len(ref)) if math.isfinite(ref[k]) and math.isfinite(cmd[k])]
    if len(keep) < 4:
        return {}
    r, a, c = [ref[k] for k in keep], [act[k] for k in keep], [cmd[k] for k in keep]
    cur = [current[k] for k in keep] if current is not None else None
    m = tm.tracking_metrics(None, r, a, c, dt, current=cur, r_ohm=r_ohm)
    if prefix:
        # a braking run's command follows the wheels, not a tracking signal: no lag to measure (docs/campaigns.md)
        return {"pressure_rms_error_kg": m["rms_error_kg"], "pressure_max_error_kg": m["max_error_kg"],
                "phase_lag_ms": None, "chattering_p_kg": m["chattering_p_kg"],
                "chattering_i_a": m["chattering_i_a"]}
    out = {"rms_error_kg": m["rms_error_kg"], "max_error_kg": m["max_error_kg"], "phase_lag_ms": m["phase_lag_ms"],
           "chattering": m["chattering_p_kg"], "chattering_current_a": m["chattering_i_a"],
           "chattering_current_excl_corners_a": m["chattering_i_excl_corners_a"], "rms_current_a": m["rms_current_a"]}
    if r_ohm is not None:
        out["copper_loss_j"] = m["copper_loss_j"]
    return out


BENCH_DIGITS = {"rms_error_kg": 4, "max_error_kg": 4, "phase_lag_ms": 3, "chattering": 5, "chattering_current_a": 5,
                "chattering_current_excl_corners_a": 5, "rms_current_a": 4, "copper_loss_j": 3}


def rounded(metrics: dict) -> dict:
    """The EMA bench metrics as summary.json gives them (far below their resolution: 1/16 kg, 1/1024 A)."""
    return {k: round(v, BENCH_DIGITS[k]) if k in BENCH_DIGITS and isinstance(v, float) else v
            for k, v in metrics.items()}


def _finite(d: dict) -> dict:
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}
