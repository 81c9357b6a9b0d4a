"""ISO 15765-2 (ISO-TP) on the bench's clock: classic CAN, normal 11-bit addressing, every frame 8 bytes padded.

One `IsoTpEndpoint` is one end of a connection: the ECU's server (requests on its physical id and the
functional id, responses on its response id) or the campaign's scripted tester (the other way round). It is
driven by ticks, not by wall-clock timers, so a lockstep run with it is as repeatable as one without:
`on_frame(frame, tick)` as frames arrive, `poll(tick)` once per tick for the frames to send (a flow control
after a first frame, the consecutive frames the peer's flow control allows, the first frame of a new message).
Complete messages wait in `inbox` (one at a time: what arrives while one waits is dropped and counted).

Checked against can-isotp as the peer (tests/test_isotp.py). What is refused and counted, never raised:
frames too short for their PCI, unknown PCI types, single frames of length 0 or longer than the frame, first
frames of fewer than 8 bytes or escape lengths (CAN FD), consecutive frames out of sequence or without a first
frame, segmented messages on the functional id, flow controls nobody waits for, N_Bs/N_Cr timeouts.
"""
from __future__ import annotations

from collections import Counter

PAD = 0xCC
MAX_LEN = 4095
TIMEOUT_MS = 1000          # N_Bs (waiting for a flow control) and N_Cr (waiting for a consecutive frame)
MAX_WAIT_FRAMES = 16       # flow controls WAIT in a row before the sender gives up
FC_CTS, FC_WAIT, FC_OVERFLOW = 0, 1, 2


def stmin_ticks(byte: int, tick_ms: int = 1) -> int:
    """Ticks between consecutive frames for a flow control's STmin byte (0x00-0x7F ms, 0xF1-0xF9 100-900 us:
    at least one tick when not zero; reserved values as 0x7F, as ISO 15765-2 says)."""
    if byte == 0:
        return 0
    if 0xF1 <= byte <= 0xF9:
        return 1
    ms = byte if byte <= 0x7F else 0x7F
    return max(1, -(-ms // tick_ms))


class IsoTpEndpoint:
    def __init__(self, bus: str, tx_id: int, rx_id: int, functional_id: int | None = None, block_size: int = 0,
                 stmin: int = 0, timeout_ticks: int = TIMEOUT_MS, max_len: int = MAX_LEN) -> None:
        self.bus = bus
        self.tx_id = tx_id
        self.rx_id = rx_id
        self.functional_id = functional_id
        self.block_size = block_size          # what our flow controls offer
        self.stmin = stmin
        self.timeout = timeout_ticks
        self.max_len = max_len
        self.rx_ids = frozenset(i for i in (rx_id, functional_id) if i is not None)
        self.inbox: list[tuple[bytes, bool]] = []     # (message, functional): at most one
        self.counts: Counter = Counter()
        self.reset()

    def reset(self) -> None:
        """Forget every transfer in progress (an ECU reset)."""
        self.inbox.clear()
        self._rx_buf: bytearray | None = None
        self._rx_len = 0
        self._rx_sn = 0
        self._rx_deadline = 0
        self._rx_left_in_block = 0
        self._fc_due: int | None = None        # flow status of a flow control to send
        self._tx: bytes | None = None
        self._tx_pos = 0
        self._tx_sn = 0
        self._tx_state = "idle"                # idle | single | first | wait_fc | sending
        self._tx_deadline = 0
        self._tx_block_left = 0
        self._tx_gap = 0
        self._tx_next = 0
        self._waits = 0

    @property
    def busy(self) -> bool:
        """A message is being sent (a new one must wait)."""
        return self._tx_state != "idle"

    @property
    def idle(self) -> bool:
        return self._tx_state == "idle" and self._rx_buf is None and self._fc_due is None and not self.inbox

    # ------------------------------------------------------------------ receiving
    def _deliver(self, payload: bytes, functional: bool) -> None:
        if self.inbox:
            self.counts["dropped_busy"] += 1          # one waiting already (a flood): not buffered
            return
        self.inbox.append((payload, functional))
        self.counts["messages_rx"] += 1

    def on_frame(self, frame, tick: int) -> None:
        """One received frame of `rx_ids` (a Frame: arbitration id, data, dlc, ...)."""
        fid, data, dlc = frame[0], frame[1], frame[2]
        self.counts["frames_rx"] += 1
        if frame[6] or frame[7] or len(data) < 1 or len(data) != dlc:
            self.counts["bad_frame"] += 1
            return
        functional = fid == self.functional_id and fid != self.rx_id
        kind = data[0] >> 4
        if kind == 0:                                   # single frame
            size = data[0] & 0xF
            if size == 0 or size > len(data) - 1:
                self.counts["bad_single_frame"] += 1
                return
            if self._rx_buf is not None and not functional:
                self.counts["interrupted"] += 1
                self._rx_buf = None
            self._deliver(bytes(data[1:1 + size]), functional)
        elif kind == 1:                                 # first frame
            if functional:
                self.counts["functional_segmented"] += 1
                return
            size = ((data[0] & 0xF) << 8) | data[1] if len(data) >= 2 else 0
            if len(data) != 8 or size < 8:
                self.counts["bad_first_frame"] += 1
                return
            if self._rx_buf is not None:
                self.counts["interrupted"] += 1
            if size > self.max_len or self.inbox:
                self.counts["overflow"] += 1
                self._rx_buf = None
                self._fc_due = FC_OVERFLOW
                return
            self._rx_buf = bytearray(data[2:8])
            self._rx_len = size
            self._rx_sn = 1
            self._rx_deadline = tick + self.timeout
            self._rx_left_in_block = self.block_size
            self._fc_due = FC_CTS
        elif kind == 2:                                 # consecutive frame
            if functional or self._rx_buf is None:
                self.counts["unexpected_cf"] += 1
                return
            if data[0] & 0xF != self._rx_sn:
                self.counts["wrong_sn"] += 1
                self._rx_buf = None
                return
            buf = self._rx_buf
            buf += data[1:1 + min(7, self._rx_len - len(buf))]
            self._rx_sn = (self._rx_sn + 1) & 0xF
            self._rx_deadline = tick + self.timeout
            if len(buf) >= self._rx_len:
                self._rx_buf = None
                self._deliver(bytes(buf), False)
            elif self.block_size:
                self._rx_left_in_block -= 1
                if self._rx_left_in_block == 0:
                    self._rx_left_in_block = self.block_size
                    self._fc_due = FC_CTS
        elif kind == 3:                                 # flow control
            if functional or self._tx_state != "wait_fc":
                self.counts["unexpected_fc"] += 1
                return
            if len(data) < 3:
                self.counts["bad_flow_control"] += 1
                return
            status = data[0] & 0xF
            if status == FC_CTS:
                self._tx_state = "sending"
                self._tx_block_left = data[1] or -1
                self._tx_gap = stmin_ticks(data[2])
                self._tx_next = tick + self._tx_gap       # STmin from the flow control on, as can-isotp waits
                self._waits = 0
            elif status == FC_WAIT:
                self._waits += 1
                self._tx_deadline = tick + self.timeout
                if self._waits > MAX_WAIT_FRAMES:
                    self._abort_tx("wait_limit")
            elif status == FC_OVERFLOW:
                self._abort_tx("peer_overflow")
            else:
                self.counts["bad_flow_control"] += 1
                self._abort_tx("bad_flow_status")
        else:
            self.counts["bad_pci"] += 1

    def take(self) -> tuple[bytes, bool] | None:
        """The complete message waiting, if any (and its addressing: True = functional)."""
        return self.inbox.pop() if self.inbox else None

    # ------------------------------------------------------------------ sending
    def send(self, payload: bytes) -> bool:
        """Queue one message; False (counted) if one is still being sent or it is too long."""
        if self._tx_state != "idle":
            self.counts["tx_busy"] += 1
            return False
        if not 0 < len(payload) <= self.max_len:
            self.counts["tx_bad_length"] += 1
            return False
        self._tx = bytes(payload)
        self._tx_state = "single" if len(payload) <= 7 else "first"
        return True

    def _abort_tx(self, why: str) -> None:
        self.counts[why] += 1
        self._tx = None
        self._tx_state = "idle"

    def _frame(self, body: bytes) -> tuple[str, int, bytes]:
        return (self.bus, self.tx_id, body + bytes((PAD,)) * (8 - len(body)))

    def poll(self, tick: int) -> list[tuple[str, int, bytes]]:
        """The frames to send in this tick."""
        out = []
        if self._fc_due is not None:
            bs = self.block_size if self._fc_due == FC_CTS else 0
            out.append(self._frame(bytes((0x30 | self._fc_due, bs, self.stmin))))
            self._fc_due = None
        elif self._rx_buf is not None and tick > self._rx_deadline:
            self.counts["timeout_cr"] += 1
            self._rx_buf = None
        state = self._tx_state
        if state == "idle":
            return out
        if state == "single":
            out.append(self._frame(bytes((len(self._tx),)) + self._tx))
            self._tx = None
            self._tx_state = "idle"
            self.counts["messages_tx"] += 1
        elif state == "first":
            size = len(self._tx)
            out.append(self._frame(bytes((0x10 | (size >> 8), size & 0xFF)) + self._tx[:6]))
            self._tx_pos = 6
            self._tx_sn = 1
            self._tx_state = "wait_fc"
            self._tx_deadline = tick + self.timeout
        elif state == "wait_fc":
            if tick > self._tx_deadline:
                self._abort_tx("timeout_bs")
        elif tick >= self._tx_next:                     # sending consecutive frames
            tx = self._tx
            while True:
                out.append(self._frame(bytes((0x20 | self._tx_sn,)) + tx[self._tx_pos:self._tx_pos + 7]))
                self._tx_pos += 7
                self._tx_sn = (self._tx_sn + 1) & 0xF
                if self._tx_pos >= len(tx):
                    self._tx = None
                    self._tx_state = "idle"
                    self.counts["messages_tx"] += 1
                    break
                if self._tx_block_left > 0:
                    self._tx_block_left -= 1
                    if self._tx_block_left == 0:
                        self._tx_state = "wait_fc"
                        self._tx_deadline = tick + self.timeout
                        break
                if self._tx_gap:
                    self._tx_next = tick + self._tx_gap
                    break
        return out

    def stats(self) -> dict:
        return dict(sorted(self.counts.items()))
