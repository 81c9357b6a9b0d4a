"""The DBC is the single source of frame layout: tools read it, the firmware's formats are generated from it."""
import cantools
import pytest
from hypothesis import given, settings, strategies as st

from tools import codegen
from tools.busload import worst_case_load
from tools.frames import BusDatabase

DB = BusDatabase()


def test_generated_signal_formats_match_the_dbc():
    committed = codegen.FORMATS_PATH.read_text()
    assert committed == codegen.render(), "firmware/signal_formats.py is stale: run `abs-hil codegen`"


def test_every_frame_is_classic_can_with_a_cycle_time_and_a_bus():
    for codec in DB.cyclic:
        assert codec.length <= 8 and codec.frame_id <= 0x7FF
        assert codec.cycle_ms > 0, codec.name
        assert codec.bus in ("brake", "actuator")


def test_ecu_service_frames_are_event_frames_of_8_bytes_below_every_control_frame():
    """The UDS (ISO-TP) and XCP identifiers: 8-byte padded event frames on the brake bus, one request/response
    pair per ECU for each protocol plus the functional and broadcast ids, all of lower priority (higher id) than
    every cyclic frame, so that a tester or master never delays the control loop's frames in arbitration."""
    services = [c for c in DB.by_id.values() if c.service is not None]
    for codec in services:
        assert codec.length == 8 and codec.cycle_ms == 0 and codec.bus == "brake" and not codec.e2e, codec.name
        assert codec.message.send_type == "Event"
    assert min(c.frame_id for c in services) > max(c.frame_id for c in DB.cyclic)
    for ecu in ("ABS", "EMA"):
        kinds = sorted(c.service for c in DB.services_of(ecu))
        assert kinds == ["UdsFunctionalRequest", "UdsPhysicalRequest", "UdsResponse", "XcpBroadcast", "XcpCmd",
                         "XcpRes"], (ecu, kinds)
    assert {c.name for c in DB.services_of("ABS")}.isdisjoint(c.name for c in DB.sent_by("ABS") + DB.received_by("ABS"))


def test_safety_relevant_frames_carry_counter_and_crc_in_profile2_layout():
    for codec in DB.cyclic:
        if codec.name.startswith("SIM_TICK"):
            continue
        assert codec.e2e, codec.name
        crc = codec.message.get_signal_by_name("Crc")
        counter = codec.message.get_signal_by_name("Counter")
        assert (crc.start, crc.length) == (0, 8) and (counter.start, counter.length) == (8, 4)


def test_distinct_e2e_data_ids():
    ids = [c.data_id for c in DB.by_id.values() if c.e2e]
    assert len(ids) == len(set(ids))


def test_worst_case_load_at_most_half_of_each_bus():
    for bus, info in worst_case_load(DB).items():
        assert info["load"] <= 0.50, (bus, info["load"])


def test_other_dbc_tools_read_it_strictly():
    db = cantools.database.load_file(str(DB.path), strict=True)
    assert {m.name for m in db.messages} >= {
        "SIM_TICK", "WHEEL_SPEED", "AIRCRAFT_SPEED", "PILOT_BRAKE", "PRESSURE_CMD", "EMA_STATUS",
        "MOTOR_CMD", "MOTOR_FB", "ABS_STATUS"}


@pytest.mark.parametrize("name", sorted(DB.by_name))
@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_fast_codec_equals_cantools(name, data):
    codec = DB[name]
    raw = {s: data.draw(st.integers(*codec._raw_limits[s])) for s in codec.signal_names}
    counter = data.draw(st.integers(0, 15))
    payload = codec.encode(raw, counter)
    assert payload == codec.encode_reference(raw, counter)
    decoded = codec.decode(payload)
    assert decoded == codec.decode_reference(payload)
    assert {k: decoded[k] for k in raw} == raw
    if codec.e2e:
        assert decoded["Counter"] == counter and codec.crc_ok(payload)
