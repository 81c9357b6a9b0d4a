"""Direct in-process closed loop WITHOUT CAN: plant_sim + the firmware steps, wired through the raw
integer formats of firmware/signal_formats.py, with the lockstep timing of the bus (design.md):

* base tick 1 ms: the plant's sensors of tick k are read, the nodes due at k run on them and on the
  outputs every node produced at tick k-1 (or earlier), then the plant integrates to tick k+1 with the
  commands of tick k (one sample of delay between a command and its effect, as on the bus);
* EMA step every tick (1 ms), ABS step every 2 ticks (2 ms), PILOT_BRAKE refreshed every 10 ms
  (the DBC's cycle times).

    from tools.closedloop import simulate, ema_bench
    res = simulate(runway="dry", v0=72.0, abs_variant="blf", ema_variant="pftsmc-fuzzy")
    res.metrics["stop_distance_m"], res.trace["slip"]
    b = ema_bench(signal="sine", freq=2, low=70, high=150, ema_variant="pid", duration=5)
"""
from __future__ import annotations

import copy
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

from firmware import signal_formats as sf
from firmware.abs import make_abs
from firmware.ema import make_ema
from tools import metrics

ROOT = Path(__file__).resolve().parents[1]
CAL_DIR = ROOT / "calibration"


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
    p = Path(path) if path is not None else CAL_DIR / f"{node}.toml"
    with open(p, "rb") as fh:
        cal = tomllib.load(fh)
    return _merge(cal, overrides or {})


# ----------------------------------------------------------------------------- results
@dataclass
class Result:
    trace: dict[str, list]
    metrics: dict[str, Any]
    info: dict[str, Any] = field(default_factory=dict)


def _default_pilot(t: float) -> float:
    return 400.0   # full pedal: far above what any runway can use, so the ABS limits the pressure


def simulate(runway: str = "dry", v0: float = 72.0, abs_variant: str = "blf", ema_variant: str = "pftsmc-fuzzy",
             duration: float | None = None, pilot: Callable[[float], float] | None = None,
             plant_overrides: Mapping | None = None, abs_overrides: Mapping | None = None,
             ema_overrides: Mapping | None = None, seed: int = 0, ema_in_loop: bool = True,
             record_every: int = 1) -> Result:
    """Landing roll from v0 to standstill (or `duration` s). `ema_variant=None` or `ema_in_loop=False`
    bypasses the EMA (the ABS command is applied at the brake directly, with the bus delay)."""
    from plant_sim import Plant, load_config
    from plant_sim.ideal import ideal_stop

    cfg = load_config(runway=runway, overrides=plant_overrides)
    plant = Plant(cfg, v0=v0, seed=seed)
    abs_cal = load_calibration("abs", overrides={"variant": abs_variant, "runway": runway, **(abs_overrides or {})})
    abs_ctl = make_abs(abs_cal)
    use_ema = ema_in_loop and ema_variant is not None
    if use_ema:
        ema_ctl = make_ema(load_calibration("ema", overrides={"variant": ema_variant, **(ema_overrides or {})}))
        ema_st = ema_ctl.init()
    abs_st = abs_ctl.init()
    pilot = pilot or _default_pilot
    dt = cfg.dt
    abs_every = max(1, round(abs_ctl.period_us * 1e-6 / dt))
    pilot_every = 10
    t_end = duration if duration is not None else cfg.t_max
    n_ticks = int(round(t_end / dt))

    # latched frames ("the bus"): the latest of each message every node has received
    pressure_cmd = {"PressureCmd": 0}
    ema_status = {"PressureFb": 0, "MotorCurrent": 0, "FltCmdTimeout": 0, "FltMotorFb": 0,
                  "FltOverCurrent": 0, "FltOverPressure": 0}
    pilot_frame = {"PilotDemand": encode(pilot(0.0), sf.PILOT_BRAKE_PILOT_DEMAND)}
    abs_valid = {"WHEEL_SPEED": True, "AIRCRAFT_SPEED": True, "PILOT_BRAKE": True, "EMA_STATUS": True}
    ema_valid = {"PRESSURE_CMD": True, "MOTOR_FB": True}
    abs_status = {"Mode": 0, "Slip": 0, "SlipRef": 0}
    current_cmd = {"CurrentCmd": 0, "DriveEnable": 0}

    cols = ("t", "v_x", "omega", "slip", "mu", "n_b", "p_brake", "x", "slip2", "wow",
            "p_cmd", "pilot", "mode", "slip_meas", "slip_ref", "i_cmd")
    tr: dict[str, list] = {c: [] for c in cols}
    F_OM, F_VX = sf.WHEEL_SPEED_OMEGA1, sf.AIRCRAFT_SPEED_VX
    F_P, F_I, F_W = sf.MOTOR_FB_PRESSURE_SENSOR, sf.MOTOR_FB_MOTOR_CURRENT, sf.MOTOR_FB_MOTOR_SPEED
    stopped_at = None
    for k in range(n_ticks + 1):
        s = plant.sensors()
        t = plant.t
        new_pressure_cmd = None
        if k % pilot_every == 0:
            pilot_frame = {"PilotDemand": encode(pilot(t), sf.PILOT_BRAKE_PILOT_DEMAND)}
        if use_ema:
            motor_fb = {"MotorCurrent": encode(s.motor_current_a, F_I), "MotorSpeed": encode(s.motor_speed_rad_s, F_W),
                        "PressureSensor": encode(s.p_sensor_kg, F_P)}
            ema_st, eo = ema_ctl.step(ema_st, {"PRESSURE_CMD": pressure_cmd, "MOTOR_FB": motor_fb, "valid": ema_valid})
        if k % abs_every == 0:
            ai = {"WHEEL_SPEED": {"Omega1": encode(s.omega[0], F_OM), "Omega2": encode(s.omega[-1], F_OM)},
                  "AIRCRAFT_SPEED": {"Vx": encode(s.v_x, F_VX), "WeightOnWheels": int(s.wow)},
                  "PILOT_BRAKE": pilot_frame, "EMA_STATUS": ema_status, "valid": abs_valid}
            abs_st, ao = abs_ctl.step(abs_st, ai)
            new_pressure_cmd = ao["PRESSURE_CMD"]
            abs_status = ao["ABS_STATUS"]
        # commands of tick k act during tick k -> k+1; frames reach the other nodes at tick k+1
        if use_ema:
            current_cmd = eo["MOTOR_CMD"]
            plant.set_motor_current_cmd(decode(current_cmd["CurrentCmd"], sf.MOTOR_CMD_CURRENT_CMD),
                                        bool(current_cmd["DriveEnable"]))
            if k % 2 == 0:
                ema_status = eo["EMA_STATUS"]
        if new_pressure_cmd is not None:
            pressure_cmd = new_pressure_cmd
            if not use_ema:
                plant.set_brake_pressure(decode(pressure_cmd["PressureCmd"], sf.PRESSURE_CMD_PRESSURE_CMD))
        if k % record_every == 0:
            row = plant.truth_row()
            tr["t"].append(t)
            tr["v_x"].append(row[1])
            tr["omega"].append(row[2])
            tr["slip"].append(row[3])
            tr["mu"].append(row[4])
            tr["n_b"].append(row[5])
            tr["p_brake"].append(row[6])
            tr["x"].append(row[7])
            tr["slip2"].append(row[9])
            tr["wow"].append(row[17])
            tr["p_cmd"].append(decode(pressure_cmd["PressureCmd"], sf.PRESSURE_CMD_PRESSURE_CMD))
            tr["pilot"].append(decode(pilot_frame["PilotDemand"], sf.PILOT_BRAKE_PILOT_DEMAND))
            tr["mode"].append(abs_status["Mode"])
            tr["slip_meas"].append(decode(abs_status["Slip"], sf.ABS_STATUS_SLIP))
            tr["slip_ref"].append(decode(abs_status["SlipRef"], sf.ABS_STATUS_SLIP_REF))
            tr["i_cmd"].append(decode(current_cmd["CurrentCmd"], sf.MOTOR_CMD_CURRENT_CMD))
        if duration is None and plant.stopped:
            stopped_at = k
            break
        plant.step(dt)
    ideal_t, ideal_x = ideal_stop(cfg, v0)
    lam_max = abs_cal["runways"][runway]["lambda_max"] if runway in abs_cal["runways"] else None
    m = metrics.stop_metrics(tr["t"], tr["v_x"], tr["x"], v_stop=cfg.v_stop)
    if plant.stop_distance is not None:
        m["stop_time_s"], m["stop_distance_m"] = plant.stop_time, plant.stop_distance
    m["ideal_stop_time_s"], m["ideal_stop_distance_m"] = ideal_t, ideal_x
    if m.get("stop_distance_m") is not None and math.isfinite(ideal_x) and ideal_x > 0:
        m["distance_vs_ideal"] = m["stop_distance_m"] / ideal_x - 1.0
    slip_max = [max(a, b) for a, b in zip(tr["slip"], tr["slip2"])]
    m["max_slip_above_10mps"] = metrics.max_slip_above(slip_max, tr["v_x"], 10.0)
    if lam_max is not None:
        m["lambda_max"] = lam_max
        m["time_above_lambda_max_s"] = metrics.time_above(tr["t"], slip_max, lam_max, tr["v_x"], 10.0)
    mu_star = cfg.runway.segments[0].mu_star
    m["mu_utilisation"] = metrics.mu_utilisation(tr["mu"], tr["wow"], mu_star, tr["v_x"], 10.0)
    info = {"runway": runway, "v0": v0, "abs_variant": abs_variant, "ema_variant": ema_variant if use_ema else None,
            "abs_overflows": abs_st.ovf, "ema_overflows": ema_st.ovf if use_ema else 0, "stopped_tick": stopped_at}
    return Result(tr, m, info)


# ----------------------------------------------------------------------------- EMA bench
def reference_signal(signal: str, freq: float, low: float, high: float) -> Callable[[float], float]:
    """The bench's signal generator waveform (the same function the siggen node sends over CAN)."""
    from tools.nodes.siggen import waveform

    return waveform(signal, freq, low, high)


def ema_bench(signal: str = "sine", freq: float = 2.0, low: float = 70.0, high: float = 150.0,
              ema_variant: str = "pid", duration: float = 5.0, ema_overrides: Mapping | None = None,
              plant_overrides: Mapping | None = None, settle: float = 1.0, ref_period_ms: int = 2,
              ema_calibration: str | Path | None = None) -> Result:
    """EMA plant only (plant_sim.ema.EMA with the plant's sensor formats), reference p* from a signal
    generator sent every `ref_period_ms` like the ABS. Metrics skip the first `settle` seconds.
    The pressure sensor's delay (plant override sensors.pressure.delay, in ticks) is honoured;
    `ema_calibration` is a calibration file (default calibration/ema.toml) the overrides apply to."""
    from collections import deque

    from plant_sim import load_config
    from plant_sim.ema import EMA

    cfg = load_config(overrides=plant_overrides)
    ema = EMA(cfg)
    ctl = make_ema(load_calibration("ema", ema_calibration, overrides={"variant": ema_variant, **(ema_overrides or {})}))
    st = ctl.init()
    ref = reference_signal(signal, freq, low, high)
    dt = cfg.dt
    valid = {"PRESSURE_CMD": True, "MOTOR_FB": True}
    pcmd = {"PressureCmd": encode(ref(0.0), sf.PRESSURE_CMD_PRESSURE_CMD)}
    tr: dict[str, list] = {c: [] for c in ("t", "p_ref", "p", "p_sensor", "i_cmd", "i", "omega_m", "k2", "tau1")}
    n_ticks = int(round(duration / dt))
    t = 0.0
    F_P, F_I, F_W = sf.MOTOR_FB_PRESSURE_SENSOR, sf.MOTOR_FB_MOTOR_CURRENT, sf.MOTOR_FB_MOTOR_SPEED
    p_delay = cfg.sensors.pressure.delay
    p_hist = deque([encode(ema.force_n / cfg.g, F_P)] * (p_delay + 1), maxlen=p_delay + 1)
    for k in range(n_ticks):
        t = k * dt
        p_kg = ema.force_n / cfg.g
        p_hist.append(encode(p_kg, F_P))
        fb = {"MotorCurrent": encode(ema.i, F_I), "MotorSpeed": encode(ema.w, F_W), "PressureSensor": p_hist[0]}
        st, out = ctl.step(st, {"PRESSURE_CMD": pcmd, "MOTOR_FB": fb, "valid": valid})
        i_cmd = decode(out["MOTOR_CMD"]["CurrentCmd"], sf.MOTOR_CMD_CURRENT_CMD)
        tr["t"].append(t)
        tr["p_ref"].append(decode(pcmd["PressureCmd"], sf.PRESSURE_CMD_PRESSURE_CMD))
        tr["p"].append(p_kg)
        tr["p_sensor"].append(decode(fb["PressureSensor"], F_P))
        tr["i_cmd"].append(i_cmd)
        tr["i"].append(ema.i)
        tr["omega_m"].append(ema.w)
        tr["k2"].append(st.k2 / 65536)
        tr["tau1"].append(st.tau1 / 65536)
        if k % ref_period_ms == ref_period_ms - 1:
            pcmd = {"PressureCmd": encode(ref(t + dt), sf.PRESSURE_CMD_PRESSURE_CMD)}
        ema.step(dt, i_cmd, bool(out["MOTOR_CMD"]["DriveEnable"]))
    k0 = int(round(settle / dt))
    m = metrics.tracking_metrics(tr["t"][k0:], tr["p_ref"][k0:], tr["p"][k0:], tr["i_cmd"][k0:], dt,
                                 current=tr["i"][k0:], r_ohm=cfg.R)
    info = {"signal": signal, "freq": freq, "low": low, "high": high, "ema_variant": ema_variant,
            "duration": duration, "settle": settle, "ema_overflows": st.ovf}
    return Result(tr, m, info)
