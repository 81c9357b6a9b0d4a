"""Bus server of the default bus (`abs_hil_local` python-can interface): loopback only, no root.

Clients connect to one Unix stream socket and name the channels they use (one channel = one CAN bus;
a client may use several, as a node on two buses does over one connection). A single-threaded poll loop
relays every frame record to every other client of the record's channel, so all receivers see one total
frame order per channel, as on a real bus. Each run starts its own server on a socket in its own private
directory, so parallel runs never see each other.

Protocol: the client sends ``ABSHIL2 <channel>[,<channel>...] <receive_own 0|1>[ node=<role>[ roster]]\\n``; the
server answers ``OK <id> [<id>...]\\n``, one small integer per channel, the same for every client of that
channel. Then both sides exchange fixed-size records (`RECORD`) whose ``channel`` field is that id. The server
reads only that field; it never looks inside frames. A bench node names its role (``node=abs``); the relay
takes its pid from the socket (SO_PEERCRED), so a hosting plant knows which of the nodes it waits for have
joined. Any other client (a python-can tool: can.logger, a tester, a calibration master) is a listener: it
gets every frame and may send, but no run waits for it. When the bus ends in order (the run is over, the
server is stopped) every client gets one last record on channel `END_CHANNEL` before the socket closes, so a
tool can tell the end of a run from a crash. A node that asks for the ``roster`` (a plant started by hand
against a bus server, which must know when its controllers are there) gets one record on `ROSTER_CHANNEL`
per bench node that joins or leaves (and one per node already there): no other client ever sees one.

A lockstep run started by `abs-hil run` hosts the relay in the plant's own process (`BusRelay` with the
plant's channels; tools.canbus.HostLink): the same socket, protocol and total order for every client (the
controllers, an intruder, a user's sniffer), without a hop through a separate process twice per tick.

This module does not import `can`; the python-can side is `tools.canbus.LocalBus`.
"""
from __future__ import annotations

import os
import select
import signal
import socket
import struct
import sys
import time

# timestamp (f64), arbitration id with flags (u32), dlc (u8), flags (u8), channel id (u16), data (8 bytes)
RECORD = struct.Struct("<dIBBH8s")
CHANNEL_OFFSET = 14                  # byte offset of the channel id in a record (low byte: ids < 256)
HELLO_MAGIC = b"ABSHIL2"
MAX_HELLO = 512
MAX_CHANNELS = 255
END_CHANNEL = 0xFFFF                 # channel id of the one record that says the bus ended in order
END_RECORD = RECORD.pack(0.0, 0, 0, 0, END_CHANNEL, bytes(8))
ROSTER_CHANNEL = 0xFFFE              # a bench node joined (dlc 1) or left (dlc 0): pid in the id field, role in data
MAX_BACKLOG = 16 << 20               # bytes a client may fall behind; beyond, its frames are dropped (an overrun)
_PEERCRED = struct.Struct("3i")      # struct ucred: pid, uid, gid


class _Client:
    __slots__ = ("sock", "channels", "receive_own", "inbuf", "outbuf", "hello_done", "role", "pid", "overruns",
                 "roster")

    def __init__(self, sock: socket.socket | None) -> None:
        self.sock = sock
        self.channels: frozenset[int] = frozenset()
        self.receive_own = False
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.hello_done = False
        self.role: str | None = None          # a bench node's role (its hello's node=); None: a listener
        self.pid: int | None = None           # the peer's pid, from the socket (SO_PEERCRED)
        self.overruns = 0                     # records dropped because the client fell MAX_BACKLOG behind
        self.roster = False                   # it asked for the bench nodes' joins and leaves (ROSTER_CHANNEL)


class BusRelay:
    """The relay itself: the listening socket, its clients, one total frame order per channel.

    Run alone by `serve` (the bus server process), or hosted inside a node's own process (`own` names the
    channels it uses: the lockstep plant, tools.canbus.HostLink), which then takes part without a socket of its
    own: `publish` relays its records to the clients, `step` returns the records the clients sent it."""

    def __init__(self, path: str, own: tuple[str, ...] = ()) -> None:
        self.path = path
        self.listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.listener.bind(path)
        self.listener.listen(64)
        self.listener.setblocking(False)
        self.poller = select.poll()
        self.poller.register(self.listener, select.POLLIN)
        self.clients: dict[int, _Client] = {}
        self.channel_ids: dict[bytes, int] = {}
        self.host: _Client | None = None
        if own:
            self.host = _Client(None)
            self.host.channels = frozenset(_channel_id(self.channel_ids, n.encode()) for n in own)
            self.host.hello_done = True
        self._pending: set[_Client] = set()     # clients with records waiting in their outbuf
        self._targets: list[_Client] = []       # who may receive a client's records: the clients and the host
        self._update_targets()

    def nodes(self) -> list[tuple[str, int | None]]:
        """(role, pid) of the clients that joined as bench nodes (the others are listeners)."""
        return [(c.role, c.pid) for c in self.clients.values() if c.hello_done and c.role is not None]

    @property
    def listeners(self) -> int:
        return sum(1 for c in self.clients.values() if c.hello_done and c.role is None)

    def step(self, timeout_ms: int, flush: bool = True, watch_fd: int | None = None) -> bytes | None:
        """One poll of up to `timeout_ms`: accept, read, relay. Returns the records addressed to the host (b"" if
        none), or None if `watch_fd` became readable or hung up. With flush=False the clients' records wait in
        their buffers until `flush_all` (or the host's next `publish`): one write per client per tick."""
        try:
            events = self.poller.poll(timeout_ms)
        except InterruptedError:
            return b""
        size = RECORD.size
        clients = self.clients
        for fd, ev in events:
            if fd == watch_fd:
                return None
            if fd == self.listener.fileno():
                try:
                    conn, _ = self.listener.accept()
                except (BlockingIOError, InterruptedError):
                    continue
                conn.setblocking(False)
                conn.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
                clients[conn.fileno()] = client = _Client(conn)
                client.pid = _peer_pid(conn)
                self.poller.register(conn, select.POLLIN)
                self._update_targets()
                continue
            client = clients.get(fd)
            if client is None:
                continue
            if ev & select.POLLOUT:
                self._flush(client)
            if not ev & (select.POLLIN | select.POLLHUP | select.POLLERR):
                continue
            try:
                data = client.sock.recv(1 << 16)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                data = b""
            if not data:
                self._drop(fd, client)
                continue
            if client.hello_done and not client.inbuf and len(data) % size == 0:
                chunk = data                   # the usual case: whole records, no copy
            else:
                client.inbuf += data
                if not client.hello_done:
                    if not _read_hello(client, self.channel_ids):
                        if client.sock.fileno() < 0:      # a bad hello: the client was dropped
                            self._drop(fd, client)
                        continue
                    self._joined(client)
                usable = len(client.inbuf) - len(client.inbuf) % size
                if not usable:
                    continue
                chunk = bytes(client.inbuf[:usable])
                del client.inbuf[:usable]
            _relay(client, chunk, self._targets, self._pending)
        host = self.host
        if host is not None:
            self._pending.discard(host)
        if flush:
            self.flush_all()
        if host is None or not host.outbuf:
            return b""
        out = bytes(host.outbuf)
        host.outbuf.clear()
        return out

    @property
    def pending(self) -> bool:
        """Records wait in some client's buffer (step with flush=False)."""
        return bool(self._pending)

    def publish(self, chunk: bytes) -> None:
        """The host's own records: to every client of their channels, now (with what was waiting for them)."""
        _relay(self.host, chunk, self.clients.values(), self._pending)
        self.flush_all()

    def flush_all(self) -> None:
        pending = self._pending
        while pending:
            self._flush(pending.pop())

    def _update_targets(self) -> None:
        self._targets = [*self.clients.values(), *((self.host,) if self.host is not None else ())]

    def _flush(self, client: _Client) -> None:
        if client.sock is None:                   # the host: its records are returned by step
            return
        _flush(client, self.poller)

    def _joined(self, client: _Client) -> None:
        """Roster records for a client past its hello: it, if a node, to the roster clients; the nodes already
        there to it, if it asked."""
        if client.roster:
            for other in self.clients.values():
                if other is not client and other.hello_done and other.role is not None:
                    client.outbuf += _roster_record(other, True)
                    self._pending.add(client)
        if client.role is not None:
            self._tell_roster(client, True)

    def _tell_roster(self, node: _Client, joined: bool) -> None:
        record = _roster_record(node, joined)
        for other in self.clients.values():
            if other.roster and other.hello_done and other is not node:
                other.outbuf += record
                self._pending.add(other)

    def _drop(self, fd: int, client: _Client) -> None:
        if client.hello_done and client.role is not None:
            self._tell_roster(client, False)
        try:
            self.poller.unregister(fd)
        except (KeyError, ValueError):
            pass
        if client.sock.fileno() >= 0:
            client.sock.close()
        self._pending.discard(client)
        del self.clients[fd]
        self._update_targets()

    def close(self, end: bool = True, wait_s: float = 0.5) -> None:
        """Close the bus. With `end` (an orderly end: the run is over, the server was told to stop) each client
        first gets what is still queued for it and the END record, within `wait_s` in all; a client that does
        not read that long just sees the socket close."""
        deadline = time.monotonic() + wait_s
        for client in self.clients.values():
            if end and client.hello_done:
                _send_last(client, deadline)
            client.sock.close()
        self.clients.clear()
        self._update_targets()
        self.listener.close()
        try:
            os.unlink(self.path)
        except OSError:
            pass


def serve(path: str, ready_fd: int | None = None, on_ready=None, parent_fd: int | None = None,
          ready_note: bytes = b"") -> None:
    """Serve until SIGTERM/SIGINT (or, with `parent_fd`, until that pipe's other end closes: the launcher
    died). Writes b'ready <note>\\n' to ready_fd (and calls on_ready) once listening."""
    relay = BusRelay(path)
    stop = False

    def _stop(_signum, _frame):
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    if ready_fd is not None:
        os.write(ready_fd, b"ready " + ready_note + b"\n")
        os.close(ready_fd)
    if on_ready is not None:
        on_ready()
    if parent_fd is not None:
        relay.poller.register(parent_fd, select.POLLIN | select.POLLHUP)
    try:
        while not stop:
            if relay.step(200, watch_fd=parent_fd) is None:
                break
    finally:
        relay.close()


def _relay(sender: _Client, chunk: bytes, clients, touched: set) -> None:
    """Append the chunk's records to every other client of their channels (whole chunk where it can)."""
    used = set(chunk[CHANNEL_OFFSET::RECORD.size])
    size = RECORD.size
    parts = None
    for other in clients:
        if not other.hello_done or (other is sender and not other.receive_own):
            continue
        mine = used & other.channels
        if not mine:
            continue
        if len(other.outbuf) > MAX_BACKLOG:     # a client that stopped reading: its frames are lost, the bus goes on
            other.overruns += len(chunk) // size
            continue
        if len(mine) == len(used):
            other.outbuf += chunk
        else:
            if parts is None:
                parts = {}
                for i in range(0, len(chunk), size):
                    parts.setdefault(chunk[i + CHANNEL_OFFSET], []).append(chunk[i:i + size])
            if len(mine) == 1:
                other.outbuf += b"".join(parts[next(iter(mine))])
            else:     # keep the chunk's order across the client's channels
                other.outbuf += b"".join(chunk[i:i + size] for i in range(0, len(chunk), size)
                                         if chunk[i + CHANNEL_OFFSET] in mine)
        touched.add(other)


def _roster_record(node: _Client, joined: bool) -> bytes:
    return RECORD.pack(0.0, node.pid or 0, 1 if joined else 0, 0, ROSTER_CHANNEL,
                       node.role.encode("ascii", "replace")[:8].ljust(8, b"\0"))


def roster_role(data: bytes) -> str:
    """The role a roster record names (its first 8 characters)."""
    return bytes(data).rstrip(b"\0").decode("ascii", "replace")


def _read_hello(client: _Client, channel_ids: dict[bytes, int]) -> bool:
    end = client.inbuf.find(b"\n")
    if end < 0:
        if len(client.inbuf) > MAX_HELLO:
            client.sock.close()               # not one of ours: drop it
        return False
    parts = bytes(client.inbuf[:end]).split()
    del client.inbuf[: end + 1]
    role = None
    roster = len(parts) == 5 and parts[4] == b"roster"
    if roster:
        parts.pop()
    if len(parts) == 4 and parts[3].startswith(b"node=") and len(parts[3]) > 5:
        role = parts.pop()[5:].decode("ascii", "replace")
    names = parts[1].split(b",") if len(parts) == 3 else []
    if len(parts) != 3 or parts[0] != HELLO_MAGIC or not all(names) or parts[2] not in (b"0", b"1"):
        client.sock.close()
        return False
    if len(set(names) - channel_ids.keys()) + len(channel_ids) > MAX_CHANNELS:
        client.sock.close()
        return False
    ids = [_channel_id(channel_ids, name) for name in names]
    client.channels = frozenset(ids)
    client.receive_own = parts[2] == b"1"
    client.role = role
    client.roster = roster and role is not None
    client.hello_done = True
    try:
        client.sock.sendall(b"OK " + b" ".join(b"%d" % i for i in ids) + b"\n")
    except OSError:
        client.sock.close()
        return False
    return True


def _channel_id(channel_ids: dict[bytes, int], name: bytes) -> int:
    if name not in channel_ids:
        channel_ids[name] = len(channel_ids)
    return channel_ids[name]


def _peer_pid(conn: socket.socket) -> int | None:
    """The connecting process's pid, as the kernel knows it (Linux SO_PEERCRED), or None elsewhere."""
    try:
        return _PEERCRED.unpack(conn.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, _PEERCRED.size))[0]
    except (AttributeError, OSError):
        return None


def _send_last(client: _Client, deadline: float) -> None:
    """What is still queued for a client, then END_RECORD, blocking until `deadline` at the latest."""
    data = bytes(client.outbuf) + END_RECORD
    client.outbuf.clear()
    sock = client.sock
    try:
        while data:
            left = deadline - time.monotonic()
            if left <= 0:
                return
            sock.settimeout(left)
            sent = sock.send(data)
            data = data[sent:]
    except OSError:                    # gone already, or not reading: it sees the socket close
        return


def _flush(client: _Client, poller: select.poll) -> None:
    try:
        sent = client.sock.send(client.outbuf)
    except (BlockingIOError, InterruptedError):
        sent = 0
    except OSError:
        client.outbuf.clear()
        return
    del client.outbuf[:sent]
    # A slow reader gets its backlog later instead of blocking the whole bus.
    try:
        poller.modify(client.sock, select.POLLIN | (select.POLLOUT if client.outbuf else 0))
    except (OSError, ValueError):
        pass


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv:
        print("usage: python -m tools.busserver SOCKET_PATH [READY_FD [PARENT_FD|-]] [--realtime] [--remove-dir]",
              file=sys.stderr)
        return 2
    from tools.lifecycle import die_with_parent

    die_with_parent()                 # ends with its launcher, however that died
    remove_dir = "--remove-dir" in argv
    argv = [a for a in argv if a != "--remove-dir"]
    ready_fd = int(argv[1]) if len(argv) > 1 else None
    parent_fd = int(argv[2]) if len(argv) > 2 and argv[2] != "-" else None
    note = b""
    if "--realtime" in argv:
        import json

        from tools.nodes import rt

        note = json.dumps(rt.configure("server")).encode()
    try:
        serve(argv[0], ready_fd, parent_fd=parent_fd, ready_note=note)
    finally:
        if remove_dir:                # the launcher's private folder of the socket (empty once it is unlinked)
            try:
                os.rmdir(os.path.dirname(os.path.abspath(argv[0])))
            except OSError:
                pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
