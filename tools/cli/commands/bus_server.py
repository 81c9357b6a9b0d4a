"""`abs-hil bus-server PATH`: the default bus's relay on a Unix socket, for nodes started by hand."""
from __future__ import annotations

import os
import socket
import stat
from pathlib import Path

from tools.errors import UserError


def add_subparser(subparsers) -> None:
    parser = subparsers.add_parser("bus-server", help="serve the default (loopback, Unix socket) bus")
    parser.add_argument("path", help="Unix socket path to create, e.g. /tmp/abs-hil.sock")
    parser.set_defaults(func=run)


def run(args) -> int:
    from tools.busserver import serve

    path = Path(args.path)
    if path.is_symlink() or path.exists():
        if path.is_symlink() or not stat.S_ISSOCK(path.lstat().st_mode):
            raise UserError(f"{path} exists and is not a socket: pick another path (the bus server removes only "
                            "a stale socket of its own)")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            probe.connect(str(path))
        except OSError:
            os.unlink(path)          # a stale socket left by a dead server
        else:
            raise UserError(f"bus socket {path} is in use by a running server: pick another path or stop it")
        finally:
            probe.close()
    if not path.parent.is_dir():
        raise UserError(f"folder {path.parent} does not exist: pick a socket path in an existing folder")
    def announce() -> None:
        print(f"default bus serving on {path} (Ctrl-C stops), channels brake and actuator; nodes use "
              f"-i abs_hil_local --bus-kwargs socket={path}, e.g. `abs-hil node abs -i abs_hil_local "
              f"--bus-kwargs socket={path}` (start the plant last)", flush=True)

    try:
        serve(str(path), on_ready=announce)
    except OSError as exc:
        raise UserError(f"cannot serve on {path}: {exc.strerror}; pick another path") from exc
    return 0
