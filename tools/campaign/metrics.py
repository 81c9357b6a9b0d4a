"""Per-run metrics of a campaign, from the run folder only (plant.csv, signals.csv, summary.json, bus.log).

This module is the one place that defines each campaign metric (the table below, `METRICS`); the trace
functions are tools/metrics.py's and the bus load is tools/busload.py's ``measured_load``.

Samples "while braking" are those with weight on wheels and aircraft speed above ``V_MIN_MPS`` (10 m/s,
as tools/closedloop.py: below it the slip of a slow wheel is ill-conditioned and the ABS hands over to
the low-speed logic). Slip is the larger of the two back wheels' at each sample.
"""
from __future__ import annotations

import csv
import functools
import json
import math
import tomllib
from pathlib import Path

from tools import metrics as tm
from tools.scenario import RunConfig

V_MIN_MPS = 10.0
EMA_SETTLE_S = 1.0          # EMA bench: the first second (start transient) is left out of the tracking metrics

# name -> (unit, definition). Criteria may use every name here and the constants of CONSTANTS.
METRICS: dict[str, tuple[str, str]] = {
    "stop_time_s": ("s", "time at which the aircraft speed falls below v_stop (0.5 m/s); none if it does not"),
    "stop_distance_m": ("m", "distance rolled until then"),
    "ideal_stop_distance_m": ("m", "plant_sim.ideal.ideal_stop: mu held at mu* whenever the wheels carry load"),
    "distance_vs_ideal": ("-", "stop_distance_m / ideal_stop_distance_m - 1"),
    "max_slip": ("-", "maximum slip while v > 10 m/s (both wheels)"),
    "max_slip_active": ("-", "maximum slip while v > v_cutout (the ABS's low-speed cut-out, 4 m/s): all of the ABS's range"),
    "time_above_lambda_max_active_s": ("s", "time with slip >= lambda_max while v > v_cutout"),
    "slip_rms_error": ("-", "RMS of slip - lambda_star while braking"),
    "time_above_lambda_max_s": ("s", "time with slip >= lambda_max while v > 10 m/s"),
    "mu_utilisation": ("-", "mean of mu / mu*(runway at x) while braking (mean of both wheels)"),
    "airborne_max_pressure_kg": ("kg", "maximum true brake pressure while weight on wheels is false (plant.csv): "
                                       "touchdown protection; none if the wheels were loaded throughout"),
    "pressure_rms_error_kg": ("kg", "RMS of actual brake pressure (plant) - PRESSURE_CMD (bus)"),
    "pressure_max_error_kg": ("kg", "max |actual - commanded pressure|"),
    "phase_lag_ms": ("ms", "lag of the actual pressure behind the command (cross-correlation peak)"),
    "chattering_p_kg": ("kg", "chattering index of the actual pressure: RMS of its 2nd difference per 1 ms tick"),
    "chattering_i_a": ("A", "chattering index of the motor current command"),
    "deadline_misses": ("-", "lockstep ticks some node did not answer in time (summary.json)"),
    "frames_rejected": ("-", "frames rejected by the nodes' rx checks, all nodes (summary.json)"),
    "bus_load_brake": ("-", "measured load of the brake bus at 1 Mbit/s (bus.log, stuffed bits)"),
    "bus_load_actuator": ("-", "measured load of the actuator bus at 1 Mbit/s"),
    "sim_time_s": ("s", "simulated time"),
    "wall_time_s": ("s", "wall-clock time of the run"),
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
CONSTANTS: dict[str, str] = {
    "lambda_star": "optimal slip of the ABS calibration's runway (calibration/abs.toml runways.*.lambda_ref)",
    "lambda_max": "slip limit of the ABS calibration's runway (runways.*.lambda_max)",
    "mu_star": "peak adhesion of the runway's first segment",
    "v0": "initial speed, m/s",
    "v_cutout": "the ABS calibration's low-speed cut-out (logic.v_cutout_mps), m/s",
}
RUN_ONLY = {"stop_time_s", "stop_distance_m", "ideal_stop_distance_m", "distance_vs_ideal", "max_slip",
            "max_slip_active", "time_above_lambda_max_active_s", "slip_rms_error", "time_above_lambda_max_s",
            "mu_utilisation", "airborne_max_pressure_kg"}


def names() -> set[str]:
    return set(METRICS) | set(CONSTANTS)


# ----------------------------------------------------------------------------- constants of a run
def abs_runway_limits(abs_cal: dict, runway: str) -> tuple[float | None, float | None]:
    """(lambda_star, lambda_max) of `runway` in an ABS calibration dict, None where it has none."""
    table = abs_cal.get("runways", {}).get(runway, {})
    return table.get("lambda_ref"), table.get("lambda_max")


def run_constants(cfg: RunConfig) -> dict:
    from plant_sim import load_config

    plant_cfg = load_config(path=cfg.plant_config, runway=cfg.runway)
    consts: dict = {"v0": cfg.speed, "mu_star": plant_cfg.runway.segments[0].mu_star,
                    "lambda_star": None, "lambda_max": None, "v_cutout": None}
    if cfg.mode == "run":
        from tools.nodes.build import CALIBRATION_DIR

        path = Path(cfg.abs_calibration) if cfg.abs_calibration else CALIBRATION_DIR / "abs.toml"
        if path.exists():
            cal = tomllib.loads(path.read_text())
            lam_s, lam_m = abs_runway_limits(cal, cal.get("runway", plant_cfg.runway.segments[0].preset))
            consts["lambda_star"], consts["lambda_max"] = lam_s, lam_m
            consts["v_cutout"] = cal.get("logic", {}).get("v_cutout_mps")
    return consts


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


@functools.lru_cache(maxsize=32)
def _ideal_cached(plant_toml: str, runway: str, v0: float) -> tuple[float, float]:
    from plant_sim import load_config
    from plant_sim.ideal import ideal_stop

    overrides = tomllib.loads(plant_toml) if plant_toml else None
    return ideal_stop(load_config(runway=runway, overrides=overrides), v0)


def _ideal(plant_config: str | None, runway: str, v0: float, cache_dir: Path | None) -> tuple[float, float]:
    """plant_sim.ideal.ideal_stop (about 1 s of CPU), cached per (plant overrides, runway, v0) in memory
    and, given cache_dir, on disk (shared by a campaign's workers)."""
    import hashlib

    text = Path(plant_config).read_text() if plant_config else ""
    key = hashlib.sha1(json.dumps([text, runway, v0]).encode()).hexdigest()[:16]
    path = Path(cache_dir) / f"ideal-{key}.json" if cache_dir else None
    if path is not None and path.exists():
        try:
            return tuple(json.loads(path.read_text()))
        except ValueError:
            pass
    value = _ideal_cached(text, runway, v0)
    if path is not None:
        import os

        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}")
        tmp.write_text(json.dumps(list(value)))
        os.replace(tmp, path)
    return value


def _nan_to_none(d: dict) -> dict:
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


def extract(run_dir: str | Path, cache_dir: str | Path | None = None) -> dict:
    """Every metric of METRICS (None where not applicable) and the constants, for one run folder."""
    run_dir = Path(run_dir)
    cfg = RunConfig.load(run_dir / "run_config.json")
    summary = json.loads((run_dir / "summary.json").read_text())
    consts = run_constants(cfg)
    m: dict = {k: None for k in METRICS}
    m["deadline_misses"] = summary.get("deadline_misses")
    m["frames_rejected"] = summary.get("frames_rejected")
    m["sim_time_s"] = summary.get("sim_time_s")
    m["wall_time_s"] = summary.get("wall_time_s")
    if summary.get("faults_report"):
        m.update(fault_metrics(summary["faults_report"]))
    log = run_dir / cfg.log_name
    if log.exists() and log.suffix == ".log":
        from tools.busload import measured_load

        for bus, entry in measured_load(log).items():
            m[f"bus_load_{bus}"] = entry["load"]
    plant_csv, signals_csv = run_dir / "plant.csv", run_dir / "signals.csv"
    if not plant_csv.exists():
        return {**_nan_to_none(m), **consts}
    p = read_columns(plant_csv, ["t", "v_x", "x", "slip", "slip2", "mu", "mu2", "p_brake", "wow"])
    if signals_csv.exists():
        s = read_columns(signals_csv, ["t", "PRESSURE_CMD.PressureCmd", "MOTOR_CMD.CurrentCmd"])
        n = min(len(s["t"]), len(p["t"]))
    else:
        s, n = None, 0
    if cfg.mode == "run":
        m.update(_braking_metrics(cfg, p, consts, cache_dir, summary))
    if s is not None and n > 3:
        t, ref, act, cmd = p["t"][:n], s["PRESSURE_CMD.PressureCmd"][:n], p["p_brake"][:n], s["MOTOR_CMD.CurrentCmd"][:n]
        if cfg.mode == "ema-bench":
            settle = min(EMA_SETTLE_S, 0.3 * t[-1])
            keep = [k for k in range(n) if t[k] >= settle]
        else:
            brk = [k for k in range(n) if p["wow"][k] >= 0.5 and p["v_x"][k] > V_MIN_MPS]
            keep = list(range(brk[0], brk[-1] + 1)) if brk else []
        keep = [k for k in keep if math.isfinite(ref[k]) and math.isfinite(cmd[k])]
        if len(keep) > 3:
            dt = (t[keep[-1]] - t[keep[0]]) / (len(keep) - 1)
            tr = tm.tracking_metrics([t[k] for k in keep], [ref[k] for k in keep], [act[k] for k in keep],
                                     [cmd[k] for k in keep], dt)
            m["pressure_rms_error_kg"] = tr["rms_error_kg"]
            m["pressure_max_error_kg"] = tr["max_error_kg"]
            m["phase_lag_ms"] = tr["phase_lag_ms"]
            m["chattering_p_kg"] = tr["chattering_p_kg"]
            m["chattering_i_a"] = tr["chattering_i_a"]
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


def _braking_metrics(cfg: RunConfig, p: dict, consts: dict, cache_dir, summary: dict) -> dict:
    from plant_sim import load_config

    plant_cfg = load_config(path=cfg.plant_config, runway=cfg.runway)
    t, v, x = p["t"], p["v_x"], p["x"]
    slip = [max(a, b) for a, b in zip(p["slip"], p["slip2"])]
    out: dict = {}
    out.update(tm.stop_metrics(t, v, x, v_stop=plant_cfg.v_stop))
    if summary.get("ideal_stop_distance_m") is not None:      # the runtime's postprocess computed it already
        ideal_x = float(summary["ideal_stop_distance_m"])
    else:
        _t, ideal_x = _ideal(cfg.plant_config, cfg.runway, float(cfg.speed), cache_dir)
    out["ideal_stop_distance_m"] = ideal_x
    if out.get("stop_distance_m") is not None and math.isfinite(ideal_x) and ideal_x > 0:
        out["distance_vs_ideal"] = out["stop_distance_m"] / ideal_x - 1.0
    out["max_slip"] = tm.max_slip_above(slip, v, V_MIN_MPS)
    v_cut = consts.get("v_cutout")
    if v_cut is not None:
        out["max_slip_active"] = tm.max_slip_above(slip, v, v_cut)
    braking = [k for k in range(len(t)) if p["wow"][k] >= 0.5 and v[k] > V_MIN_MPS]
    lam_s, lam_m = consts.get("lambda_star"), consts.get("lambda_max")
    if braking and lam_s is not None:
        out["slip_rms_error"] = tm.rms_error_kg([lam_s] * len(braking), [slip[k] for k in braking])
    if lam_m is not None:
        out["time_above_lambda_max_s"] = tm.time_above(t, slip, lam_m, v, V_MIN_MPS)
        if v_cut is not None:
            out["time_above_lambda_max_active_s"] = tm.time_above(t, slip, lam_m, v, v_cut)
    airborne = [pb for pb, w in zip(p["p_brake"], p["wow"]) if w < 0.5]
    out["airborne_max_pressure_kg"] = max(airborne) if airborne else None
    segs = plant_cfg.runway
    mu_norm = [0.5 * (a + b) / segs.segment_at(xx).mu_star for a, b, xx in zip(p["mu"], p["mu2"], x)]
    out["mu_utilisation"] = tm.mu_utilisation(mu_norm, [int(w >= 0.5) for w in p["wow"]], 1.0, v, V_MIN_MPS)
    return out
