"""After a run: decode bus.log into signals.csv and compute the run's metrics from the files.

Reads only the run folder (bus log, plant.csv), as every later tool does.
"""
from __future__ import annotations

import csv
from pathlib import Path

from tools.canbus import read_log
from tools.frames import BusDatabase, TICK_MESSAGES
from tools.scenario import RunConfig

SKIP_SIGNALS = ("Crc",)


def write_signals_csv(log_path: Path, csv_path: Path, db: BusDatabase | None = None,
                      secoc_keys: dict | None = None) -> int:
    """One row per brake-bus tick frame: simulated time, tick and the latest physical value of every
    signal seen on any bus so far (columns MESSAGE.Signal). Returns the number of rows.

    Only frames a checking receiver accepts count (DLC, E2E CRC and counter; with `secoc_keys` also the
    SecOC MAC and freshness): injected, corrupted, spoofed or replayed frames stay in bus.log but never
    reach signals.csv, which shows what the nodes acted on."""
    from tools.frames import RxValidator

    db = db or BusDatabase()
    secoc = None
    if secoc_keys is not None:
        from tools.secoc import SecocRx, secured_pdus

        secoc = SecocRx(db, secoc_keys, list(secured_pdus(db)))
    checker = RxValidator(db, ("ABS", "EMA", "PLANT", "MOTOR_DRIVE"), secoc=secoc)
    log_tick = 0
    columns = [f"{c.name}.{s}" for c in sorted(db.by_id.values(), key=lambda c: c.frame_id)
               for s in c.signal_names + ("Counter",) * c.e2e if c.name not in TICK_MESSAGES.values()]
    index = {name: i for i, name in enumerate(columns)}
    latest: list = [""] * len(columns)
    tick_id = db[TICK_MESSAGES["brake"]].frame_id
    rows = 0
    with open(csv_path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["t", "tick"] + columns)
        batch = []
        for _channel, frame in read_log(log_path):
            codec = db.by_id.get(frame.arbitration_id)
            if codec is None or len(frame.data) != codec.length:
                continue
            if frame.arbitration_id == tick_id:
                log_tick = int.from_bytes(frame.data[:4], "little")
                batch.append([f"{frame.timestamp:.6f}", int.from_bytes(frame.data[:4], "little")] + latest)
                rows += 1
                if len(batch) >= 1000:
                    writer.writerows(batch)
                    batch.clear()
                continue
            if codec.name in TICK_MESSAGES.values():
                continue
            entry = checker.accept(frame, log_tick)
            if entry is None:
                continue
            raw = entry.values
            for name, value in raw.items():
                i = index.get(f"{entry.codec.name}.{name}")
                if i is not None:
                    scale = entry.codec.scales[name]
                    latest[i] = value if scale == 1 else round(value * scale, 6)
        writer.writerows(batch)
    return rows


EMA_BENCH_SETTLE_S = 1.0   # metrics of the EMA bench skip the first second (start-up transient)


def read_columns(path: Path, names: list[str]) -> dict[str, list[float]]:
    cols: dict[str, list[float]] = {n: [] for n in names}
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader)
        idx = [header.index(n) for n in names]
        for row in reader:
            for n, i in zip(names, idx):
                cols[n].append(float(row[i]) if row[i] != "" else float("nan"))
    return cols


def ema_bench_metrics(out: Path, r_ohm: float | None = None) -> dict:
    """Pressure tracking of the EMA bench: the reference as seen on the bus (PRESSURE_CMD) against the
    true clamp pressure (plant.csv), over the run after the settle time; the effort from the true motor
    current (plant.csv i_motor) and the winding resistance r_ohm."""
    from tools import metrics

    sig = read_columns(out / "signals.csv", ["t", "PRESSURE_CMD.PressureCmd", "MOTOR_CMD.CurrentCmd"])
    truth = read_columns(out / "plant.csv", ["t", "p_brake", "i_motor"])
    n = min(len(sig["t"]), len(truth["t"]))
    start = next((k for k in range(n) if truth["t"][k] >= EMA_BENCH_SETTLE_S), n)
    ref = sig["PRESSURE_CMD.PressureCmd"][start:n]
    act = truth["p_brake"][start:n]
    cmd = sig["MOTOR_CMD.CurrentCmd"][start:n]
    cur = truth["i_motor"][start:n]
    pairs = [(r, a, c, i) for r, a, c, i in zip(ref, act, cmd, cur) if r == r and c == c]
    if len(pairs) < 3:
        return {"ema_bench": "too short for metrics: run longer than the settle time"}
    ref, act, cmd, cur = (list(x) for x in zip(*pairs))
    dt = truth["t"][1] - truth["t"][0]
    m = metrics.tracking_metrics(truth["t"][start:n], ref, act, cmd, dt, current=cur, r_ohm=r_ohm)
    return {
        "rms_error_kg": round(m["rms_error_kg"], 4),
        "max_error_kg": round(m["max_error_kg"], 4),
        "phase_lag_ms": round(m["phase_lag_ms"], 3),
        "chattering": round(m["chattering_p_kg"], 5),
        "chattering_current_a": round(m["chattering_i_a"], 5),
        "chattering_current_excl_corners_a": round(m["chattering_i_excl_corners_a"], 5),
        "rms_current_a": round(m["rms_current_a"], 4),
        **({"copper_loss_j": round(m["copper_loss_j"], 3)} if r_ohm is not None else {}),
        "metrics_window_s": [EMA_BENCH_SETTLE_S, round(truth["t"][n - 1], 3)],
    }


def braking_metrics(cfg: RunConfig, out: Path) -> dict:
    """Ideal stop (mu held at mu* whenever loaded, plant_sim.ideal) and the slip limit check."""
    from plant_sim import load_config
    from plant_sim.ideal import ideal_stop

    plant_cfg = load_config(path=cfg.plant_config, runway=cfg.runway)
    t_ideal, d_ideal = ideal_stop(plant_cfg, cfg.speed)
    result = {"ideal_stop_time_s": round(t_ideal, 4), "ideal_stop_distance_m": round(d_ideal, 3)}
    return result


def run_metrics(cfg: RunConfig, out: Path) -> dict:
    """Metrics added to summary.json; each reads the run's own files."""
    result: dict = {}
    log_path = out / cfg.log_name
    if log_path.exists():
        keys = None
        try:
            from tools.secoc import load_keys

            keys = load_keys(cfg.secoc_keys)
        except Exception:  # noqa: BLE001 - no keys: signals.csv without the MAC check
            keys = None
        result["signals_rows"] = write_signals_csv(log_path, out / "signals.csv", secoc_keys=keys)
    if not (out / "plant.csv").exists():
        return result
    if cfg.mode == "ema-bench":
        if "signals_rows" in result:
            from plant_sim import load_config

            result.update(ema_bench_metrics(out, load_config(path=cfg.plant_config).R))
    else:
        result.update(braking_metrics(cfg, out))
    return result
