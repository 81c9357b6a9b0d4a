"""Runs with faults: processes (with the intruder node, planned node deaths and restarts) and the fault report.

`run_with_faults(cfg, start_server)` is `tools.launcher.run_processes` for a RunConfig with faults: a node
that dies as a fault planned it (kill: exit by SIGKILL, stop: exit 0, restart: exit 75) does not fail the
run; a restart starts the node again (ABS_HIL_RESTART=1, it adds its earlier counts to its own). Any other
death fails the run as usual. Afterwards `fault_report` reads the run folder only (run_config.json,
signals.csv, plant.csv, node-*.json) and adds a ``faults_report`` block to summary.json: per fault its
onset, the detecting signal and its latency, the reaction, maximum pressure and slip in the fault window,
frames rejected (by reason) and frames lost from the log (every frame any node sent must be in bus.log).
"""
from __future__ import annotations

import csv
import json
import os
import signal
import time
from pathlib import Path

from tools.faults import INTRUDER_TYPES, NODE_TYPES, tick_of
from tools.launcher import READY_TIMEOUT_S, NodeProcess, _describe_death, await_controllers, launch
from tools.nodes.process import RESTART_EXIT
from tools.scenario import RunConfig

MODE_NAMES = {0: "TOUCHDOWN_WAIT", 1: "ANTISKID", 2: "LOW_SPEED_PASSTHROUGH", 3: "FAILSAFE_PILOT", 4: "OFF"}
# what detects a fault on a message / sensor / node (a 0/1 column of signals.csv)
DETECTORS = {
    "WHEEL_SPEED": "ABS_STATUS.FltWheelSpeed", "WHEEL_SPEED_MAC": "ABS_STATUS.FltWheelSpeed",
    "wheel_speed": "ABS_STATUS.FltWheelSpeed", "AIRCRAFT_SPEED": "ABS_STATUS.FltAircraftSpeed",
    "aircraft_speed": "ABS_STATUS.FltAircraftSpeed", "EMA_STATUS": "ABS_STATUS.FltEmaStatus",
    "ema": "ABS_STATUS.FltEmaStatus", "PILOT_BRAKE": "ABS_STATUS.FltPilot",
    "PRESSURE_CMD": "EMA_STATUS.FltCmdTimeout", "abs": "EMA_STATUS.FltCmdTimeout",
    "MOTOR_FB": "EMA_STATUS.FltMotorFb", "pressure": "EMA_STATUS.FltOverPressure",
    "motor_current": "EMA_STATUS.FltOverCurrent",
}


class FaultNodeProcess(NodeProcess):
    """A node process whose stderr log is appended to (a restarted node keeps its first life's lines)."""

    def __init__(self, role: str, cfg_path: Path, out: Path, restart: bool = False,
                 extra_env: dict | None = None) -> None:
        super().__init__(role, cfg_path, out, {**({"ABS_HIL_RESTART": "1"} if restart else {}), **(extra_env or {})},
                         stderr_mode="a")


def planned_exit(cfg: RunConfig, role: str) -> dict[int, str]:
    """Exit codes a node may end with because of a planned fault -> the fault's type."""
    codes = {}
    for f in cfg.faults:
        if f["type"] in NODE_TYPES and f["node"] == role:
            codes[{"kill": -signal.SIGKILL, "stop": 0, "restart": RESTART_EXIT}[f["type"]]] = f["type"]
    return codes


def run_with_faults(cfg: RunConfig, start_server: bool, progress=None, empty_out: bool = False) -> dict:
    """tools.launcher.launch with the fault nodes (intruders) as extra processes, planned deaths and
    restarts handled by the watcher, and the fault report added to the summary."""
    out = Path(cfg.out)
    events: list[str] = []
    summary, exit_codes = launch(cfg, start_server, extra_roles=list(cfg.fault_nodes), node_class=FaultNodeProcess,
                                 watch=lambda nodes, cfg_path: _watch(cfg, nodes, cfg_path, out, events),
                                 progress=progress, empty_out=empty_out)
    return add_fault_report(cfg, summary, exit_codes, events)


def add_fault_report(cfg: RunConfig, summary: dict, exit_codes: dict, events: list[str]) -> dict:
    """The fault nodes' rows, the events and the fault report added to a finished run's summary (processes or
    MIL), rewritten to summary.json."""
    out = Path(cfg.out)
    for role in cfg.fault_nodes:
        path = out / f"node-{role}.json"
        st = json.loads(path.read_text()) if path.exists() else {"name": role}
        summary["nodes"].append({"name": role, "pid": st.get("pid"), "exit_code": exit_codes.get(role),
                                 "frames_tx": st.get("frames_tx", 0), "frames_rx": st.get("frames_rx", 0),
                                 "frames_rejected": 0, "rejected_by_reason": {},
                                 "sent_by_type": st.get("sent_by_type", {}), "cpu_time_s": st.get("cpu_time_s")})
    summary["fault_events"] = events
    summary["faults_report"] = fault_report(out)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def _watch(cfg: RunConfig, nodes: list[NodeProcess], cfg_path: Path, out: Path, events: list[str]) -> str | None:
    plant = nodes[0]
    while True:
        for k, node in enumerate(nodes):
            code = node.proc.poll()
            if code is None or node is plant and code == 0:
                if node is plant and code == 0:
                    failed = await_controllers(nodes[1:], lambda other, c: c not in (None, 0)
                                               and c not in planned_exit(cfg, other.role))
                    return _describe_death(failed) if failed else None
                continue
            planned = planned_exit(cfg, node.role)
            if getattr(node, "_reported", False):
                continue
            if code == 0 and node is not plant and code not in planned:
                continue                     # answered the stop tick and left, as controllers do
            if node is plant or code not in planned:
                return _describe_death(node)
            node._reported = True
            kind = planned[code]
            events.append(f"node {node.role} (pid {node.proc.pid}) {kind} as planned: exit code {code}")
            if kind == "restart":
                node.close()
                new = FaultNodeProcess(node.role, cfg_path, out, restart=True)
                new.wait_ready(READY_TIMEOUT_S)
                nodes[k] = new
                events.append(f"node {node.role} restarted (pid {new.proc.pid})")
        time.sleep(0.02)


# ----------------------------------------------------------------------------- report (files only)
def _read_csv(path: Path, names: list[str]) -> dict[str, list[float]]:
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader)
        idx = {n: header.index(n) for n in names if n in header}
        cols: dict[str, list[float]] = {n: [] for n in idx}
        for row in reader:
            for n, i in idx.items():
                cols[n].append(float(row[i]) if row[i] != "" else float("nan"))
    return cols


def _onset_tick(f: dict, index: int, stats: dict) -> int | None:
    if f["type"] in NODE_TYPES:
        pf = stats.get(f["node"], {}).get("planned_fault") or next(
            (inc.get("planned_fault") for inc in stats.get(f["node"], {}).get("incarnations", [])
             if inc.get("planned_fault")), None)
        return pf["tick"] if pf else None
    return tick_of(f["start"])


def detector_of(f: dict) -> str | None:
    if f.get("description", "").startswith("detector="):
        return f["description"].split("=", 1)[1].split()[0]
    if f["type"] in INTRUDER_TYPES or f["type"] in ("supply_sag", "mu_jump"):
        return None
    if f["type"] in NODE_TYPES:
        return DETECTORS.get(f["node"])
    if f["type"] in ("stuck", "noise", "offset", "dropout"):
        return DETECTORS.get(f["sensor"])
    return DETECTORS.get(f.get("message"))


def fault_report(out: Path) -> list[dict]:
    out = Path(out)
    cfg = json.loads((out / "run_config.json").read_text())
    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
    stats = {}
    for path in out.glob("node-*.json"):
        try:
            stats[path.stem[5:]] = json.loads(path.read_text())
        except ValueError:
            pass
    faults = cfg.get("faults", [])
    sig_cols = sorted({d for d in DETECTORS.values()} | {"ABS_STATUS.Mode", "PRESSURE_CMD.PressureCmd",
                                                        "PILOT_BRAKE.PilotDemand", "MOTOR_CMD.CurrentCmd"})
    sig = _read_csv(out / "signals.csv", ["t"] + sig_cols) if (out / "signals.csv").exists() else {"t": []}
    truth = _read_csv(out / "plant.csv", ["t", "v_x", "slip", "p_brake"]) if (out / "plant.csv").exists() else {}
    tx = sum(s.get("frames_tx", 0) for s in stats.values())
    log_frames = stats.get("plant", {}).get("log_frames", 0)
    rejected: dict[str, int] = {}
    for role, s in stats.items():
        for reason, n in s.get("rejected_by_reason", {}).items():
            if n:
                rejected[reason] = rejected.get(reason, 0) + n
    rows = []
    t_sig = sig.get("t", [])
    for i, f in enumerate(faults):
        onset_tick = _onset_tick(f, i, stats)
        if f["type"] in INTRUDER_TYPES:
            first = stats.get("intruder", {}).get("first_tick", {}).get(str(i))
            onset_tick = first if first is not None else onset_tick
        onset = None if onset_tick is None else onset_tick * 0.001
        end = f["end"] if f.get("end") is not None else float("inf")
        row = {"index": i, "type": f["type"], "target": f.get("message") or f.get("node") or f.get("sensor")
               or f.get("to") or (f"id 0x{f['id']:03X}" if "id" in f else ""), "onset_s": onset,
               "description": f.get("description", "")}
        det = detector_of(f)
        row["detector"] = det
        latency = None
        reaction = ""
        if det and onset is not None and det in sig:
            col = sig[det]
            for t, v in zip(t_sig, col):
                if t >= onset - 1e-9 and v == 1:
                    latency = round((t - onset) * 1000.0, 3)
                    mode_col = sig.get("ABS_STATUS.Mode", [])
                    k = t_sig.index(t)
                    later = min(len(mode_col) - 1, k + 10)
                    if mode_col:
                        reaction = f"{det.split('.')[1]}=1; ABS mode {MODE_NAMES.get(int(mode_col[later]), '?')}"
                    break
        row["detection_latency_ms"] = latency
        row["reaction"] = reaction
        if truth and onset is not None:
            pts = [(p, s, v) for t, p, s, v in zip(truth["t"], truth["p_brake"], truth["slip"], truth["v_x"])
                   if onset <= t <= end]
            row["max_pressure_kg"] = round(max((p for p, _, _ in pts), default=0.0), 3)
            row["max_slip"] = round(max((s for _, s, v in pts if v > 0.5), default=0.0), 4)
        if f["type"] in INTRUDER_TYPES:
            row["frames_injected"] = stats.get("intruder", {}).get("sent_by_fault", {}).get(str(i), 0)
        rows.append(row)
    extra = {"frames_tx_all_nodes": tx, "log_frames": log_frames, "frames_lost": tx - log_frames,
             "frames_rejected": sum(rejected.values()), "rejected_by_reason": rejected,
             "exit_codes": {n["name"]: n.get("exit_code") for n in summary.get("nodes", [])}}
    # commands within their documented ranges (as the receivers accepted them: signals.csv)
    p_cmd, pilot = sig.get("PRESSURE_CMD.PressureCmd", []), sig.get("PILOT_BRAKE.PilotDemand", [])
    over = [c - d for c, d in zip(p_cmd, pilot) if c == c and d == d]
    extra["max_pressure_cmd_over_pilot_kg"] = round(max(over, default=0.0), 4)
    cur = [abs(c) for c in sig.get("MOTOR_CMD.CurrentCmd", []) if c == c]
    extra["max_abs_current_cmd_a"] = round(max(cur, default=0.0), 4)
    return [{"run": extra}] + rows


def report_lines(summary: dict) -> list[str]:
    """The fault events and the fault report of a run's summary, one line each, for the terminal."""
    lines = [f"fault: {line}" for line in summary.get("fault_events", [])]
    report = summary.get("faults_report") or []
    if not report:
        return lines
    run = report[0]["run"]
    for row in report[1:]:
        lat = row.get("detection_latency_ms")
        lines.append(f"fault {row['index']} {row['type']} {row['target']} at {row['onset_s']} s: "
                     f"detected by {row.get('detector') or '-'} after {lat if lat is not None else '-'} ms; "
                     f"{row.get('reaction') or ''}; max pressure {row.get('max_pressure_kg')} kg, "
                     f"max slip {row.get('max_slip')}"
                     + (f"; injected {row['frames_injected']} frames" if 'frames_injected' in row else ""))
    lines.append(f"frames: sent {run['frames_tx_all_nodes']}, in the log {run['log_frames']}, lost "
                 f"{run['frames_lost']}; rejected {run['frames_rejected']} {run['rejected_by_reason']}")
    return lines


def scalar_metrics(report: list[dict]) -> dict:
    """Flat metrics of a fault report for criteria (first fault row = the scenario's fault)."""
    run = report[0]["run"]
    m = {"frames_lost": run["frames_lost"], "frames_rejected_total": run["frames_rejected"],
         "pressure_cmd_over_pilot_kg": run["max_pressure_cmd_over_pilot_kg"],
         "current_cmd_max_a": run["max_abs_current_cmd_a"]}
    for reason in ("crc", "counter_repeated", "counter_skipped", "dlc", "unknown_id", "mac", "replay",
                   "freshness", "unauthenticated"):
        m[f"rejected_{reason}"] = run["rejected_by_reason"].get(reason, 0)
    m["rejected_spoof_replay"] = m["rejected_mac"] + m["rejected_replay"] + m["rejected_freshness"]
    rows = report[1:]
    if rows:
        r = rows[0]
        m["detection_latency_ms"] = r.get("detection_latency_ms")
        m["fault_max_pressure_kg"] = r.get("max_pressure_kg")
        m["fault_max_slip"] = r.get("max_slip")
        m["frames_injected"] = sum(x.get("frames_injected", 0) for x in rows)
    m["nodes_crashed"] = sum(1 for c in run["exit_codes"].values() if c not in (0, None, -9, RESTART_EXIT))
    return m
