"""MIL: every node in one process, the same nodes and lockstep tick as the separate processes
(tools/nodes/engine.py): on the in-process frame router, or on python-can's virtual interface."""
from __future__ import annotations

import json
import os
import resource
import time
from pathlib import Path

from tools.frames import BASE_PERIOD_MS, BUSES, BusDatabase
from tools.launcher import finish_run, preflight, prepare_out
from tools.lifecycle import interrupt_on_stop_signals, restore_signals
from tools.nodes import build, engine
from tools.scenario import RunConfig

INPROCESS = "inprocess"          # RunConfig.buses interface of the in-process router (not a python-can interface)


def inprocess_buses() -> dict:
    return {b: {"interface": INPROCESS, "channel": b, "bitrate": None, "kwargs": {}} for b in BUSES}


def build_nodes(cfg: RunConfig, db: BusDatabase, inproc: build.InProcess | None = None):
    """The plant and the controller nodes of `cfg`, for one process."""
    roles = list(cfg.controller_roles) + list(cfg.fault_nodes)      # the intruder: one more node on the router
    controllers = [build.make_controller_node(role, cfg, db, inproc) for role in roles]
    plant = build.make_plant_node(cfg, db, {b: b for b in BUSES}, inproc)
    return plant, controllers


def _ticking(progress, every: int = 100):
    """engine.run_inprocess's should_exit, reporting the simulated time to `progress` every `every` ticks."""
    from tools.frames import BASE_PERIOD_MS

    count = 0

    def check() -> bool:
        nonlocal count
        count += 1
        if count % every == 0:
            progress(count * BASE_PERIOD_MS / 1000.0)
        return False

    return check


def check_mil_faults(cfg: RunConfig) -> None:
    """MIL takes every fault but those of node processes (kill, stop, restart)."""
    from tools.errors import UserError
    from tools.faults import NODE_TYPES

    node_faults = sorted({f.get("type") for f in cfg.faults if isinstance(f, dict) and f.get("type") in NODE_TYPES})
    if node_faults:
        raise UserError(f"faults of type {', '.join(node_faults)} need the nodes as separate processes: leave out "
                        "--mil (mil = false in a campaign)")


def run_mil(cfg: RunConfig, progress=None, empty_out: bool = False) -> dict:
    check_mil_faults(cfg)
    preflight(cfg)
    out = prepare_out(Path(cfg.out), empty_out)
    cfg.save(out / "run_config.json")
    db = BusDatabase.shared()
    started = time.monotonic()
    plant = None
    controllers: list = []
    links: list = []
    loop_s = None
    failure = failed_role = None
    interrupted = False
    # a stop signal ends the run like Ctrl-C (the launcher's way): closed, summarised, its log kept
    previous = interrupt_on_stop_signals()
    try:
        virtual = any(spec.get("interface") == "virtual" for spec in cfg.buses.values())
        if virtual:
            from tools.canbus import open_link

            controllers = [build.make_controller_node(role, cfg, db)
                           for role in list(cfg.controller_roles) + list(cfg.fault_nodes)]
            pairs = [(node, open_link({b: cfg.bus_spec(b) for b in node.buses})) for node in controllers]
            plant_link = open_link({b: cfg.bus_spec(b) for b in BUSES})
            links = [link for _, link in pairs] + [plant_link]
            plant = build.make_plant_node(cfg, db, {b: b for b in BUSES})     # private channel names: log the buses
            loop_started = time.monotonic()
            engine.run_virtual(plant, plant_link, pairs)
            loop_s = time.monotonic() - loop_started
        else:
            plant, controllers = build_nodes(cfg, db, build.InProcess(write_files=True))
            loop_started = time.monotonic()
            engine.run_inprocess(plant, controllers, _ticking(progress) if progress else (lambda: False))
            loop_s = time.monotonic() - loop_started
    except KeyboardInterrupt:            # Ctrl-C: the run so far, closed and summarised like a finished one
        interrupted = True
    except build.LawFailed as exc:       # the run ends there, as the node process would
        failed_role = exc.role
        failure = f"node {exc.role}: {exc} at {plant.ticks * BASE_PERIOD_MS / 1000:.3f} s simulated"
    finally:
        restore_signals(previous)
        shared = {"pid": os.getpid(), "cpu_time_s": round(time.process_time(), 3),   # one process for all
                  "peak_rss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
                  "wall_time_s": round(time.monotonic() - started, 3)}
        if plant is not None:
            plant.close()
            (out / "node-plant.json").write_text(json.dumps({**plant.stats(), **shared, "loop_wall_s": loop_s}))
        for node in controllers:
            (out / f"node-{node.name}.json").write_text(json.dumps({**node.stats(), **shared}))
        for link in links:
            link.close()
    wall = time.monotonic() - started
    codes = {"plant": 0, **{node.name: 1 if node.name == failed_role else 0 for node in controllers}}
    summary = finish_run(cfg, out, wall, "mil", codes, failure, interrupted)
    if cfg.faults:
        from tools.faultrun import add_fault_report

        summary = add_fault_report(cfg, summary, codes, [])
    return summary
