"""`abs-hil run`: start the bus server (default bus), the controller nodes and the plant as separate
OS processes, watch them, stop them cleanly (Ctrl-C included), and write the run's summary.

Children get their own session so that Ctrl-C reaches only the launcher, which then stops the
plant first (it owns time and the bus log), then the controllers, then the bus server.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import time
from collections import deque
from pathlib import Path

from tools.errors import UserError
from tools.frames import BusDatabase
from tools.lifecycle import interrupt_on_stop_signals, restore_signals
from tools.scenario import RunConfig

# How long a node may take to import and open its buses (Python is ~10x slower in the test VM).
READY_TIMEOUT_S = float(os.environ.get("ABS_HIL_READY_TIMEOUT", "300" if os.environ.get("ABS_HIL_IN_VM") else "60"))
STOP_GRACE_S = 5.0


def node_env(extra: dict | None = None) -> dict:
    """A node process's environment: ours, this process as its parent (it dies with us: tools/lifecycle.py), and
    the plant's progress lines on (read by `follow_progress`)."""
    from tools.lifecycle import child_env
    from tools.nodes.process import PROGRESS_ENV

    return child_env({**os.environ, "PYTHONUNBUFFERED": "1", PROGRESS_ENV: "1", **(extra or {})})


class NodeProcess:
    """One node as a child process (`python -m tools.nodes ROLE RUN_CONFIG`), its stderr in OUT/node-ROLE.stderr.log
    (appended to with `stderr_mode` "a": a restarted node keeps its first life's lines)."""

    def __init__(self, role: str, cfg_path: Path, out: Path, extra_env: dict | None = None,
                 stderr_mode: str = "w") -> None:
        self.role = role
        self.stderr_path = out / f"node-{role}.stderr.log"
        self._stderr = open(self.stderr_path, stderr_mode)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "tools.nodes", role, str(cfg_path)],
            stdout=subprocess.PIPE, stderr=self._stderr, start_new_session=True, env=node_env(extra_env),
        )

    def wait_ready(self, timeout: float) -> None:
        import select

        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise NodeDied(self)
            ready, _, _ = select.select([self.proc.stdout], [], [], 0.1)
            if ready:
                line = self.proc.stdout.readline()
                if line.strip() == b"ready":
                    return
                if not line:
                    raise NodeDied(self)
        raise UserError(f"node {self.role} did not get ready within {timeout:.0f} s; see {self.stderr_path}")

    def last_stderr(self, lines: int = 5) -> str:
        self._stderr.flush()
        try:
            tail = deque(self.stderr_path.read_text(errors="replace").splitlines(), maxlen=lines)
        except OSError:
            return ""
        return "\n".join(tail)

    def stop(self, sig: int = signal.SIGTERM) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.send_signal(sig)
            except ProcessLookupError:
                pass

    def close(self) -> None:
        if self.proc.stdout:
            self.proc.stdout.close()
        self._stderr.close()


class NodeDied(Exception):
    def __init__(self, node: NodeProcess) -> None:
        self.node = node
        try:
            code = node.proc.wait(STOP_GRACE_S)
        except subprocess.TimeoutExpired:
            code = None
        super().__init__(f"node {node.role} (pid {node.proc.pid}) exited with code {code}")


def _socket_place(path: str | None) -> tuple[str | None, str]:
    """(private folder or None, socket path): the user's `path` (--bus-socket), else one in a new private folder."""
    if path:
        return None, os.path.abspath(path)
    folder = tempfile.mkdtemp(prefix="abs-hil-bus-")
    return folder, os.path.join(folder, "bus.sock")


class BusServer:
    """The default bus's relay process, on a Unix socket in a private temporary directory (or at `path`)."""

    def __init__(self, realtime: bool = False, path: str | None = None) -> None:
        self.dir, self.path = _socket_place(path)
        read_fd, write_fd = os.pipe()
        # the server also watches a pipe of ours: its other end closes when we die, on any system
        self._parent_r, self._parent_w = os.pipe()
        args = [sys.executable, "-m", "tools.busserver", self.path, str(write_fd), str(self._parent_r)] + (
            ["--remove-dir"] * (self.dir is not None)) + (["--realtime"] * realtime)
        from tools.lifecycle import child_env

        self.proc = subprocess.Popen(args, pass_fds=(write_fd, self._parent_r), start_new_session=True,
                                     env=child_env())
        os.close(write_fd)
        os.close(self._parent_r)
        import select

        ready, _, _ = select.select([read_fd], [], [], 30.0)
        line = os.read(read_fd, 4096) if ready else b""
        ok = line.startswith(b"ready")
        self.realtime_setup = json.loads(line[6:]) if ok and line[6:].strip() else None
        os.close(read_fd)
        if not ok:
            self.stop()
            raise UserError("the default bus server did not start; run with --debug and see its stderr")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(STOP_GRACE_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self._parent_w is not None:
            os.close(self._parent_w)
            self._parent_w = None
        _remove_place(self.dir, self.path)


class HostedBus:
    """The default bus of a lockstep run, hosted by the plant node: a private folder for its socket, or the
    user's path (the plant listens there and removes the socket; the private folder goes here)."""

    realtime_setup = None

    def __init__(self, path: str | None = None) -> None:
        self.dir, self.path = _socket_place(path)

    def stop(self) -> None:
        _remove_place(self.dir, self.path)


def _remove_place(folder: str | None, path: str) -> None:
    """A bus's socket, gone with the bus (in case its process could not remove it), and its private folder."""
    if folder is not None:
        shutil.rmtree(folder, ignore_errors=True)
        return
    try:
        if stat.S_ISSOCK(os.lstat(path).st_mode):
            os.unlink(path)
    except OSError:
        pass


def prepare_out(out: Path, empty: bool = False) -> Path:
    """The run's folder, after the run's checks: emptied first when `empty` (a command line's --overwrite of
    earlier work, tools/outdir.py), writable, without the files of an earlier incarnation of this run."""
    from tools.progress import writable_folder

    if empty:
        from tools.outdir import clear_out

        clear_out(out)
    writable_folder(str(out))
    for stale in list(out.glob("node-*.json")) + list(out.glob("node-*.stderr.log")) + [out / "summary.json"]:
        stale.unlink(missing_ok=True)
    return out


def preflight(cfg: RunConfig) -> None:
    """Find the user's mistakes before any process starts: plant configuration, calibrations, buses."""
    from plant_sim import load_config
    from tools.canbus import LOCAL_INTERFACE, open_port
    from tools.nodes import build

    load_config(path=cfg.plant_config, runway=cfg.runway)
    db = BusDatabase.shared()
    for role in cfg.controller_roles:
        build.make_controller_node(role, cfg, db)
    for name in cfg.buses:
        spec = cfg.bus_spec(name)
        if spec.interface not in (LOCAL_INTERFACE, "virtual", "inprocess"):
            open_port(spec, name).close()


def follow_progress(plant: NodeProcess, progress) -> "threading.Thread":
    """Read the plant's progress lines ("t <ticks>", tools/nodes/process.py) until it exits, calling
    `progress(simulated seconds)` for each (if given); always drains the pipe so that the plant never blocks."""
    import threading

    from tools.frames import BASE_PERIOD_MS

    def follow() -> None:
        try:
            for line in plant.proc.stdout:
                if progress is not None and line.startswith(b"t "):
                    try:
                        progress(int(line[2:]) * BASE_PERIOD_MS / 1000.0)
                    except ValueError:
                        pass
        except (OSError, ValueError):    # the pipe was closed under us: the run is over
            pass

    thread = threading.Thread(target=follow, name="plant-progress", daemon=True)
    thread.start()
    return thread


def launch(cfg: RunConfig, start_server: bool, extra_roles=(), node_class=None, watch=None, progress=None,
           empty_out: bool = False):
    """Start the bus server (if asked), the controllers and `extra_roles`, then the plant; watch them with
    `watch(nodes, cfg_path)` (default: stop at the first unexpected death); stop them all; write the summary.
    `progress(simulated seconds)` is called as the plant's time advances; `empty_out`: prepare_out's. Returns
    (summary, exit code per role)."""
    node_class = node_class or NodeProcess
    preflight(cfg)                   # the user's mistakes before anything is written or started
    out = prepare_out(Path(cfg.out), empty_out)
    # A lockstep run hosts the default bus in the plant's process (tools.canbus.HostLink); real time keeps the
    # relay in a process of its own, at its own real-time priority.
    hosted = start_server and not cfg.realtime
    server = (HostedBus(cfg.bus_socket) if hosted else BusServer(cfg.realtime, cfg.bus_socket)) if start_server \
        else None
    if server is not None:
        for spec in cfg.buses.values():
            spec["kwargs"] = {**spec.get("kwargs", {}), "socket": server.path}
    if hosted:
        cfg.bus_host = server.path
        cfg.bus_host_remove_dir = server.dir is not None
        cfg.bus_host_nodes = list(cfg.controller_roles) + list(extra_roles)
        for spec in cfg.buses.values():          # the others start with the plant: wait for its socket as long
            spec["kwargs"]["connect_timeout"] = READY_TIMEOUT_S      # as for a node to get ready
    cfg_path = out / "run_config.json"
    cfg.save(cfg_path)
    nodes: list[NodeProcess] = []
    failure: str | None = None
    interrupted = False
    started = time.monotonic()
    previous = interrupt_on_stop_signals()
    follower = None
    try:
        for role in list(cfg.controller_roles) + list(extra_roles):
            nodes.append(node_class(role, cfg_path, out))
        if hosted:
            # all at once: the others connect as soon as the plant listens; the plant starts time once the nodes
            # started here (these pids) have joined, whoever else (a listener) is on the bus
            from tools.nodes.process import NODE_PIDS_ENV

            pids = ",".join(f"{n.role}:{n.proc.pid}" for n in nodes)
            nodes.insert(0, node_class("plant", cfg_path, out, extra_env={NODE_PIDS_ENV: pids}))
        for node in nodes:
            node.wait_ready(READY_TIMEOUT_S)
        if not hosted:
            nodes.insert(0, node_class("plant", cfg_path, out))
            nodes[0].wait_ready(READY_TIMEOUT_S)
        plant = nodes[0]
        follower = follow_progress(plant, progress)
        failure = watch(nodes, cfg_path) if watch else _watch(nodes)
    except NodeDied as exc:
        failure = _describe_death(exc.node)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        restore_signals(previous)
        _stop_all(nodes)
        if server is not None:
            server.stop()
        if follower is not None:
            follower.join(STOP_GRACE_S)
        for node in nodes:
            node.close()
    wall = time.monotonic() - started
    exit_codes = {n.role: n.proc.returncode for n in nodes}
    extra = {"realtime_setup": {"server": server.realtime_setup}} if server is not None and server.realtime_setup else {}
    return finish_run(cfg, out, wall, "multi-process", exit_codes, failure, interrupted, extra), exit_codes


def _watch(nodes: list[NodeProcess]) -> str | None:
    plant = nodes[0]
    while True:
        for node in nodes:
            code = node.proc.poll()
            if code is None:
                continue
            if code != 0:
                return _describe_death(node)
            if node is plant:
                failed = await_controllers(nodes[1:], lambda other, code: code not in (None, 0))
                return _describe_death(failed) if failed else None
        time.sleep(0.05)


def await_controllers(others: list[NodeProcess], failed) -> NodeProcess | None:
    """Time is over: the controllers answer the stop tick and exit on their own within STOP_GRACE_S.
    Returns the first whose exit code `failed(node, code)` calls a failure."""
    deadline = time.monotonic() + STOP_GRACE_S
    for other in others:
        try:
            other.proc.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            pass
        if failed(other, other.proc.poll()):
            return other
    return None


def _describe_death(node: NodeProcess) -> str:
    try:
        code = node.proc.wait(STOP_GRACE_S)
    except subprocess.TimeoutExpired:
        code = node.proc.poll()
    tail = node.last_stderr()
    msg = f"node {node.role} (pid {node.proc.pid}) exited with code {code}"
    if tail and "\n" not in tail:             # the node said what happened in one line
        return f"{msg}: {tail}"
    return msg + (f"; last stderr lines:\n{tail}" if tail else "")


def _stop_all(nodes: list[NodeProcess]) -> None:
    # every node at once (plant first: it owns time and the bus log), so that the controllers are stopping too when
    # a plant that hosts the bus closes it
    for node in nodes:
        node.stop()
    for node in nodes:
        try:
            node.proc.wait(STOP_GRACE_S)
        except subprocess.TimeoutExpired:
            node.proc.kill()
            node.proc.wait()


def finish_run(cfg: RunConfig, out: Path, wall_time_s: float, transport_mode: str,
               exit_codes: dict[str, int | None], failure: str | None, interrupted: bool,
               extra: dict | None = None) -> dict:
    """Merge the nodes' stats (outputs and metrics were computed during the run) into summary.json."""
    stats = {}
    for role in ["plant"] + list(cfg.controller_roles):
        path = out / f"node-{role}.json"
        stats[role] = json.loads(path.read_text()) if path.exists() else {"name": role}
    plant = stats["plant"]
    nodes = []
    for role, st in stats.items():
        nodes.append({
            "name": role,
            "pid": st.get("pid"),
            "exit_code": exit_codes.get(role),
            "frames_tx": st.get("frames_tx", 0),
            "frames_rx": st.get("frames_rx", 0),
            "frames_rejected": st.get("frames_rejected", 0),
            "rejected_by_reason": st.get("rejected_by_reason", {}),
            "cpu_time_s": st.get("cpu_time_s"),
            "peak_rss_kb": st.get("peak_rss_kb"),
            **({"xcp": st["xcp"]} if "xcp" in st else {}),
        })
    first_bus = next(iter(cfg.buses.values()), {})
    metrics = dict(plant.get("metrics") or {})
    loop_s = plant.get("loop_wall_s")
    summary = {
        "transport": first_bus.get("interface") or "python-can config",
        "process_mode": transport_mode,
        "time_mode": "realtime" if cfg.realtime else "lockstep",
        "mode": cfg.mode,
        "runway": cfg.runway,
        "initial_speed_mps": cfg.speed,
        "abs": cfg.abs_variant if cfg.mode == "run" else "siggen",
        "abs_runway": _abs_runway_line(cfg),
        "ema": cfg.ema_variant,
        "sim_time_s": plant.get("sim_time_s"),
        "wall_time_s": round(wall_time_s, 3),
        "realtime_factor": round(plant.get("sim_time_s", 0) / wall_time_s, 3) if wall_time_s > 0 else None,
        "loop_wall_s": loop_s,
        "loop_realtime_factor": round(plant.get("sim_time_s", 0) / loop_s, 3) if loop_s else None,
        "stop_time_s": plant.get("stop_time_s"),
        "stop_distance_m": plant.get("stop_distance_m"),
        # max_slip: the all-speeds maximum (kept for one release; max_slip_all_speeds says what it is)
        "max_slip": metrics.get("max_slip_all_speeds"),
        "max_slip_all_speeds": metrics.get("max_slip_all_speeds"),
        "max_slip_above_10ms": metrics.get("max_slip_above_10ms"),
        "max_slip_active": metrics.get("max_slip_active"),
        "deadline_misses": plant.get("deadline_misses", 0),
        "missed_by_node": plant.get("missed_by_node", {}),
        "frames_rejected": sum(n["frames_rejected"] for n in nodes),
        "log_frames": plant.get("log_frames", 0),
        "signals_rows": plant.get("signals_rows", 0),
        "nodes": nodes,
        "failure": failure,
        "interrupted": interrupted,
        "outputs": {"bus_log": cfg.log_name, "plant_csv": "plant.csv", "signals_csv": "signals.csv"} if cfg.record == "full"
        else {"plant_csv": "plant.csv (every 10 ms)"},
        "record": cfg.record,
        # every change of a characteristic by XCP (tools/nodes/xcp_slave.py), in the order of simulated time
        "calibration_changes": calibration_changes(stats),
    }
    if "jitter" in plant:
        summary["tick_jitter_ms"] = plant["jitter"]
        ticks = plant.get("ticks") or 0
        summary["deadline_miss_fraction"] = round(summary["deadline_misses"] / ticks, 6) if ticks else None
        setup = {role: st["realtime_setup"] for role, st in stats.items() if st.get("realtime_setup")}
        setup.update((extra or {}).get("realtime_setup", {}))
        summary["realtime_setup"] = setup
        from tools.hoststall import mark

        watch = plant.get("host_watch") or {}
        stalls = plant.get("host_stalls", []) + watch.get("silences", [])
        summary["host_stalls"] = sorted(stalls, key=lambda s: s["t_s"])
        summary["failsafe_episodes"] = mark(watch.get("failsafe_episodes", []), summary["host_stalls"],
                                            (cfg.e2e or {}).get("window", 10))
    if plant.get("bus_load"):
        summary["bus_load"] = plant["bus_load"]
    if cfg.mode == "ema-bench":
        from tools.runmetrics import rounded

        summary.update(rounded(metrics))
    else:
        summary["metrics"] = metrics
        summary.update(ideal_stop(cfg, metrics.get("v_cutout_mps")))
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def _abs_runway_line(cfg: RunConfig) -> str | None:
    from tools.nodes.build import abs_runway_line

    return abs_runway_line(cfg)


def calibration_changes(stats: dict) -> list[dict]:
    """The nodes' calibration changes, by tick; a change a campaign's calibration step made (the plant's scripted
    master names it, tools/nodes/xcp_master.py) is marked who = "campaign"."""
    steps = {(s["ecu"], s["name"], s["tick"]) for s in stats.get("plant", {}).get("calibration_steps", [])}
    changes = [c for st in stats.values() for c in st.get("calibration_changes", [])]
    for c in changes:
        if (c["ecu"], c["name"], c["tick"]) in steps:
            c["who"] = "campaign"
    return sorted(changes, key=lambda c: (c["tick"], c["ecu"]))


def ideal_stop(cfg: RunConfig, v_cutout: float | None = None) -> dict:
    """The ideal stop (mu held at mu* whenever loaded, plant_sim.ideal, closed form) of the run's plant; with the
    ABS's cut-out speed also the ideal roll down to that speed (the end of the ABS's range)."""
    import dataclasses

    from plant_sim import load_config
    from plant_sim.ideal import ideal_stop as ideal
    from tools.faults import runway_with_jumps

    plant_cfg = load_config(path=cfg.plant_config, runway=runway_with_jumps(cfg.runway, cfg.faults))
    t_ideal, d_ideal = ideal(plant_cfg, cfg.speed)
    out = {"ideal_stop_time_s": round(t_ideal, 4), "ideal_stop_distance_m": round(d_ideal, 3)}
    if v_cutout is not None and v_cutout > plant_cfg.v_stop:
        t_cut, d_cut = ideal(dataclasses.replace(plant_cfg, v_stop=float(v_cutout)), cfg.speed)
        out.update(ideal_cutout_time_s=round(t_cut, 4), ideal_cutout_distance_m=round(d_cut, 3))
    return out


def check_bus_db() -> None:
    BusDatabase()
