"""The default bus hosted in a node's process (tools.canbus.HostLink, how a lockstep `abs-hil run` runs it): the
clients see the host's frames and each other's in one total order, frames between clients are not held back
beyond HostLink.LAZY_FLUSH_S, a node's acceptance filter drops only other nodes' known frames, and a bus that the
run's nodes do not join fails with one clear message."""
from __future__ import annotations

import os
import threading
import time

import can
import pytest

from tools.canbus import LOCAL_INTERFACE, BusFailure, BusSpec, HostLink, open_link
from tools.errors import UserError


@pytest.fixture
def host(tmp_path):
    link = HostLink(str(tmp_path / "bus.sock"), ["brake", "actuator"])
    yield link, str(tmp_path / "bus.sock")
    link.close()


def join(link: HostLink, path: str, channels: list[str]) -> list[can.BusABC]:
    """Clients through python-can's factory, as the controller nodes open them (each naming its role), while
    the host relays."""
    roles = {f"node{i}": None for i in range(len(channels))}
    waiter = threading.Thread(target=link.wait_for_nodes, args=(roles, 5.0))
    waiter.start()
    clients = [can.Bus(interface=LOCAL_INTERFACE, channel=ch, socket=path, node=role)
               for ch, role in zip(channels, roles)]
    waiter.join()
    return clients


def received(bus: can.BusABC, wait: float = 0.5) -> list[tuple[int, bytes]]:
    got = []
    while (msg := bus.recv(wait)) is not None:
        got.append((msg.arbitration_id, bytes(msg.data)))
        wait = 0.1
    return got


def host_recv(link: HostLink, expect: int, timeout: float = 2.0) -> list:
    got = []
    deadline = time.monotonic() + timeout
    while len(got) < expect and time.monotonic() < deadline:
        got.extend(link.recv(0.05))
    return got


def test_clients_see_the_host_and_each_other_in_one_order(host):
    link, path = host
    a, b = join(link, path, ["brake", "brake"])
    try:
        link.send([("brake", 0x10, b"\x00")])
        a.send(can.Message(arbitration_id=0xA0, data=b"\x01", is_extended_id=False))
        got = host_recv(link, 1)
        assert [(f.arbitration_id, f.data, f.bus) for f in got] == [(0xA0, b"\x01", "brake")]
        link.send([("brake", 0x11, b"\x02"), ("actuator", 0x60, b"\x03")])   # b is not on actuator
        assert received(b) == [(0x10, b"\x00"), (0xA0, b"\x01"), (0x11, b"\x02")]
        assert received(a) == [(0x10, b"\x00"), (0x11, b"\x02")], "a client got its own frame back"
    finally:
        for c in (a, b):
            c.shutdown()


def test_frames_between_clients_are_not_held_back(host):
    link, path = host
    a, b = join(link, path, ["brake", "brake"])
    try:
        a.send(can.Message(arbitration_id=0xA0, data=b"\x01", is_extended_id=False))
        assert host_recv(link, 1), "the host did not get the frame"
        link.recv(5 * HostLink.LAZY_FLUSH_S)        # the host waits for more, but sends nothing itself
        assert received(b, 0.2) == [(0xA0, b"\x01")]
    finally:
        for c in (a, b):
            c.shutdown()


def test_a_bus_the_nodes_do_not_join_fails_clearly(host):
    link, _path = host
    with pytest.raises(BusFailure, match=r"only 0 of the run's 2 other nodes joined .*\(missing: abs, ema\)"):
        link.wait_for_nodes({"abs": None, "ema": None}, 0.3)


def test_hosting_on_a_path_in_use_is_a_user_error(host):
    _link, path = host
    with pytest.raises(UserError, match="cannot host the default bus"):
        HostLink(path, ["brake"])


def test_the_acceptance_filter_drops_only_other_nodes_known_frames(host):
    link, path = host
    waiter = threading.Thread(target=link.wait_for_nodes, args=({"abs": None}, 5.0))
    waiter.start()
    node = open_link({"brake": BusSpec(LOCAL_INTERFACE, "brake", None, {"socket": path})}, node="abs")
    waiter.join()
    try:
        node.set_acceptance_filter(frozenset({0x100, 0x110}))      # known, but another node's
        link.send([("brake", 0x100, b"\x01"), ("brake", 0x0A0, b"\x02"), ("brake", 0x110, b"\x03"),
                   ("brake", 0x100 | 0x80000000, b"\x04"),           # extended id 0x100: not the known frame
                   ("brake", 0x100 | 0x20000000, b"")])              # an error frame
        got = []
        deadline = time.monotonic() + 2.0
        while len(got) < 3 and time.monotonic() < deadline:
            got.extend(node.recv(0.1))
        assert [(f.arbitration_id, f.is_extended, f.is_error) for f in got] == [
            (0x0A0, False, False), (0x100, True, False), (0x100, False, True)]
        assert (node.frames_rx, node.filtered) == (5, 2), "every frame counts as received, the dropped ones too"
    finally:
        node.close()


def connect(link: HostLink, path: str, **kwargs) -> can.BusABC:
    """One client through python-can's factory, the host relaying (answering its hello) meanwhile."""
    done = threading.Event()

    def pump():
        while not done.is_set():
            link._relay.step(20)

    pumper = threading.Thread(target=pump)
    pumper.start()
    try:
        return can.Bus(interface=LOCAL_INTERFACE, channel="brake", socket=path, **kwargs)
    finally:
        done.set()
        pumper.join()


def test_only_the_launched_nodes_count_toward_the_start(host):
    """A listener (no role), a node of another role and a node with the right role but another pid than the one
    the launcher started do not let time start; the launched node does."""
    import os

    link, path = host
    clients = [connect(link, path), connect(link, path, node="ema")]       # a listener and another node
    try:
        with pytest.raises(BusFailure, match=r"only 0 of the run's 1 other nodes .*missing: abs"):
            link.wait_for_nodes({"abs": None}, 0.3)
        clients.append(connect(link, path, node="abs"))                      # this process: its pid
        with pytest.raises(BusFailure, match=r"missing: abs"):
            link.wait_for_nodes({"abs": os.getpid() + 1}, 0.3)              # the launcher started another
        link.wait_for_nodes({"abs": os.getpid(), "ema": None}, 2.0)
        assert link._relay.listeners == 1
        assert sorted(r for r, _ in link._relay.nodes()) == ["abs", "ema"]
    finally:
        for c in clients:
            c.shutdown()


def test_a_listener_that_stops_reading_does_not_stop_the_bus(host, monkeypatch):
    """Past MAX_BACKLOG behind (after the kernel's socket buffers are full), a client's frames are dropped (an
    overrun, counted) and the others go on."""
    from tools import busserver

    monkeypatch.setattr(busserver, "MAX_BACKLOG", 64 * busserver.RECORD.size)
    link, path = host
    stalled = connect(link, path)
    waiter = threading.Thread(target=link.wait_for_nodes, args=({"abs": None}, 5.0))
    waiter.start()
    reader = open_link({"brake": BusSpec(LOCAL_INTERFACE, "brake", None, {"socket": path})}, node="abs")
    waiter.join()
    try:
        batches, per_batch = 200, 1000          # 4.8 MB: more than both kernel buffers of the stalled client
        got = 0
        for k in range(batches):
            link.send([("brake", 0x10, k.to_bytes(2, "little"))] * per_batch)
            while len(frames := reader.recv(0.01)):
                got += len(frames)
        deadline = time.monotonic() + 5.0
        while got < batches * per_batch and time.monotonic() < deadline:
            got += len(reader.recv(0.1))
        assert got == batches * per_batch, "the reading client lost frames"
        client = next(c for c in link._relay.clients.values() if c.role is None)
        assert client.overruns > 0, "the stalled client's backlog was never cut"
        assert len(client.outbuf) <= 64 * busserver.RECORD.size + per_batch * busserver.RECORD.size
    finally:
        stalled.shutdown()
        reader.close()


def test_a_plant_on_a_bus_server_knows_its_nodes_and_listeners_see_only_frames(bus_server):
    """The roster a hand-started plant asks for: joins and leaves of the bench nodes, the ones already there
    included; a listener (can.logger's way) never receives a roster record, and a frame sent while the plant
    waits reaches its first recv."""
    spec = {"brake": BusSpec(LOCAL_INTERFACE, "brake", None, {"socket": bus_server.path})}
    early = can.Bus(interface=LOCAL_INTERFACE, channel="brake", socket=bus_server.path, node="ema")
    plant = open_link(spec, node="plant", roster=True)
    listener = can.Bus(interface=LOCAL_INTERFACE, channel="brake", socket=bus_server.path)
    try:
        assert plant.wait_for_nodes({"ema": None, "abs": None}, 0.3) == ["abs"]
        late = can.Bus(interface=LOCAL_INTERFACE, channel="brake", socket=bus_server.path, node="abs")
        assert plant.wait_for_nodes({"ema": None, "abs": None}, 5.0) == []
        late.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
        late.shutdown()
        deadline = time.monotonic() + 5.0
        got = []
        while ("abs", os.getpid()) in plant._bus.nodes and time.monotonic() < deadline:
            got += plant.recv(0.05)
        assert plant.wait_for_nodes({"abs": None}, 0.2) == ["abs"], "a node that left still counts"
        got += plant.recv(0.0)
        assert [(f.arbitration_id, f.data) for f in got] == [(0x123, b"\x01")]    # once, before the node left
        assert received(listener) == [(0x123, b"\x01")]          # the frame, and no roster record
    finally:
        for bus in (early, listener):
            bus.shutdown()
        plant.close()
