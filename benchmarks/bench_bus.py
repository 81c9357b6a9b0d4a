"""The runtime's speed, in one run on one machine (not a test: it prints numbers).

    python benchmarks/bench_bus.py [--quick] [--skip-realtime] [--skip-paper]

1. the default bus's raw ping-pong: two processes, one frame each way, through the bus server on the records path
   the nodes use (tools.canbus.LocalLink) and through python-can's Message API; and between a client and a
   process hosting the bus (tools.canbus.HostLink, what the plant of a lockstep run does);
2. lockstep ticks/s inside the loop, separate processes on the default bus and MIL, and the multi-process rate
   as a fraction of the ping-pong rate of step 1;
3. end-to-end wall time of `abs-hil run --runway dry --out D` (the 29.8 s stop), both ways;
4. `abs-hil run --runway dry --duration 60 --realtime`: tick jitter p50/p99/max, missed deadlines, stop distance
   against the lockstep run's; and the machine's floor: one process that only waits for 1 ms deadlines;
5. `abs-hil paper --out D` wall time (2 workers);
6. per node: CPU time per tick and peak RSS.
At the 1 kHz base tick, ticks/s / 1000 is the real-time factor.
"""
from __future__ import annotations

import argparse
import csv
import json
import shutil
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

ECHO = """
import sys
from tools.canbus import BusSpec, LOCAL_INTERFACE, open_link
link = open_link({"brake": BusSpec(LOCAL_INTERFACE, "brake", None, {"socket": sys.argv[1]})}, node="echo")
print("ready", flush=True)
while True:
    frames = link.recv(5.0)
    if not frames or frames[0].arbitration_id == 0x7FF:
        break
    link.send([("brake", f.arbitration_id + 1, f.data) for f in frames])
link.close()
"""


def ping_pong(n: int) -> tuple[float, float]:
    """(round trips/s through the records path, through python-can Messages) on one default-bus server."""
    from tools.canbus import LOCAL_INTERFACE, BusSpec, open_link, open_port
    from tools.launcher import BusServer

    server = BusServer()
    try:
        echo = subprocess.Popen([sys.executable, "-c", ECHO, server.path], stdout=subprocess.PIPE, cwd=ROOT)
        echo.stdout.readline()
        spec = BusSpec(LOCAL_INTERFACE, "brake", None, {"socket": server.path})
        link = open_link({"brake": spec})
        out = [("brake", 0x100, b"\x01\x02\x03\x04")]
        for _ in range(200):                     # warm-up
            link.send(out)
            link.recv(2.0)
        start = time.perf_counter()
        for _ in range(n):
            link.send(out)
            if not link.recv(2.0):
                raise RuntimeError("echo lost a frame")
        records = n / (time.perf_counter() - start)
        port = open_port(spec, "brake")          # python-can's API: can.Message in and out on this side
        start = time.perf_counter()
        for _ in range(n // 2):
            port.send(0x100, b"\x01\x02\x03\x04")
            got = None
            while got is None or got.arbitration_id != 0x101:
                got = port.recv(2.0)
                if got is None:
                    raise RuntimeError("echo lost a frame")
        messages = (n // 2) / (time.perf_counter() - start)
        link.send([("brake", 0x7FF, b"")])
        echo.wait(10)
        link.close()
        port.close()
    finally:
        server.stop()
    return records, messages


def host_ping_pong(n: int) -> float:
    """Round trips/s between a client and a process hosting the default bus (tools.canbus.HostLink), the path
    of a lockstep run: the plant hosts the bus, each controller is a client."""
    from tools.canbus import HostLink

    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "bus.sock")
        link = HostLink(path, ["brake"])
        echo = subprocess.Popen([sys.executable, "-c", ECHO, path], stdout=subprocess.PIPE, cwd=ROOT)
        try:
            link.wait_for_nodes({"echo": echo.pid}, 30.0)       # it names itself, as a bench node does
            echo.stdout.readline()
            out = [("brake", 0x100, b"\x01\x02\x03\x04")]

            def round_trip() -> None:
                link.send(out)
                if not link.recv(2.0):
                    raise RuntimeError("echo lost a frame")

            for _ in range(200):
                round_trip()
            start = time.perf_counter()
            for _ in range(n):
                round_trip()
            rate = n / (time.perf_counter() - start)
            link.send([("brake", 0x7FF, b"")])
            echo.wait(10)
        finally:
            if echo.poll() is None:
                echo.kill()
            link.close()
    return rate


FLOOR = """
import sys, time
from tools.nodes import rt
spin = sys.argv[2] == "spin"
if not spin:
    rt.configure("plant")
period, n = 0.001, int(sys.argv[1])
late = []
start = time.monotonic()
for k in range(n):
    deadline = start + k * period
    if spin:
        while time.monotonic() < deadline:
            pass
    else:
        rt.wait_until(deadline, lambda timeout: time.sleep(timeout) if timeout > 0 else None)
    late.append(time.monotonic() - deadline)
late.sort()
print(late[n // 2], late[int(0.99 * (n - 1))], late[-1], sum(1 for x in late if x > period))
"""


def realtime_floor(ticks: int, spin: bool = False) -> tuple[float, float, float, int]:
    """The machine's own floor for item 4: one process doing nothing but wait for 1 ms deadlines the way the
    real-time plant does (tools/nodes/rt.py: same scheduling, sleep then spin), or spinning all the time at normal
    priority (`spin`, what a bench could do with a core to spare): (p50, p99, max) lateness in s and the
    deadlines missed by a full period."""
    out = subprocess.run([sys.executable, "-c", FLOOR, str(ticks), "spin" if spin else "sleep"], cwd=ROOT,
                         capture_output=True, text=True, check=True).stdout.split()
    return float(out[0]), float(out[1]), float(out[2]), int(out[3])


def abs_hil(*args: str, keep: Path | None = None) -> tuple[dict, float]:
    """Run `abs-hil ARGS --out D`: (summary, wall time). With `keep`, D is that folder and stays."""
    with tempfile.TemporaryDirectory() as tmp:
        out = keep or Path(tmp) / "run"
        started = time.monotonic()
        subprocess.run([sys.executable, "-m", "tools", *args, "--out", str(out), "--overwrite"], check=True,
                       cwd=ROOT, stdout=subprocess.DEVNULL)
        wall = time.monotonic() - started
        summary = json.loads((out / "summary.json").read_text())
    return summary, wall


def failsafe_s(run: Path, above_mps: float = 10.0) -> float:
    """Time the ABS reported FAILSAFE_PILOT (ABS_STATUS.Mode 3) while the aircraft rolled above `above_mps`."""
    with open(run / "signals.csv", newline="") as f:
        rows = csv.reader(f)
        head = next(rows)
        mode, vx = head.index("ABS_STATUS.Mode"), head.index("AIRCRAFT_SPEED.Vx")
        ticks = sum(1 for r in rows if r[mode] == "3" and r[vx] and float(r[vx]) > above_mps)
    return ticks * 0.001


def nodes_line(s: dict) -> str:
    ticks = s["sim_time_s"] * 1000.0
    return "; ".join(f"{n['name']} {1e6 * (n['cpu_time_s'] or 0) / ticks:.0f} us CPU/tick, "
                     f"{(n['peak_rss_kb'] or 0) / 1024:.1f} MiB" for n in s["nodes"])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="10 s runs instead of the full stop; no paper")
    parser.add_argument("--skip-realtime", action="store_true")
    parser.add_argument("--skip-paper", action="store_true")
    args = parser.parse_args()
    print(f"python {platform.python_version()} on {platform.machine()}, {os.cpu_count()} cores, "
          f"load average {os.getloadavg()[0]:.2f}")
    records, messages = ping_pong(20000)
    hosted = host_ping_pong(20000)
    print(f"1. default bus ping-pong, two clients through the bus server: {records:,.0f} round trips/s "
          f"({1e6 / records:.0f} us) on the records path; {messages:,.0f}/s ({1e6 / messages:.0f} us) through "
          f"python-can Messages; a client and the process hosting the bus (a lockstep run's path): "
          f"{hosted:,.0f}/s ({1e6 / hosted:.0f} us)")
    run = ["run", "--runway", "dry"] + (["--duration", "10"] if args.quick else [])
    mp, mp_wall = abs_hil(*run)
    mil, mil_wall = abs_hil(*run, "--mil")
    mp_rate = 1000.0 * mp["loop_realtime_factor"]
    print(f"2. lockstep inside the loop: separate processes {mp_rate:,.0f} ticks/s = {mp['loop_realtime_factor']:.2f}x "
          f"real time = {mp_rate / records:.0%} of the two-client ping-pong rate, {mp_rate / hosted:.0%} of the hosted "
          f"one; MIL {1000 * mil['loop_realtime_factor']:,.0f} ticks/s = {mil['loop_realtime_factor']:.2f}x")
    print(f"3. `abs-hil {' '.join(run)} --out D` ({mp['sim_time_s']} s simulated) end to end: separate processes "
          f"{mp_wall:.2f} s (loop {mp['loop_wall_s']:.2f} s), --mil {mil_wall:.2f} s (loop {mil['loop_wall_s']:.2f} s)")
    if not args.skip_realtime:
        rt_out = Path(tempfile.mkdtemp(prefix="bench-rt-"))
        rt, _ = abs_hil("run", "--runway", "dry", "--duration", "10" if args.quick else "60", "--realtime",
                        keep=rt_out)
        j = rt["tick_jitter_ms"]
        stop = rt.get("stop_distance_m")
        ref = mp.get("stop_distance_m") if not args.quick else None
        versus = f", stop {stop:.2f} m vs lockstep {ref:.2f} m ({stop / ref - 1:+.3%})" if stop and ref else ""
        sched = ", ".join(f"{role} {setup.get('scheduler')}" for role, setup in rt.get("realtime_setup", {}).items())
        print(f"4. real time {rt['sim_time_s']} s: tick jitter p50 {j['p50_ms']} ms, p99 {j['p99_ms']} ms, max "
              f"{j['max_ms']} ms; missed deadlines {rt['deadline_misses']} ({rt['deadline_miss_fraction']:.3%} of the "
              f"ticks){versus}; scheduling {sched}")
        print(f"   FAILSAFE_PILOT while rolling above 10 m/s: {failsafe_s(rt_out):.3f} s")
        shutil.rmtree(rt_out, ignore_errors=True)
        ticks = 10000 if args.quick else 60000
        for spin, how in ((False, "as the plant does (SCHED_FIFO, sleep, then spin the last 150 us)"),
                          (True, "spinning all the time at normal priority")):
            p50, p99, top, missed = realtime_floor(ticks, spin)
            print(f"   the machine's floor, one process only waiting for {ticks:,} deadlines of 1 ms {how}: "
                  f"lateness p50 {1e3 * p50:.3f} ms, p99 {1e3 * p99:.3f} ms, max {1e3 * top:.1f} ms; missed "
                  f"{missed} ({missed / ticks:.3%})")
    if not (args.skip_paper or args.quick):
        with tempfile.TemporaryDirectory() as out:
            started = time.monotonic()
            subprocess.run([sys.executable, "-m", "tools", "paper", "--out", out, "--workers", "2", "--no-progress"],
                           cwd=ROOT, stdout=subprocess.DEVNULL)
            print(f"5. `abs-hil paper --out D` on 2 workers: {time.monotonic() - started:.1f} s")
    print(f"6. per node, separate processes: {nodes_line(mp)}")
    print(f"   MIL (one process for all): {nodes_line({**mil, 'nodes': mil['nodes'][:1]})}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
