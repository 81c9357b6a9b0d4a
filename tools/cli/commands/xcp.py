"""`abs-hil xcp`: measurement and calibration of a live run's ECU over XCP on CAN, with pyxcp as the master
(docs/xcp.md): read a measurement or characteristic by name, write a characteristic, record measurements by DAQ
to CSV, print the slave's properties or the pyxcp configuration for your own scripts."""
from __future__ import annotations

import csv
import sys
import time
from pathlib import Path

from tools.errors import UserError

EVENTS = {"task": 0, "10ms": 1}
QUIET_S = 5.0              # record: no DAQ packet for this long (wall clock) ends the recording


def add_subparser(subparsers) -> None:
    import argparse

    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--ecu", default="abs", choices=("abs", "ema"), help="which ECU (default abs)")
    bus = common.add_argument_group("bus (the run's brake bus)")
    bus.add_argument("--bus-socket", metavar="PATH", help="the run's default bus (abs-hil run --bus-socket PATH)")
    bus.add_argument("-i", "--interface", help="python-can interface, e.g. socketcan")
    bus.add_argument("-c", "--channel", help="its channel, e.g. vcan0 (default bus: brake)")
    bus.add_argument("--bus-kwargs", nargs="+", default=[], metavar="KEY=VALUE", help="extra python-can bus arguments")
    common.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for each answer (default 2)")
    parser = subparsers.add_parser("xcp", help="measure and calibrate a live run's ECU over XCP (pyxcp)",
                                   description=__doc__)
    actions = parser.add_subparsers(dest="action", metavar="ACTION")
    actions.required = True
    actions.add_parser("info", parents=[common], help="the slave's properties, pages and events")
    read = actions.add_parser("read", parents=[common], help="measurements or characteristics by name")
    read.add_argument("names", nargs="+", metavar="NAME")
    write = actions.add_parser("write", parents=[common], help="a characteristic (the working page)")
    write.add_argument("names", nargs=2, metavar=("NAME", "VALUE"))
    record = actions.add_parser("record", parents=[common], help="measurements by DAQ to CSV, in simulated time")
    record.add_argument("names", nargs="+", metavar="NAME")
    record.add_argument("--event", default="task", choices=tuple(EVENTS),
                        help="the DAQ event channel: the ECU's control task (default) or 10 ms")
    record.add_argument("--duration", type=float, help="simulated seconds (default: until the run ends)")
    record.add_argument("--out", required=True, help="the CSV file")
    actions.add_parser("list", parents=[common], help="every measurement and characteristic (no bus needed)")
    config = actions.add_parser("config", parents=[common], help="the pyxcp configuration file for these options")
    config.add_argument("--out", help="write it to this file (default: stdout)")
    parser.set_defaults(func=run, names=[], duration=None, out=None, event="task")


def bus_options(args) -> tuple[str, object, dict]:
    from tools.canbus import LOCAL_INTERFACE
    from tools.cli.busopts import parse_kwargs

    kwargs = parse_kwargs(args.bus_kwargs)
    if args.bus_socket:
        if args.interface and args.interface != LOCAL_INTERFACE:
            raise UserError(f"--bus-socket is the default bus ({LOCAL_INTERFACE}): leave out -i {args.interface}")
        kwargs["socket"] = str(Path(args.bus_socket).resolve())
        if args.action != "config":
            wait_for_socket(Path(kwargs["socket"]))
        return LOCAL_INTERFACE, args.channel or "brake", kwargs
    if not args.interface:
        raise UserError("give the run's bus: --bus-socket PATH (abs-hil run --bus-socket PATH), or -i INTERFACE "
                        "-c CHANNEL (e.g. -i socketcan -c vcan0)")
    if args.interface == LOCAL_INTERFACE and "socket" not in kwargs:
        raise UserError(f"-i {LOCAL_INTERFACE} needs the run's socket: --bus-socket PATH")
    return args.interface, args.channel or ("brake" if args.interface == LOCAL_INTERFACE else None), kwargs


def wait_for_socket(path: Path, wait_s: float = 10.0) -> None:
    """The run's bus socket, waited for as python-can's tools wait for it (a run that starts just after)."""
    deadline = time.monotonic() + wait_s
    while not path.exists():
        if time.monotonic() > deadline:
            raise UserError(f"no run's bus at {path}: start one with abs-hil run --bus-socket {path} (it is removed "
                            "when the run ends)")
        time.sleep(0.1)


def run(args) -> int:
    from tools.xcp import ecu_symbols, pyxcp_config

    if args.timeout <= 0:
        raise UserError(f"--timeout {args.timeout} must be positive, e.g. 2")
    if args.duration is not None and args.duration <= 0:
        raise UserError(f"--duration {args.duration} must be positive (simulated seconds)")
    table, _ = ecu_symbols(args.ecu)
    if args.action == "list":
        for m in table.measurements:
            print(f"{m.name:32} measurement    0x{m.address:05X} {m.unit}")
        for c in table.characteristics:
            flags = " read-only" if c.read_only else ""
            print(f"{c.name:32} characteristic 0x{c.address:05X} {c.unit} [{c.lo:g}, {c.hi:g}]{flags}")
        return 0
    symbols = [symbol(table, name) for name in (args.names[:1] if args.action == "write" else args.names)]
    if args.action == "write":
        if not hasattr(symbols[0], "kind"):
            raise UserError(f"{args.names[0]} is a measurement: only characteristics can be written")
        value = parse_value(symbols[0], args.names[1])
    if args.action == "record":
        out = Path(args.out)
        if not out.parent.is_dir():
            raise UserError(f"--out {out}: the folder {out.parent} does not exist")
    if args.action != "config":
        from tools.xcp import quiet_pyxcp

        quiet_pyxcp()                      # the master must be installed before the bus is worth looking for
    interface, channel, kwargs = bus_options(args)
    config = pyxcp_config(args.ecu, interface, channel, kwargs, timeout_s=args.timeout,
                          log_level=10 if getattr(args, "debug", False) else 30 if args.action == "config" else 50)
    if args.action == "config":
        if args.out:
            Path(args.out).write_text(config)
            print(f"{args.out}: pyxcp configuration of the {args.ecu.upper()} ECU; use it with "
                  f"`python your_script.py -c {args.out}`")
        else:
            sys.stdout.write(config)
        return 0
    policy = (lambda: record_list(table, symbols, args)) if args.action == "record" else None
    with session(config, args, policy) as (x, rec):
        if args.action == "info":
            info(x, table)
        elif args.action == "read":
            for s in symbols:
                print(f"{s.name} = {read(x, s)}")
        elif args.action == "write":
            write(x, symbols[0], value, args.ecu)
        else:
            record(x, rec, args)
    return 0


def symbol(table, name: str):
    found = table.by_name.get(name) or table.calibration.get(name)
    if found is None:
        import difflib

        names = list(table.by_name) + list(table.calibration)
        close = difflib.get_close_matches(name, names, n=1)
        hint = f"did you mean {close[0]}? " if close else ""
        raise UserError(f"the {table.ecu.upper()} ECU has no measurement or characteristic '{name}': {hint}"
                        "abs-hil xcp list shows them")
    return found


def parse_value(c, text: str):
    try:
        if c.kind == "flag":
            if text.lower() not in ("0", "1", "true", "false"):
                raise ValueError
            return text.lower() in ("1", "true")
        return int(text) if c.kind == "integer" else float(text)
    except ValueError:
        kind = {"flag": "true or false", "integer": "an integer", "num": "a number"}[c.kind]
        raise UserError(f"{c.name} takes {kind}, got {text!r}") from None


def record_list(table, symbols, args):
    """The DAQ list and pyxcp's on-line policy that writes each sample as a CSV row (simulated time, physical
    values): the time of the first sample from its own DAQ timestamp, the rest from pyxcp's (relative) ones."""
    from pyxcp.daq_stim import DaqList, DaqOnlinePolicy
    from pyxcp.transport.base import FrameCategory

    from tools.xcp import DAQ_TYPES, scaled

    kinds = {"num": "F32", "integer": "I32", "flag": "U8"}
    measurements = [(s.name, s.address, 0, kinds[s.kind] if hasattr(s, "kind") else DAQ_TYPES[(s.size, s.signed)])
                    for s in symbols]

    class CsvRecorder(DaqOnlinePolicy):
        start_us = None
        rows = 0
        last_wall = None

        def feed(self, category, counter, timestamp, payload):
            if category == FrameCategory.DAQ and self.start_us is None and payload and payload[0] == self.first_pid:
                self.start_us = int.from_bytes(bytes(payload[1:5]), "little")
            return super().feed(category, counter, timestamp, payload)

        def initialize(self):
            self.first_pid = 0
            self.file = open(args.out, "w", newline="")
            self.writer = csv.writer(self.file)
            names = [h[0] for h in self.daq_lists[0].headers]      # pyxcp's layout of the list
            self.order = [(names.index(s.name), s) for s in symbols]  # the columns in the user's order
            self.writer.writerow(["t_s"] + [s.name for s in symbols])

        def on_daq_list(self, daq_list, timestamp0, timestamp1, payload):
            if args.duration is not None and timestamp1 > args.duration * 1e9 + 1:
                self.last_wall = time.monotonic()
                return                                   # past --duration: the rest until DAQ stops
            t = ((self.start_us or 0) * 1000 + timestamp1) / 1e9
            values = [payload[i] if hasattr(s, "kind") else scaled(s, payload[i]) for i, s in self.order]
            self.writer.writerow([f"{t:.6f}"] + values)
            self.rows += 1
            self.last_t = t
            self.last_wall = time.monotonic()

        def finalize(self):
            if hasattr(self, "file"):
                self.file.close()

    return CsvRecorder([DaqList(f"{args.ecu}_{args.event}", EVENTS[args.event], False, True, measurements)])


class session:
    """pyxcp connected to the ECU and unlocked (the bench's seed and key); pyxcp's errors as one sentence."""

    def __init__(self, config: str, args, policy) -> None:
        self.config, self.args, self.policy = config, args, policy

    def __enter__(self):
        from tools.xcp import master, quiet_pyxcp

        quiet_pyxcp()
        from pyxcp.master.errorhandler import set_suppress_xcp_error_log

        set_suppress_xcp_error_log(not getattr(self.args, "debug", False))   # its error tables: ours is one line
        self._cm = master(self.config, policy=self.policy)
        try:
            x = self._cm.__enter__()
            x.cond_unlock()
        except BaseException as exc:
            self._cm.__exit__(*sys.exc_info())
            raise self.explain(exc) from None
        return x, x.transport.policy

    def __exit__(self, kind, exc, tb):
        try:
            self._cm.__exit__(kind, exc, tb)
        except (Exception, SystemExit):  # noqa: BLE001 - closing after the run ended (BusEnded)
            pass
        if exc is not None and not isinstance(exc, (UserError, KeyboardInterrupt)):
            raise self.explain(exc) from None
        return False

    def explain(self, exc: BaseException) -> BaseException:
        """One sentence for what pyxcp raised."""
        from firmware.ecu.xcp import ERROR_NAMES

        if isinstance(exc, (UserError, KeyboardInterrupt)) or getattr(self.args, "debug", False):
            return exc
        code = getattr(exc, "error_code", None)
        code = int(getattr(code, "intvalue", code)) if code is not None else None
        if code in ERROR_NAMES and code != 0xFF:
            return UserError(f"the {self.args.ecu.upper()} ECU refused it: {ERROR_NAMES[code]} (0x{code:02X})"
                             f"{REFUSALS.get(code, '')}")
        text = f"{type(exc).__name__}: {exc}".splitlines()[0]
        if "timeout" in text.lower() or "CONNECT" in text or "repetition" in text.lower():
            return UserError(f"no answer from the {self.args.ecu.upper()} ECU's XCP slave ({text[:120]}): is a run "
                             "on this bus? start one with abs-hil run --bus-socket PATH, or check -i/-c")
        return UserError(f"XCP over pyxcp failed: {text[:200]}")


REFUSALS = {0x22: ": the value is outside its limits (abs-hil xcp list shows them)",
            0x23: ": this characteristic is fixed while the node runs",
            0x24: ": that address is outside the memory map",
            0x25: ": the resource is locked (seed and key)"}


def read(x, s):
    from tools.xcp import physical, unpack

    data = x.shortUpload(s.size, s.address)
    return unpack(s, data) if hasattr(s, "kind") else physical(s, data)


def write(x, c, value, ecu: str) -> None:
    from tools.xcp import pack, unpack

    old = read(x, c)
    x.setMta(c.address)
    x.download(pack(c, value))
    new = unpack(c, x.shortUpload(c.size, c.address))
    print(f"{c.name}: {old} -> {new} (working page of the {ecu.upper()} ECU; the run's summary.json lists it in "
          "calibration_changes)")


def info(x, table) -> None:
    props = x.slaveProperties
    print(f"{table.ecu.upper()} ECU: XCP protocol layer {props.protocolLayerVersion}, MAX_CTO {props.maxCto}, "
          f"MAX_DTO {props.maxDto}, byte order {props.byteOrder}")
    status = x.getStatus()
    locked = [k for k, v in x.getCurrentProtectionStatus().items() if v]
    print(f"status: DAQ running {bool(status.sessionStatus.daqRunning)}, locked: {', '.join(locked) or 'none'}")
    ecu_page, xcp_page = x.getCalPage(1, 0), x.getCalPage(2, 0)
    print(f"calibration pages: ECU uses {ecu_page}, XCP accesses {xcp_page} (0 working, 1 reference)")
    daq = x.getDaqInfo(include_event_lists=True)
    for number, ch in enumerate(daq.get("channels", [])):
        print(f"event {number}: {ch['name']} every {ch['cycle']} ms")
    print(f"{len(table.measurements)} measurements, {len(table.characteristics)} characteristics "
          "(abs-hil xcp list)")


def record(x, rec, args) -> None:
    rec.setup()
    rec.start()
    started = time.monotonic()
    try:
        while True:
            time.sleep(0.05)
            now = time.monotonic()
            recorded = rec.last_t - (rec.start_us or 0) / 1e6 if rec.rows else 0.0
            if args.duration is not None and recorded >= args.duration - 1e-9:
                break
            if not x.transport.listener.is_alive():
                break                                    # the run ended: its bus is gone
            if now - (rec.last_wall or started) > QUIET_S + (10.0 if rec.last_wall is None else 0.0):
                break
    finally:
        try:
            rec.stop()
        except (Exception, SystemExit):  # noqa: BLE001 - the run ended meanwhile (its bus is gone: BusEnded)
            pass
        rec.finalize()
    print(f"{args.out}: {rec.rows} samples of {len(args.names)} measurement(s) at the {args.event} event")
