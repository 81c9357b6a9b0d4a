"""Fuzz the running nodes: random and mutated frames at high rate on the default (loopback) bus while a
closed-loop braking run goes on, then check from the run's files that

- every node exited 0 (no crash),
- every bad frame was counted (each node's rejected_by_reason adds up to its frames_rejected),
- no command left its documented range: PRESSURE_CMD <= pilot demand and |MOTOR_CMD current| <= 10 A
  (as accepted by the receivers, signals.csv), and the true pressure never above the pilot's demand + 1 kg,
- every frame any node sent is in bus.log (frames lost = 0).

    python benchmarks/fuzz_bus.py                      # >= 100,000 injected frames (about 5 s simulated)
    python benchmarks/fuzz_bus.py --frames 5000 --out /tmp/fuzz

Frames: 40 % random 11-bit id and DLC 0..8 with random data, 35 % bit flips of recorded valid frames,
15 % replays of recorded frames, 10 % id 0x000. Only the bench's default bus (a Unix socket): never a
network interface.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

PER_TICK = 25


def fuzz_run(out: Path, frames: int, seed: int = 1, per_tick: int = PER_TICK, speed: float = 40.0) -> dict:
    from tools.faultrun import run_with_faults
    from tools.scenario import RunConfig, local_buses

    duration = max(0.2, round(frames / per_tick / 1000.0 + 0.05, 3))
    faults = [{"type": "fuzz", "per_tick": per_tick, "start": 0.0, "seed": seed},
              {"type": "spoof", "message": "PRESSURE_CMD", "pressure_kg": 4000.0, "per_tick": 1, "start": 0.0},
              {"type": "replay", "message": "WHEEL_SPEED", "lag_ticks": 30, "start": 0.0}]
    cfg = RunConfig(out=str(out), speed=speed, duration=duration, faults=faults, seed=seed, tick_timeout_s=2.0)
    cfg.buses = local_buses("")
    cfg.validate()
    started = time.monotonic()
    summary = run_with_faults(cfg, True)
    return check(out, summary, time.monotonic() - started)


def check(out: Path, summary: dict, wall: float) -> dict:
    from tools.campaign.metrics import read_columns

    nodes = {n["name"]: n for n in summary["nodes"]}
    run = summary["faults_report"][0]["run"]
    counted = all(sum(v for k, v in n["rejected_by_reason"].items()) == n["frames_rejected"]
                  for n in summary["nodes"] if n["name"] != "intruder")
    truth = read_columns(out / "plant.csv", ["p_brake"])
    sig = read_columns(out / "signals.csv", ["PILOT_BRAKE.PilotDemand"])
    pilot = max(x for x in sig["PILOT_BRAKE.PilotDemand"] if x == x)
    result = {
        "injected": nodes["intruder"]["frames_tx"],
        "crashes": sum(1 for n in summary["nodes"] if n["exit_code"] != 0),
        "exit_codes": {k: n["exit_code"] for k, n in nodes.items()},
        "rejected_total": run["frames_rejected"],
        "rejected_by_reason": run["rejected_by_reason"],
        "all_rejections_counted": counted,
        "pressure_cmd_over_pilot_kg": run["max_pressure_cmd_over_pilot_kg"],
        "current_cmd_max_a": run["max_abs_current_cmd_a"],
        "true_pressure_max_kg": round(max(truth["p_brake"]), 3),
        "pilot_kg": pilot,
        "frames_lost": run["frames_lost"],
        "log_frames": run["log_frames"],
        "failure": summary.get("failure"),
        "wall_s": round(wall, 2),
        "sim_s": summary.get("sim_time_s"),
    }
    result["out_of_range_commands"] = int(result["pressure_cmd_over_pilot_kg"] > 0) + int(
        result["current_cmd_max_a"] > 10.0) + int(result["true_pressure_max_kg"] > pilot + 1.0)
    result["ok"] = (result["crashes"] == 0 and counted and result["out_of_range_commands"] == 0
                    and result["frames_lost"] == 0 and not result["failure"])
    return result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=100_000, help="fuzz frames to inject (default 100000)")
    ap.add_argument("--per-tick", type=int, default=PER_TICK)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default="runs/fuzz")
    args = ap.parse_args(argv)
    r = fuzz_run(Path(args.out), args.frames, args.seed, args.per_tick)
    print(json.dumps(r, indent=2))
    print(f"fuzz: {r['injected']} injected frames, {r['crashes']} crashes, {r['out_of_range_commands']} out-of-range "
          f"commands, {r['rejected_total']} rejected (all counted: {r['all_rejections_counted']}), "
          f"{r['frames_lost']} frames lost from the log, {r['wall_s']} s wall -> {'OK' if r['ok'] else 'FAILED'}")
    return 0 if r["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
