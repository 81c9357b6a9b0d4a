"""The one module of ours that imports `can`: buses, the default-bus backend, log writers and readers.

Everything else in the project sees `tools.frames.Frame` tuples, never `can.Message`.

- `open_port(spec, name)`: any python-can interface through `can.Bus(...)` (``-i/-c/-b``,
  python-can's config file and environment), wrapped as a `BusPort`.
- `open_link(specs)`: all buses of one node as one `Link` (frames of every bus in, batches out). On the
  default bus that is one connection for all the node's channels with records in and out in batches (no
  `can.Message` on the hot path); elsewhere one python-can bus per channel.
- `LocalBus`: the default bus, a python-can interface (entry point ``abs_hil_local``) that talks
  to `tools.busserver` over a Unix socket: loopback only, no root, one total frame order per channel.
- `open_log` / `read_log`: candump ``.log`` (tools.buslog, byte for byte python-can's writer), ``.asc`` and
  ``.blf`` through python-can's writers; any python-can readable log.
"""
from __future__ import annotations

import abc
import errno
import logging
import math
import os
import re
import select
import socket as _socket
import struct
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import can

from tools.busserver import CHANNEL_OFFSET, END_CHANNEL, HELLO_MAGIC, RECORD, ROSTER_CHANNEL, BusRelay, roster_role
from tools.errors import UserError
from tools.frames import BUSES, Frame

LOCAL_INTERFACE = "abs_hil_local"
_EXT_FLAG = 0x80000000
_RTR_FLAG = 0x40000000
_ERR_FLAG = 0x20000000
_ID_MASK = 0x1FFFFFFF
_new_frame = tuple.__new__


class BusEnded(SystemExit):
    """The run on this default bus is over (the relay closed it in order). Raised by `LocalBus.recv`/`send`
    in the main thread with on_end="exit" (the default): a python-can tool (can.logger, can.viewer, can.player)
    then leaves its loop, its `finally` closing bus and log, and exits 0 without a traceback. A script that wants
    to go on catches it. In another thread (a Notifier's reader) a plain SystemExit(0) ends the thread silently
    (threading's excepthook passes over exactly SystemExit, not its subclasses)."""

    def __init__(self, info: str) -> None:
        super().__init__(0)
        self.info = info

    def __str__(self) -> str:
        return self.info


class BusEndedError(can.CanOperationError):
    """The same end of the run with on_end="error": a CAN error like any other (the bench's own nodes)."""


class LocalBus(can.BusABC):
    """python-can backend of the default bus: frames relayed by `tools.busserver` (Unix socket).

    Options: ``channel`` (bus name, e.g. ``brake``; several as a list or ``brake,actuator``: one connection,
    each received message's ``channel`` names its bus, `send` uses ``msg.channel``), ``socket`` (server path;
    default from the ``ABS_HIL_BUS_SOCKET`` environment variable), ``receive_own_messages``, ``on_end``
    (what `recv`/`send` do once the run has ended: "exit", the default, raises `BusEnded`; "error" raises
    `BusEndedError`), ``node`` (the bench's own nodes name their role; a client without one is a listener,
    which no run waits for), ``roster`` (with ``node``: keep the list of the bench nodes on the bus, `nodes`).
    """

    def __init__(self, channel="brake", socket: str | None = None,
                 receive_own_messages: bool = False, on_end: str = "exit", node: str | None = None,
                 roster: bool = False, **kwargs) -> None:
        if on_end not in ("exit", "error"):
            raise can.CanInitializationError(f"abs_hil_local: on_end={on_end!r}: give exit or error")
        if node is not None and not re.fullmatch(r"[a-z][a-z0-9_-]{0,31}", str(node)):
            raise can.CanInitializationError(f"abs_hil_local: bad node name {node!r}")
        path = socket or os.environ.get("ABS_HIL_BUS_SOCKET")
        if not path:
            raise can.CanInitializationError(
                "the abs_hil_local interface needs the bus server's socket: pass socket=PATH "
                "(--bus-kwargs socket=PATH) or set ABS_HIL_BUS_SOCKET")
        names = [str(c).strip() for c in (channel if isinstance(channel, (list, tuple)) else str(channel).split(","))]
        if not names or not all(names) or any(" " in n for n in names):
            raise can.CanInitializationError(f"abs_hil_local: bad channel {channel!r}: give a name such as brake")
        sock = _socket.socket(_socket.AF_UNIX, _socket.SOCK_STREAM)
        try:
            _connect(sock, path, float(kwargs.pop("connect_timeout", CONNECT_WAIT_S)))
            sock.setsockopt(_socket.SOL_SOCKET, _socket.SO_RCVBUF, 1 << 20)
            sock.sendall(b"%s %s %d%s%s\n" % (HELLO_MAGIC, ",".join(names).encode(), 1 if receive_own_messages else 0,
                                              b" node=%s" % str(node).encode() if node else b"",
                                              b" roster" if node and roster else b""))
            reply = _read_line(sock, 10.0)
        except OSError as exc:
            sock.close()
            raise can.CanInitializationError(
                f"no abs-hil bus server at {path} ({exc.strerror}): start one with "
                f"`abs-hil bus-server {path}` or let `abs-hil run` start it") from exc
        parts = reply.split()
        if len(parts) != len(names) + 1 or parts[0] != b"OK":
            sock.close()
            raise can.CanInitializationError(f"{path} is not an abs-hil bus server (it answered {reply[:40]!r})")
        ids = [int(p) for p in parts[1:]]
        self._sock = sock
        self._buf = bytearray()
        self._pos = 0
        self._rcvtimeo: float | None = None
        self._on_end = on_end
        self._path = path
        self.ended = False                 # the relay said the run is over (its END record came)
        self.nodes: set[tuple[str, int]] | None = set() if node and roster else None   # (role, pid) on the bus
        self.channel_ids = dict(zip(names, ids))
        self.channel_names = dict(zip(ids, names))
        self._default_id = ids[0]
        self.channel_info = f"abs-hil local bus '{','.join(names)}' at {path}"
        super().__init__(channel=",".join(names), **kwargs)

    # ---- python-can API -------------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.ended:
            raise self._end()
        chan = self.channel_ids.get(str(msg.channel), self._default_id) if msg.channel is not None else self._default_id
        arb = msg.arbitration_id
        if msg.is_extended_id:
            arb |= _EXT_FLAG
        if msg.is_remote_frame:
            arb |= _RTR_FLAG
        if msg.is_error_frame:
            arb |= _ERR_FLAG
        self.send_records(RECORD.pack(msg.timestamp or time.time(), arb, msg.dlc, 0, chan, bytes(msg.data)))

    def _recv_internal(self, timeout: float | None):
        size = RECORD.size
        if len(self._buf) - self._pos < size:
            # a reader thread's bus may be shut down from another thread (pyxcp closes it while its listener reads)
            try:
                if not self._fill(timeout):
                    return None, False
            except (OSError, ValueError) as exc:
                raise can.CanOperationError(f"abs_hil_local: the bus is shut down ({exc})") from exc
        stamp, arb, dlc, _flags, chan, data = RECORD.unpack_from(self._buf, self._pos)
        self._pos += size
        if chan == END_CHANNEL:
            self.ended = True
            raise self._end()
        if chan == ROSTER_CHANNEL:
            self._roster(arb, dlc, data)
            return None, False
        msg = can.Message(
            timestamp=stamp, arbitration_id=arb & _ID_MASK, is_extended_id=bool(arb & _EXT_FLAG),
            is_remote_frame=bool(arb & _RTR_FLAG), is_error_frame=bool(arb & _ERR_FLAG), dlc=dlc,
            data=data[: min(dlc, 8)], channel=self.channel_names.get(chan, str(chan)), check=False)
        return msg, False

    def fileno(self) -> int:
        return self._sock.fileno()

    def shutdown(self) -> None:
        super().shutdown()
        self._sock.close()

    def _end(self) -> SystemExit | can.CanOperationError:
        info = f"abs_hil_local: the run on {self._path} is over; the bus is closed"
        if self._on_end == "error":
            return BusEndedError(info)
        logging.getLogger("can.abs_hil_local").warning("%s", info)
        return BusEnded(info) if threading.current_thread() is threading.main_thread() else SystemExit(0)

    # ---- the hot path: records in and out in batches -----------------------------------------
    def send_records(self, payload: bytes) -> None:
        if self.ended:
            raise self._end()
        try:
            self._sock.sendall(payload)
        except OSError as exc:
            raise can.CanOperationError(f"abs-hil bus server connection lost: {exc}") from exc

    def recv_records(self, timeout: float | None) -> memoryview | bytes:
        """Every whole record available now, waiting up to `timeout` for the first (b"" if none came). The END
        record, if it came, is the last one the relay ever sends: it is taken off and the next call raises."""
        if self.ended:
            raise self._end()
        size = RECORD.size
        if len(self._buf) - self._pos < size and not self._fill(timeout):
            return b""
        end = len(self._buf) - (len(self._buf) - self._pos) % size
        if self._buf[end - size + CHANNEL_OFFSET:end - size + CHANNEL_OFFSET + 2] == _END_BYTES:
            self.ended = True
            end -= size
        out = bytes(self._buf[self._pos:end])
        self._pos = end
        if self.nodes is not None and b"\xff" in out[CHANNEL_OFFSET + 1::size]:
            keep = []
            for i in range(0, len(out), size):
                _stamp, arb, dlc, _flags, chan, data = RECORD.unpack_from(out, i)
                if chan == ROSTER_CHANNEL:
                    self._roster(arb, dlc, data)
                else:
                    keep.append(out[i:i + size])
            out = b"".join(keep)
        return out

    def _roster(self, pid: int, joined: int, data: bytes) -> None:
        entry = (roster_role(data), pid)
        if joined:
            self.nodes.add(entry)
        else:
            self.nodes.discard(entry)

    def _fill(self, timeout: float | None) -> bool:
        """Read until at least one whole record is buffered (True) or the timeout passes (False)."""
        size = RECORD.size
        if self._pos:
            del self._buf[: self._pos]
            self._pos = 0
        if timeout is not None and timeout >= BLOCKING_RECV_MIN_S:
            return self._fill_blocking(timeout)
        deadline = None if timeout is None else time.monotonic() + timeout
        while len(self._buf) < size:
            chunk = self._read(_socket.MSG_DONTWAIT)
            if chunk:
                self._buf += chunk
                continue
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                return False
            ready, _, _ = select.select([self._sock], [], [], remaining)
            if not ready:
                return False
        return True

    def _fill_blocking(self, timeout: float) -> bool:
        """_fill for a long wait (a lockstep node between ticks): one blocking recv bounded by the socket's
        SO_RCVTIMEO (kernel resolution: a jiffy) instead of a try, a select and a recv per wake-up."""
        if self._rcvtimeo != timeout:
            sec = int(timeout)
            self._sock.setsockopt(_socket.SOL_SOCKET, _socket.SO_RCVTIMEO,
                                  _TIMEVAL.pack(sec, int((timeout - sec) * 1e6)))
            self._rcvtimeo = timeout
        deadline = time.monotonic() + timeout
        while len(self._buf) < RECORD.size:
            chunk = self._read()
            if chunk:
                self._buf += chunk
            elif time.monotonic() >= deadline:
                return False
        return True

    def _read(self, flags: int = 0) -> bytes | None:
        """One recv: the bytes that came, or None for none (nothing now, or the receive timeout passed)."""
        try:
            chunk = self._sock.recv(1 << 16, flags)
        except (BlockingIOError, InterruptedError):
            return None
        except OSError as exc:
            raise can.CanOperationError(f"abs-hil bus server connection lost: {exc}") from exc
        if not chunk:
            if self.ended or self._buf[-RECORD.size + CHANNEL_OFFSET:][:2] == _END_BYTES:
                self.ended = True
                raise self._end()
            raise can.CanOperationError("abs-hil bus server closed the connection")
        return chunk


_END_BYTES = struct.pack("<H", END_CHANNEL)
BLOCKING_RECV_MIN_S = 0.02    # waits this long or longer block in recv itself (SO_RCVTIMEO); shorter ones select
_TIMEVAL = struct.Struct("@ll")
CONNECT_WAIT_S = 10.0     # a node started together with its bus server (README) waits this long for the socket


def _connect(sock: _socket.socket, path: str, wait_s: float) -> None:
    """Connect to the bus server's socket, waiting up to `wait_s` for it to appear (a server started a moment
    earlier in the same shell line may not be listening yet)."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            sock.connect(path)
            return
        except (FileNotFoundError, ConnectionRefusedError):
            if time.monotonic() >= deadline:
                raise
            time.sleep(0.05)


def _read_line(sock: _socket.socket, timeout: float) -> bytes:
    sock.settimeout(timeout)
    buf = b""
    try:
        while not buf.endswith(b"\n") and len(buf) < 512:
            chunk = sock.recv(1)
            if not chunk:
                break
            buf += chunk
    except _socket.timeout:
        pass
    finally:
        sock.settimeout(None)
    return buf.strip()


@dataclass
class BusSpec:
    """How to open one bus: python-can interface, channel, bitrate and extra backend kwargs."""

    interface: str | None
    channel: str
    bitrate: int | None = None
    kwargs: dict = field(default_factory=dict)

    @property
    def label(self) -> str:
        return f"{self.interface or 'python-can config'}:{self.channel}"


class BusFailure(RuntimeError):
    """The bus went away under a running node (server died, interface down)."""


class BusPort:
    """One open bus as the rest of the project sees it: frames in, frames out, counters."""

    def __init__(self, name: str, bus: can.BusABC, log_channel: str) -> None:
        self.name = name
        self.log_channel = log_channel
        self._bus = bus
        self.frames_tx = 0
        self.frames_rx = 0

    def send(self, arbitration_id: int, data: bytes, timestamp: float = 0.0) -> None:
        self.send_many([(arbitration_id, data)], timestamp)

    def send_many(self, frames: list[tuple[int, bytes]], timestamp: float = 0.0) -> None:
        """Several frames in order; one write on the default bus, else one by one."""
        bus = self._bus
        try:
            if isinstance(bus, LocalBus):
                chan = bus.channel_ids.get(self.name, bus._default_id)
                now = timestamp or time.time()
                bus.send_records(b"".join(RECORD.pack(now, fid | (_EXT_FLAG if fid > 0x7FF else 0), len(data), 0,
                                                      chan, data) for fid, data in frames))
            else:
                for fid, data in frames:
                    bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=fid > 0x7FF,
                                         timestamp=timestamp, channel=self.log_channel, check=False))
        except can.CanError as exc:
            raise BusFailure(f"{self.name} bus: send failed: {exc}") from exc
        self.frames_tx += len(frames)

    def recv(self, timeout: float | None) -> Frame | None:
        try:
            msg = self._bus.recv(timeout)
        except can.CanError as exc:
            raise BusFailure(f"{self.name} bus: receive failed: {exc}") from exc
        if msg is None:
            return None
        self.frames_rx += 1
        return Frame(msg.arbitration_id, bytes(msg.data), msg.dlc, self.name, msg.timestamp,
                     msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame)

    def fileno(self) -> int | None:
        try:
            fd = self._bus.fileno()
        except (NotImplementedError, AttributeError):
            return None
        return fd if isinstance(fd, int) and fd >= 0 else None

    def close(self) -> None:
        try:
            self._bus.shutdown()
        except Exception:  # closing is best effort on every backend
            pass


class Link(abc.ABC):
    """All buses of one node: `send(out)` with out = [(bus, id, data), ...] in order, `recv(timeout)` -> every
    frame available now (waiting up to `timeout` for the first), in arrival order. Two transports implement it:
    `LocalLink` (the default bus) and `PortsLink` (any python-can interface)."""

    buses: tuple[str, ...]
    log_channels: dict[str, str]
    frames_tx = 0
    frames_rx = 0

    @abc.abstractmethod
    def send(self, out, timestamp: float = 0.0) -> None:
        """Send the frames in order."""

    @abc.abstractmethod
    def recv(self, timeout: float) -> list[Frame]:
        """Every frame available now, waiting up to `timeout` for the first."""

    filtered = 0        # frames the acceptance filter kept from `recv`

    def set_acceptance_filter(self, others: frozenset[int]) -> None:
        """Standard-id frames with these ids (known messages for other nodes) are counted in `filtered` and not
        returned, as a CAN controller's acceptance filter drops them before the firmware sees them; unknown
        ids, extended and error frames still come through, to be judged and counted by the receiver. The
        default bus filters (LocalLink); a python-can interface hands every frame over, as without a filter."""

    def close(self) -> None:
        pass


class LocalLink(Link):
    """The default bus: one connection for all of a node's channels, records in and out in batches."""

    def __init__(self, bus: LocalBus, buses: list[str]) -> None:
        self._bus = bus
        self.buses = tuple(buses)
        self.log_channels = {b: b for b in buses}
        self._chan = {b: bus.channel_ids[b] for b in buses}
        self._bus_of = {i: b for b, i in self._chan.items()}
        self._others = _NO_FILTER
        self._held = bytearray()              # records taken while waiting for the nodes, before time started
        self.frames_tx = 0
        self.frames_rx = 0

    def send(self, out, timestamp: float = 0.0) -> None:
        if not out:
            return
        try:
            self._bus.send_records(_records(out, self._chan, timestamp))
        except can.CanError as exc:
            raise BusFailure(f"default bus: send failed: {exc}") from exc
        self.frames_tx += len(out)

    def recv(self, timeout: float) -> list[Frame]:
        try:
            payload = self._bus.recv_records(0.0 if self._held else timeout)
        except can.CanError as exc:
            raise BusFailure(f"default bus: receive failed: {exc}") from exc
        if self._held:
            payload, self._held = bytes(self._held) + payload, bytearray()
        if not payload:
            return []
        frames = _frames(payload, self._bus_of, self._others)
        count = len(payload) // RECORD.size
        self.frames_rx += count
        self.filtered += count - len(frames)
        return frames

    def set_acceptance_filter(self, others: frozenset[int]) -> None:
        self._others = frozenset(others)

    def wait_for_nodes(self, expected: dict[str, int | None], timeout_s: float, should_exit=lambda: False) -> list:
        """Until every node of `expected` has joined the bus server (the roster, which the link asked for), at
        most `timeout_s`; the roles still missing then. Nothing is sent meanwhile: a hand-started plant's time
        starts once its controllers are there, else it goes on without them as before."""
        nodes = self._bus.nodes
        if nodes is None:
            return []
        deadline = time.monotonic() + timeout_s
        while (missing := _missing_nodes(expected, nodes)) and not should_exit():
            left = deadline - time.monotonic()
            if left <= 0:
                break
            try:
                payload = self._bus.recv_records(min(left, 0.05))
            except can.CanError as exc:
                raise BusFailure(f"default bus: receive failed: {exc}") from exc
            if payload:               # a listener's or an intruder's frames before time starts: for the first recv
                self._held += payload
        return missing

    def fileno(self) -> int:
        return self._bus.fileno()

    def close(self) -> None:
        try:
            self._bus.shutdown()
        except Exception:  # best effort
            pass


class HostLink(Link):
    """The default bus hosted in this process (tools.busserver.BusRelay): this node's frames go straight to the
    clients' sockets and theirs come straight here, in the relay's one total order per channel. Frames between
    two clients (EMA_STATUS to the ABS, PRESSURE_CMD to the EMA) wait in the relay until this node's next send
    or `LAZY_FLUSH_S`, so each client gets one write per tick."""

    LAZY_FLUSH_S = 0.001
    SPIN_S = 300e-6              # the busy-poll before a blocking wait (`_spin`)
    SPIN_GIVE_UP = 4
    SPIN_REST = 256

    def __init__(self, path: str, buses: list[str], remove_dir: bool = False) -> None:
        self._remove_dir = remove_dir        # the socket's folder is a launcher's private one: it goes with the bus
        try:
            self._relay = BusRelay(path, tuple(buses))
        except OSError as exc:
            raise UserError(f"cannot host the default bus at {path} ({exc.strerror}); is another run using it?") from exc
        self.buses = tuple(buses)
        self.log_channels = {b: b for b in buses}
        self._chan = {b: self._relay.channel_ids[b.encode()] for b in buses}
        self._bus_of = {i: b for b, i in self._chan.items()}
        self._pending_since: float | None = None
        self._spin_misses = 0
        self._spin_rest = 0
        self.frames_tx = 0
        self.frames_rx = 0

    def wait_for_nodes(self, expected: dict[str, int | None], timeout_s: float, should_exit=lambda: False) -> None:
        """Until every node of `expected` (role -> the pid the launcher started it with, or None: any) has joined
        and named itself, relaying meanwhile. Listeners (clients that name no role, or another pid) don't count."""
        deadline = time.monotonic() + timeout_s
        while (missing := self.missing_nodes(expected)) and not should_exit():
            if time.monotonic() > deadline:
                joined = len(expected) - len(missing)
                raise BusFailure(f"only {joined} of the run's {len(expected)} other nodes joined the bus within "
                                 f"{timeout_s:.0f} s (missing: {', '.join(missing)})")
            self._relay.step(50)

    def node_pids(self, role: str) -> set[int | None]:
        """The pids of the clients that joined as node `role`."""
        return {pid for r, pid in self._relay.nodes() if r == role}

    def await_rejoin(self, role: str, old_pids: set, timeout_s: float, should_exit=lambda: False) -> None:
        """Until node `role` has joined again from another process than `old_pids` (a restarted node), relaying
        meanwhile: a lockstep plant holds time for it, so the restart costs simulated time independent of how long
        the operating system takes to start the process."""
        deadline = time.monotonic() + timeout_s
        while not (self.node_pids(role) - old_pids) and not should_exit():
            if time.monotonic() > deadline:
                raise BusFailure(f"the restarted node {role} did not join the bus again within {timeout_s:.0f} s")
            self._relay.step(50)

    def missing_nodes(self, expected: dict[str, int | None]) -> list[str]:
        return _missing_nodes(expected, self._relay.nodes())

    def send(self, out, timestamp: float = 0.0) -> None:
        if not out:
            return
        self._relay.publish(_records(out, self._chan, timestamp))
        self._pending_since = None
        self.frames_tx += len(out)

    def recv(self, timeout: float) -> list[Frame]:
        relay = self._relay
        now = time.monotonic()
        deadline = now + timeout
        while True:
            wait = deadline - now
            if relay.pending:                     # frames between clients: out within LAZY_FLUSH_S at the latest
                if self._pending_since is None:
                    self._pending_since = now
                due = self._pending_since + self.LAZY_FLUSH_S - now
                if due <= 0:
                    relay.flush_all()
                    self._pending_since = None
                else:
                    wait = min(wait, due)
            payload = self._spin(min(wait, self.SPIN_S))
            if payload:
                break
            payload = relay.step(max(0, math.ceil(wait * 1000.0)), flush=False)
            if payload:
                break
            now = time.monotonic()
            if now >= deadline:
                if relay.pending and self._pending_since is not None and now >= self._pending_since + self.LAZY_FLUSH_S:
                    relay.flush_all()             # due while we waited (a loaded machine): not held to the next call
                    self._pending_since = None
                return []
        frames = _frames(payload, self._bus_of, _NO_FILTER)
        self.frames_rx += len(frames)
        return frames

    def _spin(self, budget: float) -> bytes:
        """Poll without sleeping for up to `budget` s. The answers to a tick usually come within a few hundred
        microseconds; a process that blocks instead leaves its CPU idle, and waking an idle CPU is slow (on a
        VM: several times the round trip itself). After SPIN_GIVE_UP waits in a row that spinning did not
        shorten (a loaded machine, where it would only take the others' CPU), it rests for SPIN_REST waits."""
        if self._spin_rest:
            self._spin_rest -= 1
            return b""
        relay = self._relay
        end = time.monotonic() + budget
        while True:
            payload = relay.step(0, flush=False)
            if payload:
                self._spin_misses = 0
                return payload
            if time.monotonic() >= end:
                if budget < self.SPIN_S:              # a shorter wait than the budget: nothing learnt
                    return b""
                self._spin_misses += 1
                if self._spin_misses >= self.SPIN_GIVE_UP:
                    self._spin_misses = 0
                    self._spin_rest = self.SPIN_REST
                return b""

    def close(self, linger_s: float = 0.0) -> None:
        """With `linger_s`: first let the nodes answer the stop tick and hang up (up to that long). Then the bus
        ends in order: every client still there (a listener) gets the END record (tools.busserver)."""
        relay = self._relay
        relay.flush_all()
        deadline = time.monotonic() + linger_s
        while relay.nodes() and time.monotonic() < deadline:
            relay.step(20)
        relay.close(end=True)
        if self._remove_dir:
            try:
                os.rmdir(os.path.dirname(os.path.abspath(relay.path)))
            except OSError:
                pass


_NO_FILTER: frozenset[int] = frozenset()


def _missing_nodes(expected: dict[str, int | None], joined) -> list[str]:
    """The roles of `expected` (role -> pid, None: any) that no (role, pid) of `joined` stands for (roles compared
    on the 8 characters a roster record carries, pid 0 or None: unknown)."""
    return [role for role, pid in expected.items()
            if not any(r in (role, role[:8]) and (not pid or not p or p == pid)
                       for r, p in joined)]


def _records(out, chan: dict[str, int], timestamp: float) -> bytes:
    """(bus, id, data) frames as the default bus's records, stamped `timestamp` (0: now)."""
    pack = RECORD.pack
    now = timestamp or time.time()
    return b"".join([pack(now, fid, len(data), 0, chan[bus], data) for bus, fid, data in out])


def _frames(payload: bytes, bus_of: dict[int, str], others: frozenset[int]) -> list[Frame]:
    """Records to frames, leaving out the standard-id frames of `others` (an acceptance filter)."""
    return [_new_frame(Frame, (arb & _ID_MASK, data if dlc >= 8 else data[:dlc], dlc, bus_of.get(chan, ""),
                               stamp, bool(arb & _EXT_FLAG), bool(arb & _RTR_FLAG), bool(arb & _ERR_FLAG)))
            for stamp, arb, dlc, _flags, chan, data in RECORD.iter_unpack(payload) if arb not in others]


class PortsLink(Link):
    """Any python-can interface: one bus per channel, read through select() where the backends allow."""

    def __init__(self, ports: dict[str, BusPort]) -> None:
        self.ports = ports
        self.buses = tuple(ports)
        self.log_channels = {b: p.log_channel for b, p in ports.items()}
        self._order = list(ports.values())
        filenos = [p.fileno() for p in self._order]
        self._filenos = filenos if all(fd is not None for fd in filenos) else None

    @property
    def frames_tx(self) -> int:
        return sum(p.frames_tx for p in self._order)

    @property
    def frames_rx(self) -> int:
        return sum(p.frames_rx for p in self._order)

    def send(self, out, timestamp: float = 0.0) -> None:
        if not out:
            return
        per_bus: dict[str, list] = {}
        for bus, fid, data in out:
            per_bus.setdefault(bus, []).append((fid, data))
        for bus, frames in per_bus.items():
            self.ports[bus].send_many(frames, timestamp)

    def _drain(self) -> list[Frame]:
        frames = []
        for port in self._order:
            while (frame := port.recv(0.0)) is not None:
                frames.append(frame)
        return frames

    def recv(self, timeout: float) -> list[Frame]:
        frames = self._drain()
        if frames or timeout <= 0:
            return frames
        if self._filenos is not None:
            ready, _, _ = select.select(self._filenos, [], [], timeout)
            return self._drain() if ready else []
        deadline = time.monotonic() + timeout          # backends without fileno: poll in turn
        while time.monotonic() < deadline:
            for port in self._order:
                frame = port.recv(0.0005)
                if frame is not None:
                    return [frame] + self._drain()
        return []

    def close(self) -> None:
        for port in self._order:
            port.close()


def open_link(specs: dict[str, BusSpec], receive_own: bool = False, node: str | None = None,
              roster: bool = False) -> Link:
    """The buses of one node (bus name -> spec) as one Link; one default-bus connection where they share a
    server (on which the node names its role `node`, so that a hosting plant knows it from a listener), else
    python-can buses."""
    first = next(iter(specs.values()))
    sockets = {s.kwargs.get("socket") or os.environ.get("ABS_HIL_BUS_SOCKET") for s in specs.values()}
    local = all(s.interface == LOCAL_INTERFACE for s in specs.values()) and len(sockets) == 1
    if local and all(s.channel == name for name, s in specs.items()):
        kwargs = {k: v for k, v in first.kwargs.items() if k != "receive_own_messages"}
        try:
            bus = can.Bus(interface=LOCAL_INTERFACE, channel=list(specs), receive_own_messages=receive_own,
                          on_end="error", node=node, roster=roster, **kwargs)
        except (OSError, can.CanError, ValueError, TypeError) as exc:
            raise UserError(_explain_open_failure(first, exc)) from exc
        return LocalLink(bus, list(specs))
    return PortsLink({name: open_port(spec, name, receive_own) for name, spec in specs.items()})


def open_port(spec: BusSpec, name: str, receive_own: bool = False) -> BusPort:
    """Open `spec` with can.Bus(...), turning every backend's failure into one clear UserError."""
    kwargs = dict(spec.kwargs)
    if spec.bitrate is not None:
        kwargs["bitrate"] = spec.bitrate
    if spec.interface is not None:
        kwargs["interface"] = spec.interface
    if spec.interface == LOCAL_INTERFACE:
        kwargs.setdefault("on_end", "error")      # the end of the run is a BusFailure here, as any lost bus
    try:
        bus = can.Bus(channel=spec.channel, receive_own_messages=receive_own, **kwargs)
    except can.exceptions.CanInterfaceNotImplementedError as exc:
        if spec.interface and spec.interface not in can.VALID_INTERFACES:
            raise UserError(
                f"unknown CAN interface '{spec.interface}': use one of "
                f"{', '.join(sorted(can.VALID_INTERFACES))}, or leave out -i for the default bus") from exc
        raise UserError(f"CAN interface {spec.label} is not available here ({exc}); "
                        "leave out -i to use the default bus") from exc
    except (OSError, can.CanError, ValueError, TypeError) as exc:
        raise UserError(_explain_open_failure(spec, exc)) from exc
    return BusPort(name, bus, str(spec.channel))


def python_can_client(spec: BusSpec):
    """A python-can bus and a `can.Notifier` reading it, for a client library built on python-can (udsoncan over
    can-isotp's NotifierBasedCanStack: `abs-hil diag`). On the default bus the end of a run ends the Notifier's
    thread silently."""
    kwargs = {"on_end": "exit"} if spec.interface == LOCAL_INTERFACE else {}
    port = open_port(BusSpec(spec.interface, spec.channel, spec.bitrate, {**spec.kwargs, **kwargs}), str(spec.channel))
    return port._bus, can.Notifier(port._bus, [], timeout=0.1)


def _explain_open_failure(spec: BusSpec, exc: BaseException) -> str:
    err = getattr(exc, "errno", None) or getattr(exc.__cause__, "errno", None)
    text = str(exc)
    if spec.interface == "socketcan":
        if err == errno.ENODEV or "No such device" in text:
            return (f"SocketCAN channel {spec.channel} does not exist: create it with `sudo modprobe vcan && "
                    f"sudo ip link add dev {spec.channel} type vcan && sudo ip link set up {spec.channel}`, "
                    "or leave out -i to use the default bus")
        if err in (errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT) or "Address family" in text:
            return ("this kernel has no SocketCAN support: leave out -i to use the default bus, "
                    "or run inside the throwaway VM with `abs-hil vm -- abs-hil run -i socketcan -c vcan0`")
    return f"cannot open CAN bus {spec.label}: {text}"


def python_can_config() -> tuple[str | None, str | None]:
    """(interface, channel) from python-can's config file (~/.canrc, ./can.ini, ...) or CAN_INTERFACE/CAN_CHANNEL,
    if set; an unknown interface or an unreadable file there is the user's to fix (UserError), not ignored."""
    try:
        config = dict(can.util.load_file_config())
    except (UnicodeDecodeError, ValueError, OSError, can.CanError) as exc:
        raise UserError(f"python-can's config file (~/.canrc or can.ini) cannot be read ({type(exc).__name__}: "
                        f"{exc}); fix or remove it") from None
    from_env = can.util.load_environment_config()
    config.update(from_env)
    interface = config.get("interface") or config.get("bustype")
    if interface is not None and not known_interface(str(interface)):
        where = "CAN_INTERFACE" if "interface" in from_env else "python-can's config file (~/.canrc or can.ini)"
        raise UserError(f"{where} names an unknown CAN interface '{interface}': use one of "
                        f"{', '.join(sorted(valid_interfaces()))}, or remove it for the default bus")
    channel = config.get("channel")
    return (str(interface) if interface else None), (str(channel) if channel is not None else None)


def valid_interfaces() -> frozenset[str]:
    return frozenset(can.VALID_INTERFACES) | {LOCAL_INTERFACE}


def known_interface(name: str) -> bool:
    return name in valid_interfaces()


def virtual_spec(channel: str) -> BusSpec:
    return BusSpec(interface="virtual", channel=channel)


class VectorLogSink:
    """python-can's .asc/.blf writers (Vector formats number their channels: brake = 1, actuator = 2)."""

    def __init__(self, path: Path) -> None:
        try:
            self._writer = can.Logger(str(path))
        except ValueError as exc:
            raise UserError(f"cannot write bus log {path}: {exc}; use a .log, .asc or .blf file name") from exc
        except OSError as exc:
            raise UserError(f"cannot write bus log {path}: {exc.strerror}; pick a writable --out") from exc
        self.path = Path(path)
        self.frames = 0

    def write(self, frame: Frame, channel: str, timestamp: float, is_rx: bool = True) -> None:
        self._writer.on_message_received(can.Message(
            timestamp=timestamp, arbitration_id=frame.arbitration_id, is_extended_id=frame.is_extended,
            is_remote_frame=frame.is_remote, is_error_frame=frame.is_error, dlc=frame.dlc, data=frame.data,
            channel=BUSES.index(frame.bus) if frame.bus in BUSES else 0, is_rx=is_rx, check=False))
        self.frames += 1

    def write_tick(self, t_own: float, own, t_replies: float, replies, channels: dict[str, str]) -> None:
        for bus, fid, data in own:
            self.write(Frame(fid, data, len(data), bus), channels[bus], t_own, is_rx=False)
        for frame in replies:
            self.write(frame, channels[frame.bus], t_replies)

    def flush(self) -> None:
        file = getattr(self._writer, "file", None)
        if file is not None and not file.closed:
            file.flush()

    def close(self) -> None:
        self._writer.stop()


def open_log(path: Path):
    """The bus log writer for `path` by its suffix: .log (candump -L), .asc or .blf."""
    from tools.buslog import CandumpWriter

    if Path(path).suffix.lower() == ".log":
        return CandumpWriter(path)
    return VectorLogSink(path)


def python_can_candump_writer(path: Path):
    """python-can's own candump writer, what tools.buslog.CandumpWriter is tested against."""
    return can.io.CanutilsLogWriter(str(path))


def to_message(frame: Frame, channel: str, timestamp: float, is_rx: bool) -> can.Message:
    return can.Message(timestamp=timestamp, arbitration_id=frame.arbitration_id, is_extended_id=frame.is_extended,
                       is_remote_frame=frame.is_remote, is_error_frame=frame.is_error, dlc=frame.dlc,
                       data=frame.data, channel=channel, is_rx=is_rx, check=False)


def read_log(path: Path) -> Iterator[tuple[str, Frame]]:
    """Frames of any python-can readable log, as (channel, frame)."""
    try:
        reader = can.LogReader(str(path))
    except (ValueError, OSError) as exc:
        raise UserError(f"cannot read bus log {path}: {exc}") from exc
    for msg in reader:
        channel = str(msg.channel) if msg.channel is not None else ""
        yield channel, Frame(msg.arbitration_id, bytes(msg.data), msg.dlc, channel, msg.timestamp,
                             msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame)
