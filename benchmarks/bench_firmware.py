"""Firmware step cost in microseconds per controller variant (pure Python, this machine).

    python benchmarks/bench_firmware.py [--n 20000]

Inputs are recorded from a short closed-loop run (tools.closedloop.simulate, dry runway), so each step
takes its real branch (ANTISKID for the ABS after touchdown, tracking for the EMA).
"""
from __future__ import annotations

import argparse
import time

import firmware.abs as fa
import firmware.ema as fe
from tools.closedloop import load_calibration, simulate


def snapshot(inputs: dict) -> dict:
    """A copy of a step's inputs (the node hands every step the same receive buffers, updated in place)."""
    return {k: dict(v) for k, v in inputs.items()}


def record(duration: float = 12.0):
    rec_a, rec_e = [], []
    oa, oe = fa.AbsController.step, fe.EmaController.step

    def sa(self, st, inp):
        rec_a.append(snapshot(inp))
        return oa(self, st, inp)

    def se(self, st, inp):
        rec_e.append(snapshot(inp))
        return oe(self, st, inp)

    fa.AbsController.step, fe.EmaController.step = sa, se
    try:
        simulate("dry", duration=duration)
    finally:
        fa.AbsController.step, fe.EmaController.step = oa, oe
    return rec_a, rec_e


def bench(ctl, inputs, n: int) -> float:
    st = ctl.init()
    m = len(inputs)
    step = ctl.step
    t0 = time.perf_counter()
    for k in range(n):
        st, _ = step(st, inputs[k % m])
    return (time.perf_counter() - t0) / n * 1e6


def bench_estimator(inputs, n: int) -> float:
    """The friction-peak estimator's step alone (firmware/abs/friction.py), gated on, on the same inputs."""
    from firmware import signal_formats as sf

    ctl = fa.make_abs(load_calibration("abs", overrides={"runway": "auto"}))
    est, st = ctl.estimator, ctl.estimator.init()
    r24, sh = ctl._r24, sf.WHEEL_SPEED_OMEGA1[2]
    args = []
    for i in inputs:
        w1, w2 = i["WHEEL_SPEED"]["Omega1"], i["WHEEL_SPEED"]["Omega2"]
        args.append((1, i["AIRCRAFT_SPEED"]["Vx"] << 8, (w1 * r24) >> (sh + 8), (w2 * r24) >> (sh + 8), w1, w2,
                     i["EMA_STATUS"]["PressureFb"]))
    m = len(args)
    step = est.step
    t0 = time.perf_counter()
    for k in range(n):
        step(st, *args[k % m])
    return (time.perf_counter() - t0) / n * 1e6


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20000, help="steps per variant")
    args = ap.parse_args(argv)
    rec_a, rec_e = record()
    # ABS from touchdown on: a controller started later sees the wheels already slipping (not "spun up") and
    # would wait in TOUCHDOWN_WAIT on the open-loop replay; after 20 ms of WOW it runs ANTISKID
    rec_a = rec_a[next(k for k, i in enumerate(rec_a) if i["AIRCRAFT_SPEED"]["WeightOnWheels"]):]
    rec_e = rec_e[len(rec_e) * 2 // 3:]
    print(f"{'controller':<22}{'us/step':>10}")
    for v in fa.VARIANTS:
        ctl = fa.make_abs(load_calibration("abs", overrides={"variant": v}))
        print(f"{'abs ' + v:<22}{bench(ctl, rec_a, args.n):>10.1f}")
        ctl = fa.make_abs(load_calibration("abs", overrides={"variant": v, "runway": "auto"}))
        print(f"{'abs ' + v + ' auto':<22}{bench(ctl, rec_a, args.n):>10.1f}")
    print(f"{'friction estimator':<22}{bench_estimator(rec_a, args.n):>10.1f}")
    for v in fe.VARIANTS:
        ctl = fe.make_ema(load_calibration("ema", overrides={"variant": v}))
        print(f"{'ema ' + v:<22}{bench(ctl, rec_e, args.n):>10.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
