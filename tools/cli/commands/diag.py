"""`abs-hil diag`: a tester for a live run's ECUs, on any python-can interface: read and clear DTCs, read DIDs, run
the initiated BIT. The client side is udsoncan over can-isotp's NotifierBasedCanStack (pip install
'abs-hil[diag]'); what the ECUs serve: docs/diagnostics.md."""
from __future__ import annotations

import sys
import threading

ACTIONS = ("info", "dtc", "clear", "read", "bit")
IDENT = (0xF187, 0xF18C, 0xF195, 0xF804, 0xF190, 0xF198)
STATUS_BITS = ("testFailed", "testFailedThisOperationCycle", "pendingDTC", "confirmedDTC",
               "testNotCompletedSinceLastClear", "testFailedSinceLastClear", "testNotCompletedThisOperationCycle",
               "warningIndicatorRequested")
BIT_CHECKS = ("input invalid", "not at rest", "wheel speeds disagree", "EMA fault", "feedback does not follow",
              "force not released")


def add_subparser(subparsers) -> None:
    parser = subparsers.add_parser(
        "diag", help="UDS tester for a live run's ABS or EMA (DTCs, DIDs, built-in test)",
        description="Talk UDS (ISO 14229-1 over ISO-TP) to the ABS or EMA of a running `abs-hil run` on any "
                    "python-can bus: `info` (identification DIDs), `dtc` (DTCs by status mask, with snapshot and "
                    "extended data), `clear` (all DTCs), `read DID...` (hex, e.g. 0105 F195), `bit` (the initiated "
                    "built-in test, at standstill with weight on wheels). Client: udsoncan over can-isotp.",
        epilog="example: abs-hil run --duration 60 --bus-socket /tmp/abs.sock & abs-hil diag --bus-socket /tmp/abs.sock "
               "--ecu ema dtc")
    parser.add_argument("action", choices=ACTIONS)
    parser.add_argument("dids", nargs="*", metavar="DID", help="for `read`: data identifiers in hex (docs/diagnostics.md)")
    parser.add_argument("--ecu", choices=("abs", "ema"), default="abs", help="which ECU (default abs)")
    parser.add_argument("--mask", default="0xFF", help="for `dtc`: DTC status mask (default 0xFF: every DTC with "
                                                       "a status bit set; 0x08: confirmed)")
    parser.add_argument("--wait", type=float, default=30.0, metavar="S",
                        help="wait up to S seconds for the run's tick frames before asking (default 30)")
    parser.add_argument("--timeout", type=float, default=2.0,
                        help="seconds to wait for an answer (wall clock; default 2; P2* after 0x78: 10 x this)")
    group = parser.add_argument_group("bus (python-can options; default: the run's default bus at --bus-socket)")
    group.add_argument("--bus-socket", metavar="PATH", help="the run's default bus (abs-hil run --bus-socket PATH)")
    group.add_argument("-i", "--interface", help="python-can interface, e.g. socketcan")
    group.add_argument("-c", "--channel", help="the brake bus's channel, e.g. vcan0 (default bus: brake)")
    group.add_argument("--bus-kwargs", nargs="+", default=[], metavar="KEY=VALUE", help="extra can.Bus arguments")
    parser.set_defaults(func=run)


def _spec(args):
    from tools.canbus import LOCAL_INTERFACE, BusSpec, known_interface, valid_interfaces
    from tools.cli.busopts import parse_kwargs
    from tools.errors import UserError

    kwargs = parse_kwargs(args.bus_kwargs)
    if args.bus_socket:
        if args.interface not in (None, LOCAL_INTERFACE) or "socket" in kwargs:
            raise UserError("--bus-socket is the run's default bus: leave out -i and --bus-kwargs socket=")
        return BusSpec(LOCAL_INTERFACE, args.channel or "brake", None, {**kwargs, "socket": args.bus_socket})
    if args.interface is None:
        raise UserError("no bus given: --bus-socket PATH (the socket of `abs-hil run --bus-socket PATH`) or "
                        "-i INTERFACE -c CHANNEL (e.g. -i socketcan -c vcan0)")
    if not known_interface(args.interface):
        raise UserError(f"unknown CAN interface '{args.interface}': use one of {', '.join(sorted(valid_interfaces()))}")
    channel = args.channel or ("brake" if args.interface == LOCAL_INTERFACE else None)
    if channel is None:
        raise UserError(f"interface {args.interface} needs the brake bus's channel: give -c, e.g. -c vcan0")
    return BusSpec(args.interface, channel, None, kwargs)


def _dids_to_read(args) -> list[int]:
    from firmware.ecu.dids import did_table
    from tools.errors import UserError

    table = did_table(args.ecu)
    if args.action != "read":
        return []
    if not args.dids:
        raise UserError(f"`read` needs data identifiers, e.g. `abs-hil diag --ecu {args.ecu} read F195 0105`; the "
                        f"{args.ecu.upper()}'s: {' '.join(f'{d:04X}' for d in table)}")
    out = []
    for text in args.dids:
        try:
            did = int(text, 16)
        except ValueError:
            raise UserError(f"DID {text!r} is not hex: write e.g. F195") from None
        if did not in table:
            raise UserError(f"the {args.ecu.upper()} has no DID {did:04X}: it has {' '.join(f'{d:04X}' for d in table)}")
        out.append(did)
    return out


def run(args) -> int:
    from tools.errors import UserError

    try:
        import isotp
        import udsoncan
        from udsoncan.client import Client
        from udsoncan.connections import PythonIsoTpConnection
        from udsoncan.exceptions import NegativeResponseException, TimeoutException
    except ImportError as exc:
        raise UserError(f"`abs-hil diag` needs udsoncan and can-isotp ({exc.name} is missing): "
                        "pip install 'abs-hil[diag]'") from None
    try:
        mask = int(args.mask, 0)
    except ValueError:
        mask = -1
    if not 0 <= mask <= 0xFF:
        raise UserError(f"--mask {args.mask}: give a status mask 0..0xFF, e.g. 0x08 for confirmed DTCs")
    if not args.timeout > 0:
        raise UserError(f"--timeout {args.timeout:g}: give a positive number of seconds")
    if args.dids and args.action != "read":
        raise UserError(f"`{args.action}` takes no DIDs (only `read` does)")
    dids = _dids_to_read(args)
    spec = _spec(args)
    import logging

    logging.getLogger().addHandler(logging.NullHandler())    # the libraries' log lines: our one line instead
    from firmware.ecu import dids as fw_dids
    from firmware.ecu.dtc import dtc_name, events
    from tools.canbus import python_can_client
    from tools.diag.ecu import diag_ids
    from tools.frames import BusDatabase

    table = fw_dids.did_table(args.ecu)
    db = BusDatabase.shared()
    req_id, resp_id, _func, _bus = diag_ids(db, args.ecu.upper())
    bus, notifier = python_can_client(spec)
    ticking = threading.Event()
    tick_id = db["SIM_TICK"].frame_id
    notifier.add_listener(lambda msg: msg.arbitration_id == tick_id and ticking.set())
    if not ticking.wait(args.wait):
        notifier.stop()
        bus.shutdown()
        raise UserError(f"no run on {spec.label}: no tick frame in {args.wait:g} s (start one with abs-hil run "
                        "--bus-socket PATH, or give the bus a run is on)")
    address = isotp.Address(isotp.AddressingMode.Normal_11bits, txid=req_id, rxid=resp_id)
    stack = isotp.NotifierBasedCanStack(bus, notifier, address=address,
                                        params={"tx_padding": 0xCC, "tx_data_min_length": 8, "blocking_send": False})
    config = dict(udsoncan.configs.default_client_config)
    config["data_identifiers"] = {did: udsoncan.AsciiCodec(d.size) if d.kind in ("ident", "nvm") else _codec(d)
                                  for did, d in table.items()}
    config["extended_data_size"] = 1
    config["use_server_timing"] = False     # its P2 is in simulated time; a run may go slower than real time
    config["p2_timeout"] = args.timeout
    config["p2_star_timeout"] = 10 * args.timeout
    config["request_timeout"] = 20 * args.timeout
    known = {e.dtc: e for e in events(args.ecu)}
    ecu = args.ecu.upper()
    try:
        with Client(PythonIsoTpConnection(stack), config=config) as client:
            if args.action == "info":
                for did in IDENT:
                    value = client.read_data_by_identifier(did).service_data.values[did]
                    print(f"{did:04X} {table[did].name}: {value.rstrip()}")
            elif args.action == "read":
                values = client.read_data_by_identifier(dids).service_data.values
                for did in dids:
                    print(f"{did:04X} {table[did].name}: {_show(table[did], values[did])}")
            elif args.action == "dtc":
                found = client.get_dtc_by_status_mask(mask).service_data.dtcs
                print(f"{ecu}: {len(found)} DTC(s) with status & 0x{mask:02X}")
                for dtc in found:
                    status = dtc.status.get_byte_as_int()
                    bits = ", ".join(n for i, n in enumerate(STATUS_BITS) if status >> i & 1)
                    event = known.get(dtc.id)
                    print(f"  {dtc_name(dtc.id)} status 0x{status:02X} ({bits}): {event.text if event else '?'}")
                    if status & 0x08:
                        _details(client, dtc.id, table)
            elif args.action == "clear":
                client.clear_dtc(0xFFFFFF)
                print(f"{ecu}: every DTC cleared")
            else:
                client.change_session(3)
                record = client.start_routine(0x0201).service_data.routine_status_record
                failed = [name for i, name in enumerate(BIT_CHECKS) if record[1] >> i & 1] if len(record) > 1 else []
                verdict = {0: "passed", 1: "FAILED"}.get(record[0], f"result {record[0]}") if record else "?"
                print(f"{ecu} built-in test {verdict}" + (f": {', '.join(failed)}" if failed else "")
                      + f" (record {record.hex(' ')})")
                return 0 if record[:1] == b"\x00" else 1
    except NegativeResponseException as exc:
        code = exc.response.code
        hint = {0x22: " (the BIT and ECUReset need standstill with weight on wheels)",
                0x7F: " (not in this session)", 0x33: " (security access needed)"}.get(code, "")
        print(f"{ecu} refused: NRC 0x{code:02X} {exc.response.code_name}{hint}", file=sys.stderr)
        return 1
    except TimeoutException:
        raise UserError(f"no answer from the {ecu} within {args.timeout:g} s on {spec.label}: is a run on this bus "
                        "(abs-hil run --bus-socket PATH, or -i socketcan -c vcan0)?") from None
    finally:
        notifier.stop()
        bus.shutdown()
    return 0


def _codec(did) -> str:
    """The struct format of a numeric DID (big-endian, its size and sign)."""
    letter = {1: "b", 2: "h", 4: "l"}[did.size]
    return ">" + (letter if did.signed else letter.upper())


def _show(did, value) -> str:
    if isinstance(value, str):
        return value.rstrip()
    raw = value[0] if isinstance(value, tuple) else value
    m = did.measurement
    if m is None:
        return str(raw)
    unit = f" {m.unit}" if m.unit else ""
    return f"{m.physical(raw):g}{unit} (raw {raw})"


def _details(client, dtc: int, table) -> None:
    """A confirmed DTC's snapshot (0x19 04) and extended data (0x19 06)."""
    snap = client.get_dtc_snapshot_by_dtc_number(dtc, record_number=0x01).service_data.dtcs[0].snapshots
    if snap:
        print("    snapshot: " + ", ".join(f"{table[s.did].name} {_show(table[s.did], s.data)}" for s in snap
                                           if s.did in table))
    ext = client.get_dtc_extended_data_by_dtc_number(dtc, record_number=0xFF).service_data.dtcs[0].extended_data
    if ext:
        names = {1: "occurrences", 2: "aging cycles"}
        print("    extended data: " + ", ".join(f"{names.get(e.record_number, e.record_number)} {e.raw_data[0]}"
                                                for e in ext))
