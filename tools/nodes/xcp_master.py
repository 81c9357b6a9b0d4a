"""A campaign's calibration steps (`[[scenario.calibrate]]`: at, ecu, set): an XCP master on the plant's clock
(a ScriptedClient), so a lockstep run that calibrates repeats byte for byte. From the step's time on it sends one
command every COMMAND_TICKS base ticks (a fixed schedule: when a command acts never depends on when its
answer reached the plant, which on SocketCAN may be a tick late): CONNECT, GET_SEED + UNLOCK of CAL/PAG (the
bench's seed and key), SET_MTA + DOWNLOAD of every value of the step, DISCONNECT. What it did is in the plant's
stats ("calibration_steps"); the changes themselves are the ECU's calibration_changes (who = "campaign")."""
from __future__ import annotations

from firmware.ecu import xcp
from tools.nodes.plant_node import ScriptedClient

COMMAND_TICKS = 4          # a command every 4 ms: a slave answers within 2 ticks (the ABS's task period)


def _pad(packet: bytes) -> bytes:
    return packet + bytes(8 - len(packet))


class ScriptedXcpMaster(ScriptedClient):
    """The steps for one ECU: [(tick, {characteristic name: value})], in time order; `table` its symbol table."""

    def __init__(self, ecu: str, steps: list[tuple[int, dict]], table, ids: dict, bus: str, secret: bytes) -> None:
        self.ecu = ecu
        self.table = table
        self.steps = sorted(steps, key=lambda s: s[0])
        self.cmd, self.res = ids["master"], ids["slave"]
        self.rx_ids = frozenset({self.res})
        self.bus = bus
        self.secret = secret
        self.queue: list[tuple[str, bytes, str | None]] = []    # (what, command, characteristic name)
        self.sent_at: int | None = None
        self.pending: tuple | None = None
        self.answer: bytes | None = None
        self.done: list[dict] = []
        self.step_at: int | None = None

    def _begin(self, values: dict) -> None:
        from tools.nodes.xcp_slave import encode as pack

        self.queue = [("connect", _pad(bytes([xcp.CONNECT, 0])), None),
                      ("seed", _pad(bytes([xcp.GET_SEED, 0, xcp.RES_CALPAG])), None)]
        for name, value in values.items():
            c = self.table.calibration[name]
            self.queue.append(("mta", _pad(bytes([xcp.SET_MTA, 0, 0, 0]) + c.address.to_bytes(4, "little")), name))
            data = pack(c, value)
            self.queue.append(("download", _pad(bytes([xcp.DOWNLOAD, len(data)]) + data), name))
        self.queue.append(("disconnect", _pad(bytes([xcp.DISCONNECT])), None))

    def frames_at(self, tick: int):
        if self.pending is not None:
            if tick - self.sent_at < COMMAND_TICKS:
                return []
            self._answered(tick)                # its answer, or none: the step ends
        if not self.queue:
            if not self.steps or tick < self.steps[0][0]:
                return []
            self.step_at, values = self.steps.pop(0)
            self._begin(values)
        what, command, name = self.queue.pop(0)
        self.pending, self.sent_at, self.answer = (what, name, command), tick, None
        return [(self.bus, self.cmd, command)]

    def on_frame(self, frame, tick: int) -> None:
        if self.pending is not None and self.answer is None:
            self.answer = bytes(frame[1])
            self.answer_tick = tick

    def _answered(self, tick: int) -> None:
        what, name, _command = self.pending
        answer = self.answer
        self.pending = None
        if answer is None or answer[0] != xcp.PID_RES:
            result = "no answer" if answer is None else xcp.ERROR_NAMES.get(answer[1], f"error 0x{answer[1]:02X}")
            self.done.append({"ecu": self.ecu, "at_tick": self.step_at, "name": name or what,
                              "tick": self.answer_tick if answer else tick, "result": result})
            # the rest of the step is dropped; the session is closed
            self.queue = [q for q in self.queue if q[0] == "disconnect"] if what != "disconnect" else []
            return
        if what == "seed" and answer[1]:
            from firmware.ecu.xcp import xcp_key

            key = xcp_key(self.secret, xcp.RES_CALPAG, answer[2:2 + answer[1]])
            self.queue.insert(0, ("unlock", _pad(bytes([xcp.UNLOCK, len(key)]) + key), None))
        elif what == "download":
            self.done.append({"ecu": self.ecu, "at_tick": self.step_at, "name": name, "tick": self.answer_tick,
                              "result": "ok"})

    def stats(self) -> dict:
        return {"calibration_steps": self.done}


class CalibrationSteps(ScriptedClient):
    """Every calibration step of a run: one scripted master per ECU (each on its own XCP ids)."""

    def __init__(self, masters: list[ScriptedXcpMaster]) -> None:
        self.masters = masters
        self._by_id = {m.res: m for m in masters}
        self.rx_ids = frozenset(self._by_id)

    def frames_at(self, tick: int):
        out = []
        for m in self.masters:
            out.extend(m.frames_at(tick))
        return out

    def on_frame(self, frame, tick: int) -> None:
        self._by_id[frame[0]].on_frame(frame, tick)

    def stats(self) -> dict:
        return {"calibration_steps": [d for m in self.masters for d in m.done]}


def calibration_steps(steps: list[dict], calibrations: dict, db) -> CalibrationSteps | None:
    """The scripted masters of a run's calibration steps ([{at, ecu, set}], validated), or None without any."""
    if not steps:
        return None
    from firmware.ecu.symbols import symbol_table
    from tools.frames import BASE_PERIOD_MS
    from tools.nodes.xcp_slave import can_ids, firmware_make, load_secret

    secret = load_secret()
    masters = []
    for ecu in sorted({s["ecu"] for s in steps}):
        table = symbol_table(ecu, calibrations[ecu], firmware_make(ecu))
        ids = can_ids(ecu, db)
        bus = db.by_id[ids["master"]].bus
        mine = [(round(s["at"] * 1000 / BASE_PERIOD_MS), flat(s["set"])) for s in steps if s["ecu"] == ecu]
        masters.append(ScriptedXcpMaster(ecu, mine, table, ids, bus, secret))
    return CalibrationSteps(masters)


def flat(values: dict) -> dict:
    """{"blf": {"k1": 45}} or {"blf.k1": 45} -> {"blf.k1": 45} (the plant configuration's own flattening)."""
    from plant_sim.config import _flatten

    return _flatten(values)
