"""What one `abs-hil run --runway dry --mil --out D` costs as a whole process, and how much of it is not its loop
(issue 20: per-run overhead). Not a test: it prints numbers.

    python benchmarks/bench_run_overhead.py [--runs 5] [--profile]

Per run: the wall time of the process (start to exit), the loop's wall time and ticks/s (summary.json), and the rest
(start-up imports, building the nodes, the recorder's tail, the ideal stop and summary). Then the medians, the start-up
alone (`abs-hil run --help`: imports and the parser), and with --profile the whole process under cProfile (the
functions outside the loop with the largest cumulative time). The machine's load average is printed with the figures:
on a shared machine they are not final.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RUN = ["run", "--runway", "dry", "--mil"]


def one_run(out: Path) -> tuple[float, dict]:
    started = time.monotonic()
    subprocess.run([sys.executable, "-m", "tools", *RUN, "--out", str(out), "--overwrite", "-q"], check=True, cwd=ROOT,
                   stdout=subprocess.DEVNULL)
    return time.monotonic() - started, json.loads((out / "summary.json").read_text())


def start_up(n: int = 5) -> float:
    walls = []
    for _ in range(n):
        started = time.monotonic()
        subprocess.run([sys.executable, "-m", "tools", "run", "--help"], check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
        walls.append(time.monotonic() - started)
    return statistics.median(walls)


def profile(out: Path) -> None:
    import pstats

    prof = out.parent / "run.prof"
    subprocess.run([sys.executable, "-m", "cProfile", "-o", str(prof), "-m", "tools", *RUN, "--out", str(out),
                    "--overwrite", "-q"], check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
    stats = pstats.Stats(str(prof))
    loop = "run_inprocess"
    rows = [(ct, f"{Path(fn).name}:{line}({name})") for (fn, line, name), (_cc, _nc, _tt, ct, _callers)
            in stats.stats.items() if name != loop]
    total = max(ct for ct, _ in rows)
    inner = next(ct for (fn, line, name), (_cc, _nc, _tt, ct, _c) in stats.stats.items() if name == loop)
    print(f"cProfile: process {total:.2f} s, loop (engine.{loop}) {inner:.2f} s; outside the loop, largest:")
    outside = [r for r in rows if r[0] < 0.5 * total and "engine.py" not in r[1]]
    for ct, where in sorted(outside, reverse=True)[:12]:
        print(f"  {ct:6.2f} s  {where}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--profile", action="store_true", help="also profile one run as a whole process")
    args = parser.parse_args()
    load = os.getloadavg()
    print(f"python {platform.python_version()}, {os.cpu_count()} cores, load average {load[0]:.2f} {load[1]:.2f} "
          f"{load[2]:.2f}; `abs-hil {' '.join(RUN)} --out D`, {args.runs} runs")
    walls, loops, rates = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.runs):
            wall, s = one_run(Path(tmp) / "run")
            ticks = 1000.0 * s["sim_time_s"]
            walls.append(wall)
            loops.append(s["loop_wall_s"])
            rates.append(ticks / s["loop_wall_s"])
            print(f"  run {k + 1}: {wall:.2f} s end to end, loop {s['loop_wall_s']:.2f} s ({rates[-1]:,.0f} ticks/s, "
                  f"{s['sim_time_s']:.1f} s simulated), outside the loop {wall - s['loop_wall_s']:.2f} s")
        print(f"median: {statistics.median(walls):.2f} s end to end (goal <= 3.0 s), loop {statistics.median(loops):.2f} s "
              f"at {statistics.median(rates):,.0f} ticks/s, outside the loop "
              f"{statistics.median(w - lp for w, lp in zip(walls, loops)):.2f} s; start-up alone (`abs-hil run --help`) "
              f"{start_up():.2f} s")
        if args.profile:
            profile(Path(tmp) / "prof")
    load = os.getloadavg()
    print(f"load average after: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
