"""`abs-hil vm`: run a command in a throwaway VM with SocketCAN (vcan0 and vcan1 up).

For machines whose kernel has no CAN support. See tools/vm.py and docs/vcan.md.
"""
from __future__ import annotations

import argparse
import sys


def add_subparser(subparsers) -> None:
    from tools import vm

    parser = subparsers.add_parser(
        "vm",
        help="run a command in a throwaway VM with vcan0/vcan1 up (no CAN in this kernel)",
        description=(
            "Boot a throwaway VM (virtme-ng, ~30 s, no KVM) over this machine's own filesystem, bring up "
            "vcan0 and vcan1, run COMMAND in the current directory and return its exit code. The file "
            "system is read-only in the VM except --rwdir. The command's output is printed when the VM "
            "exits. Install the VM's needs with `bash .ci/setup-vcan.sh` as root."
        ),
        epilog="example: abs-hil vm --rwdir runs -- abs-hil run -i socketcan -c vcan0 --actuator-channel vcan1 --out runs/vm1",
    )
    parser.add_argument("--timeout", type=float, default=vm.DEFAULT_TIMEOUT, metavar="S",
                        help=f"give up after S seconds, boot included (default {vm.DEFAULT_TIMEOUT:g})")
    parser.add_argument("--rwdir", default=None, metavar="DIR",
                        help="folder the command may write to (default ./.vm); created if missing")
    parser.add_argument("-e", "--env", action="append", default=[], metavar="KEY=VALUE",
                        help="set an environment variable inside the VM (repeatable); the host's environment is not passed")
    parser.add_argument("--memory", default=vm.DEFAULT_MEMORY, help=f"guest memory (default {vm.DEFAULT_MEMORY})")
    parser.add_argument("--cpus", type=int, default=vm.DEFAULT_CPUS, help=f"guest CPUs (default {vm.DEFAULT_CPUS})")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress line while the VM runs")
    parser.add_argument("-v", "--verbose", action="store_true", help="print boot time and where the VM's files are")
    parser.add_argument("vm_command", nargs=argparse.REMAINDER, metavar="-- COMMAND...",
                        help="the command to run inside the VM (after --)")
    parser.set_defaults(func=run)


def run(args) -> int:
    from tools import vm
    from tools.errors import UserError

    command = list(args.vm_command)
    if command and command[0] == "--":
        command = command[1:]
    if not command:
        raise UserError("no command given to run in the VM; pass it after `--`, e.g. `abs-hil vm -- candump -L vcan0`")
    if args.timeout <= 0:
        raise UserError(f"--timeout must be positive, got {args.timeout:g}; pass e.g. --timeout 600")
    env = {}
    for item in args.env:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise UserError(f"--env {item!r} is not KEY=VALUE; pass e.g. --env ABS_HIL_SEED=1")
        env[key] = value
    # A single argument with spaces is taken as a shell command line ("cmd1 && cmd2"); several are argv.
    shell_command = command[0] if len(command) == 1 else command
    from tools.progress import VmProgress

    bar = VmProgress(args.quiet)
    try:
        result = vm.run_in_vm(shell_command, rwdir=args.rwdir, timeout=args.timeout, env=env,
                              memory=args.memory, cpus=args.cpus, progress=bar if bar.how else None)
    finally:
        bar.close()
    sys.stdout.write(result.output)
    sys.stdout.flush()
    if args.verbose:
        boot = f"{result.boot_seconds:.1f} s" if result.boot_seconds is not None else "unknown"
        print(f"abs-hil vm: kernel {result.kernel}, boot {boot}, total {result.wall_seconds:.1f} s, "
              f"exit {result.returncode}, files in {result.state_dir}", file=sys.stderr)
    return result.returncode
