"""The XCP slave's protocol layer (firmware/ecu/xcp.py) and the node's memory (tools/nodes/xcp_slave.py) on bad
master input: an unknown command, a wrong length, DAQ allocation beyond the slave's resources, UPLOAD outside the
memory map, a read-only or out-of-limit DOWNLOAD, a wrong key: each gets the XCP error code the standard defines,
is counted, and never raises. A DOWNLOAD changes only its own value, taken whole; a run without a master sends
nothing."""
from __future__ import annotations

import struct

import pytest
from hypothesis import given, settings, strategies as st

from firmware.ecu import xcp
from tools.frames import BusDatabase
from tools.nodes import build
from tools.scenario import RunConfig
from tools.nodes.xcp_slave import load_secret

DB = BusDatabase.shared()
CMD, RES = 0x600, 0x601


def pad(*b) -> bytes:
    return bytes(b) + bytes(8 - len(b))


@pytest.fixture
def node(tmp_path):
    """The ABS controller node with its XCP slave, driven tick by tick with frames as the bus delivers them."""
    cfg = RunConfig(out=str(tmp_path))
    return build.make_controller_node("abs", cfg, DB)


def exchange(node, tick: int, *commands: bytes) -> list[bytes]:
    """Commands in before tick `tick` (an even tick: the ABS answers with its frames); its XCP answers out."""
    svc = node.services[0]
    for c in commands:
        svc.on_frame((CMD, c, len(c), "brake", 0.0, False, False, False), tick)
    return [data for _bus, fid, data in node.on_tick(tick) if fid == RES]


def connect(node, tick=0, unlock=True):
    assert exchange(node, tick, pad(xcp.CONNECT, 0))[0][0] == xcp.PID_RES
    if unlock:
        for resource in (xcp.RES_CALPAG, xcp.RES_DAQ):
            seed = exchange(node, tick + 2, pad(xcp.GET_SEED, 0, resource))[0]
            key = xcp.xcp_key(load_secret(), resource, seed[2:2 + seed[1]])
            assert exchange(node, tick + 4, pad(xcp.UNLOCK, len(key), *key))[0][0] == xcp.PID_RES


def error(answers) -> int:
    assert answers and answers[0][0] == xcp.PID_ERR, answers
    return answers[0][1]


def test_a_run_without_a_master_sends_nothing_and_costs_one_check(node):
    for tick in range(0, 40, 2):
        assert not [f for f in node.on_tick(tick) if f[1] in (CMD, RES)]
    assert node.stats()["xcp"]["commands"] == 0


def test_bad_master_input_gets_the_standards_error_codes_and_is_counted(node):
    connect(node)
    table = node.services[0].memory.table
    assert error(exchange(node, 10, pad(0xC9))) == xcp.ERR_CMD_UNKNOWN              # PROGRAM_MAX: not ours
    assert error(exchange(node, 12, bytes([xcp.SET_MTA, 0, 0]))) == xcp.ERR_CMD_SYNTAX  # too short
    assert error(exchange(node, 14, b"")) == xcp.ERR_CMD_SYNTAX
    assert error(exchange(node, 16, pad(xcp.SHORT_UPLOAD, 4, 0, 0, 0, 0, 0x50, 0))) == xcp.ERR_ACCESS_DENIED
    exchange(node, 18, pad(xcp.SET_MTA, 0, 0, 0, *(0x0003_0000).to_bytes(4, "little")))
    assert error(exchange(node, 20, pad(xcp.UPLOAD, 8))) == xcp.ERR_ACCESS_DENIED   # outside the memory map
    assert error(exchange(node, 22, pad(xcp.ALLOC_DAQ, 0, xcp.MAX_DAQ + 1, 0))) == xcp.ERR_MEMORY_OVERFLOW
    exchange(node, 24, pad(xcp.FREE_DAQ), pad(xcp.ALLOC_DAQ, 0, 1, 0))
    assert error(exchange(node, 26, pad(xcp.ALLOC_ODT, 0, 0, 0, xcp.MAX_ODT + 1))) == xcp.ERR_MEMORY_OVERFLOW
    exchange(node, 28, pad(xcp.ALLOC_ODT, 0, 0, 0, 1))
    assert error(exchange(node, 30, pad(xcp.ALLOC_ODT_ENTRY, 0, 0, 0, 0, 200))) == xcp.ERR_MEMORY_OVERFLOW
    assert error(exchange(node, 32, pad(xcp.ALLOC_DAQ, 0, 1, 0))) == xcp.ERR_SEQUENCE   # not after ALLOC_ODT
    k1 = table.calibration["blf.k1"]
    exchange(node, 34, pad(xcp.SET_MTA, 0, 0, 0, *k1.address.to_bytes(4, "little")))
    assert error(exchange(node, 36, pad(xcp.DOWNLOAD, 4, *struct.pack("<f", 2e4)))) == xcp.ERR_OUT_OF_RANGE
    period = table.calibration["period_us"]
    exchange(node, 38, pad(xcp.SET_MTA, 0, 0, 0, *period.address.to_bytes(4, "little")))
    assert error(exchange(node, 40, pad(xcp.DOWNLOAD, 4, *struct.pack("<i", 1000)))) == xcp.ERR_WRITE_PROTECTED
    assert error(exchange(node, 42, pad(xcp.SYNCH))) == xcp.ERR_CMD_SYNCH
    counted = node.stats()["xcp"]["errors"]
    assert counted == {"ERR_ACCESS_DENIED": 2, "ERR_CMD_SYNTAX": 2, "ERR_CMD_UNKNOWN": 1, "ERR_MEMORY_OVERFLOW": 3,
                       "ERR_OUT_OF_RANGE": 1, "ERR_SEQUENCE": 1, "ERR_WRITE_PROTECTED": 1}
    assert node.stats()["calibration_changes"] == []


def test_a_wrong_key_leaves_the_resource_locked_and_disconnects(node):
    connect(node, unlock=False)
    exchange(node, 2, pad(xcp.GET_SEED, 0, xcp.RES_CALPAG))
    assert error(exchange(node, 4, pad(xcp.UNLOCK, 6, 1, 2, 3, 4, 5, 6))) == xcp.ERR_ACCESS_LOCKED
    assert exchange(node, 6, pad(xcp.GET_STATUS)) == []                              # disconnected: silent
    connect(node, 8, unlock=False)
    status = exchange(node, 10, pad(xcp.GET_STATUS))[0]
    assert status[2] & xcp.RES_CALPAG
    k1 = node.services[0].memory.table.calibration["blf.k1"]
    exchange(node, 12, pad(xcp.SET_MTA, 0, 0, 0, *k1.address.to_bytes(4, "little")))
    assert error(exchange(node, 14, pad(xcp.DOWNLOAD, 4, *struct.pack("<f", 45.0)))) == xcp.ERR_ACCESS_LOCKED


def test_a_download_in_two_parts_is_taken_whole_and_changes_only_its_value(node):
    connect(node)
    memory = node.services[0].memory
    k1 = memory.table.calibration["blf.k1"]
    before = memory.working
    old = node.controller
    data = struct.pack("<f", 45.0)
    exchange(node, 10, pad(xcp.SET_MTA, 0, 0, 0, *k1.address.to_bytes(4, "little")))
    assert exchange(node, 12, pad(xcp.DOWNLOAD, 2, *data[:2]))[0][0] == xcp.PID_RES
    assert node.controller is old and memory.changes == []                          # half a value: not taken
    assert exchange(node, 14, pad(xcp.DOWNLOAD, 2, *data[2:]))[0][0] == xcp.PID_RES
    assert node.controller is not old
    assert [(c["name"], c["old"], c["new"], c["tick"]) for c in memory.changes] == [("blf.k1", 60.0, 45.0, 14)]
    after = memory.working
    assert after["blf"]["k1"] == 45.0
    assert {**after, "blf": {**after["blf"], "k1": 60.0}} == before                 # nothing else rounded
    assert node.controller._k1 == 45 << 16                                          # the make-time conversion


def test_daq_samples_are_taken_after_the_task_with_simulated_time_stamps(node):
    connect(node)
    slip = node.services[0].memory.table["ABS_STATUS.Slip"]
    exchange(node, 10, pad(xcp.FREE_DAQ), pad(xcp.ALLOC_DAQ, 0, 1, 0), pad(xcp.ALLOC_ODT, 0, 0, 0, 1),
             pad(xcp.ALLOC_ODT_ENTRY, 0, 0, 0, 0, 1), pad(xcp.SET_DAQ_PTR, 0, 0, 0, 0, 0),
             pad(xcp.WRITE_DAQ, 0xFF, 2, 0, *slip.address.to_bytes(4, "little")),
             pad(xcp.SET_DAQ_LIST_MODE, xcp.MODE_TIMESTAMP, 0, 0, 0, 0, 1, 0), pad(xcp.START_STOP_DAQ_LIST, 2, 0, 0),
             pad(xcp.START_STOP_SYNCH, 1))
    for tick in range(12, 20):
        dtos = [d for d in exchange(node, tick) if d[0] < 0xFC]
        if tick % 2:
            assert dtos == []
            continue
        (dto,) = dtos
        assert int.from_bytes(dto[1:5], "little") == tick * 1000
        assert int.from_bytes(dto[5:7], "little") == node.outputs["ABS_STATUS"]["Slip"]


@settings(max_examples=300, deadline=None)
@given(st.lists(st.binary(min_size=0, max_size=8), min_size=1, max_size=20))
def test_random_commands_never_crash_the_slave(tmp_path_factory, frames):
    node = build.make_controller_node("abs", RunConfig(out=str(tmp_path_factory.getbasetemp())), DB)
    exchange(node, 0, pad(xcp.CONNECT, 0))
    for i, data in enumerate(frames):
        for answer in exchange(node, 2 + 2 * i, data):
            assert len(answer) == 8 and (answer[0] in (xcp.PID_RES, xcp.PID_ERR) or answer[0] < 0xFC)
    assert node.stats()["xcp"]["commands"] >= len(frames)


def test_the_reference_page_is_the_calibration_file_and_read_only(node):
    connect(node)
    memory = node.services[0].memory
    k1 = memory.table.calibration["blf.k1"]
    at = k1.address.to_bytes(4, "little")
    exchange(node, 10, pad(xcp.SET_MTA, 0, 0, 0, *at), pad(xcp.DOWNLOAD, 4, *struct.pack("<f", 45.0)))
    assert exchange(node, 12, pad(xcp.SET_CAL_PAGE, 0x01, 0, 1))[0][0] == xcp.PID_RES    # the ECU: reference
    assert node.controller._k1 == 60 << 16
    assert exchange(node, 14, pad(xcp.SHORT_UPLOAD, 4, 0, 0, *at))[0][1:5] == struct.pack("<f", 45.0)  # XCP: working
    exchange(node, 16, pad(xcp.SET_CAL_PAGE, 0x02, 0, 1))                                # XCP: reference too
    assert exchange(node, 18, pad(xcp.SHORT_UPLOAD, 4, 0, 0, *at))[0][1:5] == struct.pack("<f", 60.0)
    exchange(node, 20, pad(xcp.SET_MTA, 0, 0, 0, *at))
    assert error(exchange(node, 22, pad(xcp.DOWNLOAD, 4, *struct.pack("<f", 50.0)))) == xcp.ERR_WRITE_PROTECTED
    exchange(node, 24, pad(xcp.SET_CAL_PAGE, 0x83, 0, 0))                                # both back to working
    assert node.controller._k1 == 45 << 16
    assert [c["who"] for c in memory.changes] == ["xcp", "xcp page", "xcp page"]
