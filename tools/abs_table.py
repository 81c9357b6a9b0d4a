"""ABS slip table and PID tuning grid with the in-process closed loop (tools.closedloop.simulate, EMA in the loop).

    python -m tools.abs_table                 # BLF and PID, both calibrations, dry/icy, 30/50/72 m/s (markdown)
    python -m tools.abs_table --pid-grid      # the PID tuning grid, scheduled and fixed gains (markdown)

Calibrations: `default` = calibration/abs.toml (both laws speed-scheduled), `paper` = calibration/abs-paper.toml
(the paper's unscheduled BLF and a fixed-gain PID). Metrics of the plant's truth, slip = the larger of the two
back wheels': max slip above the cut-out (4 m/s) and above 10 m/s, time with slip >= lambda_max above 4 m/s,
stop distance vs plant_sim.ideal.ideal_stop, RMS slip tracking error (slip - the ABS's reference lambda_r) in
ANTISKID above 10 m/s.
"""
from __future__ import annotations

import argparse
import math
from typing import Mapping

from firmware.abs import ANTISKID
from tools import metrics
from tools.closedloop import simulate
from tools.datafiles import data_file
from tools.tomlio import load_toml

CALIBRATIONS = {"default": "calibration/abs.toml", "paper": "calibration/abs-paper.toml"}
SPEEDS = (30.0, 50.0, 72.0)
RUNWAYS = ("dry", "icy")
V_CUTOUT = 4.0
V_BRAKING = 10.0


def calibration(name: str) -> dict:
    return load_toml(data_file(CALIBRATIONS[name]))


def slip_metrics(runway: str, v0: float, variant: str, cal: Mapping, extra: Mapping | None = None) -> dict:
    """One landing roll with `cal` (a whole ABS calibration dict, `extra` merged over it)."""
    over = {k: v for k, v in cal.items() if k not in ("variant", "runway")}
    if extra:
        over = {**over, **{k: ({**over.get(k, {}), **v} if isinstance(v, Mapping) else v) for k, v in extra.items()}}
    res = simulate(runway, v0, abs_variant=variant, abs_overrides=over)
    tr, m = res.trace, res.metrics
    slip = [max(a, b) for a, b in zip(tr["slip"], tr["slip2"])]
    lam_max = m["lambda_max"]
    active = [k for k, (mode, v) in enumerate(zip(tr["mode"], tr["v_x"])) if mode == ANTISKID and v > V_BRAKING]
    rms = math.sqrt(sum((slip[k] - tr["slip_ref"][k]) ** 2 for k in active) / len(active)) if active else math.nan
    return {"max_slip_4": metrics.max_slip_above(slip, tr["v_x"], V_CUTOUT),
            "max_slip_10": metrics.max_slip_above(slip, tr["v_x"], V_BRAKING),
            "t_above_max_4": metrics.time_above(tr["t"], slip, lam_max, tr["v_x"], V_CUTOUT),
            "lambda_max": lam_max, "dist_ratio": 1.0 + m["distance_vs_ideal"], "rms_err": rms,
            "overflows": res.info["abs_overflows"]}


def cases() -> list[tuple[str, str, str, dict | None]]:
    """(calibration, law, label, extra overrides): both laws in both calibrations, and for comparison the
    default's scheduled PID gains with the schedule switched off (a PID tuned for the schedule, not for fixed gains)."""
    out = [(c, v, "", None) for c in CALIBRATIONS for v in ("blf", "pid")]
    default_pid = calibration("default")["pid"]
    out.append(("paper", "pid", " (default's gains, unscheduled)",
                {"pid": {"kp_kg": default_pid["kp_kg"], "ki_kg_s": default_pid["ki_kg_s"], "v_sched_mps": 0.0}}))
    return out


def slip_table() -> str:
    rows = ["| calibration | law | runway | v0 m/s | max slip > 4 m/s | max slip > 10 m/s | λmax | t ≥ λmax (> 4 m/s) s "
            "| stop / ideal | RMS slip − λr |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for cal_name, variant, label, extra in cases():
        cal = calibration(cal_name)
        for runway in RUNWAYS:
            for v0 in SPEEDS:
                r = slip_metrics(runway, v0, variant, cal, extra)
                rows.append(f"| {cal_name} | {variant}{label} | {runway} | {v0:.0f} | {r['max_slip_4']:.4f} | "
                            f"{r['max_slip_10']:.4f} | {r['lambda_max']} | {r['t_above_max_4']:.3f} | "
                            f"{r['dist_ratio']:.4f} | {r['rms_err']:.1e} |")
    return "\n".join(rows)


PID_GRID_KP = (500.0, 1500.0, 4000.0, 10000.0)
PID_GRID_KI = (5000.0, 20000.0, 60000.0, 150000.0)


def pid_grid(v0: float = 72.0, kps=PID_GRID_KP, kis=PID_GRID_KI, structures=("scheduled", "fixed")) -> str:
    """Every (kp, ki) of the grid, scheduled (v_sched 30 m/s) and fixed, dry and icy from v0. Criterion of the
    tuning: the smallest RMS slip error (above 10 m/s, summed over both runways) with 0 s above lambda_max
    above the cut-out on both."""
    cal = calibration("default")
    rows = ["| PID | kp kg | ki kg/s | dry: max slip > 4, t ≥ λmax s, RMS err | icy: max slip > 4, t ≥ λmax s, "
            "RMS err | admissible | Σ RMS err |", "|---|---|---|---|---|---|---|"]
    for sched_name, vs in (("scheduled", 30.0), ("fixed", 0.0)):
        if sched_name not in structures:
            continue
        for kp in kps:
            for ki in kis:
                extra = {"pid": {"kp_kg": kp, "ki_kg_s": ki, "v_sched_mps": vs}}
                r = {rw: slip_metrics(rw, v0, "pid", cal, extra) for rw in RUNWAYS}
                ok = all(x["t_above_max_4"] == 0.0 for x in r.values())
                cells = " | ".join(f"{x['max_slip_4']:.4f}, {x['t_above_max_4']:.3f}, {x['rms_err']:.2e}" for x in r.values())
                rows.append(f"| {sched_name} | {kp:.0f} | {ki:.0f} | {cells} | {'yes' if ok else 'no'} | "
                            f"{sum(x['rms_err'] for x in r.values()):.2e} |")
    return "\n".join(rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.abs_table", description=__doc__.splitlines()[0])
    ap.add_argument("--pid-grid", action="store_true", help="the PID tuning grid instead of the slip table")
    ap.add_argument("--kp", help="grid kp values, kg (comma-separated; default %(default)s)",
                    default=",".join(f"{x:g}" for x in PID_GRID_KP))
    ap.add_argument("--ki", help="grid ki values, kg/s (comma-separated; default %(default)s)",
                    default=",".join(f"{x:g}" for x in PID_GRID_KI))
    ap.add_argument("--structure", choices=("scheduled", "fixed"), action="append",
                    help="grid only this PID structure (repeatable; default both)")
    args = ap.parse_args(argv)
    if args.pid_grid:
        nums = lambda text: tuple(float(x) for x in text.split(","))   # noqa: E731
        print(pid_grid(kps=nums(args.kp), kis=nums(args.ki), structures=args.structure or ("scheduled", "fixed")))
    else:
        print(slip_table())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
