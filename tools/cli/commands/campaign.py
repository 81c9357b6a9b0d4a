"""`abs-hil campaign FILE --out DIR`: every scenario of a campaign file on its own isolated bus, N at a
time (or on a Dask cluster), with reports; exit code 1 when a criterion fails. Format: docs/campaigns.md."""
from __future__ import annotations

import os
import sys

from tools.errors import UserError


def add_subparser(subparsers) -> None:
    parser = subparsers.add_parser(
        "campaign", help="run a campaign of scenarios (sweeps, criteria, reports)",
        description="Run every scenario of a campaign TOML file, each on its own isolated bus, and write per "
                    "scenario the outputs of `abs-hil run` (OUT/scenarios/<slug>/) and per campaign "
                    "summary.json, report.md, report.html and junit.xml. Exit code 1 when a criterion fails "
                    "or a scenario errors, 130 when interrupted (resume with --resume).")
    parser.add_argument("file", help="campaign (or single scenario) TOML file")
    parser.add_argument("--out", help="output folder (required unless --list)")
    parser.add_argument("--workers", type=int, default=None,
                        help="scenarios run in parallel (default: the file's [campaign] workers, else the cores)")
    parser.add_argument("--resume", action="store_true",
                        help="keep the finished scenarios of a previous run into --out and run only the rest")
    parser.add_argument("--overwrite", action="store_true",
                        help="--out may hold earlier work: empty it once every check has passed (otherwise that is an "
                             "error; --resume continues it instead)")
    parser.add_argument("--recompute", action="store_true",
                        help="with the finished scenarios of --out: recompute their metrics and criteria from their "
                             "run folders (after a change of criteria or metric definitions); runs the rest")
    parser.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                        help="run on this Dask scheduler, one scenario per task (needs dask.distributed)")
    parser.add_argument("--only", nargs="+", metavar="ID", help="run only these scenario ids")
    parser.add_argument("--list", action="store_true", help="validate the file, list its scenarios and exit")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar (same as --quiet)")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)


def run(args) -> int:
    from tools.campaign.runner import run_campaign
    from tools.campaign.spec import load_campaign

    camp = load_campaign(args.file, note=lambda text: print(f"campaign: {text}", file=sys.stderr))
    if args.workers is not None and args.workers < 1:
        raise UserError(f"--workers {args.workers}: give 1 or more")
    if args.only:
        unknown = [i for i in args.only if i not in {s.id for s in camp.scenarios}]
        if unknown:
            raise UserError(f"--only: no scenario '{unknown[0]}' in {args.file}; see abs-hil campaign {args.file} --list")
    if args.list:
        for sc in camp.scenarios:
            print(f"{sc.id}\t{sc.slug}")
        print(f"{len(camp.scenarios)} scenarios in {args.file}")
        return 0
    if not args.out:
        raise UserError("--out is missing: give the output folder, e.g. --out runs/campaign")
    if args.scheduler and not args.scheduler.startswith(("tcp://", "tls://", "inproc://", "ucx://")):
        raise UserError(f"--scheduler {args.scheduler}: give a Dask scheduler address like tcp://127.0.0.1:8786")
    from tools.progress import resume_hint, writable_folder

    prepare_out(args)
    writable_folder(args.out)
    with resume_hint(f"abs-hil campaign {args.file} --out {args.out} --resume", args.debug):
        summary = run_campaign(camp, args.out, workers=args.workers, resume=args.resume, scheduler=args.scheduler,
                               progress=not (args.no_progress or args.quiet), only=args.only,
                               recompute=args.recompute)
    from tools.campaign.report import _failed, margin_lines

    c = summary["counts"]
    rate = f", {summary['scenarios_per_min']:.1f} scenarios/min" if summary.get("scenarios_per_min") else ""
    print(f"campaign {summary['campaign']}: {summary['total']} scenarios, {c['pass']} pass, {c['fail']} fail, "
          f"{c['error']} error{' (interrupted: continue with --resume)' if summary['interrupted'] else ''}; "
          f"{summary['wall_s']:.1f} s wall ({summary['scenarios_run']} run{rate})")
    for r in summary["scenarios"]:
        if r["status"] != "pass":
            print(f"  {r['status']}: {r['id']}: {_failed(r)}  [{os.path.join(args.out, r['folder'])}]")
    lines = margin_lines(summary)
    if lines:
        print("worst margins:")
        for line in lines:
            print(f"  {line}")
    print(f"reports in {args.out}/: summary.json, report.md, report.html, junit.xml")
    sys.stdout.flush()
    return summary["exit_code"]


def prepare_out(args) -> None:
    """--out of a campaign or the paper, after its other checks (tools/outdir.py): earlier work is continued
    (--resume, --recompute) or replaced (--overwrite), else refused."""
    from pathlib import Path

    from tools.outdir import check_out, clear_out

    if args.overwrite and (args.resume or args.recompute):
        raise UserError("--overwrite starts afresh and --resume/--recompute continue the earlier work: "
                        "give one of them")
    if check_out(Path(args.out), args.overwrite or args.resume or args.recompute,
                 keep_going=", or --resume to continue it") and args.overwrite:
        clear_out(Path(args.out))
