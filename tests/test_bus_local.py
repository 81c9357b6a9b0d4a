"""The default bus (LocalBus python-can interface + tools.busserver relay): one total frame order per
channel, isolation between channels and between servers, receive_own_messages, clear failures."""
from __future__ import annotations

import os
import signal
import socket
import threading
import time

import can
import pytest

from tools.canbus import LOCAL_INTERFACE, BusFailure, BusSpec, LocalBus, open_port
from tools.errors import UserError
from tools.launcher import BusServer

N_PER_SENDER = 300


def connect(server, channel="brake", **kw) -> can.BusABC:
    # through python-can's own factory and the package's entry point, as a user would
    return can.Bus(interface=LOCAL_INTERFACE, channel=channel, socket=server.path, **kw)


def drain(bus, expect: int, timeout: float = 5.0) -> list[can.Message]:
    got = []
    deadline = time.monotonic() + timeout
    while len(got) < expect and time.monotonic() < deadline:
        msg = bus.recv(0.2)
        if msg is not None:
            got.append(msg)
    return got


def quiet(bus, wait: float = 0.3) -> bool:
    return bus.recv(wait) is None


@pytest.fixture
def buses():
    opened = []

    def make(*args, **kw):
        bus = connect(*args, **kw)
        opened.append(bus)
        return bus

    yield make
    for bus in opened:
        bus.shutdown()


def settle():
    time.sleep(0.15)     # let the server read every client's hello before traffic starts


def test_two_senders_two_receivers_see_one_total_order(bus_server, buses):
    s1, s2, r1, r2 = (buses(bus_server) for _ in range(4))
    settle()

    def send(bus, tag):
        for i in range(N_PER_SENDER):
            bus.send(can.Message(arbitration_id=0x100 + tag, data=bytes([tag]) + i.to_bytes(2, "little"),
                                 is_extended_id=False))
            if i % 50 == 0:
                time.sleep(0.001)     # give the other sender a chance to interleave

    threads = [threading.Thread(target=send, args=(s, tag)) for tag, s in ((1, s1), (2, s2))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    seen1 = [(m.arbitration_id, bytes(m.data)) for m in drain(r1, 2 * N_PER_SENDER)]
    seen2 = [(m.arbitration_id, bytes(m.data)) for m in drain(r2, 2 * N_PER_SENDER)]
    assert len(seen1) == 2 * N_PER_SENDER, "frames lost"
    assert seen1 == seen2, "the two receivers saw different interleavings"
    for tag in (1, 2):                          # each sender's own frames stay in send order
        mine = [int.from_bytes(d[1:], "little") for fid, d in seen1 if d[0] == tag]
        assert mine == list(range(N_PER_SENDER))
    # a sender hears the other sender's frames (not its own), in the same relative order
    heard_by_s1 = [(m.arbitration_id, bytes(m.data)) for m in drain(s1, N_PER_SENDER)]
    assert heard_by_s1 == [f for f in seen1 if f[1][0] == 2]


def test_channels_are_isolated(bus_server, buses):
    brake_tx, brake_rx, act_rx = buses(bus_server, "brake"), buses(bus_server, "brake"), buses(bus_server, "actuator")
    settle()
    brake_tx.send(can.Message(arbitration_id=0x10, data=b"\x01\x00\x00\x00\x00", is_extended_id=False))
    got = drain(brake_rx, 1)
    assert [m.arbitration_id for m in got] == [0x10]
    assert got[0].channel == "brake"
    assert quiet(act_rx)


def test_two_servers_are_two_isolated_buses(bus_server, buses):
    other = BusServer()
    try:
        assert other.path != bus_server.path
        tx, rx_same, rx_other = buses(bus_server), buses(bus_server), buses(other)
        settle()
        tx.send(can.Message(arbitration_id=0x42, data=b"\x07", is_extended_id=False))
        assert len(drain(rx_same, 1)) == 1
        assert quiet(rx_other)
    finally:
        other.stop()
    assert not os.path.exists(other.path), "a stopped server leaves its socket behind"


def test_receive_own_messages(bus_server, buses):
    own, plain, peer = buses(bus_server, receive_own_messages=True), buses(bus_server), buses(bus_server)
    settle()
    own.send(can.Message(arbitration_id=0x11, data=b"\xAA", is_extended_id=False))
    plain.send(can.Message(arbitration_id=0x12, data=b"\xBB", is_extended_id=False))
    assert sorted(m.arbitration_id for m in drain(own, 2)) == [0x11, 0x12]
    assert [m.arbitration_id for m in drain(plain, 2, timeout=0.5)] == [0x11]
    assert sorted(m.arbitration_id for m in drain(peer, 2)) == [0x11, 0x12]


def test_frame_fields_survive_the_relay(bus_server, buses):
    tx, rx = buses(bus_server), buses(bus_server)
    settle()
    sent = [
        can.Message(arbitration_id=0x7FF, data=bytes(range(8)), is_extended_id=False, timestamp=12.5),
        can.Message(arbitration_id=0x1ABCDEF0, data=b"\x01\x02", is_extended_id=True),
        can.Message(arbitration_id=0x123, dlc=4, is_remote_frame=True, is_extended_id=False),
        can.Message(arbitration_id=0x004, data=bytes(8), is_error_frame=True, is_extended_id=False),
        can.Message(arbitration_id=0x000, data=b"", is_extended_id=False),
    ]
    for m in sent:
        tx.send(m)
    got = drain(rx, len(sent))
    assert len(got) == len(sent)
    for s, g in zip(sent, got):
        assert (g.arbitration_id, g.is_extended_id, g.is_remote_frame, g.is_error_frame, g.dlc) == \
               (s.arbitration_id, s.is_extended_id, s.is_remote_frame, s.is_error_frame, s.dlc)
        if not s.is_remote_frame:
            assert bytes(g.data) == bytes(s.data)
    assert got[0].timestamp == 12.5


def test_bus_port_counts_and_converts_frames(bus_server):
    spec = BusSpec(LOCAL_INTERFACE, "brake", kwargs={"socket": bus_server.path})
    a, b = open_port(spec, "brake"), open_port(spec, "brake")
    try:
        settle()
        a.send_many([(0x100, b"\x01" * 6), (0x110, b"\x02" * 4)])
        a.send(0x120, b"\x03" * 4)
        frames = [b.recv(2.0) for _ in range(3)]
        assert [f.arbitration_id for f in frames] == [0x100, 0x110, 0x120]
        assert all(f.bus == "brake" and not f.is_extended for f in frames)
        assert (a.frames_tx, b.frames_rx) == (3, 3)
        assert b.recv(0.1) is None and b.frames_rx == 3
    finally:
        a.close()
        b.close()


def test_server_going_away_is_a_bus_failure_not_a_hang():
    server = BusServer()
    port = open_port(BusSpec(LOCAL_INTERFACE, "brake", kwargs={"socket": server.path}), "brake")
    try:
        settle()
        server.stop()
        started = time.monotonic()
        with pytest.raises(BusFailure, match="is over; the bus is closed"):     # stopped in order: the END record
            port.recv(5.0)
        assert time.monotonic() - started < 2.0
    finally:
        port.close()


def test_server_crash_with_unread_frames_is_a_bus_failure():
    server = BusServer()
    port = open_port(BusSpec(LOCAL_INTERFACE, "brake", kwargs={"socket": server.path}), "brake")
    try:
        settle()
        os.kill(server.proc.pid, signal.SIGSTOP)      # the server cannot read what we send next ...
        port.send(0x10, bytes(5))
        os.kill(server.proc.pid, signal.SIGKILL)      # ... and dies with it unread
        server.proc.wait()
        with pytest.raises(BusFailure):
            port.recv(2.0)
    finally:
        server.stop()
        port.close()


def test_missing_socket_is_a_clear_init_error(tmp_path):
    missing = tmp_path / "nobody.sock"
    with pytest.raises(can.CanInitializationError) as info:
        LocalBus("brake", socket=str(missing))
    text = str(info.value)
    assert str(missing) in text and f"abs-hil bus-server {missing}" in text and "abs-hil run" in text


def test_missing_socket_via_open_port_is_one_line_user_error(tmp_path):
    missing = tmp_path / "nobody.sock"
    with pytest.raises(UserError) as info:
        open_port(BusSpec(LOCAL_INTERFACE, "brake", kwargs={"socket": str(missing)}), "brake")
    text = str(info.value)
    assert "\n" not in text and "bus-server" in text and str(missing) in text


def test_no_socket_given_names_both_ways_to_give_it(monkeypatch):
    monkeypatch.delenv("ABS_HIL_BUS_SOCKET", raising=False)
    with pytest.raises(can.CanInitializationError, match="ABS_HIL_BUS_SOCKET"):
        can.Bus(interface=LOCAL_INTERFACE, channel="brake")


def test_socket_from_environment(bus_server, monkeypatch):
    monkeypatch.setenv("ABS_HIL_BUS_SOCKET", bus_server.path)
    a, b = can.Bus(interface=LOCAL_INTERFACE, channel="brake"), connect(bus_server)
    try:
        settle()
        a.send(can.Message(arbitration_id=1, data=b"", is_extended_id=False))
        assert len(drain(b, 1)) == 1
    finally:
        a.shutdown()
        b.shutdown()


def _cpu_seconds(pid: int) -> float:
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def test_garbage_client_does_not_make_the_server_spin(bus_server, buses):
    tx, rx = buses(bus_server), buses(bus_server)
    bad = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    bad.connect(bus_server.path)
    bad.sendall(b"NOT-A-BUS-CLIENT x y\n")
    time.sleep(0.2)
    try:
        before = _cpu_seconds(bus_server.proc.pid)
        time.sleep(1.0)
        spent = _cpu_seconds(bus_server.proc.pid) - before
        tx.send(can.Message(arbitration_id=5, data=b"\x01", is_extended_id=False))
        assert len(drain(rx, 1)) == 1             # the bus still works for the good clients
        assert spent < 0.05, f"idle server burnt {spent:.2f} s CPU in 1 s"
    finally:
        bad.close()


def test_garbage_client_does_not_break_the_bus(bus_server, buses):
    tx, rx = buses(bus_server), buses(bus_server)
    bad = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    bad.connect(bus_server.path)
    bad.sendall(b"GET / HTTP/1.0\r\n\r\n" + bytes(100))
    try:
        settle()
        tx.send(can.Message(arbitration_id=5, data=b"\x01", is_extended_id=False))
        assert [m.arbitration_id for m in drain(rx, 1)] == [5]
    finally:
        bad.close()
