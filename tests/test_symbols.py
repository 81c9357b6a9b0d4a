"""The ECUs' symbol tables (firmware/ecu/symbols.py): fixed, aligned, non-overlapping addresses; every signal an
ECU sends is a measurement in its DBC format; a measurement reads what the ECU holds."""
import pytest

from firmware.ecu.symbols import MEASUREMENT_BASE, read, symbol_table
from tools.frames import BusDatabase

DB = BusDatabase.shared()


@pytest.mark.parametrize("ecu", ["abs", "ema"])
def test_addresses_are_aligned_and_do_not_overlap(ecu):
    table = symbol_table(ecu)
    spans = sorted((m.address, m.address + m.size, m.name) for m in table.measurements)
    assert spans[0][0] >= MEASUREMENT_BASE
    for (a0, a1, name), (b0, _b1, other) in zip(spans, spans[1:]):
        assert a1 <= b0, f"{name} overlaps {other}"
    assert all(m.address % m.size == 0 for m in table.measurements)


@pytest.mark.parametrize("ecu", ["abs", "ema"])
def test_every_sent_signal_is_a_measurement_in_its_dbc_format(ecu):
    table = symbol_table(ecu)
    for codec in DB.sent_by(ecu.upper()):
        for sig in codec.message.signals:
            if sig.name in ("Crc", "Counter", "SecocFreshness", "SecocMac"):
                continue
            m = table[f"{codec.name}.{sig.name}"]
            assert (m.signed, m.physical(1)) == (sig.is_signed, sig.scale), m.name
            assert m.size * 8 >= sig.length
            assert (m.lo, m.hi) == (sig.minimum, sig.maximum), m.name


def test_a_measurement_reads_the_last_output_and_state():
    table = symbol_table("abs")

    class State:
        mode = 1

    outputs = {"ABS_STATUS": {"Slip": 10_000, "Mode": 1}}
    assert read(table["ABS_STATUS.Slip"], State(), outputs) == 10_000
    assert read(table["PRESSURE_CMD.PressureCmd"], State(), outputs) == 0       # not sent yet
    assert read(table["state.mode"], State(), outputs) == 1


def _with_calibration(ecu):
    from tools.xcp import ecu_symbols

    return ecu_symbols(ecu)


@pytest.mark.parametrize("ecu", ["abs", "ema"])
def test_the_calibration_area_is_every_key_the_validation_checks_with_its_limits(ecu):
    from firmware.ecu.symbols import CALIBRATION_BASE, CALIBRATION_KEYS, record_checks
    from tools.nodes.xcp_slave import firmware_make

    table, cal = _with_calibration(ecu)
    checks = record_checks(ecu, cal, firmware_make(ecu))
    keys = dict(CALIBRATION_KEYS[ecu])
    assert set(keys) == set(checks), "a key the validation checks is not a characteristic (add it at the end)"
    for c in table.characteristics:
        check = checks[c.name]
        assert c.kind == check.kind, c.name
        assert (c.lo, c.hi, c.lo_open, c.hi_open) == (check.lo, check.hi, check.lo_open, check.hi_open), c.name
    spans = [(c.address, c.address + c.size) for c in table.characteristics]
    assert spans[0][0] == CALIBRATION_BASE and all(a1 <= b0 for (_, a1), (b0, _) in zip(spans, spans[1:]))
    assert all(c.address % c.size == 0 for c in table.characteristics)


@pytest.mark.parametrize("ecu", ["abs", "ema"])
def test_every_state_variable_is_a_measurement_the_state_holds(ecu):
    from tools.nodes import build
    from tools.scenario import RunConfig

    node = build.make_controller_node(ecu, RunConfig(), DB)
    table = symbol_table(ecu)
    state = node.state
    slots = set(type(state).__slots__) - {"fr"}
    names = {m.name for m in table.measurements}
    assert {f"state.{s}" for s in slots} <= names, "a state variable without a measurement"
    for m in table.measurements:
        if m.source[0] == "state":
            value = read(m, state, {})       # what an UPLOAD of its m.size bytes must carry without loss
            bits = 8 * m.size
            lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if m.signed else (0, (1 << bits) - 1)
            assert lo <= value <= hi, (m.name, value, m.size, m.signed)


def test_existing_addresses_stay():
    """The first entries (the skeleton's) keep their addresses: new ones go at the end."""
    table = symbol_table("abs")
    assert [(m.name, m.address) for m in table.measurements[:4]] == [
        ("PRESSURE_CMD.PressureCmd", 0x10000), ("ABS_STATUS.Mode", 0x10002), ("ABS_STATUS.Slip", 0x10004),
        ("ABS_STATUS.SlipRef", 0x10006)]
