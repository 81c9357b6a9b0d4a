"""Bus server of the default bus (`abs_hil_local` python-can interface): loopback only, no root.

Clients connect to one Unix stream socket and name the channels they use (one channel = one CAN bus;
a client may use several, as a node on two buses does over one connection). A single-threaded poll loop
relays every frame record to every other client of the record's channel, so all receivers see one total
frame order per channel, as on a real bus. Each run starts its own server on a socket in its own private
directory, so parallel runs never see each other.

Protocol: the client sends ``ABSHIL2 <channel>[,<channel>...] <receive_own 0|1>\\n``; the server answers
``OK <id> [<id>...]\\n``, one small integer per channel, the same for every client of that channel. Then
both sides exchange fixed-size records (`RECORD`) whose ``channel`` field is that id. The server reads only
that field; it never looks inside frames.

This module does not import `can`; the python-can side is `tools.canbus.LocalBus`.
"""
from __future__ import annotations

import os
import select
import signal
import socket
import struct
import sys

# timestamp (f64), arbitration id with flags (u32), dlc (u8), flags (u8), channel id (u16), data (8 bytes)
RECORD = struct.Struct("<dIBBH8s")
CHANNEL_OFFSET = 14                  # byte offset of the channel id in a record (low byte: ids < 256)
HELLO_MAGIC = b"ABSHIL2"
MAX_HELLO = 512
MAX_CHANNELS = 255


class _Client:
    __slots__ = ("sock", "channels", "receive_own", "inbuf", "outbuf", "hello_done")

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.channels: frozenset[int] = frozenset()
        self.receive_own = False
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.hello_done = False


def serve(path: str, ready_fd: int | None = None, on_ready=None, parent_fd: int | None = None,
          ready_note: bytes = b"") -> None:
    """Serve until SIGTERM/SIGINT (or, with `parent_fd`, until that pipe's other end closes: the launcher
    died). Writes b'ready <note>\\n' to ready_fd (and calls on_ready) once listening."""
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(path)
    listener.listen(64)
    listener.setblocking(False)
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

    poller = select.poll()
    poller.register(listener, select.POLLIN)
    if parent_fd is not None:
        poller.register(parent_fd, select.POLLIN | select.POLLHUP)
    clients: dict[int, _Client] = {}
    channel_ids: dict[bytes, int] = {}
    size = RECORD.size
    listen_fd = listener.fileno()
    try:
        while not stop:
            try:
                events = poller.poll(200)
            except InterruptedError:
                continue
            touched: list[_Client] = []
            for fd, ev in events:
                if fd == listen_fd:
                    conn, _ = listener.accept()
                    conn.setblocking(False)
                    conn.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
                    clients[conn.fileno()] = _Client(conn)
                    poller.register(conn, select.POLLIN)
                    continue
                if fd == parent_fd:
                    stop = True
                    break
                client = clients.get(fd)
                if client is None:
                    continue
                if ev & select.POLLOUT:
                    _flush(client, poller)
                if not ev & (select.POLLIN | select.POLLHUP | select.POLLERR):
                    continue
                try:
                    data = client.sock.recv(1 << 16)
                except (BlockingIOError, InterruptedError):
                    continue
                except OSError:
                    data = b""
                if not data:
                    poller.unregister(fd)
                    client.sock.close()
                    del clients[fd]
                    continue
                if client.hello_done and not client.inbuf and len(data) % size == 0:
                    chunk = data                   # the usual case: whole records, no copy
                else:
                    client.inbuf += data
                    if not client.hello_done and not _read_hello(client, channel_ids):
                        if client.sock.fileno() < 0:      # a bad hello: the client was dropped
                            poller.unregister(fd)
                            del clients[fd]
                        continue
                    usable = len(client.inbuf) - len(client.inbuf) % size
                    if not usable:
                        continue
                    chunk = bytes(client.inbuf[:usable])
                    del client.inbuf[:usable]
                _relay(client, chunk, clients.values(), touched)
            for other in touched:
                if other.outbuf:
                    _flush(other, poller)
    finally:
        for client in clients.values():
            client.sock.close()
        listener.close()
        try:
            os.unlink(path)
        except OSError:
            pass


def _relay(sender: _Client, chunk: bytes, clients, touched: list) -> None:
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
        touched.append(other)


def _read_hello(client: _Client, channel_ids: dict[bytes, int]) -> bool:
    end = client.inbuf.find(b"\n")
    if end < 0:
        if len(client.inbuf) > MAX_HELLO:
            client.sock.close()               # not one of ours: drop it
        return False
    parts = bytes(client.inbuf[:end]).split()
    del client.inbuf[: end + 1]
    names = parts[1].split(b",") if len(parts) == 3 else []
    if len(parts) != 3 or parts[0] != HELLO_MAGIC or not all(names) or parts[2] not in (b"0", b"1"):
        client.sock.close()
        return False
    ids = []
    for name in names:
        if name not in channel_ids:
            if len(channel_ids) >= MAX_CHANNELS:
                client.sock.close()
                return False
            channel_ids[name] = len(channel_ids)
        ids.append(channel_ids[name])
    client.channels = frozenset(ids)
    client.receive_own = parts[2] == b"1"
    client.hello_done = True
    try:
        client.sock.sendall(b"OK " + b" ".join(b"%d" % i for i in ids) + b"\n")
    except OSError:
        client.sock.close()
        return False
    return True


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
