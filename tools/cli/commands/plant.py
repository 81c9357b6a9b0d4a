"""`abs-hil plant`: the plant alone (no CAN, no firmware), brake pressure applied directly at the brake.

    abs-hil plant --runway dry --speed 72 --pressure 60 --duration 30 --out trace.csv
    abs-hil plant --runway icy --pressure-profile demand.csv          # columns t,p_brake (kg)
    abs-hil plant --runway dry --dump-config                          # effective configuration as TOML
"""
from __future__ import annotations

import csv
import math
import sys

from tools.errors import UserError


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser(
        "plant",
        help="run the plant alone with a brake-pressure profile at the brake (EMA bypassed)",
        description="Run the plant simulator alone: no CAN, no firmware; the brake pressure (kg) is applied "
        "directly at both back brakes. Prints the stop time and distance.",
    )
    p.add_argument("--runway", default=None,
                   help="runway preset (dry, icy, dry_asphalt, wet_asphalt, dry_concrete, dry_cobblestone, "
                        "wet_cobblestone, snow, ice) or segments PRESET,X:PRESET,... (e.g. dry,400:icy); "
                        "default: the config file's runway, else dry")
    p.add_argument("--config", metavar="FILE.toml", default=None, help="TOML overrides of the plant configuration")
    p.add_argument("--speed", type=float, default=72.0, help="initial aircraft and wheel speed, m/s (default 72)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--pressure", type=float, default=None, help="constant brake pressure at the brake, kg (default 0)")
    g.add_argument("--pressure-profile", metavar="FILE.csv", default=None,
                   help="brake pressure profile, CSV with columns t,p_brake (s, kg), linear between rows")
    p.add_argument("--duration", type=float, default=None,
                   help="simulated time, s (default: until standstill, at most the config's t_max)")
    p.add_argument("--dt", type=float, default=None, help="plant step, s (default: the config's dt, 0.001)")
    p.add_argument("--out", metavar="FILE.csv", default=None, help="write the truth trace as CSV")
    p.add_argument("--overwrite", action="store_true", help="--out may be an existing file: replace it")
    p.add_argument("--every", type=int, default=1, help="write every N-th step to the CSV (default 1)")
    p.add_argument("--seed", type=int, default=0, help="sensor-noise seed (noise is off by default)")
    p.add_argument("--dump-config", action="store_true", help="print the effective configuration as TOML and exit")
    p.set_defaults(func=run)


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.9g}"
    return str(v)


def run(args) -> int:
    from plant_sim import CSV_COLUMNS, Plant, dump_toml, load_config, pilot

    overrides = {}
    if args.dt is not None:
        if not (args.dt > 0):
            raise UserError(f"--dt {args.dt} must be > 0; give the step in seconds, e.g. 0.001")
        overrides["dt"] = args.dt
        overrides["ema_substep"] = min(5e-5, args.dt)
    cfg = load_config(path=args.config, runway=args.runway, overrides=overrides or None)
    if args.dump_config:
        sys.stdout.write(dump_toml(cfg))
        return 0

    if args.duration is not None and not (args.duration > 0 and math.isfinite(args.duration)):
        raise UserError(f"--duration {args.duration} must be a positive number of seconds")
    if args.every < 1:
        raise UserError(f"--every {args.every} must be >= 1")
    if args.pressure_profile is not None:
        profile = pilot.from_csv(args.pressure_profile, column=None)
    else:
        profile = pilot.constant(0.0 if args.pressure is None else args.pressure)
    if args.out:
        from tools.outdir import check_out_file

        check_out_file(args.out, args.overwrite)

    plant = Plant(cfg, v0=args.speed, seed=args.seed)
    t_end = args.duration if args.duration is not None else cfg.t_max
    dt = cfg.dt
    n_steps = int(round(t_end / dt))
    to_standstill = args.duration is None

    out = None
    writer = None
    if args.out:
        try:
            out = open(args.out, "w", newline="")
        except OSError as exc:
            raise UserError(f"cannot write {args.out} ({exc.strerror}); check the path") from None
        writer = csv.writer(out)
        writer.writerow(CSV_COLUMNS)
    try:
        plant.set_brake_pressure(profile(0.0))
        if writer:
            writer.writerow([_fmt(v) for v in plant.truth_row()])
        every = args.every
        for k in range(1, n_steps + 1):
            plant.step(dt)
            plant.set_brake_pressure(profile(plant.t))  # zero-order hold: p(t) acts on the next step
            if writer and k % every == 0:
                writer.writerow([_fmt(v) for v in plant.truth_row()])
            if to_standstill and plant.stopped:
                if writer and k % every:
                    writer.writerow([_fmt(v) for v in plant.truth_row()])
                break
    finally:
        if out:
            out.close()

    where = f"runway {cfg.runway.name}, v0 {args.speed:g} m/s"
    if plant.stop_time is not None:
        print(f"stopped (v_x < {cfg.v_stop:g} m/s) at t = {plant.stop_time:.3f} s after "
              f"{plant.stop_distance:.2f} m ({where})")
    else:
        print(f"not stopped after {plant.t:.3f} s: v_x = {plant.v_x:.2f} m/s, x = {plant.x:.2f} m ({where})")
    if args.out:
        print(f"wrote {args.out}")
    return 0
