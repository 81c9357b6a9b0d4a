"""`abs-hil run`: plant, ABS and EMA as separate OS processes over CAN (or all in one with --mil)."""
from __future__ import annotations

import json
from pathlib import Path

from tools.cli import busopts
from tools.errors import UserError
from tools.faults import load_faults_file
from tools.scenario import ABS_VARIANTS, EMA_VARIANTS, RunConfig


def add_subparser(subparsers) -> None:
    parser = subparsers.add_parser(
        "run", help="closed-loop braking run: plant, ABS and EMA nodes over CAN",
        description="Run plant, ABS and EMA as separate processes exchanging CAN frames; writes bus.log, "
                    "plant.csv, signals.csv and summary.json to --out. With --faults FILE.toml ([[faults]] tables, "
                    "docs/failsafe.md) summary.json also gets a faults_report (detection latency, reaction, "
                    "excursions, rejected and lost frames).")
    add_run_args(parser)
    parser.set_defaults(func=run)


def add_run_args(parser) -> None:
    """The options of `abs-hil run` (also those of its alias `abs-hil fault-run`)."""
    add_scenario_args(parser)
    parser.add_argument("--abs", dest="abs_variant", default="blf", choices=ABS_VARIANTS, help="ABS controller")
    parser.add_argument("--abs-runway", help="runway the ABS's on-board model is calibrated for, or 'auto': "
                        "estimated online from a conservative prior (default: the plant's runway, known)")
    add_fault_args(parser)
    busopts.add_run_args(parser)
    busopts.add_bus_socket_arg(parser)


def add_fault_args(parser) -> None:
    parser.add_argument("--faults", help="TOML file of [[faults]] tables (docs/failsafe.md)")
    parser.add_argument("--secoc-keys", help="SecOC key file (default keys/secoc_test_keys.toml: TEST keys)")
    parser.add_argument("--seed", type=int, default=0, help="seed of sensor noise and fault draws")
    parser.add_argument("--nvm-from", metavar="DIR", help="start the ECUs' fault memories (NVM) from an earlier run's "
                        "nvm-abs.json / nvm-ema.json (a power cycle; docs/diagnostics.md)")


def add_scenario_args(parser) -> None:
    parser.add_argument("--runway", default="dry", help="runway preset (dry, icy, ...)")
    parser.add_argument("--speed", type=float, default=72.0, help="initial speed, m/s (default 72)")
    parser.add_argument("--duration", type=float, default=None,
                        help="simulated seconds (default: until standstill)")
    parser.add_argument("--ema", dest="ema_variant", default="pftsmc-fuzzy", choices=EMA_VARIANTS,
                        help="EMA controller")
    parser.add_argument("--pilot", dest="pilot_demand_kg", type=float, default=150.0,
                        help="pilot brake demand, kg (default 150: full pedal)")
    parser.add_argument("--pilot-profile", metavar="FILE.csv",
                        help="pilot brake demand over time: CSV with columns t,p_brake (overrides --pilot)")
    parser.add_argument("--plant-config", help="TOML file of plant parameter overrides")
    parser.add_argument("--abs-calibration", help="ABS calibration TOML (default calibration/abs.toml)")
    parser.add_argument("--ema-calibration", help="EMA calibration TOML (default calibration/ema.toml)")
    parser.add_argument("--abs-law", metavar="FILE.py:CLASS",
                        help="your own ABS control law in place of the firmware (init/step on raw integers, "
                             "docs/contracts.md; e.g. examples/my_abs.py:MyAbs)")
    parser.add_argument("--ema-law", metavar="FILE.py:CLASS", help="your own EMA control law, likewise")


def run(args) -> int:
    cfg = RunConfig(
        out=busopts.out_folder(args), runway=args.runway, speed=args.speed, duration=args.duration,
        realtime=args.realtime, abs_variant=args.abs_variant, abs_runway=args.abs_runway, ema_variant=args.ema_variant,
        pilot_demand_kg=args.pilot_demand_kg, pilot_profile=pilot_points(args.pilot_profile),
        plant_config=args.plant_config,
        abs_calibration=args.abs_calibration, ema_calibration=args.ema_calibration,
        log_name=args.log_name, tick_timeout_s=args.tick_timeout, faults=load_faults_file(args.faults),
        secoc_keys=args.secoc_keys, seed=args.seed, abs_law=args.abs_law, ema_law=args.ema_law,
        bus_socket=args.bus_socket, nvm_seed=nvm_seed(args.nvm_from))
    if cfg.faults and args.mil:
        from tools.mil import check_mil_faults

        check_mil_faults(cfg)
    code = busopts.execute(cfg, args)
    if cfg.faults:
        summary_path = Path(cfg.out) / "summary.json"
        if summary_path.exists():
            from tools.faultrun import report_lines

            for line in report_lines(json.loads(summary_path.read_text())):
                print(line)
    return code


def nvm_seed(folder: str | None) -> dict | None:
    """The NVM images of --nvm-from (read now: --out may be the same folder, emptied by --overwrite)."""
    if not folder:
        return None
    from tools.diag.nvm import load_folder

    return load_folder(folder)


def pilot_points(path: str | None) -> list | None:
    """A pilot profile CSV (columns t,p_brake) as [[t, kg], ...] for the run's configuration."""
    if not path:
        return None
    from plant_sim.pilot import from_csv

    profile = from_csv(path)
    return [[t, v] for t, v in zip(profile.times, profile.values)]
