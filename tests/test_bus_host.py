"""The default bus hosted in a node's process (tools.canbus.HostLink, how a lockstep `abs-hil run` runs it): the
clients see the host's frames and each other's in one total order, frames between clients are not held back
beyond HostLink.LAZY_FLUSH_S, a node's acceptance filter drops only other nodes' known frames, and a bus that the
run's nodes do not join fails with one clear message."""
from __future__ import annotations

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
    """Clients through python-can's factory, as the controller nodes open them, while the host relays."""
    waiter = threading.Thread(target=link.wait_for_clients, args=(len(channels), 5.0))
    waiter.start()
    clients = [can.Bus(interface=LOCAL_INTERFACE, channel=ch, socket=path) for ch in channels]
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
    with pytest.raises(BusFailure, match="only 0 of the run's 2 other nodes joined"):
        link.wait_for_clients(2, 0.3)


def test_hosting_on_a_path_in_use_is_a_user_error(host):
    _link, path = host
    with pytest.raises(UserError, match="cannot host the default bus"):
        HostLink(path, ["brake"])


def test_the_acceptance_filter_drops_only_other_nodes_known_frames(host):
    link, path = host
    waiter = threading.Thread(target=link.wait_for_clients, args=(1, 5.0))
    waiter.start()
    node = open_link({"brake": BusSpec(LOCAL_INTERFACE, "brake", None, {"socket": path})})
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
