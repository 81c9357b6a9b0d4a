"""A fresh process per campaign scenario without paying Python's start-up each time: a server that has imported the
bench once (firmware, plant, nodes, DBC) forks one child per scenario (`python -m tools.campaign.forkserver`).

Protocol on the server's stdin/stdout, one line each: the runner writes `run TASK.json LOG`, the server answers
`pid N` once the child runs, and `exit N CODE` when it ended. The child is what `python -m tools.campaign.worker
TASK.json` would be, in a session of its own (the runner stops it with SIGTERM, as it stops a worker), its output in
LOG; it dies with the server, and the server with the runner (tools/lifecycle.py).
"""
from __future__ import annotations

import os
import select
import signal
import subprocess
import sys

from tools.lifecycle import child_env

WARM = ("tools.campaign.worker", "tools.campaign.metrics", "tools.mil", "tools.launcher", "tools.runs",
        "tools.nodes.build", "tools.nodes.engine", "tools.nodes.recorder", "tools.faultrun", "firmware.abs",
        "firmware.ema", "plant_sim", "plant_sim.ideal")


def _child(task: str, log: str) -> None:
    """In the forked child: the worker, its output in `log`; never returns."""
    code = 1
    try:
        os.setsid()
        fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
        os.environ["ABS_HIL_PARENT_PID"] = str(os.getppid())
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
        from tools.campaign import worker

        code = worker.main([task])
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    except BaseException:  # noqa: BLE001 - the child's crash is its scenario's error, in its log
        import traceback

        traceback.print_exc()
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


def serve() -> int:
    from tools.lifecycle import die_with_parent

    die_with_parent()
    import importlib

    for name in WARM:
        importlib.import_module(name)
    from tools.frames import BusDatabase

    BusDatabase.shared()

    def say(line: str) -> None:
        sys.stdout.write(line + "\n")
        sys.stdout.flush()

    children: set[int] = set()
    say("ready")
    stdin = sys.stdin.fileno()
    buf = b""
    open_ = True
    while open_ or children:
        ready, _, _ = select.select([stdin] if open_ else [], [], [], 0.05)
        if ready:
            chunk = os.read(stdin, 65536)
            if not chunk:                      # the runner closed our stdin: it is done, or gone
                open_ = False
                for pid in list(children):
                    try:
                        os.kill(pid, signal.SIGTERM)
                    except ProcessLookupError:
                        pass
            buf += chunk
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                parts = line.decode().split()
                if len(parts) == 3 and parts[0] == "run":
                    pid = os.fork()
                    if pid == 0:
                        _child(parts[1], parts[2])
                    children.add(pid)
                    say(f"pid {pid}")
        while children:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                children.clear()
                break
            if pid == 0:
                break
            children.discard(pid)
            say(f"exit {pid} {os.waitstatus_to_exitcode(status)}")
    return 0


class ForkServer:
    """The runner's side: start the server once, then `start(task, log)` a child per scenario."""

    def __init__(self) -> None:
        env = child_env({**os.environ, "PYTHONUNBUFFERED": "1", "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"})
        self.proc = subprocess.Popen([sys.executable, "-m", "tools.campaign.forkserver"], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, bufsize=1, env=env)
        self._buf = ""
        self.exits: dict[int, int] = {}
        self._pids: list[int] = []
        if self._line(60.0) != "ready":
            raise RuntimeError("the campaign's fork server did not start")

    def _line(self, timeout: float | None) -> str | None:
        while "\n" not in self._buf:
            ready, _, _ = select.select([self.proc.stdout], [], [], timeout)
            if not ready:
                return None
            chunk = os.read(self.proc.stdout.fileno(), 65536).decode()
            if not chunk:
                return None
            self._buf += chunk
        line, self._buf = self._buf.split("\n", 1)
        return line

    def _pump(self, timeout: float = 0.0) -> None:
        while True:
            line = self._line(timeout)
            if line is None:
                return
            parts = line.split()
            if parts[0] == "exit":
                self.exits[int(parts[1])] = int(parts[2])
            elif parts[0] == "pid":
                self._pids.append(int(parts[1]))
            timeout = 0.0

    def start(self, task: str, log: str) -> "ForkedChild":
        self.proc.stdin.write(f"run {task} {log}\n")
        self.proc.stdin.flush()
        while not self._pids:
            self._pump(30.0)
            if self.proc.poll() is not None and not self._pids:
                raise RuntimeError("the campaign's fork server died")
        return ForkedChild(self, self._pids.pop(0))

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.stdin.close()
            except OSError:
                pass
            try:
                self.proc.wait(15.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


class ForkedChild:
    """A forked scenario worker, with the part of subprocess.Popen's interface the runner uses."""

    def __init__(self, server: ForkServer, pid: int) -> None:
        self.server = server
        self.pid = pid
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            self.server._pump()
            self.returncode = self.server.exits.pop(self.pid, None)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        import time

        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                raise subprocess.TimeoutExpired("forked worker", timeout)
            self.server._pump(0.05 if left is None else min(0.05, left))
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.returncode is None:
            try:
                os.kill(self.pid, sig)
            except ProcessLookupError:
                pass

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


if __name__ == "__main__":
    sys.exit(serve())
