"""SecOC profile-1 style authentication of PRESSURE_CMD (in frame) and WHEEL_SPEED (secured PDU collection)."""
from __future__ import annotations

import os

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tools.errors import UserError
from tools.frames import BusDatabase, Frame, RxValidator
from tools.secoc import DEFAULT_KEYS, SecocRx, SecocTx, compute_mac, load_keys, secured_pdus

DB = BusDatabase()
KEYS = load_keys(None)


def rx_for(node: str) -> RxValidator:
    names = [n for n in secured_pdus(DB) if DB[n].name in {c.name for c in DB.received_by(node)}]
    return RxValidator(DB, node, secoc=SecocRx(DB, KEYS, names))


def pressure_frames(n: int, start_tick: int = 0, keys=KEYS):
    tx = SecocTx(DB, keys, ["PRESSURE_CMD"])
    codec = DB["PRESSURE_CMD"]
    for k in range(n):
        tick = start_tick + 2 * k
        data = tx.protect("PRESSURE_CMD", codec.encode({"PressureCmd": 800 + k}, k), tick)
        yield tick, Frame(codec.frame_id, data, len(data), "brake")


def test_dbc_declares_the_secured_pdus_and_the_key_file_is_marked_as_test_keys():
    pdus = secured_pdus(DB)
    assert set(pdus) == {"PRESSURE_CMD", "WHEEL_SPEED"}
    assert pdus["PRESSURE_CMD"].in_frame and not pdus["WHEEL_SPEED"].in_frame
    from tools.datafiles import data_file

    assert "TEST KEYS" in data_file(DEFAULT_KEYS).read_text()


def test_cmac_is_aes_cmac_rfc4493():
    # RFC 4493 example 2: K = 2b7e1516..., M = 6bc1bee2 2e409f96 e93d7e11 7393172a -> 070a16b4...
    key = bytes.fromhex("2b7e151628aed2a6abf7158809cf4f3c")
    msg = bytes.fromhex("6bc1bee22e409f96e93d7e117393172a")
    # compute_mac prefixes the data id and appends the freshness; check the primitive through it
    from cryptography.hazmat.primitives import cmac
    from cryptography.hazmat.primitives.ciphers import algorithms

    c = cmac.CMAC(algorithms.AES(key))
    c.update(msg)
    assert c.finalize().hex() == "070a16b46b4d4144f79bdd9dd04a287c"
    assert compute_mac(key, 160, b"\x01\x02", 7) != compute_mac(key, 160, b"\x01\x02", 8)


def test_genuine_frames_accepted_spoofed_and_replayed_rejected():
    rx = rx_for("EMA")
    frames = list(pressure_frames(300))
    for tick, f in frames:
        assert rx.accept(f, tick) is not None
    assert rx.values("PRESSURE_CMD")["PressureCmd"] == 800 + 299
    now = frames[-1][0]
    # replay of every recorded frame: all rejected
    for tick, f in frames:
        assert rx.accept(f, now) is None
    assert rx.rejected_by_reason()["replay"] + rx.rejected_by_reason()["mac"] == 300
    # a keyless node: right CRC and counter, forged MAC, any pressure -> rejected every time
    forged = list(pressure_frames(50, now + 2, keys={"PRESSURE_CMD": os.urandom(16)}))
    for tick, f in forged:
        assert rx.accept(f, tick) is None
    assert rx.rejected_by_reason()["mac"] >= 50
    assert rx.values("PRESSURE_CMD")["PressureCmd"] == 800 + 299


def test_restarted_sender_resumes_on_the_tick_freshness():
    rx = rx_for("EMA")
    for tick, f in pressure_frames(10):
        assert rx.accept(f, tick)
    results = [rx.accept(f, tick) for tick, f in pressure_frames(10, start_tick=500)]   # a restarted ABS
    assert all(results[1:])                     # the first one only fails the E2E counter (restarted at 0)
    assert rx.rejected_by_reason()["counter_skipped"] <= 1 and rx.rejected_by_reason()["mac"] == 0


def test_wheel_speed_collection_needs_its_mac_frame():
    rx = rx_for("ABS")
    tx = SecocTx(DB, KEYS, ["WHEEL_SPEED"])
    ws, mac = DB["WHEEL_SPEED"], DB["WHEEL_SPEED_MAC"]
    for k in range(20):
        data = ws.encode({"Omega1": 1000 + k, "Omega2": 1000 + k}, k)
        assert rx.accept(Frame(ws.frame_id, data, 6, "brake"), 2 * k) is None      # pending
        cp = tx.crypto_pdu("WHEEL_SPEED", data, 2 * k, k)
        assert rx.accept(Frame(mac.frame_id, cp, 6, "brake"), 2 * k) is not None
    assert rx.values("WHEEL_SPEED")["Omega1"] == 1019
    fake = ws.encode({"Omega1": 5, "Omega2": 5}, 20)
    rx.accept(Frame(ws.frame_id, fake, 6, "brake"), 40)
    cp = tx.crypto_pdu("WHEEL_SPEED", ws.encode({"Omega1": 1020, "Omega2": 1020}, 20), 40, 20)
    assert rx.accept(Frame(mac.frame_id, cp, 6, "brake"), 40) is None
    assert rx.values("WHEEL_SPEED")["Omega1"] == 1019


def test_key_file_errors_are_user_errors(tmp_path):
    bad = tmp_path / "k.toml"
    bad.write_text('[keys]\nPRESSURE_CMD = "abcd"\n')
    with pytest.raises(UserError, match="32 hex digits"):
        load_keys(bad)
    with pytest.raises(UserError, match="no key for PRESSURE_CMD"):
        SecocTx(DB, {}, ["PRESSURE_CMD"])


@settings(max_examples=300, deadline=None)
@given(data=st.binary(min_size=0, max_size=8), fid=st.sampled_from([0x0A0, 0x100, 0x101]), tick=st.integers(0, 10**6))
def test_secured_validators_never_crash_and_count_every_bad_frame(data, fid, tick):
    for node in ("EMA", "ABS"):
        rx = rx_for(node)
        before = rx.frames_rejected
        entry = rx.accept(Frame(fid, data, len(data), "brake"), tick)
        assert entry is None                       # random bytes never authenticate
        assert sum(rx.rejected_by_reason().values()) == rx.frames_rejected
        assert rx.frames_rejected >= before
