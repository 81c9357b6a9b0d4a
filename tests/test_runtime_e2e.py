"""E2E protection of the DBC messages: AUTOSAR profile-2 CRC8, 4-bit alive counter, raw round trips."""
from __future__ import annotations

import cantools
import cantools.autosar
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tools.frames import BusDatabase, crc8_profile2

DB = BusDatabase()
E2E = [c for c in DB.by_id.values() if c.e2e]


def raw_range(signal) -> tuple[int, int]:
    """A signal's raw integer range from its bit length and sign in the DBC (not from the codec)."""
    if signal.is_signed:
        return -(1 << (signal.length - 1)), (1 << (signal.length - 1)) - 1
    return 0, (1 << signal.length) - 1


def raw_values(message) -> st.SearchStrategy:
    return st.fixed_dictionaries({s.name: st.integers(*raw_range(s)) for s in message.signals
                                  if s.name not in ("Crc", "Counter")})


@settings(max_examples=300, deadline=None)
@given(payload=st.binary(min_size=2, max_size=8), data_id=st.integers(0, 255))
def test_crc_equals_cantools_profile2(payload, data_id):
    assert crc8_profile2(payload, data_id) == cantools.autosar.compute_profile2_crc(payload, data_id)


def test_crc_ignores_byte0_and_depends_on_every_other_byte_and_data_id():
    data = bytes([0x00, 0x13, 0x37, 0x42, 0x99, 0x01])
    ref = crc8_profile2(data, 16)
    assert crc8_profile2(bytes([0xFF]) + data[1:], 16) == ref      # byte 0 is the CRC itself
    for i in range(1, len(data)):
        flipped = bytearray(data)
        flipped[i] ^= 0x01
        assert crc8_profile2(bytes(flipped), 16) != ref, f"byte {i} not protected"
    assert crc8_profile2(data, 17) != ref                           # the data ID is protected too


def test_data_ids_are_unique_per_e2e_message():
    """Profile 2 tells masqueraded frames apart by data ID: two messages must not share one."""
    ids = [c.data_id for c in E2E]
    assert len(E2E) == 10 and len(set(ids)) == len(ids)     # 10 with WHEEL_SPEED_MAC (SecOC, docs/security.md), ABS_FRICTION


@pytest.mark.parametrize("name", sorted(DB.by_name))
def test_codec_round_trip_on_raw_values(name):
    codec = DB[name]
    message = codec.message

    @settings(max_examples=60, deadline=None)
    @given(values=raw_values(message), counter=st.integers(0, 100))
    def check(values, counter):
        data = codec.encode(values, counter)
        assert len(data) == message.length
        decoded = codec.decode(data)
        for key, value in values.items():
            assert decoded[key] == value, key
        if codec.e2e:
            assert decoded["Counter"] == counter % 16
            assert codec.crc_ok(data)
            # the CRC byte is the one cantools computes with the DBC's data ID + counter
            assert data[0] == cantools.autosar.compute_profile2_crc(data, (codec.data_id + counter % 16) & 0xFF)
            # and cantools' own decoder (scaled) reads the same physical values
            phys = message.decode(data, decode_choices=False)
            for key, value in values.items():
                assert phys[key] == pytest.approx(value * codec.scales[key])

    check()


@pytest.mark.parametrize("name", [c.name for c in E2E])
def test_counter_wraps_at_16(name):
    codec = DB[name]
    counters = [codec.decode(codec.encode({}, k))["Counter"] for k in range(40)]
    assert counters == [k % 16 for k in range(40)]
    assert codec.encode({}, 16) == codec.encode({}, 0)
    assert codec.encode({}, 15) != codec.encode({}, 0)


@pytest.mark.parametrize("name", [c.name for c in E2E])
def test_any_single_bit_error_is_caught_by_crc(name):
    codec = DB[name]
    data = codec.encode({}, 5)
    for bit in range(8, 8 * len(data)):                 # every bit except the CRC byte itself
        bad = bytearray(data)
        bad[bit // 8] ^= 1 << (bit % 8)
        assert not codec.crc_ok(bytes(bad)), f"bit {bit} flip undetected"


def test_to_raw_saturates_and_rounds_to_signal_width():
    ws = DB["WHEEL_SPEED"]        # u16 Q10.6 rad/s
    assert ws.to_raw("Omega1", 400.0) == 400 * 64
    assert ws.to_raw("Omega1", 1e6) == 0xFFFF
    assert ws.to_raw("Omega1", -5.0) == 0
    assert ws.to_raw("Omega1", 1.0 / 64 * 0.6) == 1
    mc = DB["MOTOR_CMD"]          # s16 Q5.10 A
    assert mc.to_raw("CurrentCmd", -100.0) == -32768
    assert mc.to_raw("CurrentCmd", 100.0) == 32767
    assert mc.to_physical("CurrentCmd", mc.to_raw("CurrentCmd", -1.5)) == -1.5


def test_cycle_times_and_buses_come_from_the_dbc():
    dbc = cantools.database.load_file(str(DB.path))
    for message in dbc.messages:
        codec = DB.by_id[message.frame_id]
        if codec.service is not None:               # UDS/XCP event frames: never due on a cycle
            assert message.cycle_time is None and not any(codec.due(k) for k in range(20))
            continue
        assert codec.cycle_ms == message.cycle_time
        assert codec.due(0)
        assert [k for k in range(20) if codec.due(k)] == list(range(0, 20, message.cycle_time))
    assert {c.name for c in DB.by_id.values() if c.bus == "actuator"} == {"SIM_TICK_ACT", "MOTOR_CMD", "MOTOR_FB"}
