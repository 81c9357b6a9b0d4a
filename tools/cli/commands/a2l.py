"""`abs-hil a2l`: the A2L of an ECU (ASAP2 1.71), written from its symbol table (docs/xcp.md)."""
from __future__ import annotations

from pathlib import Path

from tools.errors import UserError


def add_subparser(subparsers) -> None:
    parser = subparsers.add_parser("a2l", help="write an ECU's A2L (measurements, characteristics, XCP on CAN)")
    parser.add_argument("--ecu", required=True, choices=("abs", "ema"), help="which ECU")
    parser.add_argument("--out", required=True, help="the A2L file to write, e.g. abs.a2l")
    parser.add_argument("--calibration", help="the ECU's calibration file the limits and task period come from "
                                              "(default calibration/ECU.toml)")
    parser.set_defaults(func=run)


def run(args) -> int:
    from importlib.metadata import PackageNotFoundError, version

    from tools.a2l import a2l_text
    from tools.xcp import ecu_symbols

    out = Path(args.out)
    if out.is_dir():
        raise UserError(f"--out {out} is a folder: give a file name, e.g. {out / (args.ecu + '.a2l')}")
    if not out.parent.is_dir():
        raise UserError(f"--out {out}: the folder {out.parent} does not exist; create it or pick another path")
    table, cal = ecu_symbols(args.ecu, args.calibration)
    period_ticks = max(1, int(cal.get("period_us", 1000)) // 1000)
    try:
        release = version("abs-hil")
    except PackageNotFoundError:
        release = ""
    try:
        out.write_text(a2l_text(table, period_ticks, version=release))
    except OSError as exc:
        raise UserError(f"cannot write {out}: {exc.strerror}") from exc
    print(f"{out}: {len(table.measurements)} measurements, {len(table.characteristics)} characteristics "
          f"of the {args.ecu.upper()} ECU")
    return 0
