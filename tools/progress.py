"""Progress of long commands on stderr (tqdm): simulated time, real-time factor and ETA of a run; scenarios
done, running and failed of a campaign. On only when stderr is a terminal and --quiet is not given;
ABS_HIL_PROGRESS=plain writes a plain line every few seconds instead, ABS_HIL_PROGRESS=file:PATH keeps the
latest such line in PATH (what `abs-hil vm` asks of the command in the VM, and shows on the host),
ABS_HIL_PROGRESS=0 turns it off everywhere."""
from __future__ import annotations

import os
import sys
import threading
import time

ENV = "ABS_HIL_PROGRESS"
WRITE_PROBE = ".write-test-"        # writable_folder's probe file (tools/outdir.py does not count it)
PLAIN_EVERY_S = 5.0


def mode(quiet: bool = False, stream=None) -> str | None:
    """"bar", "plain" or None (off) for this process's stderr: a bar on a terminal that reports its width, plain
    lines on one that does not (a pseudo-terminal of 0 columns, where a bar would print nothing)."""
    stream = stream or sys.stderr
    setting = os.environ.get(ENV, "")
    if quiet or setting == "0":
        return None
    if setting == "plain" or setting.startswith("file:"):
        return "plain"
    if not (hasattr(stream, "isatty") and stream.isatty()):
        return None
    try:
        width = os.get_terminal_size(stream.fileno()).columns
    except (OSError, ValueError, AttributeError):
        width = 0
    return "bar" if width > 0 else "plain"


def plain_line(text: str) -> None:
    """A plain progress line: on stderr, or (ABS_HIL_PROGRESS=file:PATH) as the whole content of PATH."""
    setting = os.environ.get(ENV, "")
    if setting.startswith("file:"):
        path = setting[5:]
        try:
            with open(path + ".tmp", "w") as f:
                f.write(text + "\n")
            os.replace(path + ".tmp", path)
        except OSError:
            pass
        return
    print(text, file=sys.stderr, flush=True)


def _bar(**kwargs):
    from tqdm import tqdm

    return tqdm(file=sys.stderr, dynamic_ncols=True, leave=True, **kwargs)


class SimProgress:
    """One run: `update(simulated seconds)` from any thread; shows simulated time of `total_s`, the real-time
    factor and the ETA."""

    def __init__(self, total_s: float, label: str, how: str | None) -> None:
        self.total = max(total_s, 1e-3)
        self.label = label
        self.how = how
        self.t0 = time.monotonic()
        self._last_plain = self.t0
        self._lock = threading.Lock()
        self._bar = None
        self.sim = 0.0
        if how == "bar":
            self._bar = _bar(total=round(self.total, 3), desc=label, unit="s",
                             bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:.1f} s simulated "
                                        "[{elapsed}<{remaining}{postfix}]")

    def rtf(self) -> float:
        wall = time.monotonic() - self.t0
        return self.sim / wall if wall > 0 else 0.0

    def __call__(self, sim_s: float) -> None:
        with self._lock:
            self.sim = min(sim_s, self.total)
            if self._bar is not None:
                self._bar.n = round(self.sim, 3)
                now = time.monotonic()
                if now - self._last_plain >= 0.2:
                    self._last_plain = now
                    self._bar.set_postfix_str(f"{self.rtf():.2f}x real time", refresh=False)
                    self._bar.refresh()
            elif self.how == "plain" and time.monotonic() - self._last_plain >= PLAIN_EVERY_S:
                self._last_plain = time.monotonic()
                rtf = self.rtf()
                eta = (self.total - self.sim) / rtf if rtf > 0 else float("nan")
                plain_line(f"{self.label}: {self.sim:.1f}/{self.total:.1f} s simulated, {rtf:.3f}x real time, "
                           f"ETA {eta:.0f} s")

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


def sim_progress(total_s: float, label: str, quiet: bool = False) -> SimProgress | None:
    how = mode(quiet)
    return SimProgress(total_s, label, how) if how else None


class CampaignProgress:
    """Scenarios of a campaign: done of total, pass/fail/error and running; refreshed at least once a second
    (`tick()` from the runner's loop) so that the elapsed time moves while long scenarios run."""

    def __init__(self, total: int, done: int = 0, enabled: bool = True, label: str = "scenarios") -> None:
        self.total, self.done = total, done
        self.counts = {"pass": 0, "fail": 0, "error": 0}
        self.running = 0
        self.how = mode() if enabled else None
        self.t0 = time.monotonic()
        self._last = 0.0
        self._bar = _bar(total=total, initial=done, desc=label, unit="scenario",
                         bar_format="{desc}: {n}/{total} |{bar}| [{elapsed}<{remaining}] {postfix}") \
            if self.how == "bar" else None

    def _postfix(self) -> str:
        c = self.counts
        return f"pass {c['pass']} fail {c['fail']} error {c['error']} running {self.running}"

    def add_kept(self, block: dict) -> None:
        self.counts[block["status"]] = self.counts.get(block["status"], 0) + 1
        self.tick(force=True)

    def update(self, block: dict | None = None, running: int | None = None) -> None:
        if running is not None:
            self.running = running
        if block is not None:
            self.done += 1
            self.counts[block["status"]] = self.counts.get(block["status"], 0) + 1
            if self._bar is not None:
                self._bar.update(1)
            elif self.how == "plain":
                plain_line(f"{self.done}/{self.total} {self._postfix()}, {time.monotonic() - self.t0:.0f} s: "
                           f"{block['status']} {block['id']}")
        self.tick(force=True)

    def tick(self, force: bool = False) -> None:
        now = time.monotonic()
        if self._bar is None or (not force and now - self._last < 1.0):
            return
        self._last = now
        self._bar.set_postfix_str(self._postfix(), refresh=False)
        self._bar.refresh()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


class VmProgress:
    """`abs-hil vm`: booting or running, the elapsed time, and the command's own latest progress line."""

    def __init__(self, quiet: bool = False) -> None:
        self.how = mode(quiet)
        self._bar = _bar(total=None, desc="vm", bar_format="{desc}: {postfix} [{elapsed}]") \
            if self.how == "bar" else None
        self._last_plain = 0.0

    def __call__(self, phase: str, elapsed: float, line: str) -> None:
        text = phase + (f": {line}" if line else "")
        if self._bar is not None:
            self._bar.set_postfix_str(text, refresh=False)
            self._bar.refresh()
        elif self.how == "plain" and time.monotonic() - self._last_plain >= PLAIN_EVERY_S:
            self._last_plain = time.monotonic()
            plain_line(f"vm: {text} [{elapsed:.0f} s]")

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


# ------------------------------------------------------------------------ before and after the work
def require_module(module: str, what: str) -> None:
    """Before any work: the optional module `module` that `what` needs is importable, else one line saying
    what to install."""
    import importlib.util

    from tools.errors import UserError

    if importlib.util.find_spec(module) is None:
        raise UserError(f"{what} need {module}, which is not installed: pip install -e . (or pip install {module})")


def writable_folder(path: str) -> None:
    """Before any work: `path` is (or can be made) a writable folder."""
    from pathlib import Path

    from tools.errors import UserError

    folder = Path(path)
    if folder.exists() and not folder.is_dir():
        raise UserError(f"--out {folder} is a file: give a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f"{WRITE_PROBE}{os.getpid()}"     # per process: nodes sharing a folder start at once
        probe.write_text("")
        probe.unlink(missing_ok=True)
    except OSError as exc:
        raise UserError(f"cannot write to --out {folder}: {exc.strerror}; pick a writable folder") from None


class resume_hint:
    """Around long work that keeps what it finished: an unexpected failure ends in one line saying how to
    continue (`command`) and exit code 1, instead of a traceback (--debug shows it)."""

    def __init__(self, command: str, debug: bool = False) -> None:
        self.command, self.debug = command, debug

    def __enter__(self):
        return self

    def __exit__(self, kind, exc, _tb):
        from tools.errors import UserError

        if exc is None or self.debug or isinstance(exc, (KeyboardInterrupt, SystemExit, UserError)):
            return False
        print(f"{self.command.split(' --')[0]}: failed after partial work ({kind.__name__}: {exc}); the finished "
              f"runs are kept: continue with `{self.command}` (--debug shows the traceback)", file=sys.stderr)
        raise SystemExit(1)
