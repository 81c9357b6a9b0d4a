"""`abs-hil ema-bench`: the paper's §4.1 EMA bench over CAN: a signal generator node in place of the
ABS, the EMA controller node, and the EMA plant. summary.json holds rms_error_kg, max_error_kg,
phase_lag_ms, chattering (RMS second difference of the true pressure, kg, per 1 ms sample),
chattering_current_a (the same of the current command, A), chattering_current_excl_corners_a (the same
away from the reference's corners), rms_current_a and copper_loss_j (of the true motor current), over
the run after its first second (definitions: tools/metrics.py).

Several controllers at once (`--ema pid,pftsmc`) run one after the other into OUT/<controller>/ and
print their metrics side by side."""
from __future__ import annotations

import copy
import json
from pathlib import Path

from tools.cli import busopts
from tools.errors import UserError
from tools.scenario import EMA_VARIANTS, SIGNALS, RunConfig

METRICS = ("rms_error_kg", "max_error_kg", "phase_lag_ms", "chattering", "chattering_current_a",
           "chattering_current_excl_corners_a", "rms_current_a", "copper_loss_j")


def add_subparser(subparsers) -> None:
    parser = subparsers.add_parser("ema-bench", help="EMA pressure tracking bench (paper §4.1)",
                                   description=__doc__)
    parser.add_argument("--signal", default="sine", choices=SIGNALS, help="reference waveform")
    parser.add_argument("--freq", type=float, default=2.0, help="Hz (default 2)")
    parser.add_argument("--low", type=float, default=70.0, help="kg (default 70)")
    parser.add_argument("--high", type=float, default=150.0, help="kg (default 150)")
    parser.add_argument("--ema", dest="ema_variant", default="pftsmc-fuzzy",
                        help=f"EMA controller, or several separated by commas ({', '.join(EMA_VARIANTS)})")
    parser.add_argument("--duration", type=float, default=5.0, help="simulated seconds (default 5)")
    parser.add_argument("--plant-config", help="TOML file of plant parameter overrides")
    parser.add_argument("--ema-calibration", help="EMA calibration TOML (default calibration/ema.toml)")
    busopts.add_run_args(parser)
    busopts.add_bus_socket_arg(parser)
    parser.set_defaults(func=run)


def run(args) -> int:
    variants = [v.strip() for v in args.ema_variant.split(",") if v.strip()]
    unknown = [v for v in variants if v not in EMA_VARIANTS]
    if unknown or not variants:
        raise UserError(f"unknown EMA controller '{','.join(unknown)}': use one or more of {', '.join(EMA_VARIANTS)}")
    if args.low < 0 or args.high <= args.low:
        raise UserError(f"--low {args.low} and --high {args.high} must satisfy 0 <= low < high (kg)")
    base = Path(busopts.out_folder(args))
    cfgs = {v: RunConfig(out=str(base / v if len(variants) > 1 else base), mode="ema-bench", duration=args.duration,
                         realtime=args.realtime, ema_variant=v, signal=args.signal, freq=args.freq, low=args.low,
                         high=args.high, plant_config=args.plant_config, ema_calibration=args.ema_calibration,
                         log_name=args.log_name, tick_timeout_s=args.tick_timeout, bus_socket=args.bus_socket)
            for v in variants}
    checked = {}
    if len(variants) > 1:
        # OUT holds one folder per controller: every run's checks before OUT (an earlier bench) is emptied
        from tools.launcher import preflight
        from tools.outdir import check_out, clear_out

        empty = check_out(base, args.overwrite or args.out is None, subfolders=EMA_VARIANTS)
        for v, cfg in cfgs.items():
            checked[v] = busopts.check(cfg, args)
            if empty:
                preflight(cfg)
        if empty:
            clear_out(base)
    code = 0
    results = {}
    for variant, cfg in cfgs.items():
        code = max(code, busopts.execute(cfg, copy.copy(args), checked.get(variant)))
        results[variant] = json.loads((Path(cfg.out) / "summary.json").read_text())
    window = next(iter(results.values())).get("metrics_window_s") or [1.0, args.duration]
    print(f"{args.signal} {args.freq:g} Hz {args.low:g}-{args.high:g} kg, metrics from {window[0]:g} s to "
          f"{window[1]:g} s:")
    width = max(len(k) for k in METRICS) + 1
    print(f"  {'metric':<{width}}" + "".join(f"{v:>15}" for v in variants))
    for key in METRICS:
        print(f"  {key:<{width}}" + "".join(f"{_value(results[v].get(key)):>15}" for v in variants))
    return code


def _value(v) -> str:
    """A metric of the table; n/a where it is undefined for the run (null in summary.json, docs/campaigns.md)."""
    return "n/a" if v is None else f"{v:.4g}"
