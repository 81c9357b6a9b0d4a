"""The bench's ISO-TP (tools/diag/isotp.py, driven by ticks) against can-isotp as the peer: segmented messages both
ways with the peer's block sizes and STmin, padding, functional addressing; and everything it refuses is counted."""
from __future__ import annotations

import queue
import time

import isotp
import pytest

from tools.diag.isotp import IsoTpEndpoint, stmin_ticks
from tools.frames import Frame

REQ, RESP, FUNC = 0x740, 0x748, 0x7DF


class Wire:
    """can-isotp's TransportLayer on one side (its own thread, wall-clock timers), our endpoint on the other,
    stepped once per millisecond of wall time as the bench's ticks."""

    def __init__(self, peer_params: dict | None = None, functional: bool = False) -> None:
        self.to_peer: queue.Queue = queue.Queue()
        self.sent: list[tuple[int, bytes]] = []          # (tick, frame) of ours
        self.ours = IsoTpEndpoint("brake", RESP, REQ, functional_id=FUNC)
        mode = isotp.AddressingMode.Normal_11bits
        address = isotp.Address(mode, txid=FUNC if functional else REQ, rxid=RESP)
        self.tick = 0
        self._inbox: queue.Queue = queue.Queue()
        self.peer = isotp.TransportLayer(rxfn=self._peer_rx, txfn=self._inbox.put, address=address,
                                         params={"tx_padding": 0xCC, **(peer_params or {})})
        self.peer.start()

    def _peer_rx(self, timeout: float):
        try:
            return self.to_peer.get(timeout=timeout)
        except queue.Empty:
            return None

    def step(self, ticks: int = 1) -> None:
        for _ in range(ticks):
            while not self._inbox.empty():
                m = self._inbox.get()
                data = bytes(m.data)
                self.ours.on_frame(Frame(m.arbitration_id, data, len(data), "brake"), self.tick)
            for _bus, fid, data in self.ours.poll(self.tick):
                self.sent.append((self.tick, data))
                self.to_peer.put(isotp.CanMessage(arbitration_id=fid, dlc=len(data), data=data))
            self.tick += 1
            time.sleep(0.001)

    def until(self, done, limit: int = 3000) -> None:
        for _ in range(limit):
            if done():
                return
            self.step()
        raise AssertionError("no progress")

    def close(self) -> None:
        self.peer.stop()


@pytest.fixture
def wire():
    made = []

    def make(**kw):
        w = Wire(**kw)
        made.append(w)
        return w

    yield make
    for w in made:
        w.close()


def test_a_segmented_request_from_can_isotp(wire):
    w = wire()
    payload = bytes(range(200))
    w.peer.send(payload)
    w.until(lambda: w.ours.inbox)
    assert w.ours.take() == (payload, False)
    fc = [d for _t, d in w.sent]
    assert fc == [bytes((0x30, 0, 0)) + b"\xcc" * 5], "one flow control: block size 0, STmin 0, padded"


@pytest.mark.parametrize("blocksize, stmin", [(0, 0), (4, 0), (3, 5), (8, 0xF3)])
def test_a_segmented_response_to_can_isotp_honours_its_flow_control(wire, blocksize, stmin):
    w = wire(peer_params={"blocksize": blocksize, "stmin": stmin})
    payload = bytes((i * 7) & 0xFF for i in range(300))
    assert w.ours.send(payload)
    got = []
    w.until(lambda: got or (w.peer.available() and got.append(w.peer.recv())))
    assert got == [payload]
    assert all(len(d) == 8 for _t, d in w.sent), "every frame padded to 8 bytes"
    cf_ticks = [t for t, d in w.sent if d[0] >> 4 == 2]
    assert len(cf_ticks) == -(-(300 - 6) // 7)
    gap = stmin_ticks(stmin)
    if gap:
        assert min(b - a for a, b in zip(cf_ticks, cf_ticks[1:])) >= gap
    if blocksize:
        per_tick_max = max(cf_ticks.count(t) for t in set(cf_ticks))
        assert per_tick_max <= blocksize


def test_single_frames_both_ways_padded_or_not(wire):
    w = wire(peer_params={"tx_padding": None})           # can-isotp's default: unpadded
    w.peer.send(b"\x22\xf1\x95")
    w.until(lambda: w.ours.inbox)
    assert w.ours.take() == (b"\x22\xf1\x95", False)
    w.ours.send(b"\x7e\x00")
    got = []
    w.until(lambda: got or (w.peer.available() and got.append(w.peer.recv())))
    assert got == [b"\x7e\x00"] and w.sent[-1][1] == b"\x02\x7e\x00" + b"\xcc" * 5


def test_functional_single_frames_and_no_segmented_functional(wire):
    w = wire(functional=True)
    w.peer.send(b"\x3e\x80")
    w.until(lambda: w.ours.inbox)
    assert w.ours.take() == (b"\x3e\x80", True)
    ours = IsoTpEndpoint("brake", RESP, REQ, functional_id=FUNC)
    ours.on_frame(Frame(FUNC, bytes((0x10, 0x14)) + bytes(6), 8, "brake"), 0)
    assert not ours.inbox and ours.counts["functional_segmented"] == 1


def test_what_it_refuses_is_counted_and_never_raised():
    e = IsoTpEndpoint("brake", RESP, REQ, functional_id=FUNC)
    bad = [b"", b"\x00", b"\x08" + bytes(7), b"\x05\x01", b"\x10\x05" + bytes(6), b"\x10\x20\x00", b"\x21" + bytes(7),
           b"\x30\x00\x00", b"\x40" + bytes(7), b"\xf0"]
    for k, data in enumerate(bad):
        e.on_frame(Frame(REQ, data, len(data), "brake"), k)
    assert not e.inbox
    assert e.counts["bad_frame"] == 1 and e.counts["bad_single_frame"] == 3 and e.counts["bad_first_frame"] == 2
    assert e.counts["unexpected_cf"] == 1 and e.counts["unexpected_fc"] == 1 and e.counts["bad_pci"] == 2
    e.on_frame(Frame(REQ, bytes((0x10, 20)) + bytes(6), 8, "brake"), 100)        # a first frame ...
    e.poll(100)
    e.on_frame(Frame(REQ, bytes((0x22,)) + bytes(7), 8, "brake"), 101)          # ... then SN 2, not 1
    assert e.counts["wrong_sn"] == 1 and not e.inbox
    e.on_frame(Frame(REQ, bytes((0x10, 20)) + bytes(6), 8, "brake"), 200)
    e.poll(200)
    e.poll(1300)                                                               # no consecutive frame: N_Cr
    assert e.counts["timeout_cr"] == 1
    e.on_frame(Frame(REQ, bytes((0x1F, 0xFF)) + bytes(6), 8, "brake"), 300)    # 4095 bytes: fits
    assert e.poll(300)[0][2][:3] == b"\x30\x00\x00"


def test_a_flood_keeps_the_first_request_and_counts_the_rest():
    e = IsoTpEndpoint("brake", RESP, REQ)
    for k in range(50):
        e.on_frame(Frame(REQ, bytes((0x02, 0x3E, k)) + bytes(5), 8, "brake"), 0)
    assert e.take() == (b"\x3e\x00", False) and e.counts["dropped_busy"] == 49


def test_the_sender_gives_up_without_flow_control_or_on_overflow():
    e = IsoTpEndpoint("brake", RESP, REQ)
    e.send(bytes(40))
    assert e.poll(0)[0][2][:2] == b"\x10\x28"
    assert not e.send(b"\x01") and e.counts["tx_busy"] == 1
    e.poll(1001)
    assert e.counts["timeout_bs"] == 1 and not e.busy
    e.send(bytes(40))
    e.poll(2000)
    e.on_frame(Frame(REQ, b"\x32\x00\x00" + bytes(5), 8, "brake"), 2001)
    assert e.counts["peer_overflow"] == 1 and not e.busy
