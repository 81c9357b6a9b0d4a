"""The closed loop in this process, for tests and benches: thin wrappers over the tick engine
(tools/nodes/engine.py), so they run the nodes a user runs: the same frames, receive checks, E2E, SecOC and
task schedule as `abs-hil run --mil`, on the in-process frame router, without files.

    from tools.closedloop import simulate, ema_bench
    res = simulate(runway="dry", v0=72.0, abs_variant="blf", ema_variant="pftsmc-fuzzy")
    res.metrics["stop_distance_m"], res.trace["slip"]
    b = ema_bench(signal="sine", freq=2, low=70, high=150, ema_variant="pid", duration=5)

Traces are sampled at the end of each tick k: the plant's truth at k·dt with what the nodes sent at tick k.
`simulate(ema_in_loop=False)` puts an ideal actuator in the EMA's place (tools/nodes/ideal_actuator.py): the
ABS command acts at the brake directly, one tick later.
"""
from __future__ import annotations

import copy
import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

from tools.frames import BusDatabase
from tools.tomlio import load_toml

EMA_BENCH_SETTLE_S = 1.0


# ----------------------------------------------------------------------------- raw conversion
def encode(value: float, fmt: tuple) -> int:
    """Physical value -> raw integer of a DBC signal format (rounded, clamped to the raw range)."""
    _bits, _signed, frac, lo, hi = fmt
    raw = math.floor(value * (1 << frac) + 0.5)
    return lo if raw < lo else (hi if raw > hi else raw)


def decode(raw: int, fmt: tuple) -> float:
    return raw / (1 << fmt[2])


# ----------------------------------------------------------------------------- calibration
def _merge(base: dict, over: Mapping) -> dict:
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(base.get(k), dict):
            _merge(base[k], v)
        else:
            base[k] = copy.deepcopy(v)
    return base


def load_calibration(node: str, path: str | Path | None = None, overrides: Mapping | None = None) -> dict:
    """calibration/<node>.toml (or `path`) as a dict, with nested `overrides` merged in."""
    from tools.datafiles import data_file

    p = Path(path) if path is not None else data_file(f"calibration/{node}.toml")
    return _merge(load_toml(p, f"calibration file {p}"), overrides or {})


# ----------------------------------------------------------------------------- results
@dataclass
class Result:
    trace: dict[str, list]
    metrics: dict[str, Any]
    info: dict[str, Any] = field(default_factory=dict)


def _default_pilot(t: float) -> float:
    return 400.0   # full pedal: far above what any runway can use, so the ABS limits the pressure


def _run(cfg, inproc, probe):
    """Build the nodes of `cfg` in this process and run them on the in-process router."""
    from tools.mil import build_nodes, inprocess_buses
    from tools.nodes import engine

    cfg.buses = inprocess_buses()
    cfg.validate(bench_window=False)
    plant, controllers = build_nodes(cfg, BusDatabase.shared(), inproc)
    engine.run_inprocess(plant, controllers, probe=lambda tick: probe(tick, plant, controllers))
    plant.close()
    return plant, controllers


def _signal(plant, message: str, signal: str) -> float:
    """A signal as the bench's bus monitor last accepted it (0 before the first frame), physical units."""
    rx = plant.recorder.tap.rx
    return rx.values(message)[signal] * rx.by_name[message].codec.scales[signal]


def simulate(runway: str = "dry", v0: float = 72.0, abs_variant: str = "blf", ema_variant: str = "pftsmc-fuzzy",
             duration: float | None = None, pilot: Callable[[float], float] | None = None,
             plant_overrides: Mapping | None = None, abs_overrides: Mapping | None = None,
             ema_overrides: Mapping | None = None, seed: int = 0, ema_in_loop: bool = True,
             record_every: int = 1) -> Result:
    """Landing roll from v0 to standstill (or `duration` s). `ema_variant=None` or `ema_in_loop=False`
    bypasses the EMA (the ABS command is applied at the brake directly, with the bus delay)."""
    from plant_sim import load_config
    from tools.nodes.build import InProcess
    from tools.scenario import RunConfig

    use_ema = ema_in_loop and ema_variant is not None
    abs_cal = load_calibration("abs", overrides={"variant": abs_variant, "runway": runway, **(abs_overrides or {})})
    ema_cal = load_calibration("ema", overrides={"variant": ema_variant or "pid", **(ema_overrides or {})})
    plant_cfg = load_config(runway=runway, overrides=plant_overrides)
    cfg = RunConfig(out=tempfile.gettempdir(), runway=runway, speed=float(v0), duration=duration,
                    max_duration=plant_cfg.t_max, abs_variant=abs_variant, ema_variant=ema_variant or "pid",
                    seed=seed, actuator="ema" if use_ema else "ideal")
    cols = ("t", "v_x", "omega", "slip", "mu", "n_b", "p_brake", "x", "slip2", "wow",
            "p_cmd", "pilot", "mode", "slip_meas", "slip_ref", "i_cmd")
    tr: dict[str, list] = {c: [] for c in cols}

    def probe(tick: int, plant, _controllers) -> None:
        if tick % record_every:
            return
        row = plant.last_truth
        for c, i in (("t", 0), ("v_x", 1), ("omega", 2), ("slip", 3), ("mu", 4), ("n_b", 5), ("p_brake", 6),
                     ("x", 7), ("slip2", 9), ("wow", 17)):
            tr[c].append(row[i])
        tr["p_cmd"].append(_signal(plant, "PRESSURE_CMD", "PressureCmd"))
        tr["pilot"].append(_signal(plant, "PILOT_BRAKE", "PilotDemand"))
        tr["mode"].append(plant.recorder.tap.rx.values("ABS_STATUS")["Mode"])
        tr["slip_meas"].append(_signal(plant, "ABS_STATUS", "Slip"))
        tr["slip_ref"].append(_signal(plant, "ABS_STATUS", "SlipRef"))
        tr["i_cmd"].append(_signal(plant, "MOTOR_CMD", "CurrentCmd"))

    inproc = InProcess(abs_calibration=abs_cal, ema_calibration=ema_cal, plant_overrides=dict(plant_overrides or {}),
                       pilot=pilot or _default_pilot)
    plant, controllers = _run(cfg, inproc, probe)
    from plant_sim.ideal import ideal_stop

    m = dict(plant.recorder.results(0.001)["metrics"])
    ideal_t, ideal_x = ideal_stop(plant_cfg, v0)
    m["stop_time_s"], m["stop_distance_m"] = plant.plant.stop_time, plant.plant.stop_distance
    m["ideal_stop_time_s"], m["ideal_stop_distance_m"] = ideal_t, ideal_x
    if m["stop_distance_m"] is not None and math.isfinite(ideal_x) and ideal_x > 0:
        m["distance_vs_ideal"] = m["stop_distance_m"] / ideal_x - 1.0
    m["max_slip_above_10mps"] = m["max_slip_above_10ms"]
    # the bound of the first runway segment (plant truth; the ABS calibration's table for a known runway)
    m["lambda_max"] = abs_cal.get("runways", {}).get(runway, {}).get("lambda_max",
                                                                     plant_cfg.runway.segments[0].lambda_max)
    node = {n.name: n for n in controllers}
    info = {"runway": runway, "v0": v0, "abs_variant": abs_variant, "ema_variant": ema_variant if use_ema else None,
            "abs_overflows": node["abs"].state.ovf,
            "ema_overflows": node["ema"].state.ovf if use_ema else 0,
            "stopped_tick": plant.ticks - 1 if duration is None and plant.plant.stopped else None,
            "frames_rejected": sum(n.frames_rejected for n in controllers) + plant.validator.frames_rejected}
    return Result(tr, m, info)


# ----------------------------------------------------------------------------- EMA bench
def reference_signal(signal: str, freq: float, low: float, high: float) -> Callable[[float], float]:
    """The bench's signal generator waveform (the same function the siggen node sends over CAN)."""
    from tools.nodes.siggen import waveform

    return waveform(signal, freq, low, high)


def ema_bench(signal: str = "sine", freq: float = 2.0, low: float = 70.0, high: float = 150.0,
              ema_variant: str = "pid", duration: float = 5.0, ema_overrides: Mapping | None = None,
              plant_overrides: Mapping | None = None, settle: float = EMA_BENCH_SETTLE_S,
              ema_calibration: str | Path | None = None) -> Result:
    """The paper's §4.1 bench as `abs-hil ema-bench --mil` runs it (signal generator node, EMA node, the plant
    in bench mode); metrics are the CLI's (tools/runmetrics.py), after the first `settle` seconds.
    `ema_calibration`: a calibration file (default calibration/ema.toml) the overrides apply to."""
    from tools.nodes.build import InProcess
    from tools.scenario import RunConfig

    cfg = RunConfig(out=tempfile.gettempdir(), mode="ema-bench", duration=duration, ema_variant=ema_variant,
                    signal=signal, freq=freq, low=low, high=high)
    ema_cal = load_calibration("ema", ema_calibration, overrides={"variant": ema_variant, **(ema_overrides or {})})
    tr: dict[str, list] = {c: [] for c in ("t", "p_ref", "p", "p_sensor", "i_cmd", "i", "omega_m", "k2", "tau1")}

    def probe(tick: int, plant, controllers) -> None:
        row = plant.last_truth
        state = controllers[-1].state
        tr["t"].append(row[0])
        tr["p_ref"].append(_signal(plant, "PRESSURE_CMD", "PressureCmd"))
        tr["p"].append(row[6])
        tr["p_sensor"].append(_signal(plant, "MOTOR_FB", "PressureSensor"))
        tr["i_cmd"].append(_signal(plant, "MOTOR_CMD", "CurrentCmd"))
        tr["i"].append(row[13])
        tr["omega_m"].append(row[14])
        tr["k2"].append(getattr(state, "k2", 0) / 65536)
        tr["tau1"].append(getattr(state, "tau1", 0) / 65536)

    inproc = InProcess(ema_calibration=ema_cal, plant_overrides=dict(plant_overrides or {}), bench_settle_s=settle)
    plant, controllers = _run(cfg, inproc, probe)
    info = {"signal": signal, "freq": freq, "low": low, "high": high, "ema_variant": ema_variant,
            "duration": duration, "settle": settle, "ema_overflows": getattr(controllers[-1].state, "ovf", 0)}
    m = dict(plant.recorder.results(0.001)["metrics"])
    for name, key in (("chattering_p_kg", "chattering"), ("chattering_i_a", "chattering_current_a"),
                      ("chattering_i_excl_corners_a", "chattering_current_excl_corners_a")):
        if key in m:                 # also under tools.metrics.tracking_metrics' names
            m[name] = m[key]
    return Result(tr, m, info)
