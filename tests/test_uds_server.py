"""The UDS server's handlers (firmware/ecu/uds.py) as pure steps on request bytes: services, the negative-response
check order, the silence rules of functional addressing, suppress-positive-response, response pending, security
access with its attempt counter and delay, sessions and S3; bad input of any kind gets an NRC or silence, never an
exception, and is counted."""
from __future__ import annotations

import pytest
from hypothesis import given, settings, strategies as st

from firmware.ecu import dem as dm
from firmware.ecu.bit import AbsBit, EmaBit
from firmware.ecu.dids import SNAPSHOT
from firmware.ecu.dtc import events, parse_dtc
from firmware.ecu.uds import (MAX_ATTEMPTS, P2_STAR_MS, S3_MS, SECURITY_DELAY_MS, UdsServer, security_key)

NRCS = {0x10, 0x11, 0x12, 0x13, 0x21, 0x22, 0x24, 0x31, 0x33, 0x35, 0x36, 0x37, 0x78, 0x7E, 0x7F}


class Ecu:
    """What the node runner shows the server (tools/diag/ecu.py): time, the control law's inputs and outputs,
    the fault memory."""

    def __init__(self, ecu="abs", rolling=False):
        self.now = 1000
        self.cycle_start = 0
        self.state = None
        speed = 2000 if rolling else 0
        self.inputs = {"AIRCRAFT_SPEED": {"Vx": speed, "WeightOnWheels": 1}, "WHEEL_SPEED": {"Omega1": 0, "Omega2": 0},
                       "EMA_STATUS": {"PressureFb": 2400, "FltCmdTimeout": 0, "FltMotorFb": 0, "FltOverCurrent": 0,
                                      "FltOverPressure": 0, "MotorCurrent": 0},
                       "PILOT_BRAKE": {"PilotDemand": 2400}, "PRESSURE_CMD": {"PressureCmd": 2400},
                       "MOTOR_FB": {"PressureSensor": 2400, "MotorCurrent": 0, "MotorSpeed": 0},
                       "valid": dict.fromkeys(("AIRCRAFT_SPEED", "WHEEL_SPEED", "EMA_STATUS", "PILOT_BRAKE",
                                               "PRESSURE_CMD", "MOTOR_FB"), True)}
        self.outputs = {"PRESSURE_CMD": {"PressureCmd": 2400}, "ABS_STATUS": {"Mode": 2, "Slip": 0}}
        self.dem = dm.DemConfig(events(ecu), 2, len(SNAPSHOT[ecu]))
        self.mem = self.dem.init()
        self.dem.start_cycle(self.mem)
        self.results = []

    def bit_done(self, result):
        self.results.append(result)


def server(ecu="abs", rolling=False):
    view = Ecu(ecu, rolling)
    srv = UdsServer(ecu, view.dem, (AbsBit if ecu == "abs" else EmaBit)(2 if ecu == "abs" else 1),
                    {"software_version": f"{ecu.upper()}-FW 01.00.00", "serial_number": f"{ecu.upper()}0000001"})
    return srv, srv.init(), view


def ask(srv, st, view, hexreq: str, functional=False):
    out = srv.handle(st, bytes.fromhex(hexreq), functional, view)
    return None if out is None else out.hex(" ").upper()


def test_session_control_announces_p2_and_p2_star():
    srv, st, view = server()
    assert ask(srv, st, view, "10 03") == "50 03 00 32 01 F4"          # P2 50 ms, P2* 500 x 10 ms
    assert ask(srv, st, view, "10 01") == "50 01 00 32 01 F4"


@pytest.mark.parametrize("request_, answer", [
    ("85 01", "7F 85 11"),            # service not supported
    ("2E F1 98 41", "7F 2E 7F"),      # not in the default session: before its length is looked at
    ("10", "7F 10 13"),               # length before the sub-function
    ("10 02", "7F 10 12"),            # programming session: not supported
    ("3E 01", "7F 3E 12"),
    ("3E 00 00", "7F 3E 13"),
    ("22 F1", "7F 22 13"),
    ("22 12 34", "7F 22 31"),         # no such DID
    ("19 02", "7F 19 13"),
    ("19 04 00 00 01 01", "7F 19 31"),  # not a DTC of this ECU
    ("19 06 D1 40 87 05", "7F 19 31"),  # no such extended data record
    ("14 FF FF", "7F 14 13"),
    ("14 12 34 56", "7F 14 31"),
    ("11 03", "7F 11 12"),
    ("11 81", "7F 11 12"),            # a reset without its answer: refused (the bench follows resets by it)
    ("27 01", "7F 27 7F"),            # security access only in the extended session
    ("31 01 02 01", "7F 31 7F"),
])
def test_negative_responses_in_the_standard_order(request_, answer):
    srv, st, view = server()
    assert ask(srv, st, view, request_) == answer


def test_extended_session_checks():
    srv, st, view = server()
    ask(srv, st, view, "10 03")
    assert ask(srv, st, view, "2E F1 98 41 42") == "7F 2E 33"            # security before the DID check
    assert ask(srv, st, view, "2E 12 34 41") == "7F 2E 33"
    assert ask(srv, st, view, "27 02 00 00 00 00") == "7F 27 24"          # a key without a seed
    assert ask(srv, st, view, "27 01 00") == "7F 27 13"
    assert ask(srv, st, view, "31 01 FF FF") == "7F 31 31"
    assert ask(srv, st, view, "31 03 02 01") == "7F 31 24"                # results before a start
    assert ask(srv, st, view, "31 02 02 01") == "7F 31 12"


def test_functional_requests_keep_silent_on_the_standard_nrcs_only():
    srv, st, view = server()
    for req in ("85 01", "10 02", "22 12 34", "2E F1 98 41", "19 04 00 00 01 01"):
        assert ask(srv, st, view, req, functional=True) is None, req
    assert ask(srv, st, view, "22 F1", functional=True) == "7F 22 13"      # 0x13 is not silenced
    assert ask(srv, st, view, "3E 00", functional=True) == "7E 00"
    assert st.counts["silenced"] == 5


def test_suppress_positive_response_suppresses_only_positive_answers():
    srv, st, view = server()
    assert ask(srv, st, view, "3E 80") is None and st.counts["suppressed"] == 1
    assert ask(srv, st, view, "10 83") is None and st.session == 3
    assert ask(srv, st, view, "3E 80 00") == "7F 3E 13"


def test_read_several_dids_and_the_live_values():
    srv, st, view = server()
    view.inputs["AIRCRAFT_SPEED"]["Vx"] = 0x1234
    answer = ask(srv, st, view, "22 F1 95 01 05 12 34 01 01")              # 1234 unknown: left out
    assert answer == "62 F1 95 " + b"ABS-FW 01.00.00 ".hex(" ").upper() + " 01 05 12 34 01 01 02"
    assert ask(srv, st, view, "22 " + " ".join(["F1 95"] * 9)) == "7F 22 13"          # at most 8
    assert ask(srv, st, view, "22 01 00") == "62 01 00 00 00 03 E8"                   # 1000 ms since the cycle


def test_write_data_by_identifier_needs_the_extended_session_and_the_key():
    srv, st, view = server()
    ask(srv, st, view, "10 03")
    seed = int(ask(srv, st, view, "27 01")[6:].replace(" ", ""), 16)
    assert ask(srv, st, view, "27 02 " + security_key(seed, "abs").to_bytes(4, "big").hex()) == "67 02"
    assert ask(srv, st, view, "27 01") == "67 01 00 00 00 00"               # unlocked: a zero seed
    assert ask(srv, st, view, "2E F1 98 41 42") == "7F 2E 13"               # F198 is 10 bytes
    assert ask(srv, st, view, "2E F1 87 " + "41" * 16) == "7F 2E 31"         # not writable
    assert ask(srv, st, view, "2E F1 98 " + "41" * 10) == "6E F1 98"
    assert st.dirty and st.nvm["dids"][0xF198] == b"A" * 10
    assert ask(srv, st, view, "22 F1 98") == "62 F1 98 " + " ".join(["41"] * 10)
    ask(srv, st, view, "10 01")
    assert ask(srv, st, view, "27 01") == "7F 27 7F", "back to default: locked again"


def test_wrong_keys_then_the_delay():
    srv, st, view = server()
    ask(srv, st, view, "10 03")
    answers = []
    for _ in range(MAX_ATTEMPTS):
        seed = int(ask(srv, st, view, "27 01")[6:].replace(" ", ""), 16)
        wrong = security_key(seed, "abs") ^ 1
        answers.append(ask(srv, st, view, "27 02 " + wrong.to_bytes(4, "big").hex()))
    assert answers == ["7F 27 35"] * (MAX_ATTEMPTS - 1) + ["7F 27 36"]
    assert ask(srv, st, view, "27 01") == "7F 27 37"
    view.now += SECURITY_DELAY_MS
    ask(srv, st, view, "10 03")
    assert ask(srv, st, view, "27 01").startswith("67 01")
    # the lock-out survives a power cycle while it runs (NVM), then the delay starts again
    for _ in range(MAX_ATTEMPTS):
        seed = int(ask(srv, st, view, "27 01")[6:].replace(" ", ""), 16)
        ask(srv, st, view, "27 02 " + (security_key(seed, "abs") ^ 1).to_bytes(4, "big").hex())
    st2 = srv.init(st.nvm, view.now)
    ask(srv, st2, view, "10 03")
    assert ask(srv, st2, view, "27 01") == "7F 27 37"


def test_seeds_differ_and_keys_are_the_published_algorithm():
    srv, st, view = server("ema")
    ask(srv, st, view, "10 03")
    seeds = set()
    for k in range(5):
        view.now += 7
        seeds.add(ask(srv, st, view, "27 01"))
    assert len(seeds) == 5
    # docs/diagnostics.md: key = ((seed XOR secret) rotated left by 11 bits + 0x9E3779B9) mod 2^32
    for ecu, secret in (("abs", 0x41425331), ("ema", 0x454D4131)):
        for seed in (0, 0x12345678, 0xFFFFFFFF, 0x80000001):
            x = seed ^ secret
            assert security_key(seed, ecu) == ((((x << 11) | (x >> 21)) & 0xFFFFFFFF) + 0x9E3779B9) % 2 ** 32
    assert security_key(0x12345678, "ema") != security_key(0x12345678, "abs")


def test_s3_timeout_falls_back_to_the_default_session():
    srv, st, view = server()
    ask(srv, st, view, "10 03")
    view.now += S3_MS - 1
    srv.poll(st, view)
    assert st.session == 3
    ask(srv, st, view, "3E 80")                                   # any request restarts S3
    view.now += S3_MS
    srv.poll(st, view)
    assert st.session == 1 and not st.unlocked


def test_the_bit_is_refused_while_rolling_and_answered_pending_then_final():
    srv, st, view = server("abs", rolling=True)
    ask(srv, st, view, "10 03")
    assert ask(srv, st, view, "31 01 02 01") == "7F 31 22"
    view.inputs["AIRCRAFT_SPEED"]["Vx"] = 0
    assert ask(srv, st, view, "31 81 02 01") == "7F 31 78"               # suppress bit: the final still comes
    assert ask(srv, st, view, "22 F1 95") == "7F 22 21", "busy while the routine runs"
    for _ in range(40):
        assert srv.bit_step(st, view) is None
        view.now += 2
        answer = srv.poll(st, view)
        if answer is not None:
            break
    assert answer.hex(" ").upper() == "71 01 02 01 00 00 00 00 00 00" and view.results == [0]
    assert ask(srv, st, view, "31 03 02 01") == "71 03 02 01 00 00 00 00 00 00"


def test_the_ema_bit_applies_and_releases_its_test_force():
    srv, st, view = server("ema")
    ask(srv, st, view, "10 03")
    assert ask(srv, st, view, "31 01 02 01") == "7F 31 78"
    commands = []
    answer = None
    while answer is None and len(commands) < 1000:
        cmd = srv.bit_step(st, view)
        commands.append(cmd)
        if cmd is not None:                               # an ideal actuator: the feedback follows at once
            view.inputs["MOTOR_FB"]["PressureSensor"] = cmd
        view.now += 1
        answer = srv.poll(st, view)
    assert set(commands[:150]) == {1280} and set(commands[150:300]) == {0}   # 80 kg, then 0 (Q4)
    assert answer.hex(" ").upper() == "71 01 02 01 00 00 05 00 00 00"


def test_an_unanswered_pending_request_repeats_0x78_before_p2_star():
    srv, st, view = server("ema")
    ask(srv, st, view, "10 03")
    ask(srv, st, view, "31 01 02 01")
    view.now += P2_STAR_MS - 1000
    assert srv.poll(st, view) == bytes.fromhex("7F 31 78")


def test_read_dtc_information():
    srv, st, view = server()
    cfg, mem = view.dem, view.mem
    lost = 1 << cfg.index[parse_dtc("U1140-87")]
    for _ in range(30):
        cfg.report(mem, lost, cfg.all, lambda: [1, 2, 3, 4, 5, 6])
    assert ask(srv, st, view, "19 01 08") == "59 01 FF 01 00 01"
    assert ask(srv, st, view, "19 02 08") == "59 02 FF D1 40 87 AF"
    assert ask(srv, st, view, "19 02 00") == "59 02 FF"
    assert ask(srv, st, view, "19 04 D1 40 87 FF") == ("59 04 D1 40 87 AF 01 06 01 00 00 00 00 01 01 05 00 02 "
                                                       "01 06 00 03 01 07 00 04 01 03 00 05 01 01 06")
    assert ask(srv, st, view, "19 06 D1 40 87 FF") == "59 06 D1 40 87 AF 01 01 02 00"
    assert ask(srv, st, view, "19 06 D1 10 87 01") == "59 06 D1 10 87 00"        # not stored: no records
    supported = ask(srv, st, view, "19 0A")
    assert supported.startswith("59 0A FF") and len(bytes.fromhex(supported)) == 3 + 4 * cfg.n
    assert ask(srv, st, view, "14 FF FF FF") == "54"
    assert ask(srv, st, view, "19 02 08") == "59 02 FF"


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(["abs", "ema"]), st.booleans(), st.binary(min_size=0, max_size=24), st.booleans())
def test_any_request_gets_an_answer_of_the_standard_form_or_silence(ecu, extended, request, functional):
    srv, state, view = server(ecu)
    if extended:
        ask(srv, state, view, "10 03")
    before = state.counts["requests"]
    out = srv.handle(state, request, functional, view)
    assert state.counts["requests"] == before + 1
    if out is not None:
        if out[0] == 0x7F:
            assert len(out) == 3 and out[1] == request[0] and out[2] in NRCS
        else:
            assert out[0] == request[0] + 0x40
    srv.poll(state, view)
