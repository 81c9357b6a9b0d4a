"""`abs-hil bus-server PATH`: the default bus's relay on a Unix socket, for nodes started by hand."""
from __future__ import annotations

from pathlib import Path

from tools.cli.busopts import check_socket_path
from tools.errors import UserError


def add_subparser(subparsers) -> None:
    parser = subparsers.add_parser("bus-server", help="serve the default (loopback, Unix socket) bus")
    parser.add_argument("path", help="Unix socket path to create, e.g. /tmp/abs-hil.sock")
    parser.set_defaults(func=run)


def run(args) -> int:
    from tools.busserver import serve

    path = Path(args.path)
    check_socket_path(path)
    def announce() -> None:
        print(f"default bus serving on {path} (Ctrl-C stops), channels brake and actuator; nodes use "
              f"-i abs_hil_local --bus-kwargs socket={path}, e.g. `abs-hil node abs -i abs_hil_local "
              f"--bus-kwargs socket={path}` (start the plant last)", flush=True)

    try:
        serve(str(path), on_ready=announce)
    except OSError as exc:
        raise UserError(f"cannot serve on {path}: {exc.strerror}; pick another path") from exc
    return 0
