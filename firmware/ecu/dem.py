"""Fault memory of one ECU (AUTOSAR Dem style, ISO 14229-1 DTC status byte): pure integer steps, no I/O.

    cfg = DemConfig(events, step_ms)       # make time: debounce thresholds in the ECU's steps
    mem = cfg.init()                       # a fresh memory (every DTC 0x50), or cfg.restore(image)
    cfg.start_cycle(mem)                   # an operation cycle begins (node start, restart, ECU reset)
    confirmed = cfg.report(mem, failed, tested, capture)   # once per step: bit masks over the events

Status byte, all 8 bits (ISO 14229-1 D.2): testFailed (0x01) and testFailedThisOperationCycle (0x02) follow the
monitor's result as it reports (a glitch sets them), testNotCompletedThisOperationCycle (0x40) and
testNotCompletedSinceLastClear (0x10) clear when a result arrives, testFailedSinceLastClear (0x20) on any
failed result; pendingDTC (0x04) and confirmedDTC (0x08) are set when the debounce counter reaches its failed
threshold (the fault is qualified: a DTC is "stored" only then, with its occurrence counter and its snapshot),
warningIndicatorRequested (0x80) with them for warning events until the counter reaches its passed threshold.
At the start of an operation cycle a DTC whose test completed without failing in the cycle before loses
pendingDTC and ages one cycle; after `aging_cycles` such cycles a confirmed DTC is aged out (cleared).
"""
from __future__ import annotations

from firmware.calibration import make_time
from firmware.ecu.dtc import AGING_CYCLES, FRAME_DOWN, FRAME_THRESHOLD, FRAME_UP, Event

TF, TFTOC, PENDING, CONFIRMED, TNCSLC, TFSLC, TNCTOC, WIR = 0x01, 0x02, 0x04, 0x08, 0x10, 0x20, 0x40, 0x80
AVAILABILITY_MASK = 0xFF          # every status bit is supported
CLEARED = TNCSLC | TNCTOC         # 0x50: the status after ClearDiagnosticInformation
ALL_DTCS = 0xFFFFFF               # groupOfDTC: every DTC
OCC_MAX = 255


class FaultMemory:
    """Per event (in the table's order): status byte, debounce counter, qualified state (RAM), occurrence and
    aging counters, confirmation order and the snapshot (NVM); `unsettled` marks the events a passed report can
    still change, `dirty` that the NVM image changed since the runner last saved it."""

    __slots__ = ("status", "cnt", "qualified", "occ", "aging", "order", "snap", "has_snap", "cycles", "unsettled",
                 "dirty", "next_order")

    def __init__(self, n: int, snapshot_len: int) -> None:
        self.status = [CLEARED] * n
        self.cnt = [0] * n
        self.qualified = [0] * n
        self.occ = [0] * n
        self.aging = [0] * n
        self.order = [0] * n           # 1, 2, ... in the order the DTCs were first confirmed since the clear
        self.snap = [[0] * snapshot_len for _ in range(n)]
        self.has_snap = [0] * n
        self.cycles = 0
        self.unsettled = (1 << n) - 1
        self.dirty = 1
        self.next_order = 1


class DemConfig:
    """The events of one ECU with their debounce thresholds in the ECU's reporting steps."""

    @make_time
    def __init__(self, events: tuple[Event, ...], step_ms: int, snapshot_len: int,
                 aging_cycles: int = AGING_CYCLES) -> None:
        import math

        self.events = events
        self.n = len(events)
        self.dtcs = tuple(e.dtc for e in events)
        self.index = {d: i for i, d in enumerate(self.dtcs)}
        if len(self.index) != self.n:
            raise ValueError("a DTC is used by two events of one ECU")
        self.snapshot_len = snapshot_len
        self.aging_cycles = aging_cycles
        self.up, self.down, self.fail_thr, self.pass_thr, self.jump = [], [], [], [], []
        for e in events:
            if e.monitor[0] in ("counter", "crc", "auth"):
                up, down, thr = FRAME_UP, FRAME_DOWN, FRAME_THRESHOLD
            else:
                up, down, thr = 1, 1, max(1, math.ceil(e.confirm_ms / step_ms))
            self.up.append(up)
            self.down.append(down)
            self.fail_thr.append(thr)
            self.pass_thr.append(thr)
            self.jump.append(e.jump)
        self.warning = sum(1 << i for i, e in enumerate(events) if e.warning)
        self.all = (1 << self.n) - 1

    def init(self) -> FaultMemory:
        return FaultMemory(self.n, self.snapshot_len)

    # ------------------------------------------------------------------ operation cycles
    def start_cycle(self, mem: FaultMemory) -> None:
        """End of the previous operation cycle and start of a new one: pending and aging from what the previous
        cycle saw, then every test not completed in this cycle (debounce counters start afresh)."""
        for i in range(self.n):
            st = mem.status[i]
            if not st & TNCTOC and not st & TFTOC:          # tested, never failed last cycle
                st &= ~PENDING
                if st & CONFIRMED:
                    mem.aging[i] += 1
                    if mem.aging[i] >= self.aging_cycles:
                        st &= ~(CONFIRMED | WIR)
                        self._forget(mem, i)
            mem.status[i] = (st & ~(TF | TFTOC)) | TNCTOC
            mem.cnt[i] = 0
            mem.qualified[i] = 0
        mem.cycles += 1
        mem.unsettled = self.all
        mem.dirty = 1

    def _forget(self, mem: FaultMemory, i: int) -> None:
        mem.occ[i] = 0
        mem.aging[i] = 0
        mem.order[i] = 0
        mem.has_snap[i] = 0

    # ------------------------------------------------------------------ reports
    def report(self, mem: FaultMemory, failed: int, tested: int, capture) -> int:
        """One step's monitor results: `tested` the events that reported, `failed` (within it) those that failed.
        `capture()` gives the snapshot values, called only when an event is confirmed. Returns the events
        confirmed in this step."""
        work = tested & (mem.unsettled | failed)
        if not work:
            return 0
        confirmed = 0
        status, cnt = mem.status, mem.cnt
        while work:
            low = work & -work
            work ^= low
            i = low.bit_length() - 1
            old = st = status[i]
            c = cnt[i]
            if failed & low:
                st = (st | TF | TFTOC | TFSLC) & ~(TNCTOC | TNCSLC)
                if c < 0:
                    c = 0
                c += self.up[i]
                if c >= self.fail_thr[i]:
                    c = self.fail_thr[i]
                    if not mem.qualified[i]:
                        mem.qualified[i] = 1
                        st |= PENDING | CONFIRMED
                        if self.warning & low:
                            st |= WIR
                        if mem.occ[i] < OCC_MAX:
                            mem.occ[i] += 1
                        mem.aging[i] = 0
                        if not mem.has_snap[i]:
                            mem.snap[i][:] = capture()
                            mem.has_snap[i] = 1
                            mem.order[i] = mem.next_order
                            mem.next_order += 1
                        confirmed |= low
                        mem.dirty = 1
                mem.unsettled |= low
            else:
                st &= ~(TF | TNCTOC | TNCSLC)
                if c > 0 and self.jump[i]:
                    c = 0
                c -= self.down[i]
                floor = -self.pass_thr[i]
                if c <= floor:
                    c = floor
                    if mem.qualified[i]:
                        mem.qualified[i] = 0
                    st &= ~WIR
                    mem.unsettled &= ~low
            cnt[i] = c
            if (old ^ st) & ~TF:
                mem.dirty = 1
            status[i] = st
        return confirmed

    def fdc(self, mem: FaultMemory, i: int) -> int:
        """ISO 14229-1 fault detection counter, -128..127 (127: failed threshold reached)."""
        c = mem.cnt[i]
        if c >= 0:
            return c * 127 // self.fail_thr[i]
        return -(-c * 128 // self.pass_thr[i])

    # ------------------------------------------------------------------ tester services
    def clear(self, mem: FaultMemory, group: int) -> bool:
        """ClearDiagnosticInformation: every DTC (0xFFFFFF) or one; False for a group this ECU does not have."""
        if group == ALL_DTCS:
            chosen = range(self.n)
        elif group in self.index:
            chosen = (self.index[group],)
        else:
            return False
        for i in chosen:
            mem.status[i] = CLEARED
            mem.cnt[i] = 0
            mem.qualified[i] = 0
            self._forget(mem, i)
            mem.unsettled |= 1 << i
        if group == ALL_DTCS:
            mem.next_order = 1
        mem.dirty = 1
        return True

    def matching(self, mem: FaultMemory, mask: int) -> list[int]:
        """Indexes of the events whose status has a bit of `mask` (ISO: status & mask != 0)."""
        return [i for i in range(self.n) if mem.status[i] & mask]

    def stored(self, mem: FaultMemory) -> list[int]:
        """The DTCs in the fault memory (confirmed), in the order they were first confirmed."""
        return sorted((i for i in range(self.n) if mem.status[i] & CONFIRMED), key=lambda i: mem.order[i])

    # ------------------------------------------------------------------ NVM image
    def export(self, mem: FaultMemory) -> dict:
        """What survives a power cycle, as plain integers per event (the runner writes it as JSON)."""
        return {"cycles": mem.cycles, "next_order": mem.next_order,
                "events": [{"dtc": self.dtcs[i], "status": mem.status[i], "occurrences": mem.occ[i],
                            "aging": mem.aging[i], "order": mem.order[i],
                            "snapshot": list(mem.snap[i]) if mem.has_snap[i] else None} for i in range(self.n)]}

    def restore(self, image: dict) -> FaultMemory:
        """A memory from an exported image; events it does not know start cleared, unknown DTCs are dropped."""
        mem = self.init()
        mem.cycles = image.get("cycles", 0)
        mem.next_order = image.get("next_order", 1)
        for item in image.get("events", []):
            i = self.index.get(item.get("dtc"))
            if i is None:
                continue
            mem.status[i] = item["status"] & 0xFF
            mem.occ[i] = item.get("occurrences", 0)
            mem.aging[i] = item.get("aging", 0)
            mem.order[i] = item.get("order", 0)
            snap = item.get("snapshot")
            if snap is not None and len(snap) == self.snapshot_len:
                mem.snap[i][:] = snap
                mem.has_snap[i] = 1
        return mem
