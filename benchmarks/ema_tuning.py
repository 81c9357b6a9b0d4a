"""The EMA tuning and fuzzy-corrector tables of docs/firmware.md, recomputed with the in-process bench.

    python benchmarks/ema_tuning.py k2            # k2 sweep of the default PFTSMC
    python benchmarks/ema_tuning.py diff          # reference differentiators: closed loop (k2 = 200)
    python benchmarks/ema_tuning.py fuzzy         # Table 1 and other labels where the switching term matters
    python benchmarks/ema_tuning.py pid           # the discrete PID's grid and robustness screens (~3 min)

Every run is tools.closedloop.ema_bench (2 Hz, 5 s, first second skipped); run it with nice -n 10.
"""
from __future__ import annotations

import argparse
import itertools

import numpy as np

from firmware.ema.fuzzy import RULES, rules_text
from tools.closedloop import ema_bench

SINE, TRI = ("sine", 70.0, 150.0), ("triangle", 20.0, 100.0)
DELAY_1 = {"sensors.pressure.delay": 1}


def bench(variant, over=None, sig=SINE, plant=None, duration=5.0):
    return ema_bench(sig[0], 2.0, sig[1], sig[2], variant, duration=duration, ema_overrides=over,
                     plant_overrides=plant)


def k2_sweep() -> None:
    print("k2 | sine rms/max kg, chattering A | sine + 1 tick delay rms | triangle rms/max, chattering")
    for k2 in (30, 100, 200, 300, 500):
        o = {"pftsmc": {"k2": float(k2)}}
        s, d, t = bench("pftsmc", o).metrics, bench("pftsmc", o, plant=DELAY_1).metrics, bench("pftsmc", o, TRI).metrics
        print(f"{k2} | {s['rms_error_kg']:.3f}/{s['max_error_kg']:.2f}, {s['chattering_i_a']:.3f} | "
              f"{d['rms_error_kg']:.3f} | {t['rms_error_kg']:.2f}/{t['max_error_kg']:.1f}, {t['chattering_i_a']:.3f}")


def differentiators() -> None:
    cands = [("filter wn=400", {"kind": "filter", "wn_rad_s": 400.0})] + [
        (f"tracking order {o} wo={w}", {"kind": "tracking", "order": o, "wo_rad_s": float(w)})
        for o, w in ((3, 400), (4, 150), (4, 200), (4, 250), (4, 300))]
    print("differentiator | sine rms kg / chattering A | triangle rms kg")
    for name, d in cands:
        s, t = bench("pftsmc", {"differentiator": d}).metrics, bench("pftsmc", {"differentiator": d}, TRI).metrics
        print(f"{name} | {s['rms_error_kg']:.3f} / {s['chattering_i_a']:.3f} | {t['rms_error_kg']:.3f}")


def _labels(tau_of):
    """Table 1's Delta k2 labels with Delta tau1 labels tau_of(row, col, label)."""
    rows = rules_text(RULES)
    return [" ".join(c[0] + tau_of(i, j, c[1]) for j, c in enumerate(r.split())) for i, r in enumerate(rows)]


def fuzzy() -> None:
    sw = {"pftsmc": {"tau2": 1500.0}, "fuzzy": {"dtau1_max": 3000.0}}
    tables = {"Table 1 as published": None,
              "tau labels S<->B": _labels(lambda i, j, t: {"S": "B", "B": "S", "M": "M"}[t]),
              "tau S in the z2 = ZE column": _labels(lambda i, j, t: "S" if j == 2 else t),
              "tau by |z2| (B M S M B)": _labels(lambda i, j, t: "BMSMB"[j]),
              "every cell SS": [" ".join(["SS"] * 5)] * 5}
    for cfg_name, base in (("default gains", {}), ("tau2 = 1500, dtau1_max = 3000", sw)):
        for sig in (SINE, TRI):
            print(f"== {cfg_name}, {sig[0]}: chattering i / away from corners A; rms kg; mean k2, tau1")

            def show(name, variant, over):
                r = bench(variant, over, sig)
                m = r.metrics
                k2, tau1 = float(np.mean(r.trace["k2"][1000:])), float(np.mean(r.trace["tau1"][1000:]))
                print(f"  {name:<40} {m['chattering_i_a']:.3f} / {m['chattering_i_excl_corners_a']:.3f}; "
                      f"{m['rms_error_kg']:.3f}; {k2:.1f}, {tau1:.1f}")
                return k2, tau1
            show("pftsmc (no corrector)", "pftsmc", base)
            for name, rules in tables.items():
                over = {k: dict(v) for k, v in base.items()}
                if rules is not None:
                    over.setdefault("fuzzy", {})["rules"] = rules
                k2, tau1 = show("fuzzy, " + name, "pftsmc-fuzzy", over)
                same = {k: dict(v) for k, v in base.items()}
                same.setdefault("pftsmc", {}).update({"k2": k2, "tau1": tau1})
                show("   pftsmc at its mean gains", "pftsmc", same)


def pid() -> None:
    def cal(kp, kd, ki, fd, c):
        return {"pid_discrete": {"kp_rise": kp, "ki_rise": ki, "kd_rise": kd, "kp_fall": kp, "ki_fall": ki,
                                 "kd_fall": kd, "d_filter_hz": fd, "kd_ref_weight": c}}
    rows = []
    for kp, kd, ki, fd, c in itertools.product((1, 2, 3, 4, 6), (0.005, 0.01, 0.02, 0.03, 0.04, 0.06),
                                               (30, 100, 300, 1000), (30, 60, 100, 200), (0, 1)):
        o = cal(kp, kd, ki, fd, c)
        s = bench("pid-discrete", o).metrics
        if s["chattering_i_a"] > 0.3 or s["rms_error_kg"] > 1.0:
            continue
        st = bench("pid-discrete", o, ("step", 20.0, 100.0)).metrics
        d = bench("pid-discrete", o, plant=DELAY_1).metrics
        if st["chattering_i_a"] < 3 and st["rms_current_a"] < 6.6 and d["chattering_i_a"] < 0.5 \
                and d["rms_error_kg"] < 2.5 * s["rms_error_kg"]:
            rows.append((s["rms_error_kg"], kp, kd, ki, fd, c, s["chattering_i_a"], d["rms_error_kg"]))
    rows.sort()
    print("best by sine RMS (then check tests/test_ema.py's simple model with a tick more of delay):")
    for r in rows[:10]:
        print(f"  kp {r[1]} kd {r[2]} ki {r[3]} fd {r[4]} c {r[5]}: sine {r[0]:.3f} kg, chattering {r[6]:.3f} A, "
              f"delay {r[7]:.3f} kg")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("table", choices=("k2", "diff", "fuzzy", "pid"))
    args = ap.parse_args(argv)
    {"k2": k2_sweep, "diff": differentiators, "fuzzy": fuzzy, "pid": pid}[args.table]()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
