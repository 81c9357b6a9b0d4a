"""Bus and run options shared by `run`, `ema-bench` and `node`, in python-can's CLI conventions."""
from __future__ import annotations

import os
import re
import sys
import uuid
from pathlib import Path

from tools.canbus import LOCAL_INTERFACE, known_interface, python_can_config, valid_interfaces
from tools.errors import UserError
from tools.scenario import RunConfig, local_buses

REALTIME_MISS_LIMIT = 0.001
DEFAULT_OUT = "runs/latest"      # a real-time run with more missed deadlines than this fraction of its ticks


def add_bus_args(parser) -> None:
    group = parser.add_argument_group("bus (python-can options; default: the project's loopback bus)")
    group.add_argument("-i", "--interface", help="python-can interface, e.g. socketcan (default: python-can's "
                       "config file/CAN_INTERFACE if set, else the built-in default bus)")
    group.add_argument("-c", "--channel", help="brake bus channel, e.g. vcan0 (default bus: brake)")
    group.add_argument("--actuator-channel", help="actuator bus channel (default: the brake channel's number + 1, "
                       "e.g. vcan1; on the default bus: actuator)")
    group.add_argument("-b", "--bitrate", type=int, help="bitrate in bit/s (for hardware interfaces)")
    group.add_argument("--bus-kwargs", nargs="+", default=[], metavar="KEY=VALUE",
                       help="extra keyword arguments for can.Bus, e.g. socket=/tmp/bus.sock")


def add_run_args(parser) -> None:
    parser.add_argument("--out", default=None, help=f"output folder (default {DEFAULT_OUT}, replaced by every run)")
    parser.add_argument("--overwrite", action="store_true",
                        help="--out may hold earlier work: empty it once every check has passed (otherwise that is an "
                             "error)")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--realtime", action="store_true", help="follow the monotonic clock instead of lockstep")
    parser.add_argument("--strict-realtime", action="store_true",
                        help=f"with --realtime: exit 1 when more than {REALTIME_MISS_LIMIT * 100:.1f}%% of the ticks missed "
                             "their deadline (otherwise a warning line)")
    parser.add_argument("--mil", action="store_true",
                        help="all nodes in one process (model in the loop), frames on an in-process router "
                             "(with -i virtual: on python-can's virtual interface)")
    parser.add_argument("--log-name", default="bus.log",
                        help="bus log file name in --out: .log (candump -L), .asc or .blf")
    parser.add_argument("--tick-timeout", type=float, default=2.0,
                        help="lockstep: seconds to wait for the nodes' answers before a missed deadline")
    add_bus_args(parser)


def add_bus_socket_arg(parser) -> None:
    parser.add_argument("--bus-socket", metavar="PATH",
                        help="host the run's own default bus at this Unix socket path, so that python-can tools "
                             "can join it (`python -m can.logger -i abs_hil_local -c brake --bus-kwargs "
                             "socket=PATH`); default: a private path")


def check_socket_path(path: Path) -> None:
    """A Unix socket path a bus may listen on: in an existing folder, short enough, and not in use. A stale socket
    (its server gone) is removed; anything else at the path is the user's to move."""
    import socket
    import stat

    if len(os.fsencode(str(path))) > 107:
        raise UserError(f"bus socket path {path} is too long for a Unix socket (at most 107 bytes): pick a shorter one")
    if path.is_symlink() or path.exists():
        if path.is_symlink() or not stat.S_ISSOCK(path.lstat().st_mode):
            raise UserError(f"{path} exists and is not a socket: pick another path (only a stale bus socket is "
                            "removed)")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            probe.connect(str(path))
        except OSError:
            os.unlink(path)          # a stale socket left by a dead server
        else:
            raise UserError(f"bus socket {path} is in use by a running bus: pick another path or stop it")
        finally:
            probe.close()
    if not path.parent.is_dir():
        raise UserError(f"folder {path.parent} does not exist: pick a socket path in an existing folder")


def out_folder(args) -> str:
    return args.out or DEFAULT_OUT


def parse_kwargs(items: list[str]) -> dict:
    result = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise UserError(f"--bus-kwargs item '{item}' is not KEY=VALUE: write e.g. socket=/tmp/bus.sock")
        result[key] = int(value) if re.fullmatch(r"-?\d+", value) else value
    return result


DEFAULT_CHANNELS = {"brake": "brake", "actuator": "actuator"}    # the default bus's channel of each bus


def next_channel(channel: str, interface: str | None = None) -> str | None:
    """The actuator bus's channel when only the brake bus's is given: the next number (vcan0 -> vcan1, can0 ->
    can1); on the default bus `brake` -> `actuator`; otherwise None (the user must name it)."""
    if interface == LOCAL_INTERFACE and channel == DEFAULT_CHANNELS["brake"]:
        return DEFAULT_CHANNELS["actuator"]
    match = re.fullmatch(r"(.*?)(\d+)", channel)
    return f"{match.group(1)}{int(match.group(2)) + 1}" if match else None


def resolve_buses(args) -> tuple[dict, bool]:
    """Bus specs for both buses, and whether this run must start its own default-bus server.

    The one naming rule: on the default bus the channels are `brake` and `actuator` (in bus.log too, and for
    python-can tools: `-i abs_hil_local -c actuator --bus-kwargs socket=PATH`); on other interfaces -c names the
    brake bus and the actuator bus is --actuator-channel, by default the next channel number (vcan0 -> vcan1)."""
    kwargs = parse_kwargs(args.bus_kwargs)
    if getattr(args, "bus_socket", None):
        if getattr(args, "mil", False):
            raise UserError("--bus-socket hosts the run's own bus for other processes: a --mil run has none (all "
                            "its nodes are in one process); leave out one of them")
        if args.interface is not None or "socket" in kwargs:
            raise UserError("--bus-socket hosts the run's own default bus: leave out -i/--interface and "
                            "--bus-kwargs socket=, or leave out --bus-socket to use that bus")
    if getattr(args, "mil", False):
        if args.interface not in (None, "virtual"):
            raise UserError("--mil runs every node in one process on an in-process bus: leave out -i "
                            "(or give -i virtual for python-can's virtual interface)")
        if args.interface is None:
            from tools.mil import inprocess_buses

            return inprocess_buses(), False
        tag = uuid.uuid4().hex[:8]
        return {b: {"interface": "virtual", "channel": f"abs-hil-{tag}-{b}", "bitrate": None, "kwargs": {}}
                for b in ("brake", "actuator")}, False
    config_interface, config_channel = python_can_config()
    interface = args.interface or config_interface
    if interface is not None and not known_interface(interface):
        raise UserError(f"unknown CAN interface '{interface}': use one of {', '.join(sorted(valid_interfaces()))}, "
                        "or leave out -i for the default bus")
    has_socket = "socket" in kwargs or bool(os.environ.get("ABS_HIL_BUS_SOCKET"))
    if interface is None or (interface == LOCAL_INTERFACE and not has_socket):
        if interface is None and (args.channel not in (None, "brake") or args.actuator_channel not in (None, "actuator")):
            raise UserError(f"-c/--channel needs -i/--interface (e.g. -i socketcan -c vcan0): the run's own default "
                            "bus names its channels brake and actuator")
        if args.channel not in (None, "brake") or args.actuator_channel not in (None, "actuator"):
            raise UserError("the run's own default bus names its channels brake and actuator: leave out -c and "
                            "--actuator-channel, or start `abs-hil bus-server PATH` and add -i abs_hil_local "
                            "--bus-kwargs socket=PATH to use other channel names")
        if getattr(args, "bus_socket", None):
            check_socket_path(Path(args.bus_socket))
        return local_buses(""), True
    if interface == "virtual":
        raise UserError("python-can's virtual interface connects buses inside one process only: use --mil, "
                        "or leave out -i for the default bus between processes")
    if interface == LOCAL_INTERFACE:
        brake = args.channel or DEFAULT_CHANNELS["brake"]
    else:
        brake = args.channel or (config_channel if not args.interface else None) or (
            "vcan0" if interface == "socketcan" else None)
    if brake is None:
        raise UserError(f"interface {interface} needs a channel: give -c/--channel")
    actuator = args.actuator_channel or next_channel(brake, interface)
    if actuator is None:
        raise UserError(f"-c {brake}: give the actuator bus's channel with --actuator-channel (only a numbered "
                        "channel such as vcan0 has an implied next one, vcan1)")
    if actuator == brake:
        raise UserError(f"the brake and actuator buses are both on channel {brake}: give two channels")
    buses = {
        "brake": {"interface": interface, "channel": brake, "bitrate": args.bitrate, "kwargs": kwargs},
        "actuator": {"interface": interface, "channel": actuator, "bitrate": args.bitrate, "kwargs": kwargs},
    }
    return buses, False


def check(cfg: RunConfig, args) -> tuple[bool, bool]:
    """The checks of a run's command line before anything is written: its buses, its configuration, its --out
    (tools/outdir.py; the default folder is replaced every time). Returns (start a bus server, empty --out)."""
    if getattr(args, "strict_realtime", False) and not cfg.realtime:
        raise UserError("--strict-realtime checks a real-time run's deadlines: add --realtime")
    cfg.buses, start_server = resolve_buses(args)
    cfg.validate()
    from tools.outdir import check_out

    return start_server, check_out(Path(cfg.out), args.overwrite or args.out is None)


def execute(cfg: RunConfig, args, checked: tuple[bool, bool] | None = None) -> int:
    """Run `cfg` from the command line (`checked`: what check() returned, if it ran already), print its line."""
    start_server, empty_out = checked or check(cfg, args)
    from tools.runs import run

    bar = run_progress(cfg, getattr(args, "quiet", False))
    try:
        summary = run(cfg, start_server, progress=bar, empty_out=empty_out)
    finally:
        if bar is not None:
            bar.close()
    print_summary(summary, cfg)
    if summary.get("interrupted"):
        return 130
    if summary.get("failure"):
        return 1
    if not realtime_held(summary):
        print(f"warning: the real-time run missed {summary['deadline_misses']} deadlines "
              f"({summary['deadline_miss_fraction']:.2%} of its ticks, above {REALTIME_MISS_LIMIT:.1%}); tick jitter "
              f"p99 {summary['tick_jitter_ms']['p99_ms']} ms, max {summary['tick_jitter_ms']['max_ms']} ms",
              file=sys.stderr)
        if getattr(args, "strict_realtime", False):
            return 1
    return 0


def run_progress(cfg: RunConfig, quiet: bool):
    """The progress bar of one run (tools/progress.py), its total the duration or, until standstill, the
    ideal stop time (within a few % of the real one)."""
    from tools.progress import mode, sim_progress

    if mode(quiet) is None:
        return None
    total = cfg.duration
    if total is None:
        from tools.launcher import ideal_stop

        total = min(cfg.max_duration, ideal_stop(cfg)["ideal_stop_time_s"])
    label = "run" if cfg.mode == "run" else f"ema-bench {cfg.ema_variant}"
    return sim_progress(total, label, quiet)


def realtime_held(summary: dict) -> bool:
    """A lockstep run, or a real-time run that missed at most REALTIME_MISS_LIMIT of its deadlines."""
    fraction = summary.get("deadline_miss_fraction")
    return summary.get("time_mode") != "realtime" or fraction is None or fraction <= REALTIME_MISS_LIMIT


def _slip(value) -> str:
    return "n/a" if value is None or value != value else f"{value:.4f}"


def print_summary(summary: dict, cfg: RunConfig) -> None:
    if summary.get("failure"):
        print(f"run failed: {summary['failure']}", file=sys.stderr)
    interrupted = f"interrupted at {summary['sim_time_s'] or 0} s simulated, not a finished run"
    parts = [interrupted if summary.get("interrupted") else "",
             f"{summary['process_mode']} {summary['time_mode']} on {summary['transport']}",
             f"sim {summary['sim_time_s']} s in {summary['wall_time_s']} s wall"]
    if cfg.mode == "run" and summary.get("stop_time_s") is not None:
        parts.append(f"stopped at {summary['stop_time_s']:.3f} s after {summary['stop_distance_m']:.2f} m")
    if cfg.mode == "run" and summary.get("max_slip_all_speeds") is not None:
        parts.append(f"max slip above 10 m/s {_slip(summary.get('max_slip_above_10ms'))}, above the ABS cut-out "
                     f"{_slip(summary.get('max_slip_active'))} (all speeds {_slip(summary['max_slip_all_speeds'])})")
    if summary.get("ideal_stop_distance_m"):
        parts.append(f"ideal stop {summary['ideal_stop_distance_m']:.2f} m")
    parts.append(f"deadline misses {summary['deadline_misses']}, frames rejected {summary['frames_rejected']}")
    if summary.get("abs_runway"):
        parts.append(summary["abs_runway"])
    from tools.hoststall import line

    parts.append(line(summary))
    print("; ".join(p for p in parts if p))
    written = [n for n in (cfg.log_name, "plant.csv", "signals.csv", "summary.json") if (Path(cfg.out) / n).exists()]
    print(f"outputs in {cfg.out}/: {', '.join(written) if written else 'none'}")
