"""Who runs what at base tick k: the one timing rule of every mode (MIL, processes, SocketCAN, the in-process
loops of tests and benches).

- a controller's task runs at k when k is a multiple of its period (from its calibration's ``period_us``;
  bench nodes without one run at the shortest cycle of what they send);
- a message goes out at k when k is a multiple of its DBC ``GenMsgCycleTime`` (in base ticks), carrying the
  values of the sender's latest task run; the plant sends its sensor frames the same way and its tick frames
  every base tick.

The periods are derived once, at node build time, and checked against the DBC: a task slower than a
message it sends (which would repeat stale values on the bus) or a period that is not a whole number of
base ticks is a configuration error, reported before anything starts.
"""
from __future__ import annotations

from dataclasses import dataclass

from tools.errors import UserError
from tools.frames import BASE_PERIOD_MS, MessageCodec

BASE_PERIOD_US = BASE_PERIOD_MS * 1000


@dataclass(frozen=True)
class TaskSchedule:
    node: str
    period_ticks: int
    tx: tuple[MessageCodec, ...]

    def runs_at(self, tick: int) -> bool:
        return tick % self.period_ticks == 0

    def sends_at(self, tick: int) -> list[MessageCodec]:
        return [c for c in self.tx if c.period_ticks and tick % c.period_ticks == 0]


def task_schedule(node: str, tx: list[MessageCodec], period_us: int | None = None,
                  source: str = "calibration") -> TaskSchedule:
    """The schedule of a controller task sending `tx`, checked against the DBC cycle times."""
    cycles = [c.period_ticks for c in tx if c.period_ticks]
    if period_us is None:
        if not cycles:
            raise UserError(f"node {node}: sends no cyclic message, so it has no task period; give period_us")
        period_ticks = min(cycles)
    else:
        if period_us <= 0 or period_us % BASE_PERIOD_US:
            raise UserError(f"node {node}: period_us = {period_us} in its {source} is not a whole number of "
                            f"{BASE_PERIOD_US} us base ticks: use a multiple of {BASE_PERIOD_US}")
        period_ticks = period_us // BASE_PERIOD_US
    for c in tx:
        if c.period_ticks and c.period_ticks % period_ticks:
            raise UserError(f"node {node}: its task period {period_ticks * BASE_PERIOD_MS} ms ({source}) does not "
                            f"divide the DBC cycle of {c.name} ({c.cycle_ms} ms): the frame would repeat stale "
                            f"values; make period_us a divisor of {c.cycle_ms * 1000}")
    return TaskSchedule(node, period_ticks, tuple(tx))
