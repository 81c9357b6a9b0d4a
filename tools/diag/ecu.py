"""The diagnostic service of a controller node: UDS over ISO-TP, the fault memory fed by the node's detections
and receive checks, the emulated NVM, the initiated BIT and the ECU reset (an EcuService,
tools/nodes/controller_node.py).

Every DIAG_PERIOD_MS = 2 ms, at the end of one of the node's task ticks (after its control step, where it also
sends its cyclic frames): the monitors of the DTC table (firmware/ecu/dtc.py) report to the fault memory; a complete request (ISO-TP
reassembled) is answered; the ISO-TP endpoint sends what is due; a changed NVM image is written. A running BIT
steps before the control law (the node's `pre_step`), the EMA's replacing the pressure command. An answered ECUReset (0x11 01) restarts the
node: RAM afresh, silent for RESTART_BOOT_MS, the fault memory kept and a new operation cycle begun.

Nothing is sent unless a tester asks: a run without one keeps its bus.log byte for byte.
"""
from __future__ import annotations

import hashlib
import json
from operator import itemgetter

from firmware.ecu import bit as fw_bit
from firmware.ecu.dem import DemConfig
from firmware.ecu.dids import PART_NUMBER, SNAPSHOT, SW_VERSION
from firmware.ecu.dtc import POWER_UP_MS, events
from firmware.ecu.uds import DEFAULT as DEFAULT_SESSION, UdsServer
from tools.diag import nvm as nvm_file
from tools.diag.isotp import IsoTpEndpoint
from tools.frames import BASE_PERIOD_MS, BusDatabase
from tools.nodes.controller_node import EcuService

ISOTP_REJECTS = ("bad_frame", "bad_single_frame", "bad_first_frame", "functional_segmented", "unexpected_cf",
                 "wrong_sn", "unexpected_fc", "bad_flow_control", "bad_pci", "dropped_busy", "overflow")
NOTHING: list = []
DIAG_PERIOD_MS = 2         # the diagnostic task's period (monitors, UDS, ISO-TP): the ABS's step, every other EMA step


def diag_ids(db: BusDatabase, dbc_node: str) -> tuple[int, int, int, str]:
    """(physical request id, response id, functional id, bus) of an ECU, from the DBC's EcuService frames."""
    req = db.services_of(dbc_node, "UdsPhysicalRequest")
    resp = [c for c in db.services_of(dbc_node, "UdsResponse") if dbc_node in c.senders]
    func = db.services_of(dbc_node, "UdsFunctionalRequest")
    return req[0].frame_id, resp[0].frame_id, func[0].frame_id, resp[0].bus


def calibration_id(calibration: dict | None) -> str:
    """A calibration's identification (DID F804): a hash of its content."""
    text = json.dumps(calibration or {}, sort_keys=True, default=str)
    return "CAL-" + hashlib.sha1(text.encode()).hexdigest()[:12].upper()


class DiagService(EcuService):
    def __init__(self, db: BusDatabase, role: str, dbc_node: str, period_ticks: int, calibration: dict | None = None,
                 nvm: dict | None = None, nvm_out=None, boot_ms: float = 50.0) -> None:
        self.role = role
        # the diagnostic task: every DIAG_PERIOD_MS, on one of the node's task ticks
        self.period = period_ticks * max(1, -(-DIAG_PERIOD_MS // (period_ticks * BASE_PERIOD_MS)))
        req_id, resp_id, func_id, bus = diag_ids(db, dbc_node)
        self.isotp = IsoTpEndpoint(bus, resp_id, req_id, functional_id=func_id)
        self.rx_ids = self.isotp.rx_ids
        self.dem = DemConfig(events(role), self.period * BASE_PERIOD_MS, len(SNAPSHOT[role]))
        self.bit = (fw_bit.AbsBit if role == "abs" else fw_bit.EmaBit)(period_ticks * BASE_PERIOD_MS)   # control steps
        serial = f"{role.upper()}0000001"
        self.server = UdsServer(role, self.dem, self.bit,
                                {"spare_part_number": PART_NUMBER[role], "serial_number": serial,
                                 "software_version": SW_VERSION[role], "calibration_id": calibration_id(calibration)},
                                BASE_PERIOD_MS)
        self.nvm_path = nvm_file.nvm_path(nvm_out, role) if nvm_out is not None else None
        self.mem = self.dem.restore(nvm_file.dem_image(role, nvm)) if nvm else self.dem.init()
        self._uds_nvm = nvm_file.uds_image(nvm) if nvm else None
        self.boot_ticks = int(round(boot_ms / BASE_PERIOD_MS))
        self.power_up_ticks = POWER_UP_MS // BASE_PERIOD_MS
        self.node = None
        self.now = 0
        self.cycle_start = 0
        self.resets = 0
        self._override = None

    # ------------------------------------------------------------------ the ECU view the firmware reads
    @property
    def state(self):
        return self.node.state

    @property
    def outputs(self):
        return self.node.outputs

    @property
    def inputs(self):
        return self.node.inputs

    def bit_done(self, result: int) -> None:
        self._bit_result = result

    # ------------------------------------------------------------------ wiring
    def attach(self, node) -> None:
        """Bind to the node (its receive checks and outputs) and begin the first operation cycle."""
        self.node = node
        validator = node.validator
        self._valid = node.inputs["valid"]
        groups: dict[str, list] = {}
        self._gates, self._timeouts, self._frames, self._auth = [], [], [], []
        self._bit_event = 0
        for i, e in enumerate(self.dem.events):
            bit = 1 << i
            kind = e.monitor[0]
            if kind == "flag":
                _, msg, sig, rx = e.monitor
                groups.setdefault(msg, []).append((sig, bit))
                self._gates.append((bit, validator.by_name.get(rx) if rx else None))
            elif kind == "timeout":
                self._timeouts.append((e.monitor[1], bit))
                self._gates.append((bit, validator.by_name[e.monitor[1]]))
            elif kind in ("counter", "crc"):
                entry = validator.by_name[e.monitor[1]]
                self._frames.append([bit, kind, entry, entry.accepted, self._rejects(entry, kind)])
            elif kind == "auth":
                self._auth.append([bit, e.monitor[1], 0, 0])
            elif kind == "bit":
                self._bit_event = bit
        # per message: all its flags at once (a user's law may leave some out: then one by one)
        self._flag_groups = tuple((msg, itemgetter(*(sig for sig, _ in sigs), sigs[0][0]), tuple(sigs))
                                  for msg, sigs in groups.items())      # (twice the first: always a tuple)
        self._timeout_names = tuple(name for name, _ in self._timeouts)
        self._gated_all = sum(bit for bit, _ in self._gates)
        self._frame_mask = sum(r[0] for r in self._frames) | sum(r[0] for r in self._auth)
        self._start_cycle(None)

    def _start_cycle(self, tick: int | None) -> None:
        """A new operation cycle from `tick` (None: from the node's first tick, a process started at any tick)."""
        self.dem.start_cycle(self.mem)
        self.cycle_start = tick
        previous = getattr(self, "uds", None)
        self.uds = self.server.init(self._uds_nvm, tick or 0)
        if previous is not None:
            self.uds.counts = previous.counts         # the bench's counts run on across resets
        self._uds_nvm = self.uds.nvm
        self._enabled = 0            # flag/timeout monitors whose enable condition has held in this cycle
        self._bit_result = None
        self._last_rejected = -1
        self._busy = True
        self.isotp.reset()

    @staticmethod
    def _rejects(entry, kind: str) -> int:
        r = entry.rejected
        return r["counter_repeated"] + r["counter_skipped"] if kind == "counter" else r["crc"]

    # ------------------------------------------------------------------ the node's calls
    def on_frame(self, frame, tick: int) -> None:
        if frame[5]:
            return
        self.isotp.on_frame(frame, tick)
        self._busy = True

    def on_tick(self, node, tick: int) -> list:
        # Only on the node's task ticks, where it sends cyclic frames the plant waits for: what the service sends
        # follows them in the same write, so a lockstep plant (and its tester) takes it in this very tick.
        if tick % self.period:
            self.next_tick = tick - tick % self.period + self.period
            return NOTHING
        self.next_tick = tick + self.period
        self.now = tick
        if self.cycle_start is None:
            self.cycle_start = tick
            if self.uds.nvm["locked_out"]:
                self.uds.delay_until = tick + self.server.delay     # the security delay runs from power-up
        self._monitor(tick)
        if not self._busy:                       # no tester: nothing to answer or to send
            if self.mem.dirty:
                self._save(tick)
            return NOTHING
        uds, iso = self.uds, self.isotp
        request = iso.take()
        if request is not None:
            response = self.server.handle(uds, request[0], request[1], self)
            if response is not None:
                iso.send(response)
            if uds.pending is not None and uds.bit.phase == fw_bit.RUNNING:
                node.pre_step = self._bit_pre_step
        else:
            response = self.server.poll(uds, self)
            if response is not None:
                iso.send(response)
        out = iso.poll(tick)
        if self.mem.dirty or uds.dirty:
            self._save(tick)
        if uds.reset and not iso.busy:
            self._reset(node, tick)
        self._busy = not (iso.idle and uds.pending is None and uds.session == DEFAULT_SESSION)
        return out

    def _bit_pre_step(self, node, tick: int) -> None:
        """Before the control law, while the BIT runs: its step, and its command in place of PRESSURE_CMD."""
        inputs = node.inputs
        command = self.server.bit_step(self.uds, self)
        if command is not None:
            if self._override is None:
                self._override = ("PRESSURE_CMD", inputs["PRESSURE_CMD"], {"PressureCmd": 0})
            inputs["PRESSURE_CMD"] = self._override[2]
            self._override[2]["PressureCmd"] = command
        elif self._override is not None:
            inputs[self._override[0]] = self._override[1]
            self._override = None
        if self.uds.bit.phase != fw_bit.RUNNING:
            if self._override is not None:
                inputs[self._override[0]] = self._override[1]
                self._override = None
            node.pre_step = None
            if self._bit_result is not None and self._bit_event:
                failed = self._bit_event if self._bit_result == fw_bit.FAILED else 0
                self.dem.report(self.mem, failed, self._bit_event, lambda: self.server.capture(self.uds, self))
                self._bit_result = None

    def _monitor(self, tick: int) -> None:
        """The monitors' results of this control step to the fault memory (the hot path: a few lookups when
        nothing fails and every event has settled)."""
        node = self.node
        failed = 0
        tested = self._enabled
        if tested != self._gated_all:                # enable conditions (power-up) not all met yet
            early = tick - self.cycle_start < self.power_up_ticks
            for bit, entry in self._gates:
                if not early or entry is None or entry.last_ok_tick is not None:
                    tested |= bit
            self._enabled = tested
        outputs = node.outputs
        for msg, get_all, sigs in self._flag_groups:
            values = outputs.get(msg)
            if not values:
                continue
            try:
                flags = get_all(values)
            except KeyError:
                flags = (1,)
            if not any(flags):
                continue
            for sig, bit in sigs:
                if values.get(sig):
                    failed |= bit
        valid = self._valid
        if not all(map(valid.__getitem__, self._timeout_names)):      # (all fresh: no loop in Python)
            for name, bit in self._timeouts:
                if not valid[name]:
                    failed |= bit
        failed &= tested
        mem = self.mem
        rejected = node.validator.frames_rejected
        if rejected != self._last_rejected or mem.unsettled & self._frame_mask:
            self._last_rejected = rejected
            for rec in self._frames:             # [bit, kind, entry, accepted, refused] at the last step
                bit, kind, entry = rec[0], rec[1], rec[2]
                bad = self._rejects(entry, kind)
                if bad != rec[4]:
                    failed |= bit
                    tested |= bit
                    rec[4] = bad
                elif entry.accepted != rec[3]:
                    tested |= bit
                rec[3] = entry.accepted
            secoc = node.validator.secoc
            if secoc is not None:
                for rec in self._auth:           # [bit, name, authenticated, failed] at the last step
                    bit, name = rec[0], rec[1]
                    good, bad = secoc.accepted[name], secoc.auth_failures[name]
                    if bad != rec[3]:
                        failed |= bit
                        tested |= bit
                        rec[3] = bad
                    elif good != rec[2]:
                        tested |= bit
                    rec[2] = good
        if failed or tested & mem.unsettled:
            self.dem.report(mem, failed, tested, self._capture)

    def _capture(self) -> list[int]:
        return self.server.capture(self.uds, self)

    # ------------------------------------------------------------------ NVM, reset
    def _save(self, tick: int) -> None:
        self.mem.dirty = 0
        self.uds.dirty = 0
        if self.nvm_path is not None:
            nvm_file.write(self.nvm_path, nvm_file.image(self.role, self.dem, self.mem, self.uds.nvm, tick))

    def _reset(self, node, tick: int) -> None:
        """ECUReset answered: the node restarts from tick + 1 (silent while it boots), a new operation cycle."""
        self.resets += 1
        node.pre_step = None
        self._override = None
        node.reset(tick, self.boot_ticks)
        self._start_cycle(tick + 1 + self.boot_ticks)

    # ------------------------------------------------------------------ the node's stats
    @property
    def frames_rejected(self) -> int:
        counts = self.isotp.counts
        return sum(counts[k] for k in ISOTP_REJECTS)

    def stats(self) -> dict:
        c = self.uds.counts
        return {"diag": {"stored_dtcs": [self.dem.events[i].code for i in self.dem.stored(self.mem)],
                         "uds": {**{k: v for k, v in c.items() if k != "nrc"},
                                 "nrc": {f"0x{k:02X}": v for k, v in sorted(c["nrc"].items())}},
                         "isotp": self.isotp.stats(), "frames_rejected": self.frames_rejected,
                         "resets": self.resets, "operation_cycles": self.mem.cycles}}
