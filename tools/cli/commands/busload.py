"""`abs-hil busload`: worst-case load per bus from the DBC and, with --log, the measured load."""
from __future__ import annotations

from pathlib import Path

from tools.errors import UserError


def add_subparser(subparsers) -> None:
    parser = subparsers.add_parser("busload", help="worst-case bus load from the DBC; measured load of a log")
    parser.add_argument("--dbc", help="DBC file (default dbc/abs_hil.dbc)")
    parser.add_argument("-b", "--bitrate", type=int, default=1_000_000, help="bit/s (default 1000000)")
    parser.add_argument("--log", help="bus log (.log/.asc/.blf) to measure")
    parser.set_defaults(func=run)


def run(args) -> int:
    from tools.busload import worst_case_load
    from tools.frames import BusDatabase

    if args.bitrate <= 0:
        raise UserError(f"--bitrate {args.bitrate} must be positive, e.g. 1000000")
    db = BusDatabase(Path(args.dbc) if args.dbc else None)
    measured = measure(Path(args.log), args.bitrate) if args.log else None       # a bad log: before any output
    print(f"worst case at {args.bitrate} bit/s (bit stuffing included):")
    for bus, info in worst_case_load(db, args.bitrate).items():
        print(f"  {bus} bus: {100 * info['load']:.1f} %")
        for m in info["messages"]:
            print(f"    0x{m['id']:03X} {m['name']:<15} dlc {m['dlc']} every {m['cycle_ms']:>3} ms "
                  f"{m['bits']:>4} bits  {100 * m['load']:5.1f} %")
    if measured is not None:
        print(f"measured in {args.log}:" + ("" if measured else " no frames"))
        for channel, info in measured.items():
            print(f"  {channel}: {info['frames']} frames over {info['duration_s']:.3f} s, "
                  f"{100 * info['load']:.1f} %")
    return 0


def measure(path: Path, bitrate: int) -> dict:
    """The measured load of the log at `path`, or one UserError naming what is wrong with the file."""
    from tools.busload import measured_load

    if not path.is_file():
        raise UserError(f"log file {path} does not exist: give a bus.log written by abs-hil run or candump -L")
    try:
        return measured_load(path, bitrate)
    except UnicodeDecodeError as exc:
        raise UserError(f"log file {path} is not a text log (a binary file named {path.suffix}): give a candump -L "
                        "log or a .asc, or name a BLF file .blf") from exc
    except UserError:
        raise
    except Exception as exc:  # noqa: BLE001 - whatever python-can's reader of that format makes of a bad file
        raise UserError(f"log file {path} is not a bus log of its format ({path.suffix}: {type(exc).__name__}: "
                        f"{exc}); give a bus.log written by abs-hil run or candump -L") from exc
