"""`abs-hil fault-run`: kept for compatibility, an alias of `abs-hil run` (which takes --faults itself)."""
from __future__ import annotations

from tools.cli.commands.run import add_run_args, run


def add_subparser(subparsers) -> None:
    parser = subparsers.add_parser(
        "fault-run", help="alias of `abs-hil run` (kept for compatibility): a run with --faults FILE.toml",
        description="The same as `abs-hil run` (kept for compatibility): with the faults of --faults FILE.toml "
                    "([[faults]] tables, docs/failsafe.md) summary.json gets a faults_report (detection latency, "
                    "reaction, excursions, rejected and lost frames).")
    add_run_args(parser)
    parser.set_defaults(func=run)
