"""SecOC (AUTOSAR Secure Onboard Communication) in the manner of profile 1, for the bench's frames.

Which frames are secured is the DBC's: a message with the attribute ``SecOCAuthenticPdu`` carries the
authenticator of the message it names (docs/security.md):

- ``PRESSURE_CMD`` names itself: the authenticator is in the same frame (signals ``SecocFreshness``,
  ``SecocMac``); the authentic part is bytes 1.. up to the SecOC fields (counter and pressure, not the CRC).
- ``WHEEL_SPEED_MAC`` names ``WHEEL_SPEED``: a *secured PDU collection*, the cryptographic PDU is sent
  right after the authentic one, in the same cycle; the authentic part is the whole WHEEL_SPEED frame.

Authenticator = AES-128-CMAC(key of the authentic PDU, data ID (16 bit, big endian) || authentic bytes ||
full freshness value (32 bit, big endian)), truncated to its first 24 bits. Only the low 8 bits of the
freshness value are sent; sender and receiver keep the full value.

Freshness value: the simulated tick the frame is sent on (the plant's SIM_TICK is the bench's synchronised
time, like a freshness-value master's time), and at least the previous value + 1. A restarted sender
therefore resumes above what receivers have accepted. A receiver rebuilds the full value as the smallest
value above its last accepted one with the received low 8 bits (before its first frame: above now - window),
verifies the MAC with it and refuses values further than `window` ticks in the future. A frame whose MAC only
verifies with an older freshness value is counted as a replay.

Keys come from a TOML file given at start (``--secoc-keys``); ``keys/secoc_test_keys.toml`` holds the
repository's TEST keys.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms

from tools.errors import UserError
from tools.frames import BusDatabase, MessageCodec
from tools.tomlio import load_toml


DEFAULT_KEYS = "keys/secoc_test_keys.toml"     # shipped (tools/datafiles.py): TEST keys
MAC_BITS = 24
FV_TRUNC_BITS = 8
FV_BITS = 32
DEFAULT_WINDOW_TICKS = 64     # acceptance window of the freshness value, base ticks (64 ms)
SECOC_REASONS = ("mac", "replay", "freshness", "unauthenticated")
RECENT_MACS = 64              # MACs an Authenticator remembers (a few ticks of every sender)


def load_keys(path: str | Path | None) -> dict[str, bytes]:
    """Keys per authentic PDU name from a TOML file: ``[keys] NAME = "32 hex digits"``."""
    from tools.datafiles import data_file

    file = Path(path) if path else data_file(DEFAULT_KEYS)
    data = load_toml(file, f"SecOC key file {file} (--secoc-keys; e.g. {DEFAULT_KEYS})")
    table = data.get("keys", {})
    if not isinstance(table, dict):
        raise UserError(f"SecOC key file {file}: 'keys' must be a table: write [keys] then NAME = \"32 hex digits\"")
    keys = {}
    for name, value in table.items():
        try:
            key = bytes.fromhex(str(value))
        except ValueError:
            key = b""
        if len(key) != 16:
            raise UserError(f"SecOC key file {file}: key {name} must be 32 hex digits (AES-128)")
        keys[name] = key
    return keys


@dataclass
class SecuredPdu:
    """One secured message: where its authenticator lives and how to read it."""

    name: str                   # authentic PDU (the key's name)
    authentic: MessageCodec
    carrier: MessageCodec       # the frame with SecocFreshness/SecocMac (the same codec when in-frame)
    fv_byte: int                # byte index of the truncated freshness value in the carrier
    mac_byte: int               # first byte of the 3-byte MAC in the carrier

    @property
    def in_frame(self) -> bool:
        return self.carrier is self.authentic

    def authentic_bytes(self, data: bytes) -> bytes:
        return data[1:self.fv_byte] if self.in_frame else data


def secured_pdus(db: BusDatabase) -> dict[str, SecuredPdu]:
    """Secured PDUs by authentic name, from the DBC's SecOCAuthenticPdu attributes."""
    out = {}
    for codec in db.by_id.values():
        attrs = codec.message.dbc.attributes if codec.message.dbc else {}
        target = attrs.get("SecOCAuthenticPdu")
        if target is None or not target.value:
            continue
        sigs = {s.name: s for s in codec.message.signals}
        fv, mac = sigs["SecocFreshness"], sigs["SecocMac"]
        assert fv.length == FV_TRUNC_BITS and mac.length == MAC_BITS and fv.start % 8 == 0 and mac.start % 8 == 0
        out[target.value] = SecuredPdu(target.value, db[target.value], codec, fv.start // 8, mac.start // 8)
    return out


def compute_mac(key: bytes, data_id: int, authentic: bytes, fv: int) -> int:
    return Authenticator(key, data_id)(authentic, fv)


class Authenticator:
    """The truncated AES-CMAC of one secured PDU: key schedule and data ID prefix done once, a copy of the
    keyed context per MAC (several times cheaper than a new context). The MAC is a pure function of the
    message, so the last few are remembered: in one process (MIL) the receiver's verification of a frame
    finds the value its sender computed, instead of running AES again (one instance per key and data ID,
    `authenticator`)."""

    __slots__ = ("_base", "_prefix", "_recent")

    def __init__(self, key: bytes, data_id: int) -> None:
        self._base = cmac.CMAC(algorithms.AES(key))
        self._prefix = (data_id & 0xFFFF).to_bytes(2, "big")
        self._recent: dict[bytes, int] = {}

    def __call__(self, authentic: bytes, fv: int) -> int:
        msg = self._prefix + authentic + (fv & 0xFFFFFFFF).to_bytes(4, "big")
        recent = self._recent
        mac = recent.get(msg)
        if mac is None:
            c = self._base.copy()
            c.update(msg)
            mac = int.from_bytes(c.finalize()[: MAC_BITS // 8], "big")
            if len(recent) >= RECENT_MACS:
                recent.clear()
            recent[msg] = mac
        return mac


_AUTHENTICATORS: dict[tuple[bytes, int], Authenticator] = {}


def authenticator(key: bytes, data_id: int) -> Authenticator:
    """The one Authenticator of this process for a key and data ID (senders and receivers share it)."""
    auth = _AUTHENTICATORS.get((key, data_id))
    if auth is None:
        auth = _AUTHENTICATORS[(key, data_id)] = Authenticator(key, data_id)
    return auth


def _place(pdu: SecuredPdu, data: bytes, fv: int, mac: int) -> bytes:
    buf = bytearray(data)
    buf[pdu.fv_byte] = fv & 0xFF
    buf[pdu.mac_byte:pdu.mac_byte + 3] = mac.to_bytes(3, "little")   # Intel signal: little-endian bytes
    carrier = pdu.carrier
    if carrier.e2e:
        buf[0] = carrier.crc(buf)
    return bytes(buf)


def read_auth(pdu: SecuredPdu, data: bytes) -> tuple[int, int]:
    return data[pdu.fv_byte], int.from_bytes(data[pdu.mac_byte:pdu.mac_byte + 3], "little")


class SecocTx:
    """Sender side: freshness counters and authenticators of the secured PDUs a node sends."""

    def __init__(self, db: BusDatabase, keys: dict[str, bytes], names) -> None:
        pdus = secured_pdus(db)
        self.pdus = {n: pdus[n] for n in names if n in pdus}
        missing = [n for n in self.pdus if n not in keys]
        if missing:
            raise UserError(f"SecOC: no key for {', '.join(missing)} in the key file: add it under [keys]")
        self.keys = {n: keys[n] for n in self.pdus}
        self.macs = {n: authenticator(keys[n], p.authentic.data_id) for n, p in self.pdus.items()}
        self.fv = {n: -1 for n in self.pdus}
        self.by_carrier = {p.carrier.name: p for p in self.pdus.values()}

    def next_fv(self, name: str, tick: int) -> int:
        fv = max(tick, self.fv[name] + 1) & 0xFFFFFFFF
        self.fv[name] = fv
        return fv

    def protect(self, name: str, data: bytes, tick: int) -> bytes:
        """In-frame: the frame with its freshness and MAC filled in (CRC recomputed)."""
        pdu = self.pdus[name]
        fv = self.next_fv(name, tick)
        return _place(pdu, data, fv, self.macs[name](pdu.authentic_bytes(data), fv))

    def crypto_pdu(self, name: str, authentic_data: bytes, tick: int, counter: int) -> bytes:
        """Secured PDU collection: the cryptographic PDU authenticating `authentic_data`."""
        pdu = self.pdus[name]
        fv = self.next_fv(name, tick)
        mac = self.macs[name](authentic_data, fv)
        base = pdu.carrier.encode({}, counter)
        return _place(pdu, base, fv, mac)


class SecocRx:
    """Receiver side: freshness reconstruction, MAC verification, replay detection."""

    def __init__(self, db: BusDatabase, keys: dict[str, bytes], names, window: int = DEFAULT_WINDOW_TICKS) -> None:
        pdus = secured_pdus(db)
        self.pdus = {n: pdus[n] for n in names if n in pdus}
        missing = [n for n in self.pdus if n not in keys]
        if missing:
            raise UserError(f"SecOC: no key for {', '.join(missing)} in the key file: add it under [keys]")
        self.keys = {n: keys[n] for n in self.pdus}
        self.macs = {n: authenticator(keys[n], p.authentic.data_id) for n, p in self.pdus.items()}
        self.window = window
        self.last_fv: dict[str, int | None] = {n: None for n in self.pdus}
        self.by_carrier = {p.carrier.frame_id: p for p in self.pdus.values()}
        self.accepted = dict.fromkeys(self.pdus, 0)
        self.auth_failures = dict.fromkeys(self.pdus, 0)     # frames whose authenticator did not verify (DTCs)

    def secured_ids(self) -> dict[int, tuple[str, SecuredPdu]]:
        """Frame id -> (kind, pdu) for a RxValidator: "in_frame" (authenticator in the frame itself),
        "authentic" (held until its cryptographic PDU arrives), "carrier" (the cryptographic PDU)."""
        out = {}
        for pdu in self.pdus.values():
            if pdu.in_frame:
                out[pdu.carrier.frame_id] = ("in_frame", pdu)
            else:
                out[pdu.authentic.frame_id] = ("authentic", pdu)
                out[pdu.carrier.frame_id] = ("carrier", pdu)
        return out

    def accept(self, rx, entry, data: bytes, tick: int, kind: str, pdu: SecuredPdu):
        """The SecOC part of `RxValidator.accept` for a frame with intact DLC and CRC: authenticate, then the
        E2E counter (`rx.commit_counted`, the one counter check); returns the accepted message state or None (the
        reason counted on `rx`)."""
        if kind == "authentic":                      # held until its cryptographic PDU arrives
            entry.pending.append(bytes(data))
            if len(entry.pending) > 4:
                entry.pending.pop(0)
                rx.reject(entry, "unauthenticated")
            return None
        trunc, mac = read_auth(pdu, data)
        if kind == "in_frame":
            reason = self.verify(pdu, pdu.authentic_bytes(data), trunc, mac, tick)
            if reason is not None:
                self.auth_failures[pdu.name] += 1
                rx.reject(entry, reason)
                return None
            return rx.commit_counted(entry, data, tick)
        # carrier of a secured PDU collection: authenticate the newest pending authentic frame it fits
        auth_entry = rx.rx.get(pdu.authentic.frame_id)
        if auth_entry is None:
            return None
        reason = "mac"
        matched = None
        for cand in reversed(auth_entry.pending):
            r = self.verify(pdu, cand, trunc, mac, tick)
            if r is None:
                matched, reason = cand, None
                break
            if r in ("replay", "freshness"):
                reason = r
        if matched is None:
            if auth_entry.pending:                   # a MAC was checked and failed (not a lone carrier)
                self.auth_failures[pdu.name] += 1
            rx.reject(entry, reason)
            return None
        for other in auth_entry.pending:
            if other is not matched:
                rx.reject(auth_entry, "unauthenticated")
        auth_entry.pending.clear()
        rx.commit_counted(entry, data, tick)
        return rx.commit_counted(auth_entry, matched, tick)

    def verify(self, pdu: SecuredPdu, authentic: bytes, trunc: int, mac: int, now_tick: int) -> str | None:
        """None if authentic and fresh (and the freshness state moves on), else the reject reason."""
        name = pdu.name
        last = self.last_fv[name]
        ref = last if last is not None else now_tick - self.window - 1
        cand = (ref & ~0xFF) | trunc
        if cand <= ref:
            cand += 256
        mac_of = self.macs[name]
        ok = mac_of(authentic, cand) == mac
        if not ok and last is not None:
            # a sender that restarted (or a receiver that missed more than 256 values): the value with these
            # low bits nearest below now + window, on the synchronised tick, if it is above the last accepted
            top = now_tick + self.window
            near = (top & ~0xFF) | trunc
            if near > top:
                near -= 256
            if near > last and near != cand and mac_of(authentic, near) == mac:
                cand, ok = near, True
        if not ok:
            for older in (cand - 256 * j for j in range(1, 9)):
                if older >= 0 and mac_of(authentic, older) == mac:
                    return "replay"
            return "mac"
        if cand > now_tick + self.window:
            return "freshness"
        self.last_fv[name] = cand
        self.accepted[name] += 1
        return None
