"""Bus load: the DBC's worst case (Davis et al. 2007 bit stuffing bound) and the exactly stuffed
measured load of a run's log, which can never exceed the worst case."""
from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tools.busload import _crc15, exact_frame_bits, measured_load, worst_case_bits, worst_case_load
from tools.cli import main
from tools.frames import BusDatabase

DB = BusDatabase()
BITRATE = 1_000_000


def test_worst_case_frame_bits_match_the_literature():
    # Davis, Burns, Bril, Lukkien (2007): C = (55 + 10 n) bit times (11-bit id), (80 + 10 n) (29-bit id)
    assert [worst_case_bits(n) for n in range(9)] == [55 + 10 * n for n in range(9)]
    assert [worst_case_bits(n, extended=True) for n in range(9)] == [80 + 10 * n for n in range(9)]
    assert worst_case_bits(8) == 135


def test_worst_case_load_per_bus_at_most_half_at_1_mbit():
    load = worst_case_load(DB, BITRATE)
    assert set(load) == {"brake", "actuator"}
    for bus, info in load.items():
        assert 0 < info["load"] <= 0.5, (bus, info["load"])
        # the per-message terms add up to the bus total, each from the DBC's dlc and cycle time
        assert info["load"] == pytest.approx(sum(m["load"] for m in info["messages"]))
        for m in info["messages"]:
            codec = DB[m["name"]]
            assert (m["dlc"], m["cycle_ms"]) == (codec.length, codec.cycle_ms) and codec.bus == bus
            assert m["load"] == pytest.approx(worst_case_bits(codec.length) * 1000 / codec.cycle_ms / BITRATE)
    names = {m["name"] for info in load.values() for m in info["messages"]}
    assert names == {c.name for c in DB.cyclic}      # event frames (UDS, XCP): their load is what a tester makes


def test_worst_case_load_scales_inversely_with_bitrate():
    fast, slow = worst_case_load(DB, 1_000_000), worst_case_load(DB, 250_000)
    for bus in fast:
        assert slow[bus]["load"] == pytest.approx(4 * fast[bus]["load"])


def test_crc15_is_the_can_crc():
    # CRC-15/CAN check value: "123456789" -> 0x059E
    bits = [(byte >> i) & 1 for byte in b"123456789" for i in range(7, -1, -1)]
    assert _crc15(bits) == 0x059E


@settings(max_examples=200, deadline=None)
@given(fid=st.integers(0, 0x7FF), data=st.binary(max_size=8))
def test_exact_frame_bits_within_stuffing_bounds(fid, data):
    n = len(data)
    bits = exact_frame_bits(fid, data)
    assert 47 + 8 * n <= bits <= worst_case_bits(n)


@settings(max_examples=100, deadline=None)
@given(fid=st.integers(0, 0x1FFFFFFF), data=st.binary(max_size=8))
def test_exact_extended_frame_bits_within_stuffing_bounds(fid, data):
    n = len(data)
    assert 67 + 8 * n <= exact_frame_bits(fid, data, extended=True) <= worst_case_bits(n, extended=True)


def test_exact_frame_bits_known_extremes():
    # alternating bits never need stuffing: 0x555 id, 0x55 data -> exactly the unstuffed length ... except
    # where the fixed fields (RTR/IDE/r0, DLC, CRC) create runs; all-zero frames stuff the most
    assert exact_frame_bits(0x000, bytes(8)) > exact_frame_bits(0x555, b"\x55" * 8)
    assert exact_frame_bits(0x000, bytes(8)) <= worst_case_bits(8)
    assert exact_frame_bits(0x7FF, b"") >= 47


@pytest.fixture(scope="module")
def mil_run(stub_controllers, tmp_path_factory):
    out = tmp_path_factory.mktemp("busload") / "run"
    assert main(["run", "--mil", "--duration", "0.3", "--out", str(out), *stub_controllers]) == 0
    return out


def test_measured_load_of_a_run_is_below_the_worst_case(mil_run):
    worst = worst_case_load(DB, BITRATE)
    measured = measured_load(mil_run / "bus.log", BITRATE)
    assert set(measured) == {"brake", "actuator"}
    for bus, info in measured.items():
        assert info["frames"] > 0
        assert info["duration_s"] == pytest.approx(0.301, abs=0.001)   # ticks 0..300 of 1 ms
        assert 0 < info["load"] <= worst[bus]["load"], bus
        # exact stuffing sits within the bounds, so the load is at least the unstuffed share
        assert info["load"] >= 0.6 * worst[bus]["load"]


def test_busload_cli_reports_both_buses(mil_run, capsys):
    assert main(["busload", "--log", str(mil_run / "bus.log")]) == 0
    out = capsys.readouterr().out
    assert "brake bus:" in out and "actuator bus:" in out and "measured in" in out


@pytest.mark.parametrize("argv, needle", [
    (["busload", "-b", "0"], "must be positive"),
    (["busload", "--log", "/nonexistent/bus.log"], "does not exist"),
])
def test_busload_bad_input_is_one_line(argv, needle, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert needle in err and len(err.strip().splitlines()) == 1
