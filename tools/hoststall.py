"""A real-time run whose host stalled says so (issue 17).

A stall of the machine, not of the bench: a plant tick that started more than HOST_STALL_MS late (the plant's
own clock, tools/nodes/engine.py), or a node whose frames stopped for more than HOST_STALL_MS beyond its shortest
cycle while the plant ran on (`HostWatch`, fed by the recorder with each frame's arrival time). Both are listed in
summary.json `host_stalls` with their simulated time and length. The ABS's FAILSAFE_PILOT episodes are listed in
`failsafe_episodes`; one that starts within the E2E window after a stall ends (E2E `window` cycles of the ABS's
2 ms period: the longest a lost message takes to be declared INVALID) is marked `after_host_stall`, and the
run's line says which it was. Lockstep runs have neither (a lockstep tick waits for every node).
"""
from __future__ import annotations

from tools.frames import BASE_PERIOD_MS

HOST_STALL_MS = 2.0        # a tick this late, or a node this long silent beyond its cycle: the host stalled it
FAILSAFE_PILOT = 3         # ABS_STATUS.Mode (firmware/abs: FAILSAFE_PILOT)
ABS_PERIOD_MS = 2.0
SHOWN_EPISODES = 3         # on the run's line; summary.json lists all


class HostWatch:
    """Real time, in the recorder: each node's silences (gaps in its frames' arrival) and the ABS's
    FAILSAFE_PILOT episodes (ABS_STATUS.Mode as the bus monitor accepted it), in simulated time."""

    def __init__(self, db) -> None:
        self.sender = {c.frame_id: c.senders[0] for c in db.by_id.values() if c.senders}
        cycle: dict[str, int] = {}
        for c in db.by_id.values():
            if c.senders and c.period_ticks > 0:
                cycle[c.senders[0]] = min(cycle.get(c.senders[0], c.period_ticks), c.period_ticks)
        self.limit = {node: (ticks * BASE_PERIOD_MS + HOST_STALL_MS) / 1000.0 for node, ticks in cycle.items()}
        self.last: dict[str, float] = {}
        self.silences: list[dict] = []
        self.episodes: list[dict] = []
        self._open: dict | None = None

    def frame(self, fid: int, arrived: float, sim_t: float) -> None:
        node = self.sender.get(fid)
        limit = self.limit.get(node)
        if limit is None:
            return
        last = self.last.get(node)
        self.last[node] = arrived
        if last is not None and arrived - last > limit:
            gap = arrived - last
            self.silences.append({"node": node.lower(), "t_s": round(max(0.0, sim_t - gap), 3),
                                  "length_ms": round(1000.0 * gap, 2), "kind": "silent"})

    def mode(self, sim_t: float, mode: float, v_mps: float) -> None:
        if mode == FAILSAFE_PILOT:
            if self._open is None:
                self._open = {"t_s": round(sim_t, 3), "v_mps": round(v_mps, 2) if v_mps == v_mps else None}
        elif self._open is not None:
            self._close(sim_t)

    def _close(self, sim_t: float) -> None:
        self._open["duration_s"] = round(sim_t - self._open["t_s"], 3)
        self.episodes.append(self._open)
        self._open = None

    def results(self, sim_t: float) -> dict:
        if self._open is not None:
            self._close(sim_t)
        return {"silences": self.silences, "failsafe_episodes": self.episodes}


def plant_stalls(lateness: list[float], period_s: float) -> list[dict]:
    """The plant's ticks that started more than HOST_STALL_MS late, one entry per stall (the late ticks after it,
    as the loop catches up, are the same stall): its first tick's time and the longest lateness."""
    out: list[dict] = []
    stalled = False
    for k, late in enumerate(lateness):
        if late * 1000.0 > HOST_STALL_MS:
            if not stalled:
                out.append({"node": "plant", "t_s": round(k * period_s, 3), "length_ms": 0.0, "kind": "late tick"})
            out[-1]["length_ms"] = max(out[-1]["length_ms"], round(1000.0 * late, 2))
            stalled = True
        else:
            stalled = False
    return out


def mark(episodes: list[dict], stalls: list[dict], e2e_window_cycles: int) -> list[dict]:
    """Each FAILSAFE_PILOT episode with `after_host_stall`: the stall it started within the E2E window of, or None."""
    window = e2e_window_cycles * ABS_PERIOD_MS / 1000.0
    out = []
    for ep in episodes:
        cause = next((s for s in stalls if s["t_s"] <= ep["t_s"] <= s["t_s"] + s["length_ms"] / 1000.0 + window),
                     None)
        out.append({**ep, "after_host_stall": cause})
    return out


def line(summary: dict) -> str:
    """What the run's line says of them ('' in lockstep and in a real-time run without either)."""
    stalls, episodes = summary.get("host_stalls") or [], summary.get("failsafe_episodes") or []
    parts = []
    if stalls:
        worst = max(stalls, key=lambda s: s["length_ms"])
        what = "late" if worst["kind"] == "late tick" else "silent"
        parts.append(f"host stalls {len(stalls)} (longest: {worst['node']} {what} {worst['length_ms']:g} ms at "
                     f"{worst['t_s']:g} s)")
    for ep in episodes[:SHOWN_EPISODES]:
        where = "at standstill" if ep.get("v_mps") is not None and ep["v_mps"] < 0.5 else \
            f"at {ep['v_mps']:g} m/s" if ep.get("v_mps") is not None else ""
        cause = ep.get("after_host_stall")
        why = (f"after a host stall ({cause['node']} {'late' if cause['kind'] == 'late tick' else 'silent'} "
               f"{cause['length_ms']:g} ms): the machine, not the bench") if cause else "not after a host stall"
        parts.append(f"FAILSAFE_PILOT {ep['duration_s']:g} s from {ep['t_s']:g} s {where} {why}".replace("  ", " "))
    if len(episodes) > SHOWN_EPISODES:
        after = sum(1 for ep in episodes if ep.get("after_host_stall"))
        parts.append(f"{len(episodes)} FAILSAFE_PILOT episodes in all, {after} after a host stall (summary.json)")
    return "; ".join(parts)
