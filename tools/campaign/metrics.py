"""Per-run metrics of a campaign, from the run folder only (summary.json: the run computed them while it ran,
tools/runmetrics.py; nothing re-reads its CSV files or bus log).

This module is the one place that names each campaign metric (the table below, `METRICS`); the trace
functions are tools/metrics.py's, the accumulators tools/runmetrics.py's, the bus load tools/busload.py's.

Samples "while braking" are those with weight on wheels and aircraft speed above ``V_MIN_MPS`` (10 m/s,
as tools/closedloop.py: below it the slip of a slow wheel is ill-conditioned and the ABS hands over to
the low-speed logic). Slip is the larger of the two back wheels' at each sample.
"""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path

from tools.tomlio import load_toml
from tools.scenario import RunConfig

V_MIN_MPS = 10.0
EMA_SETTLE_S = 1.0          # EMA bench: the first second (start transient) is left out of the tracking metrics

# name -> (unit, definition). Criteria may use every name here and the constants of CONSTANTS.
METRICS: dict[str, tuple[str, str]] = {
    "stop_time_s": ("s", "time at which the aircraft speed falls below v_stop (0.5 m/s); none if it does not"),
    "stop_distance_m": ("m", "distance rolled until then"),
    "ideal_stop_distance_m": ("m", "plant_sim.ideal.ideal_stop: mu held at mu* whenever the wheels carry load"),
    "ideal_stop_time_s": ("s", "the ideal stop's time (the same reference)"),
    "time_vs_ideal": ("-", "stop_time_s / ideal_stop_time_s - 1"),
    "distance_vs_ideal": ("-", "stop_distance_m / ideal_stop_distance_m - 1"),
    "cutout_time_s": ("s", "time at which the aircraft speed first falls to v_cutout (the end of the ABS's range, to one "
                           "tick); none if it does not"),
    "cutout_distance_m": ("m", "distance rolled until then"),
    "ideal_cutout_time_s": ("s", "the ideal stop's time down to v_cutout (plant_sim.ideal with v_stop = v_cutout)"),
    "time_vs_ideal_active": ("-", "cutout_time_s / ideal_cutout_time_s - 1: the time vs ideal over the ABS's range (below "
                                  "the cut-out the pilot brakes alone, by design)"),
    "distance_vs_ideal_active": ("-", "cutout_distance_m / the ideal's distance down to v_cutout - 1"),
    "max_slip_above_10ms": ("-", "maximum slip while v > 10 m/s (both wheels): the paper's braking range"),
    "max_slip": ("-", "the same as max_slip_above_10ms (old name, kept for one release: use max_slip_above_10ms)"),
    "max_slip_all_speeds": ("-", "maximum slip at any speed above 0.5 m/s: 1.0 in every full stop (the wheels lock "
                                 "below the ABS's cut-out by design)"),
    "max_slip_active": ("-", "maximum slip while v > v_cutout (the ABS's low-speed cut-out, 4 m/s): all of the ABS's range"),
    "time_above_lambda_max_active_s": ("s", "time with slip >= lambda_max of the surface under the aircraft while v > v_cutout"),
    "slip_rms_error": ("-", "RMS of slip - lambda_star (of the surface under the aircraft) while braking"),
    "time_above_lambda_max_s": ("s", "time with slip >= lambda_max of the surface under the aircraft while v > 10 m/s"),
    "max_slip_ratio_active": ("-", "maximum of slip / lambda_max(surface under the aircraft) while v > v_cutout: < 1 = "
                                   "always under the bound"),
    "jump_recovery_s": ("s", "after each friction jump: from the aircraft reaching the new segment to the end of the "
                             "last sample with slip >= its lambda_max (v > v_cutout), the worst jump; 0 if slip stayed "
                             "under; none without a jump reached"),
    "wheel_lock_time_s": ("s", "time with slip >= 0.95 (a locked wheel) while v > v_cutout"),
    "max_slip_settled_active": ("-", "maximum slip while v > v_cutout, on a runway segment entered with the slip above its "
                                     "lambda_max (a jump to lower friction) only from the first sample back under it "
                                     "(the recovery is recovery_s); per segment on a segmented runway"),
    "recovery_s": ("s", "on a segment after a friction jump: jump_recovery_s of that segment (0 on the first segment and "
                        "without a jump)"),
    "recovery_allowed_s": ("s", "on a segment after a friction jump: the released-brake bound (release_bound_s: a copy of "
                                "the plant from the jump on, the motor driven back at the drive's current limit until the "
                                "pads are off) + RECOVERY_REACTION_S; 0 on the first segment and without a jump"),
    "jump_release_bound_s": ("s", "the worst friction jump's released-brake bound (see recovery_allowed_s); none without "
                                  "a jump reached"),
    "failsafe_time_s": ("s", "time the ABS spent in FAILSAFE_PILOT (ABS_STATUS.Mode as the bench monitor accepted it)"),
    "mu_utilisation": ("-", "mean of mu / mu*(runway at x) while braking (mean of both wheels)"),
    "airborne_max_pressure_kg": ("kg", "maximum true brake pressure while weight on wheels is false (plant.csv): "
                                       "touchdown protection; none if the wheels were loaded throughout"),
    "pressure_rms_error_kg": ("kg", "RMS of actual brake pressure (plant) - PRESSURE_CMD (bus); none without 4 "
                                    "samples of an accepted command"),
    "pressure_max_error_kg": ("kg", "max |actual - commanded pressure|"),
    "phase_lag_ms": ("ms", "EMA bench: lag of the actual pressure behind the command (cross-correlation peak); none "
                           "when the peak is the +-200 ms window's edge or the command is constant, and in braking runs "
                           "(no tracking signal)"),
    "chattering_p_kg": ("kg", "chattering index of the actual pressure: RMS of its 2nd difference per 1 ms tick"),
    "chattering_i_a": ("A", "chattering index of the motor current command"),
    "chattering_i_excl_corners_a": ("A", "the same away from the reference's corners (EMA bench, tools/metrics.py)"),
    "rms_current_a": ("A", "RMS of the true motor current (EMA bench)"),
    "copper_loss_j": ("J", "winding heat R * integral of i^2 dt of the true motor current (EMA bench)"),
    "deadline_misses": ("-", "lockstep ticks some node did not answer in time (summary.json)"),
    "frames_rejected": ("-", "frames rejected by the nodes' rx checks, all nodes (summary.json)"),
    "bus_load_brake": ("-", "measured load of the brake bus at 1 Mbit/s (bus.log, stuffed bits)"),
    "bus_load_actuator": ("-", "measured load of the actuator bus at 1 Mbit/s"),
    "sim_time_s": ("s", "simulated time"),
    "wall_time_s": ("s", "wall-clock time of the run"),
    "host_stalls": ("-", "real time: stalls of the host (a plant tick > 2 ms late, a node silent > 2 ms beyond its "
                         "cycle; summary.json host_stalls, tools/hoststall.py); none in lockstep"),
    "failsafe_s": ("s", "real time: time the ABS spent in FAILSAFE_PILOT (summary.json failsafe_episodes)"),
    "failsafe_after_host_stall_s": ("s", "real time: the part of failsafe_s in episodes that began within the E2E "
                                         "window after a host stall (the machine, not the bench)"),
}
# Runs with faults (summary.json faults_report, tools.faultrun.scalar_metrics); none in a run without faults.
# The fault_* metrics are of the scenario's first fault; fault_detector/fault_reaction are text (report only).
REJECT_REASONS = ("crc", "counter_repeated", "counter_skipped", "dlc", "unknown_id", "mac", "replay", "freshness",
                  "unauthenticated")
FAULT_METRICS: dict[str, tuple[str, str]] = {
    "frames_lost": ("-", "frames sent by all nodes (intruder included) - frames in bus.log; 0 in a sound run"),
    "frames_rejected_total": ("-", "frames rejected by all receivers, every reason (faults_report)"),
    **{f"rejected_{r}": ("-", f"frames rejected for reason '{r}', all receivers") for r in REJECT_REASONS},
    "rejected_spoof_replay": ("-", "rejected_mac + rejected_replay + rejected_freshness"),
    "frames_injected": ("-", "frames the intruder node sent for the scenario's faults"),
    "detection_latency_ms": ("ms", "from the first fault's onset to the first sample of its detecting flag "
                                   "(signals.csv); none if undetected or the fault has no detector"),
    "fault_max_pressure_kg": ("kg", "maximum true brake pressure (plant.csv) from the first fault's onset to its end"),
    "fault_max_slip": ("-", "maximum slip (v > 0.5 m/s) from the first fault's onset to its end"),
    "pressure_cmd_over_pilot_kg": ("kg", "maximum of PRESSURE_CMD - pilot demand as accepted by the EMA (<= 0)"),
    "current_cmd_max_a": ("A", "maximum |MOTOR_CMD current| accepted by the motor drive"),
    "nodes_crashed": ("-", "nodes that exited other than normally or as a fault planned"),
    "fault_detector": ("text", "the first fault's detecting signal (report only)"),
    "fault_reaction": ("text", "the detecting flag and the ABS mode 20 ms later (report only)"),
    "fault_rejected_by_reason": ("text", "rejected frames by reason, e.g. 'crc 12, mac 3' (report only)"),
}
METRICS.update(FAULT_METRICS)
# Diagnostics (tools/diag/checks.py: the run folder's nvm-*.json and diag.json); a scenario's fault_memory and diag
# fields add their own checks to its criteria
DIAG_METRICS: dict[str, tuple[str, str]] = {
    "dtcs_stored": ("-", "DTCs stored (confirmed) in the ECUs' fault memories at the end of the run, both ECUs"),
    "dtcs_abs": ("text", "the ABS's stored DTCs (report only)"),
    "dtcs_ema": ("text", "the EMA's stored DTCs (report only)"),
    "diag_failed": ("-", "scripted tester exchanges that did not get their expected response in time"),
    "diag_rejected_frames": ("-", "frames of the ECUs' diagnostic ids refused (bad ISO-TP, dropped in a flood)"),
    "diag_negative": ("-", "negative responses the ECUs sent (NRCs other than 0x78)"),
    "diag_max_response_ms": ("ms", "the slowest final response of the scripted tester's exchanges (simulated)"),
}
METRICS.update(DIAG_METRICS)
CONSTANTS: dict[str, str] = {
    "lambda_star": "optimal slip of the surface under the aircraft (plant truth; per segment on a segmented runway)",
    "lambda_max": "slip bound of the surface under the aircraft (plant_sim.tyre.LAMBDA_MAX: 0.2 dry, 0.07 icy, else "
                  "1.25 lambda*; per segment on a segmented runway)",
    "mu_star": "peak adhesion of the surface under the aircraft (per segment on a segmented runway)",
    "lambda_star_calibration": "lambda_ref of the ABS calibration's runway table (the former lambda_star); none with "
                               "runway = \"auto\"",
    "lambda_max_calibration": "lambda_max of the ABS calibration's runway table (the former lambda_max); none with "
                              "runway = \"auto\"",
    "v0": "initial speed, m/s",
    "v_cutout": "the ABS calibration's low-speed cut-out (logic.v_cutout_mps), m/s",
}
RUN_ONLY = {"max_slip_settled_active", "recovery_s", "recovery_allowed_s", "jump_release_bound_s", "failsafe_time_s",
            "stop_time_s", "stop_distance_m", "ideal_stop_distance_m", "distance_vs_ideal", "max_slip",
            "max_slip_above_10ms", "max_slip_all_speeds",
            "max_slip_active", "time_above_lambda_max_active_s", "slip_rms_error", "time_above_lambda_max_s",
            "mu_utilisation", "airborne_max_pressure_kg", "max_slip_ratio_active", "jump_recovery_s",
            "wheel_lock_time_s", "ideal_stop_time_s", "time_vs_ideal", "cutout_time_s", "cutout_distance_m",
            "ideal_cutout_time_s", "time_vs_ideal_active", "distance_vs_ideal_active"}
# Evaluated once per runway segment the aircraft reached (a criterion using one of them holds on every segment):
# the slip metrics and the surface's constants of that segment (summary.json metrics "segments").
PER_SEGMENT = ("max_slip", "max_slip_active", "time_above_lambda_max_s", "time_above_lambda_max_active_s",
               "lambda_star", "lambda_max", "mu_star", "max_slip_settled_active", "recovery_s", "recovery_allowed_s")
# What an ABS needs beyond the released-brake bound after a jump to lower friction: to see the slip rise and shed its
# command (docs/campaigns.md, "Friction jumps")
RECOVERY_REACTION_S = 0.1


def names() -> set[str]:
    return set(METRICS) | set(CONSTANTS)


# ----------------------------------------------------------------------------- constants of a run
def run_constants(cfg: RunConfig) -> dict:
    from plant_sim import load_config
    from tools.nodes.build import run_limits

    plant_cfg = load_config(path=cfg.plant_config, runway=cfg.runway)
    first = plant_cfg.runway.segments[0]
    cal = run_limits(cfg)
    return {"v0": cfg.speed, "mu_star": first.mu_star, "lambda_star": first.lambda_star, "lambda_max": first.lambda_max,
            "lambda_star_calibration": cal["lambda_star"], "lambda_max_calibration": cal["lambda_max"],
            "v_cutout": cal["v_cutout"]}


# ----------------------------------------------------------------------------- reading the run folder
def read_columns(path: Path, columns: list[str]) -> dict[str, list[float]]:
    """Float columns of a CSV ('' -> nan); a missing column is all nan."""
    out: dict[str, list[float]] = {c: [] for c in columns}
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader, [])
        idx = {c: header.index(c) if c in header else None for c in columns}
        for row in reader:
            for c, i in idx.items():
                v = row[i] if i is not None and i < len(row) else ""
                out[c].append(float(v) if v not in ("", None) else math.nan)
    return out


def _nan_to_none(d: dict) -> dict:
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


# campaign name -> key of the run's metrics block (summary.json "metrics", computed during the run)
_RUN_METRICS = {"max_slip_above_10ms": "max_slip_above_10ms", "max_slip": "max_slip_above_10ms",
                "max_slip_all_speeds": "max_slip_all_speeds", "max_slip_active": "max_slip_active",
                "time_above_lambda_max_s": "time_above_lambda_max_s",
                "time_above_lambda_max_active_s": "time_above_lambda_max_active_s", "slip_rms_error": "slip_rms_error",
                "mu_utilisation": "mu_utilisation", "pressure_rms_error_kg": "pressure_rms_error_kg",
                "max_slip_ratio_active": "max_slip_ratio_active", "jump_recovery_s": "jump_recovery_s",
                "wheel_lock_time_s": "wheel_lock_time_s", "max_slip_settled_active": "max_slip_settled_active",
                "failsafe_time_s": "failsafe_time_s",
                "pressure_max_error_kg": "pressure_max_error_kg", "phase_lag_ms": "phase_lag_ms",
                "chattering_p_kg": "chattering_p_kg", "chattering_i_a": "chattering_i_a",
                "airborne_max_pressure_kg": "airborne_max_pressure_kg"}
# campaign name -> summary.json key of the EMA bench
_BENCH_METRICS = {"pressure_rms_error_kg": "rms_error_kg", "pressure_max_error_kg": "max_error_kg",
                  "phase_lag_ms": "phase_lag_ms", "chattering_p_kg": "chattering", "chattering_i_a": "chattering_current_a",
                  "chattering_i_excl_corners_a": "chattering_current_excl_corners_a", "rms_current_a": "rms_current_a",
                  "copper_loss_j": "copper_loss_j"}


def extract(run_dir: str | Path, cache_dir: str | Path | None = None) -> dict:
    """Every metric of METRICS (None where not applicable) and the constants, for one run folder. The run
    computed them while it ran (summary.json); nothing here re-reads the run's CSV files or its bus log."""
    run_dir = Path(run_dir)
    cfg = RunConfig.load(run_dir / "run_config.json")
    summary = json.loads((run_dir / "summary.json").read_text())
    consts = run_constants(cfg)
    m: dict = {k: None for k in METRICS}
    for key in ("deadline_misses", "frames_rejected", "sim_time_s", "wall_time_s"):
        m[key] = summary.get(key)
    if summary.get("faults_report"):
        m.update(fault_metrics(summary["faults_report"]))
    if "host_stalls" in summary:            # a real-time run
        episodes = summary.get("failsafe_episodes") or []
        m["host_stalls"] = len(summary["host_stalls"])
        m["failsafe_s"] = round(sum(e["duration_s"] for e in episodes), 3)
        m["failsafe_after_host_stall_s"] = round(sum(e["duration_s"] for e in episodes if e.get("after_host_stall")), 3)
    from tools.diag.checks import diag_metrics

    m.update(diag_metrics(run_dir))
    for bus, entry in (summary.get("bus_load") or {}).items():
        m[f"bus_load_{bus}"] = entry["load"]
    if cfg.mode == "run":
        run = summary.get("metrics") or {}
        m["stop_time_s"], m["stop_distance_m"] = summary.get("stop_time_s"), summary.get("stop_distance_m")
        if m["stop_time_s"] is None:
            m["stop_distance_m"] = None
        m["ideal_stop_distance_m"] = summary.get("ideal_stop_distance_m")
        ideal = m["ideal_stop_distance_m"]
        if m["stop_distance_m"] is not None and ideal is not None and math.isfinite(ideal) and ideal > 0:
            m["distance_vs_ideal"] = m["stop_distance_m"] / ideal - 1.0
        m["ideal_stop_time_s"] = t_ideal = summary.get("ideal_stop_time_s")
        if m["stop_time_s"] is not None and t_ideal is not None and math.isfinite(t_ideal) and t_ideal > 0:
            m["time_vs_ideal"] = m["stop_time_s"] / t_ideal - 1.0
        m["cutout_time_s"], m["cutout_distance_m"] = run.get("cutout_time_s"), run.get("cutout_distance_m")
        m["ideal_cutout_time_s"] = tc = summary.get("ideal_cutout_time_s")
        xc = summary.get("ideal_cutout_distance_m")
        if m["cutout_time_s"] is not None and tc is not None and math.isfinite(tc) and tc > 0:
            m["time_vs_ideal_active"] = m["cutout_time_s"] / tc - 1.0
        if m["cutout_distance_m"] is not None and xc is not None and math.isfinite(xc) and xc > 0:
            m["distance_vs_ideal_active"] = m["cutout_distance_m"] / xc - 1.0
        for name, key in _RUN_METRICS.items():
            m[name] = run.get(key)
        segs = [s for s in run.get("segments") or [] if s.get("entered_s") is not None]
        for k, seg in enumerate(segs):
            bound = seg.get("release_bound_s")
            seg["recovery_allowed_s"] = 0.0 if k == 0 or bound is None else round(bound + RECOVERY_REACTION_S, 4)
            if k == 0:
                seg["recovery_s"] = 0.0
        later = segs[1:]
        m["recovery_s"] = max((s.get("recovery_s") or 0.0 for s in later), default=0.0)
        m["recovery_allowed_s"] = max((s["recovery_allowed_s"] for s in later), default=0.0)
        bounds = [s["release_bound_s"] for s in later if s.get("release_bound_s") is not None]
        m["jump_release_bound_s"] = max(bounds) if bounds else None
        if len(segs) > 1:
            m["segments"] = [{k: s.get(k) for k in ("x_start_m", "preset", "entered_s", "v_enter_mps", "first_recovery_s",
                                                    "release_bound_s", "wheel_lock_s", *PER_SEGMENT)} for s in segs]
    else:
        for name, key in _BENCH_METRICS.items():
            m[name] = summary.get(key)
    return {**_nan_to_none(m), **consts}


def fault_metrics(report: list[dict]) -> dict:
    """The FAULT_METRICS of a run's faults_report (tools.faultrun.fault_report)."""
    from tools.faultrun import scalar_metrics

    m = {k: v for k, v in scalar_metrics(report).items() if k in FAULT_METRICS}
    first = report[1] if len(report) > 1 else {}
    m["fault_detector"] = first.get("detector")
    m["fault_reaction"] = first.get("reaction") or None
    by_reason = report[0]["run"].get("rejected_by_reason", {})
    m["fault_rejected_by_reason"] = ", ".join(f"{k} {v}" for k, v in sorted(by_reason.items()) if v) or None
    return m
