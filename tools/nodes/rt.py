"""What a real-time node asks of the operating system, and a deadline wait that holds to tens of microseconds.

`configure(role)`: SCHED_FIFO at a priority per role (where the OS permits it: root or CAP_SYS_NICE, or an
rtprio limit), else a lower nice value (also privileged), else nothing; the timer slack of the process at
1 ns (PR_SET_TIMERSLACK: a sleep ends when asked rather than up to 50 us later); optionally one CPU
(`ABS_HIL_RT_CPUS`, e.g. "plant=1,abs=0,ema=0,server=0"). Returns what was applied and what was refused, for
summary.json. The kernel's RT throttling (95 % of each second by default) keeps a stuck FIFO task from
locking the machine.

`wait_until(deadline, poll)`: sleeps in `poll(timeout)` (the node's receive, so frames are handled while it
waits) until `SPIN_S` before the deadline, then polls without sleeping until it passes: the wake-up latency of
a sleep (scheduler, timer) never delays the deadline itself.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import time

PRIORITY = {"server": 60, "plant": 55, "ema": 50, "abs": 50, "siggen": 50, "actuator": 50, "intruder": 40}
SPIN_S = 150e-6
_PR_SET_TIMERSLACK = 29


def configure(role: str) -> dict:
    report: dict = {"role": role}
    prio = PRIORITY.get(role, 45)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        report["scheduler"] = f"SCHED_FIFO {prio}"
    except (PermissionError, OSError, AttributeError) as exc:
        report["scheduler"] = "SCHED_OTHER"
        report["scheduler_refused"] = f"SCHED_FIFO {prio}: {exc}"
        try:
            os.setpriority(os.PRIO_PROCESS, 0, -10)
            report["nice"] = -10
        except (PermissionError, OSError):
            report["nice_refused"] = "nice -10: not permitted"
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if libc.prctl(_PR_SET_TIMERSLACK, 1, 0, 0, 0) == 0:
            report["timer_slack_ns"] = 1
    except (OSError, AttributeError):
        report["timer_slack_refused"] = "prctl(PR_SET_TIMERSLACK) unavailable"
    cpus = _cpu_for(role)
    if cpus is not None:
        try:
            os.sched_setaffinity(0, cpus)
            report["cpus"] = sorted(cpus)
        except (OSError, ValueError) as exc:
            report["cpus_refused"] = f"{sorted(cpus)}: {exc}"
    return report


def _cpu_for(role: str) -> set[int] | None:
    spec = os.environ.get("ABS_HIL_RT_CPUS", "")
    for item in spec.split(","):
        name, _, cpu = item.partition("=")
        if name.strip() == role and cpu.strip().isdigit():
            return {int(cpu)}
    return None


def wait_until(deadline: float, poll) -> None:
    """Until the monotonic `deadline`: `poll(timeout)` sleeping up to SPIN_S before it, then without sleeping."""
    now = time.monotonic
    while True:
        remaining = deadline - now()
        if remaining <= 0:
            return
        poll(remaining - SPIN_S if remaining > SPIN_S else 0.0)
