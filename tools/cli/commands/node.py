"""`abs-hil node {plant,abs,ema,siggen}`: one node alone in the foreground, on the given bus.

Start the controller nodes first and the plant last: the plant owns time and starts it.
On the default bus, first start a server with `abs-hil bus-server PATH` and pass
`-i abs_hil_local --bus-kwargs socket=PATH` to every node (its channels are brake and actuator).
Nodes of one run may share `--out`: the plant's files there are the plant's to check (and, with --overwrite, to
clear); a controller refuses only its own earlier `node-ROLE.json` / `nvm-ROLE.json` without --overwrite.
`--abs-law FILE.py:CLASS` runs your own control law in the ABS node (README: replace a node with your own).
"""
from __future__ import annotations

import json
import sys
from functools import partial
from pathlib import Path

from tools.cli import busopts
from tools.cli.commands.run import add_scenario_args, pilot_points
from tools.errors import UserError
from tools.nodes.build import ROLES
from tools.scenario import ABS_VARIANTS, RunConfig


def add_subparser(subparsers) -> None:
    parser = subparsers.add_parser("node", help="run one node (plant, abs, ema, siggen) alone on a bus",
                                   description=__doc__)
    parser.add_argument("role", choices=ROLES, help="which node")
    add_scenario_args(parser)
    parser.add_argument("--abs", dest="abs_variant", default="blf", choices=ABS_VARIANTS, help="ABS controller")
    parser.add_argument("--ema-bench", action="store_true", help="plant: EMA-only bench mode (signal generator)")
    busopts.add_run_args(parser)
    parser.set_defaults(func=run)


def run(args) -> int:
    from tools.diag.nvm import nvm_path
    from tools.nodes.process import run_node, stats_path
    from tools.outdir import check_out, check_shared_out, clear_out, remove_files
    from tools.progress import writable_folder

    if args.mil:
        raise UserError("--mil runs all nodes in one process: use `abs-hil run --mil`")
    cfg = RunConfig(
        out=busopts.out_folder(args), runway=args.runway, speed=args.speed, duration=args.duration, realtime=args.realtime,
        mode="ema-bench" if args.ema_bench else "run", abs_variant=args.abs_variant,
        ema_variant=args.ema_variant, pilot_demand_kg=args.pilot_demand_kg,
        pilot_profile=pilot_points(args.pilot_profile), plant_config=args.plant_config,
        abs_calibration=args.abs_calibration, ema_calibration=args.ema_calibration, log_name=args.log_name,
        tick_timeout_s=args.tick_timeout, abs_law=args.abs_law, ema_law=args.ema_law)
    cfg.buses, needs_server = busopts.resolve_buses(args)
    if needs_server:
        raise UserError("a node alone needs a running bus: start `abs-hil bus-server /tmp/abs-hil.sock` and pass "
                        "-i abs_hil_local --bus-kwargs socket=/tmp/abs-hil.sock, or use -i socketcan -c vcan0")
    cfg.validate()
    out = Path(cfg.out)
    if args.role == "plant":
        # the plant owns the folder; its recorder opens these before it connects: kept when emptying
        recording = (cfg.log_name, "signals.csv", "plant.csv")
        connected = partial(clear_out, out, keep=recording) if check_out(out, args.overwrite) else lambda: None
    else:
        # a controller shares it with the plant started after it: only its own stats and NVM are its to check
        stale = check_shared_out(out, (stats_path(out, args.role), nvm_path(out, args.role)), args.overwrite)
        connected = partial(remove_files, stale)
    writable_folder(str(out))

    print(f"{args.role}: waiting on {', '.join(s['channel'] for s in cfg.buses.values())} (Ctrl-C stops)", flush=True)
    stats = run_node(args.role, cfg, connected)
    print(json.dumps({k: v for k, v in stats.items() if not isinstance(v, dict)}))
    lost = stats.get("lost_nodes") or []
    if lost:
        from tools.nodes.plant_node import LOST_AFTER_MISSES

        them = "them" if len(lost) > 1 else "it"
        print(f"plant: lost {' and '.join(lost)} (no answer {LOST_AFTER_MISSES} ticks in a row; "
              f"{stats.get('deadline_misses', 0)} deadline misses): the run went on without {them}; start the "
              "controller nodes first and the plant last, and keep them running", file=sys.stderr)
        return 1
    return 0

