"""The E2E alive counter check is one (tools/frames.py RxValidator.commit_counted), on every path a frame takes: a
plain E2E message, an in-frame secured one (PRESSURE_CMD) and a secured PDU collection (WHEEL_SPEED and its
cryptographic PDU WHEEL_SPEED_MAC). A test per kind of message refuses a skipped or repeated counter; the mutant
of issue 18 (skips of up to two counter values let through) fails each of them."""
from __future__ import annotations

import pytest

from tools.frames import BusDatabase, Frame, RxValidator
from tools.secoc import SecocRx, SecocTx, load_keys, secured_pdus

DB = BusDatabase()
KEYS = load_keys(None)


def validator(node: str) -> RxValidator:
    names = [n for n in secured_pdus(DB) if n in {c.name for c in DB.received_by(node)}]
    return RxValidator(DB, node, secoc=SecocRx(DB, KEYS, names))


def frames_plain(counters):
    codec = DB["AIRCRAFT_SPEED"]
    for k, c in enumerate(counters):
        data = codec.encode({"Vx": 1000 + k, "WeightOnWheels": 1}, c)
        yield 2 * k, [Frame(codec.frame_id, data, len(data), "brake")]


def frames_in_frame(counters):
    tx = SecocTx(DB, KEYS, ["PRESSURE_CMD"])
    codec = DB["PRESSURE_CMD"]
    for k, c in enumerate(counters):
        data = tx.protect("PRESSURE_CMD", codec.encode({"PressureCmd": 800 + k}, c), 2 * k)
        yield 2 * k, [Frame(codec.frame_id, data, len(data), "brake")]


def frames_collection(counters, carrier_counters=None):
    tx = SecocTx(DB, KEYS, ["WHEEL_SPEED"])
    codec, carrier = DB["WHEEL_SPEED"], DB["WHEEL_SPEED_MAC"]
    for k, c in enumerate(counters):
        data = codec.encode({"Omega1": 500 + k, "Omega2": 500 + k}, c)
        mac = tx.crypto_pdu("WHEEL_SPEED", data, 2 * k, (carrier_counters or counters)[k])
        yield 2 * k, [Frame(codec.frame_id, data, len(data), "brake"), Frame(carrier.frame_id, mac, len(mac), "brake")]


KINDS = {
    "plain": ("ABS", "AIRCRAFT_SPEED", lambda cs: frames_plain(cs)),
    "in_frame": ("EMA", "PRESSURE_CMD", lambda cs: frames_in_frame(cs)),
    "collection": ("ABS", "WHEEL_SPEED", lambda cs: frames_collection(cs)),
    "collection_carrier": ("ABS", "WHEEL_SPEED_MAC", lambda cs: frames_collection(list(range(len(cs))), cs)),
}


def refused(kind: str, counters: list[int]) -> dict:
    node, name, make = KINDS[kind]
    rx = validator(node)
    for tick, frames in make(counters):
        for f in frames:
            rx.accept(f, tick)
    entry = rx.by_name[name]
    return {"accepted": entry.accepted, **{k: v for k, v in entry.rejected.items() if v}}


def check_counter(kind: str) -> None:
    """In order: accepted; a skip of 1, 2 or 3 values and a repeat: refused, each counted by reason."""
    assert refused(kind, [0, 1, 2, 3, 4]) == {"accepted": 5}
    for skip in (2, 3, 4):
        assert refused(kind, [0, 1, 1 + skip]) == {"accepted": 2, "counter_skipped": 1}, (kind, skip)
    assert refused(kind, [0, 1, 1]) == {"accepted": 2, "counter_repeated": 1}, kind
    assert refused(kind, [14, 15, 0, 1]) == {"accepted": 4}, "the counter wraps at 15"


@pytest.mark.parametrize("kind", list(KINDS))
def test_a_skipped_or_repeated_counter_is_refused(kind):
    check_counter(kind)


def test_the_mutant_of_issue_18_is_caught_on_every_kind_of_message(monkeypatch):
    """Skips of up to two values let through in the one counter check: every kind's test above must fail."""

    def mutant(self, entry, data, tick):
        counter = data[1] & 0xF
        last = entry.last_counter
        entry.last_counter = counter
        if last is not None and not 1 <= (counter - last) & 0xF <= 3:
            self.reject(entry, "counter_repeated" if counter == last else "counter_skipped")
            return None
        return self.commit(entry, data, tick)

    monkeypatch.setattr(RxValidator, "commit_counted", mutant)
    for kind in KINDS:
        with pytest.raises(AssertionError):
            check_counter(kind)
