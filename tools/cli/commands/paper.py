"""`abs-hil paper --out DIR`: the paper's §4 experiments (Figs 8-11) as a campaign; writes fig8.png ...
fig11.png, table.md (metrics beside the paper's statements) and the campaign reports. docs/reproduction.md."""
from __future__ import annotations

import time

from tools.errors import UserError


def add_subparser(subparsers) -> None:
    parser = subparsers.add_parser(
        "paper", help="reproduce the paper's §4 experiments: fig8.png ... fig11.png and table.md",
        description="Run the paper's section 4 campaign (Fig 8: EMA sine PID vs proposed; Fig 9: EMA triangle "
                    "with/without fuzzy; Figs 10, 11: dry/icy braking from 72 m/s, PID vs proposed ABS) and "
                    "draw the figures laid out like the paper's. Exit code 1 when a run errors or a criterion "
                    "fails (the proposed ABS must keep max_slip_above_10ms < lambda_max).")
    parser.add_argument("--out", default="runs/paper", help="output folder (default runs/paper)")
    parser.add_argument("--workers", type=int, default=None, help="parallel runs (default: the cores)")
    parser.add_argument("--mil", action="store_true",
                        help="every run in one process (model in the loop; the default since the runs' frames "
                             "are byte-identical either way)")
    parser.add_argument("--processes", action="store_true",
                        help="the eight figure runs as separate processes over the default bus (slower)")
    parser.add_argument("--resume", action="store_true", help="keep finished runs of a previous --out")
    parser.add_argument("--overwrite", action="store_true",
                        help="--out may hold earlier work: empty it once every check has passed (otherwise that is an "
                             "error; --resume continues it instead)")
    parser.add_argument("--recompute", action="store_true",
                        help="keep finished runs of --out, recompute their metrics, redraw figures and table")
    parser.add_argument("--quick", action="store_true",
                        help="short runs (EMA 1.2 s, braking 1 s from 40 m/s): checks the tooling, not the paper")
    parser.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="run on a Dask scheduler")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar (same as --quiet)")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)


def run(args) -> int:
    from tools.campaign.paper import run_paper
    from tools.cli.commands.campaign import prepare_out
    from tools.progress import require_module, resume_hint, writable_folder

    if args.mil and args.processes:
        raise UserError("--mil and --processes: give one of them (the default is --mil)")
    if args.workers is not None and args.workers < 1:
        raise UserError(f"--workers {args.workers}: give 1 or more")
    require_module("matplotlib", "the paper's figures")
    prepare_out(args)
    writable_folder(args.out)
    t0 = time.monotonic()
    with resume_hint(f"abs-hil paper --out {args.out} --resume", args.debug):
        summary = run_paper(args.out, workers=args.workers, mil=not args.processes, resume=args.resume, quick=args.quick,
                            scheduler=args.scheduler, progress=not (args.no_progress or args.quiet),
                            recompute=args.recompute)
    c = summary["counts"]
    if summary["interrupted"]:
        print(f"paper: interrupted after {time.monotonic() - t0:.0f} s; continue with --resume")
        return 130
    print(f"paper: {summary['total']} runs, {c['pass']} pass, {c['fail']} fail, {c['error']} error in "
          f"{time.monotonic() - t0:.0f} s")
    for name, res in summary.get("figures", {}).items():
        print(f"  {name}: {res}")
    print(f"  table: {args.out}/table.md; reports: {args.out}/report.md, report.html, junit.xml")
    if c["error"]:
        print(f"  rerun only the failed runs with: abs-hil paper --out {args.out} --resume")
    return summary["exit_code"]
