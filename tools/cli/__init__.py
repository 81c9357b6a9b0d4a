"""`abs-hil` command line: one module per subcommand in `tools.cli.commands`, registered automatically.

Each subcommand module defines ``add_subparser(subparsers)`` which adds its parser and sets
``func=callable(args) -> int``. User errors print one line and exit 2; ``--debug`` shows tracebacks.
"""
from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

from tools.errors import UserError
from tools.cli import commands


def user_error_types() -> tuple[type[BaseException], ...]:
    """Exceptions that are the user's to fix, from every layer (each layer defines its own)."""
    types: list[type[BaseException]] = [UserError]
    from plant_sim.config import ConfigError

    types.append(ConfigError)
    try:
        from firmware.calibration import CalibrationError

        types.append(CalibrationError)
    except ImportError:  # firmware calibration not present in every checkout stage
        pass
    return tuple(types)


class Parser(argparse.ArgumentParser):
    """argparse's parser (and its subcommands': add_subparsers makes them of this class) with a usage error in one
    line, the way to the help at its end, instead of the usage block."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}; see {self.prog} --help\n")


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser with every subcommand, or, when `argv` names one (its module tools/cli/commands/<name>.py, dashes
    for underscores), with that one only: a run does not pay for importing the other commands (~0.3 s)."""
    parser = Parser(
        prog="abs-hil",
        description="HIL bench for a UAV anti-skid braking system: plant, ABS and EMA nodes over CAN.",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    subparsers.required = True
    names = [m.name for m in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name)
             if not m.name.startswith("_")]
    words = [a for a in (argv or []) if not a.startswith("-")]
    named = words[0].replace("-", "_") if words else None
    for name in ([named] if named in names else names):
        module = importlib.import_module(f"{commands.__name__}.{name}")
        module.add_subparser(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser(sys.argv[1:] if argv is None else argv)
    args, extra = parser.parse_known_args(argv)
    if extra:                            # named by the subcommand they were given to, as its own errors are
        Parser(prog=f"{parser.prog} {args.command}").error(f"unrecognized arguments: {' '.join(extra)}")
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("abs-hil: interrupted", file=sys.stderr)
        return 130
    except user_error_types() as exc:
        if args.debug:
            raise
        print(f"abs-hil {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
