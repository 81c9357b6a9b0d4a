"""Process entry of one node: opens its buses, says ready, runs its loop, writes its stats, exits.

Exit codes: 0 done, 1 crashed (traceback on stderr), 2 user error (one line on stderr),
3 stopped by a signal before the run ended.
"""
from __future__ import annotations

import json
import os
import resource
import signal
import sys
import time
import traceback
from pathlib import Path

from tools.canbus import BusFailure, HostLink, open_link
from tools.frames import BusDatabase
from tools.nodes import build, engine
from tools.scenario import RunConfig


JOIN_TIMEOUT_S = 60.0     # a hosting plant waits this long for the run's other nodes to join its bus
HAND_JOIN_S = 10.0        # a plant started by hand against a bus server waits this long for its controllers
HOST_LINGER_S = 2.0       # ... and at the end this long for them to hang up
STOP_LINGER_S = 0.5       # ... or, stopped by a signal (the others get one too), this long


def stats_path(out: Path, role: str) -> Path:
    return out / f"node-{role}.json"


def run_node(role: str, cfg: RunConfig, announce=lambda: None) -> dict:
    db = BusDatabase.shared()
    stop = {"flag": False}

    def _on_signal(_signum, _frame):
        stop["flag"] = True

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    should_exit = lambda: stop["flag"]  # noqa: E731
    if role == "plant" and os.environ.get(PROGRESS_ENV):
        should_exit = _reporting(should_exit)
    out = Path(cfg.out)
    node = None
    link = None
    stats: dict = {"name": role, "pid": os.getpid()}
    previous = _previous_incarnation(out, role)
    started = time.monotonic()
    try:
        if role == "plant":
            buses = db.buses_of("PLANT") + [b for b in db.buses_of("MOTOR_DRIVE") if b not in db.buses_of("PLANT")]
            if cfg.bus_host:
                # listening before anything else, so that the others connect now; the folder is the launcher's
                link = HostLink(cfg.bus_host, buses, remove_dir=cfg.bus_host_remove_dir)
            else:
                link = open_link({b: cfg.bus_spec(b) for b in buses}, node=role, roster=True)
            node = build.make_plant_node(cfg, db, link.log_channels)
            announce()
            if cfg.bus_host:
                link.wait_for_nodes(expected_nodes(cfg.bus_host_nodes), JOIN_TIMEOUT_S, should_exit)
            elif hasattr(link, "wait_for_nodes"):
                # started by hand (README): the controllers started a moment before may still be importing; the
                # ones that do not come in time are reported lost as before
                link.wait_for_nodes(expected_nodes(list(cfg.controller_roles)), HAND_JOIN_S, should_exit)
            loop_started = time.monotonic()
            if cfg.realtime:
                jitter = engine.run_plant_realtime(node, link, should_exit, stats)
                stats["jitter"] = jitter.summary()
                stats["host_stalls"] = jitter.stalls()
                if os.environ.get("ABS_HIL_JITTER_DUMP"):
                    jitter.dump(os.environ["ABS_HIL_JITTER_DUMP"])
            else:
                engine.run_plant_lockstep(node, link, cfg.tick_timeout_s, should_exit)
            stats["loop_wall_s"] = round(time.monotonic() - loop_started, 4)
        else:
            node = build.make_controller_node(role, cfg, db)
            link = open_link({b: cfg.bus_spec(b) for b in node.buses}, node=role)
            announce()
            try:
                engine.run_controller(node, link, cfg.realtime, lambda: stop["flag"], stats)
            except BusFailure:
                if not stop["flag"]:
                    raise                   # else: stopped, and the plant that hosted the bus has closed it
        stats["interrupted"] = stop["flag"]
    except Exception as exc:
        from tools.nodes.controller_node import PlannedFault

        if isinstance(exc, PlannedFault):
            stats["planned_fault"] = {"type": exc.kind, "tick": exc.tick, "index": exc.index}
        raise
    finally:
        if node is not None:
            if role == "plant":
                node.close()                 # flushes the last tick's frames before they are counted
            stats.update(node.stats())
            stats["pid"] = os.getpid()
            if previous:
                _add_previous(stats, previous)
        stats["wall_time_s"] = round(time.monotonic() - started, 3)
        stats["cpu_time_s"] = round(time.process_time(), 3)
        stats["peak_rss_kb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        if isinstance(link, HostLink):
            # the others answer the stop tick and hang up before the bus goes (after a stop signal, which the
            # launcher sends them too, a shorter wait)
            link.close(HOST_LINGER_S if node is not None and node.stop_sent and not stop["flag"] else STOP_LINGER_S)
        elif link is not None:
            link.close()
        if out.is_dir() and link is not None:      # connected: a node that never was leaves no stats file
            stats_path(out, role).write_text(json.dumps(stats, indent=2))
    return stats


NODE_PIDS_ENV = "ABS_HIL_NODE_PIDS"   # role:pid,... of the nodes a hosting plant waits for (set by the launcher)


def expected_nodes(roles: list[str]) -> dict[str, int | None]:
    """The nodes a hosting plant waits for: its run's roles, each with the pid the launcher started it with
    (ABS_HIL_NODE_PIDS, role:pid,...), or any pid for a role the launcher did not name."""
    pids = {}
    for item in os.environ.get(NODE_PIDS_ENV, "").split(","):
        role, sep, pid = item.partition(":")
        if sep and pid.isdigit():
            pids[role] = int(pid)
    return {role: pids.get(role) for role in roles}


PROGRESS_ENV = "ABS_HIL_PROGRESS_LINES"   # set by the launcher: the plant writes "t <ticks>" lines on stdout
PROGRESS_EVERY = 100                       # ticks between two progress lines (0.1 s simulated)


def _reporting(should_exit, every: int = PROGRESS_EVERY):
    """`should_exit` (called once per tick by the plant's loops) that also writes the tick count to stdout
    every `every` ticks, for the launcher's progress bar."""
    count = 0

    def check() -> bool:
        nonlocal count
        count += 1
        if count % every == 0:
            try:
                os.write(1, b"t %d\n" % count)
            except OSError:           # the launcher is gone: the stop signal follows
                pass
        return should_exit()

    return check


RESTART_EXIT = 75     # a planned "restart" fault: the fault runner starts the node again


def _previous_incarnation(out: Path, role: str) -> dict | None:
    """A restarted node (ABS_HIL_RESTART=1) adds its earlier incarnations' counts to its own."""
    if not os.environ.get("ABS_HIL_RESTART"):
        return None
    try:
        return json.loads(stats_path(out, role).read_text())
    except (OSError, ValueError):
        return None


def _add_previous(stats: dict, previous: dict) -> None:
    for key in ("frames_tx", "frames_rx", "frames_rejected"):
        stats[key] = stats.get(key, 0) + previous.get(key, 0)
    reasons = dict(stats.get("rejected_by_reason", {}))
    for k, v in previous.get("rejected_by_reason", {}).items():
        reasons[k] = reasons.get(k, 0) + v
    stats["rejected_by_reason"] = reasons
    stats["incarnations"] = previous.get("incarnations", [])[-10:] + [
        {k: previous.get(k) for k in ("pid", "planned_fault", "frames_tx", "ticks_run")}]


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print("usage: python -m tools.nodes ROLE RUN_CONFIG.json", file=sys.stderr)
        return 2
    role, config_path = argv
    from tools.lifecycle import die_with_parent

    die_with_parent()                 # a node never outlives its launcher (SIGKILL, closed terminal)
    cfg = RunConfig.load(Path(config_path))

    def announce() -> None:
        print("ready", flush=True)

    from tools.cli import user_error_types

    profile = os.environ.get("ABS_HIL_PROFILE_DIR")   # developers: cProfile each node into this folder
    try:
        if profile:
            import cProfile

            profiler = cProfile.Profile()
            try:
                stats = profiler.runcall(run_node, role, cfg, announce)
            finally:
                profiler.dump_stats(os.path.join(profile, f"{role}.prof"))
        else:
            stats = run_node(role, cfg, announce)
    except user_error_types() as exc:
        print(f"{role}: error: {exc}", file=sys.stderr)
        return 2
    except (BusFailure, TimeoutError, build.LawFailed) as exc:
        print(f"{role}: {exc}", file=sys.stderr)
        return 1
    except Exception as exc:
        from tools.nodes.controller_node import PlannedFault

        if not isinstance(exc, PlannedFault):
            traceback.print_exc()
            return 1
        print(f"{role}: {exc}", file=sys.stderr, flush=True)
        if exc.kind == "kill":
            os.kill(os.getpid(), signal.SIGKILL)
        return RESTART_EXIT if exc.kind == "restart" else 0
    return 3 if stats.get("interrupted") else 0
