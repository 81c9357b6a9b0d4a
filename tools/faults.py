"""Fault injection at the edges (docs/failsafe.md): never in control code, never in the plant physics.

A run's faults are a list of tables (RunConfig.faults, ``abs-hil fault-run --faults FILE.toml``, the
``faults`` of a campaign scenario). Every table has a ``type`` and a time window ``start``/``end`` in
simulated seconds (``end`` omitted: to the end of the run); probabilistic ones take ``probability``.

| type | where | fields |
|---|---|---|
| drop, delay, duplicate, reorder, corrupt | `FaultInjector` on the sending node's outgoing frames | message, probability, delay_ms (delay), bits (corrupt) |
| kill, stop, restart | the node process itself at the tick (kill: SIGKILL; stop: exit 0 without answering; restart: exit, the fault runner starts it again, silent for boot_ms = 50 ms of simulated time) | node, boot_ms (restart) |
| stuck, noise, offset, dropout | `SensorFaults` in the plant node, before encoding (plant.csv keeps the truth) | sensor (wheel_speed, aircraft_speed, pressure, motor_current, weight_on_wheels), wheel, value / std |
| supply_sag | plant hook: the motor drive's supply voltage | factor (0..1) |
| mu_jump | the runway's segments (`dry,400:icy`) | at_m, to |
| spoof, replay, babble, fuzz | the `intruder` node (no SecOC keys) on the bus | message / id, per_tick, lag_ticks, seed |

Random draws use ``random.Random`` seeded with the run seed, the node and the fault's index: the same run
gives the same faults (in lockstep, the same bus log).
"""
from __future__ import annotations

import random
from dataclasses import dataclass

from tools.errors import UserError

FRAME_TYPES = ("drop", "delay", "duplicate", "reorder", "corrupt")
NODE_TYPES = ("kill", "stop", "restart")
SENSOR_TYPES = ("stuck", "noise", "offset", "dropout")
PLANT_TYPES = ("supply_sag", "mu_jump")
INTRUDER_TYPES = ("spoof", "replay", "babble", "fuzz")
TYPES = FRAME_TYPES + NODE_TYPES + SENSOR_TYPES + PLANT_TYPES + INTRUDER_TYPES
SENSORS = {"wheel_speed": ("WHEEL_SPEED", ("Omega1", "Omega2")), "aircraft_speed": ("AIRCRAFT_SPEED", ("Vx",)),
           "pressure": ("MOTOR_FB", ("PressureSensor",)), "motor_current": ("MOTOR_FB", ("MotorCurrent",)),
           "weight_on_wheels": ("AIRCRAFT_SPEED", ("WeightOnWheels",))}
NODES = ("abs", "ema", "plant", "siggen")
# A restarted node is silent for this long in simulated time (an ECU's boot). In lockstep the plant keeps time
# meanwhile instead of waiting for the new process, so the outage the others see does not depend on how long
# the operating system takes to start it.
RESTART_BOOT_MS = 50.0
DT = 0.001

_FIELDS = {
    "common": {"type", "start", "end", "probability", "description", "seed"},
    "frame": {"message", "delay_ms", "bits"},
    "node": {"node", "boot_ms"},
    "sensor": {"sensor", "wheel", "value", "std"},
    "supply_sag": {"factor"},
    "mu_jump": {"at_m", "to"},
    "intruder": {"message", "id", "per_tick", "lag_ticks", "pressure_kg"},
}


def _group(kind: str) -> str:
    if kind in FRAME_TYPES:
        return "frame"
    if kind in NODE_TYPES:
        return "node"
    if kind in SENSOR_TYPES:
        return "sensor"
    if kind in INTRUDER_TYPES:
        return "intruder"
    return kind


def parse_faults(items, where: str = "faults") -> list[dict]:
    """Validate fault tables (one line naming the table and the field on error); returns normalised dicts."""
    from tools.frames import BusDatabase

    if not isinstance(items, list):
        raise UserError(f"{where}: give a list of fault tables ([[faults]] in TOML)")
    db = BusDatabase.shared()
    out = []
    for i, raw in enumerate(items):
        w = f"{where}[{i}]"
        if not isinstance(raw, dict):
            raise UserError(f"{w}: a fault is a table with type = one of {', '.join(TYPES)}")
        f = dict(raw)
        kind = f.get("type")
        if kind not in TYPES:
            raise UserError(f"{w}: type = {kind!r}: use one of {', '.join(TYPES)}")
        allowed = _FIELDS["common"] | _FIELDS[_group(kind)]
        unknown = sorted(set(f) - allowed)
        if unknown:
            raise UserError(f"{w} ({kind}): unknown field(s) {', '.join(unknown)}; allowed: {', '.join(sorted(allowed))}")
        f.setdefault("start", 0.0)
        f.setdefault("end", None)
        f.setdefault("probability", 1.0)
        for key in ("start", "end", "probability", "delay_ms", "value", "std", "factor", "at_m", "pressure_kg"):
            v = f.get(key)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))):
                raise UserError(f"{w}: {key} = {v!r} must be a number")
        if f["start"] < 0 or (f["end"] is not None and f["end"] <= f["start"]):
            raise UserError(f"{w}: need 0 <= start < end (simulated seconds)")
        if not 0 <= f["probability"] <= 1:
            raise UserError(f"{w}: probability = {f['probability']} must be in [0, 1]")
        group = _group(kind)
        if group == "frame" or kind in ("spoof", "replay"):
            msg = f.get("message")
            if msg not in db.by_name or msg.startswith("SIM_TICK") and group != "frame":
                raise UserError(f"{w}: message = {msg!r}: give a DBC message name ({', '.join(sorted(db.by_name))})")
        if kind == "delay" and not f.get("delay_ms", 0) > 0:
            raise UserError(f"{w}: delay needs delay_ms > 0")
        if group == "node" and f.get("node") not in NODES[:2]:
            raise UserError(f"{w}: node = {f.get('node')!r}: give abs or ema")
        if kind == "restart":
            boot = f.setdefault("boot_ms", RESTART_BOOT_MS)
            if isinstance(boot, bool) or not isinstance(boot, (int, float)) or not 0 <= boot <= 10_000:
                raise UserError(f"{w}: boot_ms = {boot!r}: give the restarted node's boot time, 0..10000 ms")
        elif "boot_ms" in f:
            raise UserError(f"{w}: boot_ms is for restart faults only")
        if group == "sensor":
            if f.get("sensor") not in SENSORS:
                raise UserError(f"{w}: sensor = {f.get('sensor')!r}: use one of {', '.join(SENSORS)}")
            if kind == "offset" and "value" not in f:
                raise UserError(f"{w}: offset needs value (physical units of the sensor)")
            if kind == "noise" and not f.get("std", 0) > 0:
                raise UserError(f"{w}: noise needs std > 0 (physical units)")
            if f.get("wheel") not in (None, 1, 2):
                raise UserError(f"{w}: wheel = {f.get('wheel')!r}: give 1 or 2 (leave out for both)")
        if kind == "supply_sag" and not 0 <= f.get("factor", -1) <= 1:
            raise UserError(f"{w}: supply_sag needs factor in [0, 1] (fraction of the nominal supply voltage)")
        if kind == "mu_jump":
            from plant_sim import PRESETS

            if f.get("to") not in PRESETS or not f.get("at_m", 0) > 0:
                raise UserError(f"{w}: mu_jump needs at_m > 0 (m down the runway) and to = a runway preset "
                                f"({', '.join(sorted(PRESETS))})")
        if kind == "babble":
            fid = f.setdefault("id", 0)
            if not isinstance(fid, int) or not 0 <= fid <= 0x7FF:
                raise UserError(f"{w}: id = {fid!r}: give an 11-bit CAN id 0..0x7FF")
        if group == "intruder":
            n = f.setdefault("per_tick", 1)
            if not isinstance(n, int) or not 1 <= n <= 200:
                raise UserError(f"{w}: per_tick = {n!r}: give 1..200 frames per tick")
            f.setdefault("lag_ticks", 50)
        out.append(f)
    return out


def load_faults_file(path: str | None) -> list:
    """The [[faults]] tables of a faults file (validated later, with the run: RunConfig.validate)."""
    if not path:
        return []
    from tools.tomlio import load_toml

    data = load_toml(path, f"faults file {path}")
    unknown = sorted(set(data) - {"faults"})
    if unknown:
        raise UserError(f"faults file {path}: unknown table(s) {', '.join(unknown)}; write each fault as a "
                        "[[faults]] table (docs/failsafe.md)")
    faults = data.get("faults")
    if not isinstance(faults, list) or not faults:
        raise UserError(f"faults file {path} has no [[faults]] table: add at least one, e.g. [[faults]] "
                        "type = \"drop\" message = \"EMA_STATUS\" start = 1.0 end = 3.0")
    return list(faults)


def tick_of(t: float) -> int:
    return int(round(t / DT))


def active(f: dict, tick: int) -> bool:
    if tick < tick_of(f["start"]):
        return False
    return f["end"] is None or tick < tick_of(f["end"])


def rng_for(seed: int, node: str, index: int) -> random.Random:
    return random.Random(f"abs-hil-fault:{seed}:{node}:{index}")


def runway_with_jumps(runway: str, faults: list[dict]) -> str:
    """The runway spec with every mu_jump appended as a segment ('dry' + jump at 400 m to icy -> 'dry,400:icy')."""
    jumps = [f for f in faults if f["type"] == "mu_jump"]
    if not jumps:
        return runway
    from plant_sim.config import parse_runway_spec

    # in order along the runway: the jumps among the runway's own segments
    segments = sorted(parse_runway_spec(runway) + [(float(f["at_m"]), f["to"]) for f in jumps], key=lambda s: s[0])
    return ",".join(name if i == 0 else f"{x:g}:{name}" for i, (x, name) in enumerate(segments))


@dataclass
class FaultEvent:
    index: int
    type: str
    tick: int


class FaultInjector:
    """Frame faults on one node's outgoing frames: ``apply(tick, out)`` -> the frames that go on the bus."""

    def __init__(self, faults: list[dict], node: str, tx_names: dict[int, str], seed: int = 0) -> None:
        self.node = node
        self.names = tx_names                         # frame id -> message name (this node's frames)
        self.faults = [(i, f, rng_for(f.get("seed", seed), node, i)) for i, f in enumerate(faults)
                       if f["type"] in FRAME_TYPES and f["message"] in tx_names.values()]
        self.held: list[tuple[int, tuple]] = []       # (release tick, frame) for delay
        self.reorder_held: dict[int, tuple] = {}      # frame id -> frame waiting for the next one
        self.counts = dict.fromkeys(FRAME_TYPES, 0)
        self.first_tick: dict[int, int] = {}          # fault index -> first tick it acted

    def __bool__(self) -> bool:
        return bool(self.faults)

    def _hit(self, i: int, f: dict, rng: random.Random, tick: int) -> bool:
        if not active(f, tick):
            return False
        if f["probability"] < 1.0 and rng.random() >= f["probability"]:
            return False
        self.counts[f["type"]] += 1
        self.first_tick.setdefault(i, tick)
        return True

    def apply(self, tick: int, out: list) -> list:
        result = [frame for release, frame in self.held if release <= tick]
        self.held = [(release, frame) for release, frame in self.held if release > tick]
        for frame in out:
            bus, fid, data = frame
            name = self.names.get(fid)
            keep = [frame]
            for i, f, rng in self.faults:
                if f["message"] != name or not self._hit(i, f, rng, tick):
                    continue
                kind = f["type"]
                if kind == "drop":
                    keep = []
                elif kind == "duplicate":
                    keep = keep + keep[-1:]
                elif kind == "corrupt":
                    buf = bytearray(data)
                    for _ in range(int(f.get("bits", 1))):
                        bit = rng.randrange(8 * len(buf))
                        buf[bit // 8] ^= 1 << (bit % 8)
                    keep = [(bus, fid, bytes(buf)) for _ in keep]
                elif kind == "delay":
                    release = tick + max(1, int(round(f["delay_ms"] / (DT * 1000))))
                    self.held.extend((release, k) for k in keep)
                    keep = []
                elif kind == "reorder":
                    older = self.reorder_held.pop(fid, None)
                    if older is None:
                        self.reorder_held[fid] = frame       # held: goes out after the next frame of its id
                        keep = []
                    else:
                        keep = keep + [older]                # the newer frame first, then the older one
                break
            result.extend(keep)
        return result

    def flush(self) -> list:
        """Frames still held at the end of the run (sent so that the log has every frame that was sent)."""
        frames = [frame for _, frame in self.held] + list(self.reorder_held.values())
        self.held, self.reorder_held = [], {}
        return frames

    def stats(self) -> dict:
        return {"injected": {k: v for k, v in self.counts.items() if v},
                "first_tick": {str(k): v for k, v in self.first_tick.items()}}


class SensorFaults:
    """Sensor faults in the plant node: physical sensor values are changed before they are encoded."""

    def __init__(self, faults: list[dict], seed: int = 0) -> None:
        self.faults = [(i, f, rng_for(f.get("seed", seed), "plant-sensor", i)) for i, f in enumerate(faults)
                       if f["type"] in SENSOR_TYPES]
        self.held: dict[tuple[int, str], float] = {}
        self.first_tick: dict[int, int] = {}

    def __bool__(self) -> bool:
        return bool(self.faults)

    def apply(self, tick: int, values: dict) -> dict:
        for i, f, rng in self.faults:
            if not active(f, tick):
                continue
            message, signals = SENSORS[f["sensor"]]
            if message not in values:
                continue
            if f.get("wheel"):
                signals = (signals[f["wheel"] - 1],)
            self.first_tick.setdefault(i, tick)
            row = values[message]
            for sig in signals:
                v = row[sig]
                kind = f["type"]
                if kind == "stuck":
                    v = self.held.setdefault((i, sig), f.get("value", v))
                elif kind == "noise":
                    v = v + rng.gauss(0.0, f["std"])
                elif kind == "offset":
                    v = v + f["value"]
                elif kind == "dropout":
                    v = 0
                row[sig] = max(0, v) if sig != "MotorCurrent" and sig != "WeightOnWheels" else (
                    v if sig == "MotorCurrent" else (1 if v else 0))
        return values

    def stats(self) -> dict:
        return {"first_tick": {str(k): v for k, v in self.first_tick.items()}}


def node_faults(faults: list[dict], node: str) -> list[tuple[int, dict]]:
    return [(i, f) for i, f in enumerate(faults) if f["type"] in NODE_TYPES and f["node"] == node]
