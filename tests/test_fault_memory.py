"""The fault memory (firmware/ecu/dem.py) and its DTC table (firmware/ecu/dtc.py): ISO 14229-1 status bits, counter
debounce (a glitch sets testFailed, never confirmed), occurrence counter, snapshot, clear, operation cycles and
aging, the NVM image."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from firmware.ecu import dem as dm
from firmware.ecu.dtc import AGING_CYCLES, EVENTS, LOST_MS, dtc_code, dtc_name, events, parse_dtc

DOC = Path(__file__).resolve().parents[1] / "docs" / "diagnostics.md"


def memory(ecu: str = "abs", step_ms: int = 2):
    cfg = dm.DemConfig(events(ecu), step_ms, 3)
    mem = cfg.init()
    cfg.start_cycle(mem)
    return cfg, mem


def bit_of(cfg, code: str) -> int:
    return 1 << cfg.index[parse_dtc(code)]


def status(cfg, mem, code: str) -> int:
    return mem.status[cfg.index[parse_dtc(code)]]


def steps(cfg, mem, n: int, failed: int, tested: int, snap=(1, 2, 3)) -> int:
    confirmed = 0
    for _ in range(n):
        confirmed |= cfg.report(mem, failed, tested, lambda: list(snap))
    return confirmed


def test_dtc_codes_are_three_bytes_in_j2012_form_and_unique_per_ecu():
    assert dtc_code("U0121", 0x87) == 0xC12187 and dtc_name(0xC12187) == "U0121-87"
    assert parse_dtc("c0044-85") == 0x404485 and parse_dtc("0xD14087") == parse_dtc("U1140-87")
    for ecu, table in EVENTS.items():
        codes = [e.dtc for e in table]
        assert len(set(codes)) == len(codes), ecu
        assert all(0 < c <= 0xFFFFFF and dtc_name(c) == e.code for c, e in zip(codes, table))
    with pytest.raises(ValueError):
        parse_dtc("X1234-56")


def test_the_dtc_table_in_the_docs_is_the_firmware_s():
    rows = re.findall(r"^\| (abs|ema) \| `([^`]+)` \| ([PCBU][0-9A-F]{4}-[0-9A-F]{2}) \|", DOC.read_text(), re.M)
    assert rows == [(ecu, e.name, e.code) for ecu, table in EVENTS.items() for e in table]


def test_a_glitch_sets_test_failed_but_is_not_stored():
    cfg, mem = memory()
    lost = bit_of(cfg, "U1140-87")
    needed = LOST_MS // 2                      # ABS steps of 2 ms
    steps(cfg, mem, needed - 1, lost, lost)    # failed one step short of the debounce
    st = status(cfg, mem, "U1140-87")
    assert st & dm.TF and st & dm.TFTOC and st & dm.TFSLC
    assert not st & (dm.PENDING | dm.CONFIRMED) and cfg.stored(mem) == []
    steps(cfg, mem, 1, 0, lost)                # passes again: testFailed follows the result
    assert status(cfg, mem, "U1140-87") == dm.TFTOC | dm.TFSLC       # 0x22
    assert steps(cfg, mem, needed - 1, lost, lost) == 0, "the counter jumped to 0 on the pass: a new glitch"


def test_a_persistent_failure_is_confirmed_after_the_debounce_with_its_snapshot():
    cfg, mem = memory()
    lost = bit_of(cfg, "U1140-87")
    assert steps(cfg, mem, LOST_MS // 2 - 1, lost, cfg.all) == 0
    assert steps(cfg, mem, 1, lost, cfg.all, snap=(7, 8, 9)) == lost
    i = cfg.index[parse_dtc("U1140-87")]
    assert mem.status[i] == dm.TF | dm.TFTOC | dm.PENDING | dm.CONFIRMED | dm.TFSLC | dm.WIR
    assert mem.snap[i] == [7, 8, 9] and mem.occ[i] == 1 and cfg.stored(mem) == [i]
    steps(cfg, mem, 200, 0, cfg.all)           # heals: the warning goes, the DTC stays stored
    assert mem.status[i] == dm.TFTOC | dm.PENDING | dm.CONFIRMED | dm.TFSLC
    steps(cfg, mem, LOST_MS // 2, lost, lost, snap=(0, 0, 0))
    assert mem.occ[i] == 2 and mem.snap[i] == [7, 8, 9], "a new occurrence counts, the first snapshot stays"


def test_frame_checks_accumulate_a_lone_bad_frame_is_not_stored():
    cfg, mem = memory()
    crc = bit_of(cfg, "U1410-83")
    for _ in range(20):                        # one bad frame, then good ones, again and again
        steps(cfg, mem, 1, crc, crc)
        steps(cfg, mem, 6, 0, crc)
    assert not status(cfg, mem, "U1410-83") & dm.CONFIRMED
    assert steps(cfg, mem, 4, crc, crc) == crc, "4 bad steps in a row confirm"


def test_clear_and_clear_one():
    cfg, mem = memory()
    a, b = bit_of(cfg, "U1110-87"), bit_of(cfg, "U1120-87")
    steps(cfg, mem, 50, a | b, cfg.all)
    assert cfg.clear(mem, parse_dtc("U1110-87"))
    assert status(cfg, mem, "U1110-87") == dm.CLEARED and status(cfg, mem, "U1120-87") & dm.CONFIRMED
    assert not cfg.clear(mem, 0x123456), "not a DTC of this ECU: out of range"
    assert cfg.clear(mem, dm.ALL_DTCS)
    assert all(s == 0x50 for s in mem.status) and cfg.stored(mem) == [] and not any(mem.has_snap)


def test_operation_cycles_pending_and_aging():
    cfg, mem = memory()
    lost = bit_of(cfg, "U1140-87")
    steps(cfg, mem, 50, lost, cfg.all)
    steps(cfg, mem, 50, 0, cfg.all)
    cfg.start_cycle(mem)                       # the cycle before failed: pending stays, no aging
    st = status(cfg, mem, "U1140-87")
    assert st & dm.PENDING and st & dm.CONFIRMED and st & dm.TNCTOC and not st & (dm.TF | dm.TFTOC)
    for cycle in range(AGING_CYCLES):
        steps(cfg, mem, 5, 0, cfg.all)         # tested and passed
        cfg.start_cycle(mem)
        st = status(cfg, mem, "U1140-87")
        assert not st & dm.PENDING
        if cycle < AGING_CYCLES - 1:
            assert st & dm.CONFIRMED and mem.aging[cfg.index[parse_dtc("U1140-87")]] == cycle + 1
    assert not status(cfg, mem, "U1140-87") & dm.CONFIRMED and cfg.stored(mem) == [], "aged out"
    assert status(cfg, mem, "U1140-87") & dm.TFSLC, "failed since the last clear: only a clear resets it"


def test_a_cycle_without_the_test_does_not_age():
    cfg, mem = memory()
    lost = bit_of(cfg, "U1140-87")
    steps(cfg, mem, 50, lost, cfg.all)
    for _ in range(AGING_CYCLES + 2):
        cfg.start_cycle(mem)                   # nothing reported: test not completed
    assert status(cfg, mem, "U1140-87") & dm.CONFIRMED


def test_the_nvm_image_round_trips():
    cfg, mem = memory("ema", 1)
    steps(cfg, mem, 60, bit_of(cfg, "U0121-87"), cfg.all, snap=(4, 5, 6))
    image = cfg.export(mem)
    back = cfg.restore(image)
    assert cfg.export(back) == image
    image["events"].append({"dtc": 0x123456, "status": 9})        # an unknown DTC (another table): dropped
    assert cfg.export(cfg.restore(image)) == cfg.export(back)


def test_the_fault_detection_counter():
    cfg, mem = memory()
    i = cfg.index[parse_dtc("U1140-87")]
    steps(cfg, mem, LOST_MS // 4, 1 << i, 1 << i)
    assert 0 < cfg.fdc(mem, i) < 127
    steps(cfg, mem, LOST_MS, 1 << i, 1 << i)
    assert cfg.fdc(mem, i) == 127
    steps(cfg, mem, 200, 0, 1 << i)
    assert cfg.fdc(mem, i) == -128
