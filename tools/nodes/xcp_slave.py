"""The XCP-on-CAN slave of a controller node (its transport and memory; the protocol is firmware/ecu/xcp.py).

The slave's memory is the ECU's symbol table (firmware/ecu/symbols.py): the measurement area reads the
controller's state and last outputs as they are at the end of the base tick; the calibration area has a reference
page (the calibration the node was built with, read-only) and a working page (RAM). A DOWNLOAD lands on the
working page: a characteristic is taken once all of its bytes have been written (never torn), checked against the
limits of the calibration's validation and then by that validation itself (make_abs / make_ema on the calibration
with only this value changed: the derived fixed-point constants come from the make-time conversion), and the node
runs its next task with the controller rebuilt from it, on the same state. Everything happens at the end of a
base tick, after its control tasks: at a task boundary.
"""
from __future__ import annotations

import bisect
import copy
import math
import struct
import sys
from pathlib import Path

from firmware.calibration import CalibrationError
from firmware.ecu import xcp
from firmware.ecu.symbols import CALIBRATION_BASE, INFO_BASE, MEASUREMENT_BASE, read, symbol_table
from tools.nodes.controller_node import NOTHING, EcuService, Outgoing

PAGE_WORKING, PAGE_REFERENCE = 0, 1
IDLE = 1 << 62                                # XcpService.next_tick without a master: never
SECRET_FILE = "keys/xcp_test_keys.toml"      # shipped (tools/datafiles.py): TEST key
_PACK = {"num": struct.Struct("<f"), "integer": struct.Struct("<i")}


def firmware_make(ecu: str):
    """The make-time conversion of an ECU's firmware (make_abs / make_ema)."""
    if ecu == "abs":
        from firmware.abs import make_abs

        return make_abs
    from firmware.ema import make_ema

    return make_ema


def can_ids(ecu: str, db=None) -> dict[str, int]:
    """The ECU's XCP identifiers from the DBC: master (CMD), slave (RES, also DAQ), broadcast."""
    from tools.frames import BusDatabase

    db = db or BusDatabase.shared()
    kinds = {c.service: c.frame_id for c in db.services_of(ecu.upper())}
    return {"master": kinds["XcpCmd"], "slave": kinds["XcpRes"], "broadcast": kinds["XcpBroadcast"]}


def load_secret(path: str | Path | None = None) -> bytes:
    """The bench's XCP seed-and-key secret (keys/xcp_test_keys.toml: TEST key, published with the bench)."""
    from tools.tomlio import load_toml

    from tools.errors import UserError

    from tools.datafiles import data_file

    data = load_toml(path or data_file(SECRET_FILE), "XCP key file")
    try:
        return bytes.fromhex(data["xcp"]["secret"])
    except (KeyError, TypeError, ValueError, AttributeError):
        raise UserError(f"XCP key file {path or SECRET_FILE}: give [xcp] secret = \"<hex digits>\"") from None


def get_key(calibration: dict, dotted: str):
    node = calibration
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return node


def with_key(calibration: dict, dotted: str, value) -> dict:
    """A copy of `calibration` with one key changed (its other values untouched: never rounded through a page)."""
    out = copy.deepcopy(calibration)
    node = out
    parts = dotted.split(".")
    for part in parts[:-1]:
        node = node.setdefault(part, {})
    node[parts[-1]] = value
    return out


def encode(c, value) -> bytes:
    if c.kind == "flag":
        return bytes([1 if value else 0])
    if c.kind == "integer":
        return _PACK["integer"].pack(int(value))
    v = float(value)
    return _PACK["num"].pack(v if abs(v) < 3.4e38 else math.copysign(3.4e38, v))


def decode(c, data: bytes):
    if c.kind == "flag":
        return None if data[0] > 1 else bool(data[0])
    return _PACK[c.kind].unpack(data)[0]


def within(c, value) -> bool:
    """The characteristic's limits (those of the calibration's validation)."""
    if value is None or c.kind == "flag":
        return value is not None
    if isinstance(value, float) and not math.isfinite(value):
        return False
    if value < c.lo or value > c.hi:
        return False
    return not ((c.lo_open and value == c.lo) or (c.hi_open and value == c.hi))


def retarget(controller, state) -> None:
    """Recompute what the state holds that the calibration derives (the ABS's slip targets, qb^2, its floor and the
    barrier cap), after a controller was rebuilt on it."""
    if hasattr(controller, "set_slip_targets") and getattr(state, "fr", None) is not None:
        s = controller.estimator.bank[state.fr.cls]
        controller.set_slip_targets(state, s.lam_star28, s.lam_max28)


class EcuMemory:
    """The XCP slave's view of the ECU: read-only strings at INFO_BASE, the measurement area, the two pages of
    the calibration area. `node` is the ControllerNode (its state and outputs are read at the end of the tick)."""

    def __init__(self, ecu: str, calibration: dict, make, out_dir: Path | None, strings: list[bytes]) -> None:
        self.ecu = ecu
        self.make = make
        self.node = None
        self.out_dir = out_dir
        self.table = symbol_table(ecu, calibration, make)
        self.reference = copy.deepcopy(calibration)
        self.working = copy.deepcopy(calibration)
        self.ecu_page = self.xcp_page = PAGE_WORKING
        self.changes: list[dict] = []
        chars = self.table.characteristics
        self._chars = chars
        self._char_starts = [c.address for c in chars]
        self.cal_end = chars[-1].address + chars[-1].size if chars else CALIBRATION_BASE
        image = bytearray(self.cal_end - CALIBRATION_BASE)
        for c in chars:
            value = get_key(calibration, c.name)
            if value is not None:
                image[c.address - CALIBRATION_BASE:c.address - CALIBRATION_BASE + c.size] = encode(c, value)
        self.pages = [image, bytes(image)]               # working (RAM), reference (flash)
        self._pending: dict[str, bytearray] = {}         # characteristics partly written: bytes so far
        self._written: dict[str, set] = {}
        ms = self.table.measurements
        self._meas = ms
        self._meas_starts = [m.address for m in ms]
        self.meas_end = max(m.address + m.size for m in ms)
        self.info = b"".join(strings)
        self.stores = 0

    # ----------------------------------------------------------------------------------------- reads
    def read(self, address: int, n: int) -> bytes | None:
        end = address + n
        if MEASUREMENT_BASE <= address and end <= self.meas_end:
            return self._read_measurements(address, n)
        if CALIBRATION_BASE <= address and end <= self.cal_end:
            page = self.pages[self.xcp_page]
            return bytes(page[address - CALIBRATION_BASE:end - CALIBRATION_BASE])
        if INFO_BASE <= address and end <= INFO_BASE + len(self.info):
            return self.info[address - INFO_BASE:end - INFO_BASE]
        return None

    def _read_measurements(self, address: int, n: int) -> bytes:
        out = bytearray(n)
        node = self.node
        ms = self._meas
        i = max(0, bisect.bisect_right(self._meas_starts, address) - 1)
        end = address + n
        while i < len(ms) and ms[i].address < end:
            m = ms[i]
            i += 1
            if m.address + m.size <= address:
                continue
            raw = read(m, node.state, node.outputs, node.inputs) & ((1 << (8 * m.size)) - 1)
            b = raw.to_bytes(m.size, "little")
            lo, hi = max(address, m.address), min(end, m.address + m.size)
            out[lo - address:hi - address] = b[lo - m.address:hi - m.address]
        return bytes(out)

    # ----------------------------------------------------------------------------------------- writes
    def write(self, address: int, data: bytes, tick: int) -> int:
        end = address + len(data)
        if not (CALIBRATION_BASE <= address and end <= self.cal_end):
            inside = (MEASUREMENT_BASE <= address and end <= self.meas_end) or \
                (INFO_BASE <= address and end <= INFO_BASE + len(self.info))
            return xcp.ERR_WRITE_PROTECTED if inside else xcp.ERR_ACCESS_DENIED
        if self.xcp_page == PAGE_REFERENCE:
            return xcp.ERR_WRITE_PROTECTED
        pending = {k: bytearray(v) for k, v in self._pending.items()}
        written = {k: set(v) for k, v in self._written.items()}
        touched = []
        for offset, byte in enumerate(data):
            a = address + offset
            i = bisect.bisect_right(self._char_starts, a) - 1
            if i < 0:
                continue
            c = self._chars[i]
            if a >= c.address + c.size:
                continue                                  # alignment gap: nothing lives there
            if c.read_only:
                return xcp.ERR_WRITE_PROTECTED
            buf = pending.setdefault(c.name, bytearray(self.pages[PAGE_WORKING][c.address - CALIBRATION_BASE:
                                                                                c.address - CALIBRATION_BASE + c.size]))
            buf[a - c.address] = byte
            written.setdefault(c.name, set()).add(a - c.address)
            if c not in touched:
                touched.append(c)
        complete = [c for c in touched if len(written[c.name]) == c.size]
        values = {}
        for c in complete:
            value = decode(c, bytes(pending[c.name]))
            if not within(c, value):
                return xcp.ERR_OUT_OF_RANGE
            values[c.name] = value
        if values:
            candidate = self.working
            for name, value in values.items():
                candidate = with_key(candidate, name, value)
            try:
                controller = self.make(candidate)             # the validation, also while the ECU runs page 1
            except CalibrationError:
                return xcp.ERR_OUT_OF_RANGE                   # a limit that depends on another value
            old = self.working
            self.working = candidate
            for c in complete:
                start = c.address - CALIBRATION_BASE
                self.pages[PAGE_WORKING][start:start + c.size] = pending.pop(c.name)
                written.pop(c.name)
            if self.ecu_page == PAGE_WORKING:
                self._take(controller, old, candidate, tick, "xcp")
        self._pending = pending
        self._written = written
        return 0

    def _take(self, controller, old: dict, new: dict, tick: int, who: str) -> None:
        """The node's next task runs `controller` (built from `new`) on its state; every value that differs
        from `old` is a calibration change, in the log and in summary.json."""
        node = self.node
        node.controller = controller
        retarget(controller, node.state)
        for c in self._chars:
            before, after = get_key(old, c.name), get_key(new, c.name)
            if before != after:
                change = {"tick": tick, "t_s": round(tick * 0.001, 3), "ecu": self.ecu, "name": c.name,
                          "old": before, "new": after, "who": who}
                self.changes.append(change)
                print(f"{self.ecu}: calibration at tick {tick} (t = {change['t_s']:.3f} s): {c.name} "
                      f"{before!r} -> {after!r} ({who})", file=sys.stderr, flush=True)

    # ----------------------------------------------------------------------------------------- pages
    def page(self, mode: int) -> int:
        return self.ecu_page if mode == 1 else self.xcp_page

    def set_page(self, ecu: bool, xcp_access: bool, page: int, tick: int) -> int:
        if xcp_access:
            self.xcp_page = page
        if ecu and page != self.ecu_page:
            before, after = (self.working, self.reference) if page == PAGE_REFERENCE else (self.reference,
                                                                                              self.working)
            self.ecu_page = page
            self._take(self.make(after), before, after, tick, "xcp page")
        return 0

    def store(self) -> int:
        """STORE_CAL_REQ: the working page into the emulated NVM (the run folder's calibration file)."""
        if self.out_dir is None:
            return xcp.ERR_GENERIC
        self.save(self.out_dir / f"calibration-{self.ecu}.toml")
        self.stores += 1
        return 0

    def save(self, path: Path) -> None:
        from tools.campaign import tomlw

        head = (f"# {self.ecu.upper()} calibration: the working page of the XCP slave ({len(self.changes)} change(s) "
                "in the run; summary.json calibration_changes).\n# Read it back with "
                f"--{self.ecu}-calibration {path.name}.\n")
        path.write_text(head + tomlw.dumps(self.working))


class XcpService(EcuService):
    """XCP on CAN for one controller node: commands on the DBC's XcpCmd id (and the broadcast id) are answered
    on the XcpRes id, which also carries the DAQ packets (8 bytes, padded). Event channels: the node's control
    task (its period) and 10 ms. Silent without a master.

    The slave answers at the end of the ticks the node sends its cyclic frames in (the ABS every 2 ms, the EMA
    every 1 ms: every DBC cycle of the node is a multiple of `answer_every`): in lockstep the plant waits for those
    frames, so what goes out with them is in that tick's answers, whatever the machine's timing (a lockstep run
    with a scripted master repeats byte for byte). DAQ samples are taken at their event's tick and go out then."""

    def __init__(self, db, dbc_node: str, ecu: str, calibration: dict, make, period_ticks: int,
                 out_dir: Path | None = None, secret: bytes | None = None) -> None:
        codecs = {c.service: c for c in db.services_of(dbc_node) if c.service in ("XcpCmd", "XcpRes")}
        self.cmd_id = codecs["XcpCmd"].frame_id
        self.res = (codecs["XcpRes"].bus, codecs["XcpRes"].frame_id)
        self.broadcast_ids = frozenset(c.frame_id for c in db.services_of(dbc_node, "XcpBroadcast"))
        self.rx_ids = frozenset({self.cmd_id}) | self.broadcast_ids
        from firmware.ecu.symbols import xcp_events

        events = xcp_events(ecu, period_ticks)
        names = [name.encode() for name, _ in events]
        ident = f"abs-hil {ecu.upper()} ECU".encode()
        strings = [ident, f"abs_hil_{ecu}".encode(), *names]
        self.memory = EcuMemory(ecu, calibration, make, out_dir, strings)
        starts, at = [], INFO_BASE
        for s in strings:
            starts.append((at, len(s)))
            at += len(s)
        self.slave = xcp.XcpSlave(self.memory, events, starts[2:], 1000, {0: starts[0], 1: starts[1]},
                                  secret if secret is not None else load_secret(), self.cmd_id)
        self.answer_every = math.gcd(*(c.period_ticks for c in db.sent_by(dbc_node) if c.period_ticks)) or 1
        self._inbox: list[tuple[bool, bytes]] = []
        self._held: list[bytes] = []
        self.overruns = 0
        self.bad_frames = 0

    def on_frame(self, frame, tick: int) -> None:
        if frame[6] or frame[7]:                 # remote or error frame: not a command
            self.bad_frames += 1
            return
        if len(self._inbox) >= xcp.MAX_COMMANDS_PER_TICK:
            self.overruns += 1
            return
        self._inbox.append((frame[0] != self.cmd_id, bytes(frame[1])))
        self.next_tick = 0

    def on_tick(self, node, tick: int) -> list[Outgoing]:
        slave = self.slave
        if not self._inbox and not slave.running and not self._held:
            self.next_tick = IDLE                # nothing to do until a command arrives (on_frame)
            return NOTHING
        self.memory.node = node
        out = self._held
        if slave.running:
            out.extend(slave.sample(tick))
        if tick % self.answer_every:
            return NOTHING                       # held until the node's next frames
        if self._inbox:
            for is_broadcast, cto in self._inbox:
                out.extend(slave.broadcast(cto, tick) if is_broadcast else slave.command(cto, tick))
            self._inbox.clear()
        self._held = []
        bus, fid = self.res
        return [(bus, fid, p) for p in out]

    def stats(self) -> dict:
        """The node's stats at the end of the run; a working page that was changed is saved beside the run
        (OUT/calibration-ECU.toml, what --ECU-calibration reads back)."""
        mem = self.memory
        if mem.changes and mem.out_dir is not None and mem.out_dir.is_dir():
            mem.save(mem.out_dir / f"calibration-{mem.ecu}.toml")
        s = self.slave.stats()
        s.update(overruns=self.overruns, bad_frames=self.bad_frames, stores=self.memory.stores)
        return {"xcp": s, "calibration_changes": self.memory.changes}
