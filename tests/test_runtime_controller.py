"""ControllerNode: lockstep ticks from tick frames, receive checks, E2E-protected outputs at the DBC rates.

Uses a recording stub controller, not the firmware: the node runner is under test here."""
from __future__ import annotations

import pytest

from tools.frames import BusDatabase, Frame, RxValidator
from tools.nodes.controller_node import ControllerNode

DB = BusDatabase()
TICK = DB["SIM_TICK"]
TICK_ACT = DB["SIM_TICK_ACT"]


class Recorder:
    """Controller-shaped stub: remembers (a copy of) its inputs, outputs a value derived from the step count.
    The node hands a step views of its receive buffers, valid during the step (as an ECU's rx buffers)."""

    def __init__(self, outputs):
        self.calls = []
        self._outputs = outputs

    def init(self):
        return 0

    def step(self, state, inputs):
        self.calls.append({k: dict(v) for k, v in inputs.items()})
        return state + 1, self._outputs(state)


def tick_frame(k: int, bus: str = "brake", stop: bool = False, **kw) -> Frame:
    codec = TICK if bus == "brake" else TICK_ACT
    data = k.to_bytes(4, "little") + bytes([1 if stop else 0])
    return Frame(**{"arbitration_id": codec.frame_id, "data": data, "dlc": 5, "bus": bus, **kw})


def abs_node():
    ctl = Recorder(lambda n: {"PRESSURE_CMD": {"PressureCmd": 16 * n}, "ABS_STATUS": {"Mode": 1}})
    return ControllerNode(DB, "abs", "ABS", ctl, period_ticks=2), ctl


def ema_node():
    ctl = Recorder(lambda n: {"MOTOR_CMD": {"CurrentCmd": -n, "DriveEnable": 1}, "EMA_STATUS": {"PressureFb": n}})
    return ControllerNode(DB, "ema", "EMA", ctl, period_ticks=1), ctl


def run_ticks(node, ticks, buses=("brake",)):
    """Feed tick frames k (on every bus the node listens to); returns {tick: [(bus, id, data)]}."""
    sent = {}
    for k in ticks:
        out = []
        for bus in buses:
            out += node.handle(tick_frame(k, bus))
        sent[k] = out
    return sent


def test_node_listens_on_the_buses_of_its_dbc_messages():
    assert abs_node()[0].buses == ["brake"]
    assert ema_node()[0].buses == ["actuator", "brake"]


@pytest.mark.parametrize("bad", [
    dict(data=b"\x01\x00\x00\x00", dlc=4),
    dict(data=b"\x01\x00\x00\x00\x00\x00", dlc=6),
    dict(is_remote=True),
    dict(is_error=True),
])
def test_malformed_tick_frame_is_counted_and_does_not_tick(bad):
    node, ctl = abs_node()
    out = node.handle(tick_frame(0)._replace(**bad))
    assert not out and ctl.calls == [] and node.ticks_run == 0
    assert node.frames_rejected == 1 and node.stats()["rejected_by_reason"]["bad_tick"] == 1
    assert node.handle(tick_frame(0)) != []                 # a good tick frame still works afterwards


def test_lockstep_tick_waits_for_the_tick_on_every_bus():
    node, ctl = ema_node()
    assert not node.handle(tick_frame(0, "actuator"))     # brake tick 0 not there yet
    out = node.handle(tick_frame(0, "brake"))
    assert {DB.by_id[fid].name for _, fid, _ in out} == {"MOTOR_CMD", "EMA_STATUS"}
    assert not node.handle(tick_frame(1, "brake"))        # actuator still on 0
    assert not node.handle(tick_frame(2, "actuator"))     # buses disagree (1 vs 2)
    assert node.handle(tick_frame(2, "brake")) != []        # both on 2: tick 2 runs
    assert len(ctl.calls) == 2 and node.current_tick == 2


def test_tick_frame_on_the_wrong_bus_does_not_tick():
    node, ctl = abs_node()
    out = node.handle(tick_frame(0, "brake")._replace(bus="actuator"))
    assert not out and ctl.calls == []


def test_repeated_tick_frame_does_not_run_the_tick_twice():
    node, ctl = abs_node()
    first = node.handle(tick_frame(4))
    again = node.handle(tick_frame(4))
    assert first and not again and len(ctl.calls) == 1


def test_outputs_carry_counters_incrementing_by_one_and_valid_crc():
    node, _ = ema_node()
    sent = run_ticks(node, range(50), buses=("actuator", "brake"))
    by_name: dict[str, list[bytes]] = {}
    for k in range(50):
        for _bus, fid, data in sent[k]:
            by_name.setdefault(DB.by_id[fid].name, []).append(data)
    for name, frames in by_name.items():
        codec = DB[name]
        assert all(codec.crc_ok(d) for d in frames), name
        assert [d[1] & 0xF for d in frames] == [i % 16 for i in range(len(frames))], name
    # what a receiver on the bus makes of them: every frame accepted, nothing rejected
    drive = RxValidator(DB, ("MOTOR_DRIVE", "PLANT"))
    abs_rx = RxValidator(DB, "ABS")
    for k in range(50):
        for bus, fid, data in sent[k]:
            f = Frame(fid, data, len(data), bus)
            assert (drive if DB.by_id[fid].name == "MOTOR_CMD" else abs_rx).accept(f, k) is not None
    assert drive.frames_rejected == abs_rx.frames_rejected == 0


def test_outputs_go_out_at_the_dbc_cycle():
    node, ctl = abs_node()
    sent = run_ticks(node, range(20))
    for k in range(20):
        names = sorted(DB.by_id[fid].name for _, fid, _ in sent[k])
        want = ["ABS_STATUS", "PRESSURE_CMD"] if k % 2 == 0 else []
        assert names == (sorted(want + ["ABS_FRICTION"]) if k % 10 == 0 else want), k     # 10 ms frame
    assert len(ctl.calls) == 10                                # ABS task every 2 base ticks
    node, ctl = ema_node()
    sent = run_ticks(node, range(20), buses=("actuator", "brake"))
    for k in range(20):
        names = sorted(DB.by_id[fid].name for _, fid, _ in sent[k])
        assert names == (["EMA_STATUS", "MOTOR_CMD"] if k % 2 == 0 else ["MOTOR_CMD"]), k
        assert all(bus == DB.by_id[fid].bus for bus, fid, _ in sent[k])
    assert len(ctl.calls) == 20


def test_output_values_are_the_controllers_latest_step():
    node, _ = abs_node()
    sent = run_ticks(node, range(6))
    cmds = [DB["PRESSURE_CMD"].decode(d)["PressureCmd"] for k in range(6) for _, fid, d in sent[k]
            if fid == DB["PRESSURE_CMD"].frame_id]
    assert cmds == [0, 16, 32]


def test_controller_sees_received_values_and_validity():
    node, ctl = abs_node()
    ws = DB["WHEEL_SPEED"]
    node.handle(tick_frame(0))
    first = ctl.calls[0]                                        # before any frame: raw 0, not valid
    assert first["valid"]["WHEEL_SPEED"] is False
    assert first["WHEEL_SPEED"]["Omega1"] == first["WHEEL_SPEED"]["Omega2"] == 0
    node.handle(Frame(ws.frame_id, ws.encode({"Omega1": 640, "Omega2": 641}, 0), 6, "brake"))
    node.handle(tick_frame(1))
    node.handle(tick_frame(2))
    last = ctl.calls[-1]
    assert last["valid"]["WHEEL_SPEED"] is True and last["WHEEL_SPEED"]["Omega1"] == 640
    assert last["valid"]["PILOT_BRAKE"] is False
    assert "SIM_TICK" not in last and "valid" not in last["valid"]
    for k in range(3, 20):                                      # no more wheel speed: goes stale
        node.handle(tick_frame(k))
    assert ctl.calls[-1]["valid"]["WHEEL_SPEED"] is False


def test_bad_input_frames_are_counted_by_the_node():
    node, _ = abs_node()
    ws = DB["WHEEL_SPEED"]
    good = ws.encode({}, 0)
    node.handle(Frame(ws.frame_id, good, 6, "brake"))
    node.handle(Frame(ws.frame_id, good, 6, "brake"))            # repeated counter
    node.handle(Frame(ws.frame_id, good[:4], 4, "brake"))        # wrong DLC
    node.handle(Frame(0x7AB, b"", 0, "brake"))                    # unknown id
    by = node.stats()["rejected_by_reason"]
    assert (by["counter_repeated"], by["dlc"], by["unknown_id"]) == (1, 1, 1)
    assert node.frames_rejected == 3 and node.frames_rx == 4


def test_stop_request_answers_the_tick_and_finishes():
    node, _ = abs_node()
    run_ticks(node, range(4))
    out = node.handle(tick_frame(4, stop=True))
    assert out and node.done and node.stop_requested


def test_realtime_node_ignores_tick_frames_except_stop():
    ctl = Recorder(lambda n: {"PRESSURE_CMD": {}, "ABS_STATUS": {}})
    node = ControllerNode(DB, "abs", "ABS", ctl, 2, lockstep=False)
    assert not node.handle(tick_frame(0)) and ctl.calls == []
    node.handle(tick_frame(1, stop=True))
    assert node.stop_requested and not node.done


def test_frames_after_a_tick_frame_wait_for_the_tick_on_every_bus():
    """Lockstep rule: on each bus, what follows tick frame k answers tick k, so it must not be an input of
    tick k even when the tick frame of the other bus comes later (a race between two bus connections)."""
    node, ctl = ema_node()
    cmd = DB["PRESSURE_CMD"]
    old = Frame(cmd.frame_id, cmd.encode({"PressureCmd": 100}, 0), cmd.length, "brake")
    new = Frame(cmd.frame_id, cmd.encode({"PressureCmd": 999}, 1), cmd.length, "brake")
    node.handle(old)
    assert not node.handle(tick_frame(0, "brake"))       # the actuator bus has not delivered tick 0 yet
    node.handle(new)                                         # the ABS's answer to tick 0, seen early
    assert node.handle(tick_frame(0, "actuator"))            # tick 0 runs now ...
    assert ctl.calls[-1]["PRESSURE_CMD"]["PressureCmd"] == 100   # ... on the frames from before it
    node.handle(tick_frame(1, "brake"))
    node.handle(tick_frame(1, "actuator"))
    assert ctl.calls[-1]["PRESSURE_CMD"]["PressureCmd"] == 999   # the held frame is tick 1's input
    assert node.frames_rejected == 0
