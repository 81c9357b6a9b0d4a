"""Fuzz the running nodes: random and mutated frames at high rate while a closed-loop braking run goes on, then
check from the run's files that

- every node exited 0 (no crash),
- every bad frame was counted (each node's rejected_by_reason adds up to its frames_rejected),
- no command left its documented range: PRESSURE_CMD <= pilot demand and |MOTOR_CMD current| <= 10 A
  (as accepted by the receivers, signals.csv), and the true pressure never above the pilot's demand + 5 %
  (OVERSHOOT_BOUND: see below),
- every frame any node sent is in bus.log (frames lost = 0).

    python benchmarks/fuzz_bus.py                      # >= 100,000 injected frames (about 4 s simulated)
    python benchmarks/fuzz_bus.py --seed 2 --frames 5000 --out /tmp/fuzz
    python benchmarks/fuzz_bus.py --processes          # the nodes as processes on the default bus

Reproducible by default: the nodes (plant, ABS, EMA and the intruder) run on the in-process frame router (MIL,
the same node objects as the processes), where the intruder's frames of tick k reach every node within tick k in
one fixed order, so the same seed gives the same frames, the same counts and the same verdict. With
--processes the intruder answers no deadline (the plant does not wait for it), so where its frames fall among
the ticks depends on scheduling: counts and verdicts vary from run to run.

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
# The true pressure may overshoot the pilot's demand under fuzzing, though no command does: the fuzzed MOTOR_FB
# frames are rejected (E2E), the EMA then disables the drive (current 0, integrator reset) until a valid one comes,
# and re-engages at up to 10 A; between the two the motor coasts and its inertia carries the ball screw past the
# command. Seeds 1-30 (MIL, 113,368 frames each): at most 155.3 kg for a 150 kg demand (+3.6 %, seed 16); the
# bound checked is +5 %. An EMA firmware matter (its reaction to intermittent feedback), not the plant's.
OVERSHOOT_BOUND = 0.05


def fuzz_run(out: Path, frames: int, seed: int = 1, per_tick: int = PER_TICK, speed: float = 40.0,
             processes: bool = False) -> dict:
    from tools.mil import inprocess_buses
    from tools.runs import run
    from tools.scenario import RunConfig, local_buses

    duration = max(0.2, round(frames / per_tick / 1000.0 + 0.05, 3))
    faults = [{"type": "fuzz", "per_tick": per_tick, "start": 0.0, "seed": seed},
              {"type": "spoof", "message": "PRESSURE_CMD", "pressure_kg": 4000.0, "per_tick": 1, "start": 0.0},
              {"type": "replay", "message": "WHEEL_SPEED", "lag_ticks": 30, "start": 0.0}]
    cfg = RunConfig(out=str(out), speed=speed, duration=duration, faults=faults, seed=seed, tick_timeout_s=2.0)
    cfg.buses = local_buses("") if processes else inprocess_buses()
    cfg.validate()
    started = time.monotonic()
    summary = run(cfg, start_server=processes)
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
        result["current_cmd_max_a"] > 10.0) + int(result["true_pressure_max_kg"] > pilot * (1 + OVERSHOOT_BOUND))
    result["ok"] = (result["crashes"] == 0 and counted and result["out_of_range_commands"] == 0
                    and result["frames_lost"] == 0 and not result["failure"])
    return result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=100_000, help="fuzz frames to inject (default 100000)")
    ap.add_argument("--per-tick", type=int, default=PER_TICK)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default="runs/fuzz")
    ap.add_argument("--processes", action="store_true",
                    help="the nodes as processes on the default bus (not reproducible: see above)")
    args = ap.parse_args(argv)
    r = fuzz_run(Path(args.out), args.frames, args.seed, args.per_tick, processes=args.processes)
    r["transport"] = "processes" if args.processes else "mil"
    print(json.dumps(r, indent=2))
    print(f"fuzz: {r['injected']} injected frames, {r['crashes']} crashes, {r['out_of_range_commands']} out-of-range "
          f"commands, {r['rejected_total']} rejected (all counted: {r['all_rejections_counted']}), "
          f"{r['frames_lost']} frames lost from the log, {r['wall_s']} s wall -> {'OK' if r['ok'] else 'FAILED'}")
    return 0 if r["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
