"""The bench recorder (tools/nodes/recorder.py) in a process of its own, fed by the plant node through a pipe:
bus.log, signals.csv, plant.csv, metrics and bus load are produced beside the lockstep loop, on the other core,
at lower priority (nice), instead of inside it.

The plant side (`RecorderPipe`) has the recorder's interface; it batches what each tick hands over (frames,
truth rows) and writes a batch every `BATCH_TICKS` ticks: a 4-byte length and a `pickle`
payload. The writer (`python -m tools.nodes.writer`) reads until end of file, which comes when the plant
closes the pipe or dies: either way it writes everything it has received, so no run loses its log, and it
never outlives the plant. Its last act is one JSON line of results on stdout.
"""
from __future__ import annotations

import json
import os
import pickle
import struct
import subprocess
import sys

from tools.errors import UserError
from tools.lifecycle import child_env
from tools.frames import Frame

BATCH_TICKS = 50
WRITER_NICE = 5
PIPE_BYTES = 1 << 20              # the pipe's buffer (F_SETPIPE_SZ, up to /proc/sys/fs/pipe-max-size)
_LEN = struct.Struct("<I")
_F_SETPIPE_SZ = 1031


class RecorderPipe:
    """Never blocks the loop: batches go into the pipe as far as it takes them, the rest waits in memory
    for the next batch (a writer that falls behind costs memory, not deadlines)."""

    def __init__(self, spec: dict) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "tools.nodes.writer"], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, preexec_fn=_lower_priority,
                                     env=child_env(),
                                     bufsize=0)
        self._fd = self.proc.stdin.fileno()
        try:
            import fcntl

            fcntl.fcntl(self._fd, _F_SETPIPE_SZ, PIPE_BYTES)
        except OSError:
            pass                                  # the default 64 KB pipe: the spill below covers it
        os.set_blocking(self._fd, False)
        self._spill = bytearray()
        self._items: list = []
        self._ticks = 0
        self._results: dict | None = None
        # No waiting for the writer's start (its imports take a few hundred ms, beside the loop's own start):
        # what the loop sends waits in the pipe; a writer that could not start is reported by the first write
        # that finds the pipe closed, or at the end.
        self._queue(pickle.dumps(spec))

    def _queue(self, payload: bytes) -> None:
        self._spill += _LEN.pack(len(payload)) + payload
        self._push()

    def _push(self) -> None:
        while self._spill:
            try:
                n = os.write(self._fd, self._spill)
            except BlockingIOError:
                return
            except (BrokenPipeError, OSError):
                raise UserError(f"the bench recorder process died: {self._stderr()}") from None
            del self._spill[:n]

    def _send(self) -> None:
        if self._items:
            self._queue(pickle.dumps(self._items, protocol=pickle.HIGHEST_PROTOCOL))
            self._items = []

    def truth(self, tick: int, row: tuple) -> None:
        self._items.append((1, tick, row))
        self._ticks += 1
        if self._ticks % BATCH_TICKS == 0:
            self._send()

    # Frames cross the pipe as plain tuples: pickle takes a NamedTuple through a Python call each (__getnewargs__),
    # which made the batches 4x dearer, about 7 us of the loop's ~130 us per tick in MIL (benchmarks/bench_bus.py).
    def lockstep_tick(self, tick: int, t_own: float, own, t_replies: float, replies) -> None:
        self._items.append((2, t_own, own, t_replies, [tuple(f) for f in replies]))

    def frames(self, frames, stamps, own: bool, log_offset: float = 0.0) -> None:
        self._items.append((3, [tuple(f) for f in frames], list(stamps), own, log_offset))

    def drain(self) -> None:
        """Nothing to do here: the writer drains as batches arrive."""

    def close(self) -> None:
        if self._results is not None:
            return
        try:
            self._send()
            os.set_blocking(self._fd, True)
            self._push()
            self.proc.stdin.close()
        except (BrokenPipeError, OSError, UserError):
            pass
        out = self.proc.stdout.read().decode().strip().splitlines()
        code = self.proc.wait()
        if not out or out[0] != "ready":
            raise UserError(f"the bench recorder process did not start: {self._stderr()}")
        if code != 0:
            raise UserError(f"the bench recorder process failed (exit {code}): {self._stderr()}")
        self._results = json.loads(out[-1])

    def _stderr(self) -> str:
        try:
            tail = self.proc.stderr.read().decode(errors="replace").strip().splitlines()
        except (OSError, ValueError):
            tail = []
        return tail[-1] if tail else "no message"

    def results(self, dt: float) -> dict:
        return self._results or {}


def _lower_priority() -> None:
    try:
        os.nice(WRITER_NICE)
    except OSError:
        pass


def _read_exact(stream, n: int) -> bytes | None:
    buf = b""
    while len(buf) < n:
        chunk = stream.read(n - len(buf))
        if not chunk:
            return None
        buf += chunk
    return buf


def main() -> int:
    from tools.frames import BusDatabase
    from tools.nodes.recorder import RunRecorder

    print("ready", flush=True)
    stream = sys.stdin.buffer
    head = _read_exact(stream, _LEN.size)
    if head is None:
        return 1
    spec = pickle.loads(_read_exact(stream, _LEN.unpack(head)[0]))
    dt = spec.pop("dt")
    rec = RunRecorder(BusDatabase.shared(spec.pop("dbc")), **spec)
    new_frame = tuple.__new__              # the plant's plain tuples back to Frames
    try:
        while True:
            head = _read_exact(stream, _LEN.size)
            if head is None:
                break                                    # the plant closed the pipe (or died): finish
            payload = _read_exact(stream, _LEN.unpack(head)[0])
            if payload is None:
                break
            for item in pickle.loads(payload):
                kind = item[0]
                if kind == 1:
                    rec.truth(item[1], item[2])
                elif kind == 2:
                    rec.lockstep_tick(0, item[1], item[2], item[3], [new_frame(Frame, f) for f in item[4]])
                else:
                    rec.frames([new_frame(Frame, f) for f in item[1]], item[2], item[3], item[4])
            rec.drain()
    finally:
        rec.close()
    print(json.dumps(rec.results(dt)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
