"""Child processes that never outlive the process that started them (nodes, the bus server, campaign workers).

The launcher starts its children in their own sessions (Ctrl-C reaches only the launcher, which stops them in
order), so neither a closed terminal (SIGHUP) nor a SIGKILL of the launcher reaches them. Each child therefore
asks the kernel for a signal when its parent dies (Linux: prctl(PR_SET_PDEATHSIG)) and checks once that the
parent named in ABS_HIL_PARENT_PID is still its parent (it may have died before the prctl). The signal is
SIGTERM: the child stops as on any SIGTERM (a node ends its loop, the bus server removes its socket and folder).
"""
from __future__ import annotations

import ctypes
import os
import signal
import sys

PARENT_ENV = "ABS_HIL_PARENT_PID"
_PR_SET_PDEATHSIG = 1


def child_env(env: dict | None = None) -> dict:
    """The environment of a child of this process: `env` (default ours) naming this process as the parent.
    Children are started as `python -m tools...`, which puts the working folder first on sys.path: a user's
    own `tools` folder there would be imported instead of ours. PYTHONSAFEPATH (Python 3.11+) leaves it out."""
    return {**(os.environ if env is None else env), PARENT_ENV: str(os.getpid()), "PYTHONSAFEPATH": "1"}


def die_with_parent(sig: int = signal.SIGTERM) -> None:
    """In a child started with child_env(): get `sig` when the parent dies (at once if it has died already).
    A process started by hand (no ABS_HIL_PARENT_PID) is left alone."""
    parent = os.environ.get(PARENT_ENV)
    if not parent:
        return
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
        except (OSError, AttributeError):    # no libc prctl: the parent check below still runs once
            pass
    if str(os.getppid()) != parent:
        os.kill(os.getpid(), sig)


STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP)


def raise_interrupt(_signum, _frame):
    raise KeyboardInterrupt


def interrupt_on_stop_signals() -> dict:
    """From now on a stop signal (SIGTERM, SIGHUP) ends the work like Ctrl-C: the run so far is closed and
    summarised, its log kept. Returns the handlers it replaced, for `restore_signals` (before the clean-up, so that
    a second signal cannot cut it short)."""
    return {sig: signal.signal(sig, raise_interrupt) for sig in STOP_SIGNALS}


def restore_signals(previous: dict) -> None:
    for sig, handler in previous.items():
        signal.signal(sig, handler)
