"""Frames as the rest of the bench sees them, and everything the DBC says about them.

- `Frame`: one CAN frame (no python-can types outside tools/canbus.py).
- `BusDatabase`: the DBC loaded once: ids, buses, cycle times, senders, receivers, E2E data IDs.
- `MessageCodec`: raw-integer encode/decode plus the E2E profile 2 alive counter and CRC8. The per-tick
  path uses functions generated once per message from the DBC layout (shifts and masks, the CRC unrolled
  over the table); `encode_reference`/`decode_reference` are cantools itself, what tests compare them with.
- `RxValidator`: per-node receive checks (unknown id, DLC, CRC, counter, freshness) with per-message
  counters folded into one validity flag per message. SecOC checks are `tools.secoc.SecocRx`'s, handed in.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import cantools
import crccheck.crc

from tools.errors import UserError

BUSES = ("brake", "actuator")
TICK_MESSAGES = {"brake": "SIM_TICK", "actuator": "SIM_TICK_ACT"}
BASE_PERIOD_MS = 1
E2E_SIGNALS = ("Crc", "Counter")


class Frame(NamedTuple):
    arbitration_id: int
    data: bytes
    dlc: int
    bus: str
    timestamp: float = 0.0
    is_extended: bool = False
    is_remote: bool = False
    is_error: bool = False


def default_dbc() -> Path:
    """The bench's DBC, dbc/abs_hil.dbc, as installed (package data: tools/datafiles.py)."""
    from tools.datafiles import data_file

    return data_file("dbc/abs_hil.dbc")


def _crc8_autosar_table() -> tuple[int, ...]:
    # Byte table of the AUTOSAR CRC8 (poly 0x2F), taken from the library's own implementation
    # (register update from 0, i.e. undo its 0xFF output XOR), so the hot path is a lookup loop.
    return tuple(crccheck.crc.Crc8Autosar.calc([i], initvalue=0) ^ 0xFF for i in range(256))


CRC_TABLE = _crc8_autosar_table()


def crc8_profile2(data: bytes, data_id: int) -> int:
    """E2E profile 2 CRC: CRC8-AUTOSAR over data[1:] then the data ID (as cantools.autosar does)."""
    table = CRC_TABLE
    reg = 0xFF
    for byte in data[1:]:
        reg = table[reg ^ byte]
    reg = table[reg ^ (data_id & 0xFF)]
    return reg ^ 0xFF


def _compile(message, length: int, data_id: int, e2e: bool, layout, scales: dict, limits: dict) -> dict:
    """Per-message encode, encode_physical, decode_into and crc_ok, generated from the DBC layout once (the
    codec of the hot path: no loop over signals, no per-frame dict but the caller's)."""
    fields = [f for f in layout if not (e2e and f[0] in E2E_SIGNALS)]
    terms = " | ".join(f"((get({name!r}, 0) & {mask}) << {start})" for name, start, _l, mask, _s in fields) or "0"
    enc = ["def encode(raw, counter=0):", "    get = raw.get", f"    w = {terms}"]
    phys = ["def encode_physical(values, counter=0):", "    get = values.get", "    w = 0"]
    for name, start, _length, mask, _signed in fields:
        lo, hi = limits[name]      # MessageCodec.to_raw, inline: nearest raw value, saturated to the width
        phys += [f"    r = round(get({name!r}, 0.0) / {scales[name]!r})",
                 f"    w |= (({lo} if r < {lo} else {hi} if r > {hi} else r) & {mask}) << {start}"]
    crc_lines = []
    if e2e:
        enc.append("    c = counter & 15")
        enc.append("    w |= c << 8")
        # CRC over bytes 1..n-1 then the data ID + counter, unrolled over the table
        crc_lines.append("    r = T[255 ^ ((w >> 8) & 255)]")
        for i in range(2, length):
            crc_lines.append(f"    r = T[r ^ ((w >> {8 * i}) & 255)]")
        tail = crc_lines + [f"    w |= T[r ^ (({data_id} + c) & 255)] ^ 255"]
        enc += tail
        phys += ["    c = counter & 15", "    w |= c << 8"] + tail
    enc.append(f"    return w.to_bytes({length}, 'little')")
    phys.append(f"    return w.to_bytes({length}, 'little')")
    dec = ["def decode_into(data, out):", "    w = from_bytes(data, 'little')"]
    for name, start, length_bits, mask, signed in layout:
        if signed:
            half = 1 << (length_bits - 1)
            dec.append(f"    out[{name!r}] = (((w >> {start}) & {mask}) ^ {half}) - {half}")
        else:
            dec.append(f"    out[{name!r}] = (w >> {start}) & {mask}")
    chk = ["def crc(data):"]
    if e2e:
        chk.append("    r = T[255 ^ data[1]]")
        for i in range(2, length):
            chk.append(f"    r = T[r ^ data[{i}]]")
        chk.append(f"    return T[r ^ (({data_id} + (data[1] & 15)) & 255)] ^ 255")
        # crc_ok: the same table walk inline (every receiver runs it on every frame: one call less each)
        chk += ["", "def crc_ok(data):", *chk[1:-1],
                f"    return (T[r ^ (({data_id} + (data[1] & 15)) & 255)] ^ 255) == data[0]"]
    else:
        chk += ["    return 0", "", "def crc_ok(data):", "    return True"]
    namespace = {"T": CRC_TABLE, "from_bytes": int.from_bytes}
    exec("\n".join(enc + [""] + phys + [""] + dec + [""] + chk), namespace)   # noqa: S102 - code built from the DBC above
    return namespace


class MessageCodec:
    """Encode/decode one DBC message on raw integers, with E2E counter and CRC where it has them."""

    def __init__(self, message: cantools.database.Message) -> None:
        self.message = message
        self.name = message.name
        self.frame_id = message.frame_id
        self.length = message.length
        self.cycle_ms = int(message.cycle_time or 0)
        self.period_ticks = self.cycle_ms // BASE_PERIOD_MS
        self.senders = tuple(message.senders)
        self.receivers = tuple(sorted({r for s in message.signals for r in s.receivers}))
        attrs = message.dbc.attributes if message.dbc else {}
        self.bus = BUSES[int(attrs["Bus"].value)] if "Bus" in attrs else BUSES[0]
        self.data_id = int(attrs["E2EDataId"].value) if "E2EDataId" in attrs else 0
        # an ECU service's transport frame (UDS over ISO-TP, XCP on CAN): not a cyclic signal message; None else
        self.service = _enum_attribute(message, "EcuService")
        if self.service == "None":
            self.service = None
        names = {s.name for s in message.signals}
        self.e2e = set(E2E_SIGNALS) <= names
        self.signal_names = tuple(s.name for s in message.signals if s.name not in E2E_SIGNALS)
        self.scales = {s.name: float(s.scale) for s in message.signals}
        self._raw_limits = {s.name: ((-(1 << (s.length - 1)), (1 << (s.length - 1)) - 1) if s.is_signed
                                     else (0, (1 << s.length) - 1)) for s in message.signals}
        self._encode = message.encode
        self._decode = message.decode
        self.encode = self.encode_reference
        self.encode_physical = self._encode_physical_reference
        self.decode_into = self._decode_into_reference
        self.crc_ok = self._crc_ok_reference
        self.crc = self._crc_reference
        if all(s.byte_order == "little_endian" for s in message.signals):
            layout = tuple((s.name, s.start, s.length, (1 << s.length) - 1, s.is_signed) for s in message.signals)
            compiled = _compile(message, self.length, self.data_id, self.e2e, layout, self.scales, self._raw_limits)
            self.encode, self.encode_physical, self.decode_into, self.crc_ok, self.crc = (
                compiled["encode"], compiled["encode_physical"], compiled["decode_into"], compiled["crc_ok"],
                compiled["crc"])

    def encode_reference(self, raw: dict, counter: int = 0) -> bytes:
        """The same as `encode`, by cantools alone (what the fast path is tested against)."""
        values = dict.fromkeys(self.signal_names, 0)
        values.update({k: v for k, v in raw.items() if not (self.e2e and k in E2E_SIGNALS)})
        if self.e2e:
            values["Counter"] = counter & 0xF
            values["Crc"] = 0
        data = bytearray(self._encode(values, scaling=False, strict=False))
        if self.e2e:
            data[0] = crc8_profile2(data, self.data_id + (counter & 0xF))
        return bytes(data)

    def _encode_physical_reference(self, values: dict, counter: int = 0) -> bytes:
        return self.encode_reference({k: self.to_raw(k, v) for k, v in values.items()}, counter)

    def decode(self, data: bytes) -> dict:
        """Payload bytes to raw signal values (signed ones sign-extended)."""
        out: dict = {}
        self.decode_into(data, out)
        return out

    def decode_reference(self, data: bytes) -> dict:
        return self._decode(data, scaling=False, decode_choices=False)

    def _decode_into_reference(self, data: bytes, out: dict) -> None:
        out.update(self.decode_reference(data))

    def _crc_reference(self, data: bytes) -> int:
        """Byte 0 of an E2E frame: the profile-2 CRC of the rest (with the data ID + its counter)."""
        return crc8_profile2(data, self.data_id + (data[1] & 0xF)) if self.e2e else 0

    def _crc_ok_reference(self, data: bytes) -> bool:
        return not self.e2e or crc8_profile2(data, self.data_id + (data[1] & 0xF)) == data[0]

    def to_raw(self, signal: str, value: float) -> int:
        """Physical value to the signal's raw integer, rounded and saturated to its width."""
        lo, hi = self._raw_limits[signal]
        raw = int(round(value / self.scales[signal]))
        return lo if raw < lo else hi if raw > hi else raw

    def to_physical(self, signal: str, raw: int) -> float:
        return raw * self.scales[signal]

    def due(self, tick: int) -> bool:
        period = self.period_ticks
        return period > 0 and tick % period == 0


def _enum_attribute(message, name: str) -> str | None:
    """A message's value of an ENUM attribute, as its choice's name (its default if unset), or None if undefined."""
    dbc = message.dbc
    attr = dbc.attributes.get(name) if dbc else None
    if attr is not None:
        choices = attr.definition.choices
        return choices[attr.value] if isinstance(attr.value, int) else str(attr.value)
    return None


class BusDatabase:
    """The DBC, loaded once per process. `sent_by`/`received_by` are a node's cyclic signal messages (its control
    loop's contract); the transport frames of its ECU services (UDS, XCP) are `services_of`."""

    _cache: dict = {}

    def __init__(self, path: Path | None = None) -> None:
        path = path or default_dbc()
        try:
            self.db = cantools.database.load_file(str(path))
        except (OSError, cantools.database.UnsupportedDatabaseFormatError) as exc:
            raise UserError(f"cannot load DBC {path}: {exc}; pass a valid DBC file") from exc
        self.path = Path(path)
        self.by_id = {m.frame_id: MessageCodec(m) for m in self.db.messages}
        self.by_name = {c.name: c for c in self.by_id.values()}

    @classmethod
    def shared(cls, path: Path | None = None) -> "BusDatabase":
        """One database per process and file (loading and compiling the DBC costs ~50 ms)."""
        path = path or default_dbc()
        key = str(Path(path).resolve())
        if key not in cls._cache:
            cls._cache[key] = cls(path)
        return cls._cache[key]

    def __getitem__(self, name: str) -> MessageCodec:
        return self.by_name[name]

    def sent_by(self, node: str) -> list[MessageCodec]:
        return sorted((c for c in self.by_id.values() if node in c.senders and c.service is None),
                      key=lambda c: c.frame_id)

    def received_by(self, node: str) -> list[MessageCodec]:
        return sorted((c for c in self.by_id.values() if node in c.receivers and c.service is None),
                      key=lambda c: c.frame_id)

    def services_of(self, node: str, kind: str | None = None) -> list[MessageCodec]:
        """The ECU-service frames `node` sends or receives (of one `kind`, the DBC's EcuService value, if given)."""
        return sorted((c for c in self.by_id.values() if c.service is not None and (kind is None or c.service == kind)
                       and (node in c.senders or node in c.receivers)), key=lambda c: c.frame_id)

    @property
    def cyclic(self) -> list[MessageCodec]:
        """Every message but the ECU-service frames, by id."""
        return sorted((c for c in self.by_id.values() if c.service is None), key=lambda c: c.frame_id)

    def buses_of(self, node: str) -> list[str]:
        used = {c.bus for c in self.sent_by(node)} | {c.bus for c in self.received_by(node)}
        return [b for b in BUSES if b in used]


REJECT_REASONS = ("unknown_id", "dlc", "crc", "counter_repeated", "counter_skipped", "flags",
                  "mac", "replay", "freshness", "unauthenticated")

E2E_INIT, E2E_VALID, E2E_INVALID = "INIT", "VALID", "INVALID"
E2E_SPARE_FRAMES = 1       # good frames a receiver may hold beyond the open E2E window (jitter across a boundary)


@dataclass(frozen=True)
class E2EConfig:
    """Per-message E2E state machine in the manner of AUTOSAR E2E profile 2's: once per message cycle the
    receiver records whether an intact (and, where secured, authentic) frame arrived in that cycle. A VALID
    message turns INVALID when more than `max_errors` of the last `window` cycles were errors; an INVALID
    message turns VALID again only after `recovery` consecutive good cycles. A message in INIT (nothing
    received yet) turns VALID on its first good frame."""

    window: int = 10
    max_errors: int = 2
    recovery: int = 3

    @classmethod
    def from_dict(cls, d: dict | None) -> "E2EConfig | None":
        if d is None:
            return None
        unknown = set(d) - {"window", "max_errors", "recovery"}
        if unknown:
            raise UserError(f"E2E settings: unknown key(s) {', '.join(sorted(unknown))}; use window, max_errors, recovery")
        cfg = cls(**{k: int(v) for k, v in d.items()})
        if not (1 <= cfg.window <= 1000 and 0 <= cfg.max_errors < cfg.window and 1 <= cfg.recovery <= 1000):
            raise UserError(f"E2E settings {d}: need 1 <= window <= 1000, 0 <= max_errors < window, recovery >= 1")
        return cfg


@dataclass(eq=False, slots=True)
class MessageRx:
    """Receive state of one message at one node. `values` is updated in place by every accepted frame."""

    codec: MessageCodec
    length: int = 0                                     # the codec's, read per frame
    e2e: bool = False
    secured: tuple | None = None                        # (kind, SecuredPdu) when SecOC-secured
    last_counter: int | None = None
    last_ok_tick: int | None = None
    values: dict = field(default_factory=dict)
    accepted: int = 0
    rejected: dict = field(default_factory=lambda: dict.fromkeys(REJECT_REASONS, 0))
    window_ticks: int = 0                               # freshness: valid this long after the last good frame
    cycle_ticks: int = 1                                # E2E windows: one per DBC cycle
    # E2E state machine (when configured)
    state: str = E2E_INIT
    base_tick: int | None = None
    next_window: int = 0                                # the oldest E2E window (message cycle) not yet closed
    credit: int = 0                                     # good frames not yet counted for a closed window
    errors: int = 0                                     # bit i: the i-th newest closed window was an error
    ok_run: int = 0
    transitions: list = field(default_factory=list)     # (tick, new state)
    pending: list = field(default_factory=list)         # secured PDU collection: authentic frames awaiting their MAC


class RxValidator:
    """Receive checks of one node. A frame is accepted only if its id is known, its DLC matches the
    DBC, and (for E2E messages) its CRC is right and its counter moved on by exactly 1; for SecOC-secured
    messages (when `secoc`, a `tools.secoc.SecocRx`, is given) also its MAC and freshness (checked before the
    counter, so a forged frame never moves the counter state). A message is valid while its last accepted
    frame is younger than `freshness_cycles` of its DBC cycles and, with `e2e` given, while its E2E state
    machine is VALID."""

    def __init__(self, db: BusDatabase, node: str | tuple[str, ...], freshness_cycles: int = 3,
                 e2e: "E2EConfig | None" = None, secoc=None) -> None:
        self.db = db
        self.nodes = (node,) if isinstance(node, str) else tuple(node)
        self.freshness_cycles = freshness_cycles
        self.e2e = e2e
        self.secoc = secoc
        # Before a message's first good frame its values read as raw 0 (and it is not valid).
        self.rx = {c.frame_id: MessageRx(c, values={s.name: 0 for s in c.message.signals},
                                         window_ticks=max(1, c.period_ticks) * freshness_cycles,
                                         cycle_ticks=max(1, c.period_ticks))
                   for n in self.nodes for c in db.received_by(n)}
        self.by_name = {e.codec.name: e for e in self.rx.values()}
        self.known = db.by_id
        self.unknown_ids = 0
        self.error_frames = 0
        self.frames_rejected = 0
        # frame id -> (kind, SecuredPdu): kind "in_frame" | "authentic" | "carrier"
        self._secured = secoc.secured_ids() if secoc is not None else {}
        for fid, entry in self.rx.items():
            entry.length, entry.e2e, entry.secured = entry.codec.length, entry.codec.e2e, self._secured.get(fid)

    def reject(self, entry: MessageRx, reason: str) -> None:
        entry.rejected[reason] += 1
        self.frames_rejected += 1

    def commit_counted(self, entry: MessageRx, data: bytes, tick: int) -> MessageRx | None:
        """The E2E alive counter check, the one of every path (plain E2E frames here, SecOC-secured ones from
        tools.secoc once authentic): accepted and stored if the counter moved on by exactly 1 since the last
        intact frame of the message (or it is the first), else refused as repeated or skipped."""
        counter = data[1] & 0xF
        last = entry.last_counter
        entry.last_counter = counter
        if last is not None and (counter - last) & 0xF != 1:
            self.reject(entry, "counter_repeated" if counter == last else "counter_skipped")
            return None
        entry.codec.decode_into(data, entry.values)       # commit, inline: the per-frame path
        entry.last_ok_tick = tick
        entry.accepted += 1
        if self.e2e is not None:
            self._e2e_commit(entry, tick)
        return entry

    def commit(self, entry: MessageRx, data: bytes, tick: int) -> MessageRx:
        entry.codec.decode_into(data, entry.values)
        entry.last_ok_tick = tick
        entry.accepted += 1
        if self.e2e is not None:
            self._e2e_commit(entry, tick)
        return entry

    def reset(self) -> None:
        """Receive state afresh (the node's ECU reset: receive buffers are RAM); its counts are the bench's and
        stay. The values dicts are kept (the controller's inputs point at them), their values back to 0."""
        for entry in self.rx.values():
            values = entry.values
            for k in values:
                values[k] = 0
            entry.last_counter = entry.last_ok_tick = entry.base_tick = None
            entry.state, entry.next_window, entry.credit, entry.errors, entry.ok_run = E2E_INIT, 0, 0, 0, 0
            entry.pending.clear()
        if self.secoc is not None:
            self.secoc.last_fv = dict.fromkeys(self.secoc.last_fv)

    def _e2e_commit(self, entry: MessageRx, tick: int) -> None:
        if entry.base_tick is None:
            entry.base_tick = tick
            entry.next_window = 0
            entry.state = E2E_VALID
            entry.transitions.append((tick, E2E_VALID))
        # A good frame counts for the oldest open window, with one frame of spare: a frame that jitters across
        # a window boundary (real time: sender and receiver on their own timers) fills the window it was sent
        # for, not an error beside a window with two; a burst after a stall fills the windows it stands for.
        # Losses still count: a lost or refused frame adds nothing, and no frame counts for a window after its own.
        if entry.credit <= (tick - entry.base_tick) // entry.cycle_ticks - entry.next_window + E2E_SPARE_FRAMES:
            entry.credit += 1

    def accept(self, frame: Frame, tick: int) -> MessageRx | None:
        """Check one frame; store its raw values if good. Returns the message state if accepted."""
        fid, data, dlc, _bus, _ts, extended, remote, error = frame
        if error:
            self.error_frames += 1
            self.frames_rejected += 1
            return None
        entry = self.rx.get(fid)
        if entry is None or extended:
            if extended or fid not in self.known:
                self.unknown_ids += 1
                self.frames_rejected += 1
            return None          # a known frame for another node: broadcast bus, not ours to judge
        if remote:
            self.reject(entry, "flags")
            return None
        if dlc != entry.length or len(data) != dlc:
            self.reject(entry, "dlc")
            return None
        if entry.e2e:
            if not entry.codec.crc_ok(data):
                self.reject(entry, "crc")
                return None
            if entry.secured is not None:
                return self.secoc.accept(self, entry, data, tick, *entry.secured)
            return self.commit_counted(entry, data, tick)
        if entry.secured is not None:
            return self.secoc.accept(self, entry, data, tick, *entry.secured)
        return self.commit(entry, data, tick)

    def run_state_machine(self, entry: MessageRx, tick: int) -> None:
        """Close the E2E windows (message cycles) completed by `tick`, moving the state machine on."""
        cfg = self.e2e
        if entry.base_tick is None:
            return
        due = (tick - entry.base_tick) // entry.cycle_ticks      # windows before this one are complete
        gap = due - entry.next_window
        if gap == 1 and entry.credit and not entry.errors and entry.state == E2E_VALID:
            entry.credit -= 1                                     # the usual cycle: one good window, no change
            entry.next_window = due
            return
        if gap > cfg.window + cfg.recovery:                       # long silence: everything was an error
            jump = gap - cfg.window
            entry.next_window += jump
            entry.credit = 0
        recent = (1 << cfg.window) - 1
        while entry.next_window < due:
            ok = entry.credit > 0
            if ok:
                entry.credit -= 1
            entry.next_window += 1
            entry.errors = ((entry.errors << 1) | (not ok)) & recent
            if entry.state == E2E_VALID:
                if entry.errors.bit_count() > cfg.max_errors:
                    entry.state = E2E_INVALID
                    entry.ok_run = 0
                    entry.transitions.append((tick, E2E_INVALID))
            elif entry.state == E2E_INVALID:
                entry.ok_run = entry.ok_run + 1 if ok else 0
                if entry.ok_run >= cfg.recovery:
                    entry.state = E2E_VALID
                    entry.errors = 0
                    entry.transitions.append((tick, E2E_VALID))

    def entry_valid(self, entry: MessageRx, tick: int) -> bool:
        last = entry.last_ok_tick
        if last is None:
            return False
        if self.e2e is not None:
            if (tick - entry.base_tick) // entry.cycle_ticks > entry.next_window:   # a cycle has completed
                self.run_state_machine(entry, tick)
            if entry.state != E2E_VALID:
                return False
        return tick - last <= entry.window_ticks

    def valid(self, name: str, tick: int) -> bool:
        return self.entry_valid(self.by_name[name], tick)

    def state(self, name: str) -> str:
        return self.by_name[name].state

    def e2e_report(self) -> dict:
        """Per message: accepted, rejected by reason, E2E state and its transitions (tick, state)."""
        out = {}
        for entry in self.rx.values():
            out[entry.codec.name] = {"accepted": entry.accepted,
                                     "rejected": {k: v for k, v in entry.rejected.items() if v},
                                     "state": entry.state, "transitions": entry.transitions[-50:]}
        return out

    def values(self, name: str) -> dict:
        return self.by_name[name].values

    def rejected_by_reason(self) -> dict:
        total = dict.fromkeys(REJECT_REASONS, 0)
        total["unknown_id"] = self.unknown_ids
        total["flags"] += self.error_frames
        for entry in self.rx.values():
            for reason, count in entry.rejected.items():
                total[reason] += count
        return total
