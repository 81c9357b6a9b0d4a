"""The UDS server of an ECU (ISO 14229-1): service handlers as pure steps, request bytes in, response bytes out.

    server = UdsServer(ecu, dem, bit, identification)   # make time
    st = server.init(nvm)                        # RAM state (after a reset too); security counter from NVM
    response = server.handle(st, request, functional, ecu)     # one complete request (ISO-TP reassembled)
    response = server.poll(st, ecu)              # once per tick: a response that was pending (0x78), S3 timer
    override = server.bit_step(st, ecu)          # once per control step, before the control law (the BIT)

`ecu` is the runner's view of the ECU this tick (tools/diag/ecu.py): `now` (tick), `cycle_start` (tick),
`state`, `outputs`, `inputs` (the control law's receive buffers and "valid" flags), `mem` (the fault memory).
Times are in ticks of the bench's base period (1 ms), so P2 is met in simulated time: the runner hands a complete
request over within 2 ms.

Services: 0x10 (01 default, 03 extended; P2 = 50 ms, P2* = 5 s in the response), 0x3E (00), 0x22 (up to 8 DIDs),
0x2E (extended session, security unlocked, writable DIDs only), 0x19 (01, 02, 04, 06, 0A, 14), 0x14, 0x11 (01
hard reset, at standstill), 0x27 (01/02 seed and key, extended session), 0x31 (01 start, 03 results of the
initiated BIT 0x0201, extended session, at standstill: 0x78 while it runs). Negative responses in the order
of ../shared/ecu-protocols.md: service (0x11, 0x7F) -> length (0x13) -> sub-function (0x12, 0x7E) -> security
(0x33) -> sequence (0x24) -> the service's own checks (0x13, 0x31, 0x22). Functionally addressed requests
get no 0x11, 0x7F, 0x12, 0x7E or 0x31; the suppress-positive-response bit suppresses positive answers only
(and never the final answer of a request that got 0x78).
"""
from __future__ import annotations

from firmware.calibration import make_time
from firmware.ecu import dem as dm
from firmware.ecu import dids as dd
from firmware.ecu.bit import DONE, IDLE, ROUTINE_ID, RUNNING
from firmware.ecu.symbols import read

# negative response codes
GENERAL_REJECT, SERVICE_NOT_SUPPORTED, SUBFUNCTION_NOT_SUPPORTED, INCORRECT_LENGTH = 0x10, 0x11, 0x12, 0x13
BUSY_REPEAT, CONDITIONS_NOT_CORRECT, REQUEST_SEQUENCE_ERROR, REQUEST_OUT_OF_RANGE = 0x21, 0x22, 0x24, 0x31
SECURITY_ACCESS_DENIED, INVALID_KEY, EXCEEDED_ATTEMPTS, DELAY_NOT_EXPIRED = 0x33, 0x35, 0x36, 0x37
RESPONSE_PENDING = 0x78
SUBFUNCTION_NOT_SUPPORTED_IN_SESSION, SERVICE_NOT_SUPPORTED_IN_SESSION = 0x7E, 0x7F
SILENT_WHEN_FUNCTIONAL = frozenset({SERVICE_NOT_SUPPORTED, SERVICE_NOT_SUPPORTED_IN_SESSION, SUBFUNCTION_NOT_SUPPORTED,
                                    SUBFUNCTION_NOT_SUPPORTED_IN_SESSION, REQUEST_OUT_OF_RANGE})

DEFAULT, EXTENDED = 0x01, 0x03
P2_MS, P2_STAR_MS, S3_MS = 50, 5000, 5000
MAX_DIDS = 8
MAX_ATTEMPTS = 3                  # wrong keys before the delay (the last one gets 0x36)
SECURITY_DELAY_MS = 10_000
SECURITY_SECRET = {"abs": 0x41425331, "ema": 0x454D4131}
PENDING = object()                # a handler's answer: 0x78 now, the final response later (poll)
DTC_FORMAT_ISO14229 = 0x01
EXT_OCCURRENCE, EXT_AGING = 0x01, 0x02      # extended data records, one byte each
SNAPSHOT_RECORD = 0x01
ALL_RECORDS = 0xFF


def security_key(seed: int, ecu: str) -> int:
    """The key for a 32-bit seed (the bench's published test algorithm, docs/diagnostics.md): rotate
    seed XOR secret left by 11 bits, add 0x9E3779B9, modulo 2**32."""
    x = (seed ^ SECURITY_SECRET[ecu]) & 0xFFFFFFFF
    x = ((x << 11) | (x >> 21)) & 0xFFFFFFFF
    return (x + 0x9E3779B9) & 0xFFFFFFFF


def _lfsr(x: int) -> int:
    """32-bit Galois LFSR step (taps 32, 22, 2, 1): the ECU's seeds."""
    for _ in range(32):
        x = (x >> 1) ^ (0x80200003 if x & 1 else 0)
    return x & 0xFFFFFFFF


class UdsState:
    """RAM of the server; `nvm` is the record kept across power cycles (security counter, written DIDs)."""

    __slots__ = ("session", "s3_until", "unlocked", "seed", "lfsr", "delay_until", "pending", "pending_sent",
                 "reset", "bit", "nvm", "dirty", "counts")

    def __init__(self) -> None:
        self.session = DEFAULT
        self.s3_until = 0
        self.unlocked = False
        self.seed = None
        self.lfsr = 0
        self.delay_until = 0
        self.pending = None            # (sid, sub) of a request answered 0x78
        self.pending_sent = 0
        self.reset = False             # an ECUReset was answered: the runner restarts the node
        self.bit = None
        self.nvm = {"attempts": 0, "locked_out": 0, "dids": {}}
        self.dirty = 0
        self.counts = {"requests": 0, "positive": 0, "negative": 0, "suppressed": 0, "silenced": 0, "nrc": {}}


class UdsServer:
    @make_time
    def __init__(self, ecu: str, dem: dm.DemConfig, bit, identification: dict[str, str], base_ms: int = 1) -> None:
        self.ecu = ecu
        self.dem = dem
        self.bit = bit
        self.p2_star = P2_STAR_MS // base_ms
        self.s3 = S3_MS // base_ms
        self.delay = SECURITY_DELAY_MS // base_ms
        self.dids = dd.did_table(ecu)
        self.ident = {did: dd.text(identification.get(d.key, ""), d.size)
                      for did, d in self.dids.items() if d.kind == "ident"}
        self.snapshot = tuple(self.dids[d] for d in dd.SNAPSHOT[ecu])
        serial = identification.get("serial_number", ecu)
        self.seed0 = (sum(serial.encode()) * 2654435761) & 0xFFFFFFFF or 1
        both, ext = (DEFAULT, EXTENDED), (EXTENDED,)
        # sid -> (sessions, min length, {sub-function: sessions} or None, handler)
        self.services = {
            0x10: (both, 2, {0x01: both, 0x03: both}, self._session),
            0x3E: (both, 2, {0x00: both}, self._tester_present),
            0x22: (both, 3, None, self._read_did),
            0x2E: (ext, 4, None, self._write_did),
            0x19: (both, 2, {0x01: both, 0x02: both, 0x04: both, 0x06: both, 0x0A: both, 0x14: both}, self._read_dtc),
            0x14: (both, 4, None, self._clear),
            0x11: (both, 2, {0x01: both}, self._reset),
            0x27: (ext, 2, {0x01: ext, 0x02: ext}, self._security),
            0x31: (ext, 4, {0x01: ext, 0x03: ext}, self._routine),
        }
        self.timing = P2_MS.to_bytes(2, "big") + (P2_STAR_MS // 10).to_bytes(2, "big")

    def init(self, nvm: dict | None = None, now: int = 0) -> UdsState:
        """The server after power-up or reset: default session, locked; the NVM record (security attempts,
        written DIDs) restored, a lock-out that was running starts its delay again."""
        st = UdsState()
        st.bit = self.bit.init()
        st.lfsr = self.seed0
        if nvm:
            st.nvm = {"attempts": int(nvm.get("attempts", 0)), "locked_out": int(nvm.get("locked_out", 0)),
                      "dids": {int(k): bytes.fromhex(v) if isinstance(v, str) else bytes(v)
                               for k, v in nvm.get("dids", {}).items()}}
        if st.nvm["locked_out"]:
            st.delay_until = now + self.delay
        return st

    # ------------------------------------------------------------------ dispatch
    def handle(self, st: UdsState, req: bytes, functional: bool, ecu) -> bytes | None:
        counts = st.counts
        counts["requests"] += 1
        if not req:
            return None
        sid = req[0]
        if st.pending is not None:
            return self._negative(st, sid, BUSY_REPEAT, functional)
        if st.session != DEFAULT:
            st.s3_until = ecu.now + self.s3
        entry = self.services.get(sid)
        if entry is None:
            return self._negative(st, sid, SERVICE_NOT_SUPPORTED, functional)
        sessions, min_len, subs, handler = entry
        if st.session not in sessions:
            return self._negative(st, sid, SERVICE_NOT_SUPPORTED_IN_SESSION, functional)
        if len(req) < min_len:
            return self._negative(st, sid, INCORRECT_LENGTH, functional)
        suppress = False
        if subs is not None:
            sub = req[1] & 0x7F
            suppress = bool(req[1] & 0x80)
            if sub not in subs or (suppress and sid == 0x11):
                # a reset without its answer: the bench learns of a reset from the positive response
                return self._negative(st, sid, SUBFUNCTION_NOT_SUPPORTED, functional)
            if st.session not in subs[sub]:
                return self._negative(st, sid, SUBFUNCTION_NOT_SUPPORTED_IN_SESSION, functional)
        result = handler(st, req, ecu)
        if result is PENDING:
            st.pending = (sid, req[1] & 0x7F)
            st.pending_sent = ecu.now
            return self._negative(st, sid, RESPONSE_PENDING, functional)
        if isinstance(result, int):
            return self._negative(st, sid, result, functional)
        if suppress:
            counts["suppressed"] += 1
            return None
        counts["positive"] += 1
        return result

    def _negative(self, st: UdsState, sid: int, nrc: int, functional: bool) -> bytes | None:
        counts = st.counts
        counts["nrc"][nrc] = counts["nrc"].get(nrc, 0) + 1
        if functional and nrc in SILENT_WHEN_FUNCTIONAL:
            counts["silenced"] += 1
            return None
        if nrc != RESPONSE_PENDING:
            counts["negative"] += 1
        return bytes((0x7F, sid, nrc))

    def poll(self, st: UdsState, ecu) -> bytes | None:
        """Once per tick: the final response of a pending request, a repeated 0x78 before P2* runs out, the S3
        timer (back to the default session, locked, after S3 without a request)."""
        if st.pending is not None:
            sid, sub = st.pending
            if st.bit.phase == DONE:
                st.pending = None
                st.counts["positive"] += 1
                return bytes((sid + 0x40, sub)) + ROUTINE_ID.to_bytes(2, "big") + self.bit.record(st.bit)
            if ecu.now - st.pending_sent >= self.p2_star - 1000:
                st.pending_sent = ecu.now
                return bytes((0x7F, sid, RESPONSE_PENDING))
            return None
        if st.session != DEFAULT and ecu.now >= st.s3_until:
            st.session = DEFAULT
            st.unlocked = False
            st.seed = None
        return None

    def bit_step(self, st: UdsState, ecu):
        """The BIT's step, before the control law: the pressure command it imposes (EMA) or None."""
        if st.bit.phase != RUNNING:
            return None
        out = self.bit.step(st.bit, ecu.inputs, ecu.outputs)
        if st.bit.phase == DONE:
            ecu.bit_done(st.bit.result)
        return out

    # ------------------------------------------------------------------ services
    def _session(self, st: UdsState, req: bytes, ecu):
        if len(req) != 2:
            return INCORRECT_LENGTH
        sub = req[1] & 0x7F
        st.session = sub
        st.unlocked = False
        st.seed = None
        st.s3_until = ecu.now + self.s3
        return bytes((0x50, sub)) + self.timing

    def _tester_present(self, st: UdsState, req: bytes, ecu):
        return INCORRECT_LENGTH if len(req) != 2 else b"\x7e\x00"

    def did_value(self, did: dd.Did, st: UdsState, ecu) -> bytes:
        kind = did.kind
        if kind == "live":
            return dd.encode(did, read(did.measurement, ecu.state, ecu.outputs, ecu.inputs))
        if kind == "ident":
            return self.ident[did.did]
        if kind == "time":
            return dd.encode(did, ecu.now - ecu.cycle_start)
        return st.nvm["dids"].get(did.did, bytes(did.size))

    def _read_did(self, st: UdsState, req: bytes, ecu):
        n = len(req) - 1
        if n % 2 or n // 2 > MAX_DIDS:
            return INCORRECT_LENGTH
        out = bytearray(b"\x62")
        for k in range(1, len(req), 2):
            did = self.dids.get((req[k] << 8) | req[k + 1])
            if did is not None:
                out += req[k:k + 2] + self.did_value(did, st, ecu)
        return bytes(out) if len(out) > 1 else REQUEST_OUT_OF_RANGE

    def _write_did(self, st: UdsState, req: bytes, ecu):
        if not st.unlocked:
            return SECURITY_ACCESS_DENIED
        did = self.dids.get((req[1] << 8) | req[2])
        if did is None or not did.writable:
            return REQUEST_OUT_OF_RANGE
        if len(req) != 3 + did.size:
            return INCORRECT_LENGTH
        st.nvm["dids"][did.did] = bytes(req[3:])
        st.dirty = 1
        return bytes((0x6E, req[1], req[2]))

    def _clear(self, st: UdsState, req: bytes, ecu):
        if len(req) != 4:
            return INCORRECT_LENGTH
        group = (req[1] << 16) | (req[2] << 8) | req[3]
        if not self.dem.clear(ecu.mem, group):
            return REQUEST_OUT_OF_RANGE
        return b"\x54"

    def _reset(self, st: UdsState, req: bytes, ecu):
        if len(req) != 2:
            return INCORRECT_LENGTH
        if not self.bit.preconditions(ecu.inputs):
            return CONDITIONS_NOT_CORRECT
        st.reset = True
        return b"\x51\x01"

    def _security(self, st: UdsState, req: bytes, ecu):
        sub = req[1] & 0x7F
        if sub == 0x01:
            if len(req) != 2:
                return INCORRECT_LENGTH
            if ecu.now < st.delay_until:
                return DELAY_NOT_EXPIRED
            if st.nvm["locked_out"]:
                st.nvm["locked_out"] = 0
                st.dirty = 1
            if st.unlocked:
                return b"\x67\x01\x00\x00\x00\x00"
            st.lfsr = _lfsr(st.lfsr ^ (ecu.now & 0xFFFFFFFF)) or 1
            st.seed = st.lfsr
            return b"\x67\x01" + st.seed.to_bytes(4, "big")
        if len(req) != 6:
            return INCORRECT_LENGTH
        if st.seed is None:
            return REQUEST_SEQUENCE_ERROR
        seed, st.seed = st.seed, None
        if int.from_bytes(req[2:6], "big") == security_key(seed, self.ecu):
            st.unlocked = True
            if st.nvm["attempts"]:
                st.nvm["attempts"] = 0
                st.dirty = 1
            return b"\x67\x02"
        st.nvm["attempts"] += 1
        st.dirty = 1
        if st.nvm["attempts"] >= MAX_ATTEMPTS:
            st.nvm["attempts"] = 0
            st.nvm["locked_out"] = 1
            st.delay_until = ecu.now + self.delay
            return EXCEEDED_ATTEMPTS
        return INVALID_KEY

    def _routine(self, st: UdsState, req: bytes, ecu):
        sub = req[1] & 0x7F
        if (req[2] << 8) | req[3] != ROUTINE_ID:
            return REQUEST_OUT_OF_RANGE
        if len(req) != 4:
            return INCORRECT_LENGTH
        if sub == 0x03:
            if st.bit.phase == IDLE:
                return REQUEST_SEQUENCE_ERROR
            return b"\x71\x03" + req[2:4] + self.bit.record(st.bit)
        if not self.bit.preconditions(ecu.inputs):
            return CONDITIONS_NOT_CORRECT
        self.bit.start(st.bit)
        return PENDING

    def _read_dtc(self, st: UdsState, req: bytes, ecu):
        sub = req[1] & 0x7F
        dem, mem = self.dem, ecu.mem
        if sub in (0x01, 0x02):
            if len(req) != 3:
                return INCORRECT_LENGTH
            found = dem.matching(mem, req[2] & dm.AVAILABILITY_MASK)
            if sub == 0x01:
                return bytes((0x59, 0x01, dm.AVAILABILITY_MASK, DTC_FORMAT_ISO14229)) + len(found).to_bytes(2, "big")
            return bytes((0x59, 0x02, dm.AVAILABILITY_MASK)) + self._records(mem, found)
        if sub == 0x0A:
            if len(req) != 2:
                return INCORRECT_LENGTH
            return bytes((0x59, 0x0A, dm.AVAILABILITY_MASK)) + self._records(mem, range(dem.n))
        if sub == 0x14:
            if len(req) != 2:
                return INCORRECT_LENGTH
            out = bytearray(b"\x59\x14")
            for i in range(dem.n):
                f = dem.fdc(mem, i)
                if 0 < f < 127:
                    out += dem.dtcs[i].to_bytes(3, "big") + bytes((f,))
            return bytes(out)
        if len(req) != 6:                     # 0x04, 0x06: DTC and record number
            return INCORRECT_LENGTH
        i = dem.index.get(int.from_bytes(req[2:5], "big"))
        record = req[5]
        if i is None:
            return REQUEST_OUT_OF_RANGE
        head = bytes((0x59, sub)) + req[2:5] + bytes((mem.status[i],))
        if sub == 0x04:
            if record not in (SNAPSHOT_RECORD, ALL_RECORDS):
                return REQUEST_OUT_OF_RANGE
            if not mem.has_snap[i]:
                return head
            body = bytearray((SNAPSHOT_RECORD, len(self.snapshot)))
            for did, raw in zip(self.snapshot, mem.snap[i]):
                body += did.did.to_bytes(2, "big") + dd.encode(did, raw)
            return head + bytes(body)
        if record not in (EXT_OCCURRENCE, EXT_AGING, ALL_RECORDS):
            return REQUEST_OUT_OF_RANGE
        if not mem.occ[i]:
            return head
        body = bytearray()
        if record in (EXT_OCCURRENCE, ALL_RECORDS):
            body += bytes((EXT_OCCURRENCE, mem.occ[i]))
        if record in (EXT_AGING, ALL_RECORDS):
            body += bytes((EXT_AGING, min(mem.aging[i], 255)))
        return head + bytes(body)

    def _records(self, mem, indexes) -> bytes:
        dtcs, status = self.dem.dtcs, mem.status
        return b"".join(dtcs[i].to_bytes(3, "big") + bytes((status[i],)) for i in indexes)

    def capture(self, st: UdsState, ecu) -> list[int]:
        """The snapshot of a DTC confirmed now: the raw values of SNAPSHOT's DIDs."""
        out = []
        for did in self.snapshot:
            if did.kind == "time":
                out.append(ecu.now - ecu.cycle_start)
            else:
                out.append(read(did.measurement, ecu.state, ecu.outputs, ecu.inputs))
        return out
