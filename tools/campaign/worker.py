"""One scenario, in its own process: `python -m tools.campaign.worker TASK.json`.

Writes the outputs of `abs-hil run` into OUT/scenarios/<slug>/ and then, atomically, a "campaign" block
(metrics, criteria, verdict, "complete": true) into that folder's summary.json. A scenario is finished
exactly when that block is there (tools.campaign.runner.finished_result); an interrupted run never gets it.
"""
from __future__ import annotations

import json
import os
import signal
import sys
import time
import traceback
from pathlib import Path

from tools.campaign import criteria as crit
from tools.campaign import tomlw
from tools.campaign.spec import Scenario, abs_calibration, ema_calibration, fingerprint, runway_spec
from tools.scenario import RunConfig, local_buses

SCENARIO_DIR = "scenarios"


def scenario_dir(out_root: str | Path, sc: Scenario) -> Path:
    return Path(out_root) / SCENARIO_DIR / sc.slug


def write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def build_run_config(sc: Scenario, run_dir: Path) -> tuple[RunConfig, bool]:
    """The RunConfig of a scenario, its calibration/plant files written into run_dir; and whether the run
    must start its own (private) default-bus server."""
    v = sc.values
    run_dir.mkdir(parents=True, exist_ok=True)
    inputs = run_dir / "inputs"
    inputs.mkdir(exist_ok=True)
    abs_path = ema_path = plant_path = None
    if v["mode"] == "run":
        abs_path = inputs / "abs_calibration.toml"
        abs_path.write_text(tomlw.dumps(abs_calibration(v)))
    ema_path = inputs / "ema_calibration.toml"
    ema_path.write_text(tomlw.dumps(ema_calibration(v)))
    if v["plant"]:
        plant_path = inputs / "plant.toml"
        plant_path.write_text(tomlw.dumps(v["plant"]))
    cfg = RunConfig(
        out=str(run_dir), runway=runway_spec(v["runway"]), speed=float(v["speed"]),
        duration=None if v["duration"] is None else float(v["duration"]), max_duration=float(v["max_duration"]),
        realtime=v["time_mode"] == "realtime", mode=v["mode"], abs_variant=v["abs"], ema_variant=v["ema"],
        pilot_demand_kg=float(v["pilot_kg"]), pilot_profile=v.get("pilot_profile"), plant_config=str(plant_path) if plant_path else None,
        abs_calibration=str(abs_path) if abs_path else None, ema_calibration=str(ema_path),
        signal=v["signal"], freq=float(v["freq"]), low=float(v["low"]), high=float(v["high"]),
        tick_timeout_s=float(v["tick_timeout"]), seed=int(v.get("seed", 0)), record=v.get("record", "full"),
        recorder="inprocess" if v["mil"] else "auto",       # a MIL scenario in one process: the workers fill the cores
        faults=[dict(f) for f in v.get("faults", [])],      # validated (normalised) by cfg.validate()
        calibrate=[dict(c) for c in v.get("calibrate", [])])
    if v.get("diag") or v.get("nvm_from"):
        from tools.diag.nvm import load_folder
        from tools.diag.tester import parse_steps

        cfg.diag = parse_steps(v.get("diag") or [])
        cfg.nvm_seed = load_folder(v["nvm_from"]) if v.get("nvm_from") else None
    if v["mode"] == "run":
        cfg.abs_runway = abs_calibration(v)["runway"]
    start_server = False
    if v["mil"]:
        from tools.mil import inprocess_buses

        cfg.buses = inprocess_buses()
    elif v["bus"] == "private":
        cfg.buses, start_server = local_buses(""), True
    else:
        bus = v["bus"]
        brake = bus.get("channel")
        from tools.cli.busopts import next_channel

        actuator = bus.get("actuator_channel") or (next_channel(brake, bus["interface"]) if brake else None)
        cfg.buses = {"brake": {"interface": bus["interface"], "channel": brake, "bitrate": bus.get("bitrate"),
                               "kwargs": dict(bus.get("kwargs", {}))},
                     "actuator": {"interface": bus["interface"], "channel": actuator, "bitrate": bus.get("bitrate"),
                                  "kwargs": dict(bus.get("kwargs", {}))}}
    cfg.validate()
    return cfg, start_server


def evaluate(sc: Scenario, metrics: dict, run_dir: Path | None = None) -> list[dict]:
    """Every criterion of the scenario. On a segmented runway a criterion that uses a per-segment name (slip
    metrics, lambda_max, lambda_star, mu_star: tools/campaign/metrics.py PER_SEGMENT) is evaluated on each
    segment the aircraft reached, with that segment's values, and holds when it holds on all of them. With the
    run folder, also the scenario's checks of the fault memory and of its scripted tester (tools/diag/checks.py)."""
    from tools.campaign.metrics import PER_SEGMENT

    results = []
    segments = metrics.get("segments") or []
    for expr in sc.values["criteria"]:
        used = crit.names(expr)
        envs = ([(f"{s['preset']} from {s['x_start_m']:g} m", {**metrics, **{k: s.get(k) for k in PER_SEGMENT}})
                 for s in segments] if segments and used & set(PER_SEGMENT) else [("", metrics)])
        ok, details, margins = True, [], []
        for label, env in envs:
            try:
                passed = crit.evaluate(expr, env)
                detail = ", ".join(f"{n} = {_short(env.get(n))}" for n in sorted(used))
            except crit.MissingMetric as exc:
                passed, detail = False, f"{exc.name} has no value in this run"
            ok = ok and passed
            details.append(f"{label}: {detail}" if label else detail)
            margins.append(crit.margin(expr, env))
        known = [m for m in margins if m[0] is not None]
        worst = min(known, key=lambda m: m[0]) if known and len(known) == len(margins) else (None, None)
        results.append({"expr": expr, "passed": ok, "detail": "; ".join(details), "margin": worst[0],
                        "relative_margin": worst[1]})
    if run_dir is not None:
        from tools.diag.checks import diag_results

        results.extend(diag_results(run_dir, sc.values))
    return results


def _short(v) -> str:
    return f"{v:.6g}" if isinstance(v, float) else str(v)


def execute(sc: Scenario, out_root: str | Path) -> dict:
    """Run one scenario from this process (tools.runs.run: MIL here, else the nodes as processes, with the
    fault runner when it has faults) and return its campaign block; None-complete when interrupted."""
    from tools.campaign.metrics import extract

    run_dir = scenario_dir(out_root, sc)
    started = time.time()
    block = {"id": sc.id, "slug": sc.slug, "fingerprint": fingerprint(sc),
             "run_fingerprint": fingerprint(sc, run_only=True), "scenario": sc.values,
             "status": "error", "criteria": [], "metrics": {}, "failure": None, "complete": False,
             "started": started, "pid": os.getpid()}
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "scenario.json").write_text(json.dumps(sc.to_dict(), indent=2, default=str))
    try:
        cfg, start_server = build_run_config(sc, run_dir)
        from tools.runs import run

        summary = run(cfg, start_server)
    except KeyboardInterrupt:
        block["failure"] = "interrupted"
        return block
    except Exception as exc:  # noqa: BLE001 - the scenario's error, reported in the campaign
        block["failure"] = f"{type(exc).__name__}: {exc}"
        block["traceback"] = traceback.format_exc()
        block["complete"] = True          # deterministic set-up error: kept, but status error (re-run on --resume)
        summary = {}
        write_atomic(run_dir / "summary.json", json.dumps({"campaign": block}, indent=2, default=str))
        return block
    if summary.get("interrupted"):
        block["failure"] = "interrupted"
        return block
    try:
        metrics = extract(run_dir, cache_dir=Path(out_root) / ".cache")
    except Exception as exc:  # noqa: BLE001
        metrics = {}
        summary["failure"] = summary.get("failure") or f"metrics: {type(exc).__name__}: {exc}"
    block["metrics"] = metrics
    block["criteria"] = evaluate(sc, metrics, run_dir)
    block["failure"] = summary.get("failure")
    if block["failure"]:
        block["status"] = "error"
    else:
        block["status"] = "pass" if all(c["passed"] for c in block["criteria"]) else "fail"
    block["wall_s"] = round(time.time() - started, 3)
    block["complete"] = True
    summary["campaign"] = block
    write_atomic(run_dir / "summary.json", json.dumps(summary, indent=2, default=str))
    return block


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    from tools.lifecycle import die_with_parent, raise_interrupt

    die_with_parent()                 # a campaign's worker never outlives the campaign runner
    task = json.loads(Path(argv[0]).read_text())
    signal.signal(signal.SIGTERM, raise_interrupt)
    signal.signal(signal.SIGINT, raise_interrupt)
    block = execute(Scenario.from_dict(task["scenario"]), task["out"])
    if block.get("failure") == "interrupted":
        return 130
    return 0 if block["status"] == "pass" else 1


if __name__ == "__main__":
    sys.exit(main())
