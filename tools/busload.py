"""Bus load: worst case from the DBC (bit stuffing included) and measured from a log.

Worst case per frame (Davis, Burns, Bril, Lukkien 2007, "Controller Area Network (CAN)
schedulability analysis: refuted, revisited and revised", eq. 1): for a standard 11-bit id and
n data bytes, 34 + 8n bits are exposed to stuffing, giving 47 + 8n + floor((34 + 8n - 1) / 4)
bits including the 3-bit interframe space. The measured load stuffs each logged frame exactly.
"""
from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from tools.frames import BASE_PERIOD_MS, BusDatabase


def worst_case_bits(dlc: int, extended: bool = False) -> int:
    exposed = (54 if extended else 34) + 8 * dlc
    return exposed + 13 + (exposed - 1) // 4


def worst_case_load(db: BusDatabase, bitrate: int = 1_000_000) -> dict[str, dict]:
    """Per bus: its periodic messages and the load they make at their GenMsgCycleTime."""
    buses: dict[str, dict] = defaultdict(lambda: {"messages": [], "bits_per_s": 0.0})
    for codec in sorted(db.by_id.values(), key=lambda c: c.frame_id):
        if not codec.cycle_ms:
            continue
        bits = worst_case_bits(codec.length, codec.frame_id > 0x7FF)
        rate = 1000.0 / codec.cycle_ms
        bus = buses[codec.bus]
        bus["messages"].append({"name": codec.name, "id": codec.frame_id, "dlc": codec.length,
                                "cycle_ms": codec.cycle_ms, "bits": bits, "load": bits * rate / bitrate})
        bus["bits_per_s"] += bits * rate
    for bus in buses.values():
        bus["load"] = bus["bits_per_s"] / bitrate
    return dict(buses)


def _crc15(bits: list[int]) -> int:
    crc = 0
    for bit in bits:
        nxt = bit ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    return crc


def exact_frame_bits(arbitration_id: int, data: bytes, extended: bool = False, remote: bool = False) -> int:
    """Bits on the wire of one classic CAN frame: stuffed SOF..CRC, then the fixed tail and IFS."""
    dlc = len(data)
    bits = [0]                                                   # SOF
    if extended:
        ident = [(arbitration_id >> i) & 1 for i in range(28, -1, -1)]
        bits += ident[:11] + [1, 1] + ident[11:] + [1 if remote else 0, 0, 0]   # SRR, IDE, RTR, r1, r0
    else:
        bits += [(arbitration_id >> i) & 1 for i in range(10, -1, -1)] + [1 if remote else 0, 0, 0]  # RTR IDE r0
    bits += [(dlc >> i) & 1 for i in range(3, -1, -1)]
    if not remote:
        for byte in data:
            bits += [(byte >> i) & 1 for i in range(7, -1, -1)]
    crc = _crc15(bits)
    bits += [(crc >> i) & 1 for i in range(14, -1, -1)]
    stuffed, run, last = 0, 0, None
    for bit in bits:
        if bit == last:
            run += 1
            if run == 5:
                stuffed += 1
                last, run = 1 - bit, 1   # the stuff bit starts a new run of the opposite level
                continue
        else:
            last, run = bit, 1
    return len(bits) + stuffed + 1 + 2 + 7 + 3                   # CRC delim, ACK slot+delim, EOF, IFS


# ---- exact bits of many frames at once (numpy), for the run's measured load -------------------------
# Bit stuffing as a finite automaton over the unstuffed bit stream: state = last level * 4 + run length - 1
# (runs 1..4; a fifth equal bit inserts a stuff bit of the other level, which starts a run of 1), 8 = no bit yet.

def _stuff_step(state: int, bit: int) -> tuple[int, int]:
    if state == 8:
        return bit * 4, 0
    level, run = divmod(state, 4)
    if bit != level:
        return bit * 4, 0
    if run + 1 == 4:                          # the fifth equal bit: stuff
        return (1 - level) * 4, 1
    return state + 1, 0


def _stuff_tables():
    step1 = np.zeros((9, 2, 2), dtype=np.int64)
    step8 = np.zeros((9, 256, 2), dtype=np.int64)
    for state in range(9):
        for bit in range(2):
            step1[state, bit] = _stuff_step(state, bit)
        for byte in range(256):
            st, n = state, 0
            for i in range(7, -1, -1):
                st, k = _stuff_step(st, (byte >> i) & 1)
                n += k
            step8[state, byte] = (st, n)
    return step1, step8


def _crc15_table() -> np.ndarray:
    table = np.zeros(256, dtype=np.int64)
    for i in range(256):
        crc = i << 7
        for _ in range(8):
            crc = ((crc << 1) ^ 0x4599) & 0x7FFF if crc & 0x4000 else (crc << 1) & 0x7FFF
        table[i] = crc
    return table


_STEP1, _STEP8 = _stuff_tables()
_CRC_TABLE = _crc15_table()


def _bits(values: np.ndarray, width: int) -> np.ndarray:
    """(n,) integers -> (n, width) bits, most significant first."""
    shifts = np.arange(width - 1, -1, -1, dtype=np.int64)
    return (values[:, None] >> shifts) & 1


def _header(fid: int, dlc: int, extended: bool, remote: bool) -> list[int]:
    """SOF, arbitration and control fields of a classic frame, as bits."""
    if extended:
        ident = [(fid >> i) & 1 for i in range(28, -1, -1)]
        bits = [0] + ident[:11] + [1, 1] + ident[11:] + [1 if remote else 0, 0, 0]    # SRR, IDE, RTR, r1, r0
    else:
        bits = [0] + [(fid >> i) & 1 for i in range(10, -1, -1)] + [1 if remote else 0, 0, 0]   # RTR IDE r0
    return bits + [(dlc >> i) & 1 for i in range(3, -1, -1)]


def _group_bits(fid: int, dlc: int, extended: bool, remote: bool, data: np.ndarray) -> int:
    """Total exact wire bits of n frames of one id, DLC and kind; data is (n, dlc) uint8. The header is the same
    for all of them: its CRC register and stuffing state are computed once, the data bytes and the CRC for
    all frames at once (table steps of 8 bits)."""
    n = data.shape[0]
    head = _header(fid, dlc, extended, remote)
    crc0, state0, stuff0 = 0, 8, 0
    for bit in head:
        top = ((crc0 >> 14) & 1) ^ bit
        crc0 = ((crc0 << 1) & 0x7FFF) ^ (0x4599 if top else 0)
        state0, k = _stuff_step(state0, bit)
        stuff0 += k
    crc = np.full(n, crc0, dtype=np.int64)
    state = np.full(n, state0, dtype=np.int64)
    stuffed = np.full(n, stuff0, dtype=np.int64)
    if not remote:
        for j in range(dlc):
            byte = data[:, j].astype(np.int64)
            crc = ((crc << 8) & 0x7FFF) ^ _CRC_TABLE[((crc >> 7) ^ byte) & 0xFF]
            nxt = _STEP8[state, byte]
            state, stuffed = nxt[:, 0], stuffed + nxt[:, 1]
    nxt = _STEP8[state, crc >> 7]                      # CRC bits 14..7
    state, stuffed = nxt[:, 0], stuffed + nxt[:, 1]
    for i in range(6, -1, -1):                         # CRC bits 6..0
        nxt = _STEP1[state, (crc >> i) & 1]
        state, stuffed = nxt[:, 0], stuffed + nxt[:, 1]
    bits = len(head) + (0 if remote else 8 * dlc) + 15
    return int(n * (bits + 1 + 2 + 7 + 3) + stuffed.sum())           # CRC delim, ACK slot+delim, EOF, IFS


def frames_bits(ids, datas, extended, remote) -> int:
    """Total exact wire bits of many frames (sequences of id, data bytes, extended flag, remote flag)."""
    groups: dict[tuple, list[bytes]] = {}
    for fid, data, ext, rtr in zip(ids, datas, extended, remote):
        key = (fid, len(data), ext, rtr)
        group = groups.get(key)
        if group is None:
            groups[key] = [data]
        else:
            group.append(data)
    return sum(_bits_of_group(key, datas) for key, datas in groups.items())


def _bits_of_group(key: tuple, datas: list[bytes]) -> int:
    fid, dlc, ext, rtr = key
    dlc = min(dlc, 8)
    if dlc:
        data = np.frombuffer(b"".join([d[:8] for d in datas] if key[1] > 8 else datas), dtype=np.uint8)
        data = data.reshape(len(datas), dlc)
    else:
        data = np.zeros((len(datas), 0), np.uint8)
    return _group_bits(fid, dlc, bool(ext), bool(rtr), data)


class LoadMeter:
    """Measured load per bus of the frames of a run, as they are logged: each frame's payload is kept in the
    group of its (bus, id, length, kind) and the groups are evaluated in batches with numpy (`_bits_of_group`).
    Span per bus: first to last timestamp + 1 base tick."""

    BATCH_FRAMES = 10_000          # frames held before a vectorised count: ~0.5 MiB (50,000 held 2.4 MiB)

    def __init__(self) -> None:
        self.per: dict[str, dict] = {}
        self._groups: dict[tuple, list[bytes]] = {}
        self._pending = 0

    def _span(self, bus: str, t: float) -> None:
        e = self.per.get(bus)
        if e is None:
            self.per[bus] = {"frames": 0, "bits": 0, "t0": t, "t1": t}
        else:
            e["t1"] = t

    def add_frame(self, bus: str, fid: int, data: bytes, extended: bool, remote: bool, t: float) -> None:
        key = (bus, fid, len(data), bool(extended), bool(remote))
        group = self._groups.get(key)
        if group is None:
            self._groups[key] = [data]
        else:
            group.append(data)
        self._span(bus, t)
        self._count(1)

    def add_tick(self, t_own: float, own, t_frames: float, frames) -> None:
        """A lockstep tick: the logging node's frames (bus, id, data) at t_own and received Frames at t_frames."""
        groups = self._groups
        buses = set()
        for bus, fid, data in own:
            key = (bus, fid, len(data), False, False)
            group = groups.get(key)
            if group is None:
                groups[key] = [data]
            else:
                group.append(data)
            buses.add(bus)
        for bus in buses:
            self._span(bus, t_own)
        for f in frames:
            key = (f.bus, f.arbitration_id, len(f.data), bool(f.is_extended), bool(f.is_remote))
            group = groups.get(key)
            if group is None:
                groups[key] = [f.data]
            else:
                group.append(f.data)
            self._span(f.bus, t_frames)
        self._count(len(own) + len(frames))

    def _count(self, n: int) -> None:
        self._pending += n
        if self._pending >= self.BATCH_FRAMES:
            self._flush()

    def _flush(self) -> None:
        for (bus, fid, dlc, ext, rtr), datas in self._groups.items():
            e = self.per[bus]
            e["bits"] += _bits_of_group((fid, dlc, ext, rtr), datas)
            e["frames"] += len(datas)
        self._groups.clear()
        self._pending = 0

    def result(self, bitrate: int = 1_000_000) -> dict[str, dict]:
        self._flush()
        out = {}
        for bus, e in self.per.items():
            span = (e["t1"] - e["t0"]) + BASE_PERIOD_MS / 1000.0 if e["t0"] is not None else 0.0
            out[bus] = {"frames": e["frames"], "bits": e["bits"], "t0": e["t0"], "t1": e["t1"], "duration_s": span,
                        "load": e["bits"] / (span * bitrate) if span > 0 else 0.0}
        return out


def measured_load(log_path: Path, bitrate: int = 1_000_000) -> dict[str, dict]:
    """Measured load per channel of any python-can readable log."""
    from tools.canbus import read_log

    meter = LoadMeter()
    for channel, frame in read_log(log_path):
        meter.add_frame(channel, frame.arbitration_id, frame.data, frame.is_extended, frame.is_remote,
                        frame.timestamp)
    return meter.result(bitrate)
