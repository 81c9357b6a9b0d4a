"""What the ECUs' XCP slaves cost a run without a master (not a test: it prints numbers).

    python benchmarks/bench_xcp.py [--rounds 5] [--seconds 12]

The in-process closed loop (every node in one process, the MIL router) with and without the slaves in the
controller nodes, alternating, so that both see the same machine load; CPU time per base tick (process time:
what the loop itself costs, not the machine's other work). The slave's cost without a master is one check per
base tick and node; `python benchmarks/bench_bus.py` gives the rates of the whole runtime.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def cpu_per_tick_us(with_xcp: bool, seconds: float) -> float:
    from tools.closedloop import simulate
    from tools.nodes import build

    saved = build.firmware_calibration
    if not with_xcp:
        build.firmware_calibration = lambda cal, law: None          # the nodes as before the slaves
    try:
        start = time.process_time()
        simulate("dry", duration=seconds)
        return (time.process_time() - start) / (seconds * 1000) * 1e6
    finally:
        build.firmware_calibration = saved


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=12.0, help="simulated seconds per run (dry, from 72 m/s)")
    args = ap.parse_args()
    print(f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}")
    runs = {False: [], True: []}
    for _ in range(args.rounds):
        for with_xcp in (False, True):
            runs[with_xcp].append(cpu_per_tick_us(with_xcp, args.seconds))
    for with_xcp, label in ((False, "without the XCP slaves"), (True, "with the XCP slaves   ")):
        v = sorted(runs[with_xcp])
        print(f"in-process closed loop {label}: {v[0]:.1f}-{v[-1]:.1f} us CPU per tick, median {v[len(v) // 2]:.1f}")
    a, b = sorted(runs[False])[args.rounds // 2], sorted(runs[True])[args.rounds // 2]
    print(f"median with / without: {b / a:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
