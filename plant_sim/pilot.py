"""Pilot brake-demand profiles: callables t (s) -> demand (kg, the paper's pressure unit).

    constant(60.0)                  60 kg from t = 0
    ramp(150.0, 1.0, t_start=2.0)   0 kg until 2 s, linear to 150 kg at 3 s, then held
    from_csv("demand.csv")          piecewise linear through (t, value) rows, ends held
"""
from __future__ import annotations

import bisect
import csv
import math

from plant_sim.config import ConfigError


class Profile:
    """Piecewise-linear profile through (t, kg) points; held constant before the first and after the last."""

    def __init__(self, times: list[float], values: list[float], name: str = "profile"):
        if not times or len(times) != len(values):
            raise ConfigError(f"{name}: a profile needs at least one (t, value) point")
        for t0, t1 in zip(times, times[1:]):
            if t1 < t0:
                raise ConfigError(f"{name}: times must not decrease ({t1} s after {t0} s); sort the rows by t")
        self.times = [float(t) for t in times]
        self.values = [float(v) for v in values]
        self.name = name

    def __call__(self, t: float) -> float:
        ts, vs = self.times, self.values
        if t <= ts[0]:
            return vs[0]
        if t >= ts[-1]:
            return vs[-1]
        k = bisect.bisect_right(ts, t)
        t0, t1 = ts[k - 1], ts[k]
        if t1 == t0:
            return vs[k]
        return vs[k - 1] + (vs[k] - vs[k - 1]) * (t - t0) / (t1 - t0)


def _check_kg(v: float, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
        raise ConfigError(f"{what} = {v!r} is not a valid brake demand; give a finite value >= 0 kg")
    return float(v)


def constant(p_kg: float) -> Profile:
    return Profile([0.0], [_check_kg(p_kg, "pressure")], name=f"constant {p_kg} kg")


def ramp(p_final_kg: float, t_ramp: float, t_start: float = 0.0, p_initial_kg: float = 0.0) -> Profile:
    p1 = _check_kg(p_final_kg, "ramp final pressure")
    p0 = _check_kg(p_initial_kg, "ramp initial pressure")
    if not t_ramp >= 0 or not t_start >= 0:
        raise ConfigError(f"ramp times must be >= 0 (t_ramp = {t_ramp}, t_start = {t_start})")
    return Profile([t_start, t_start + t_ramp], [p0, p1], name=f"ramp to {p1} kg")


def from_csv(path: str, column: str | None = None) -> Profile:
    """Read a CSV with a header: column 't' (s) and the value column (`column`, default: the first other one)."""
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            fields = [f.strip() for f in (reader.fieldnames or [])]
            if "t" not in fields:
                raise ConfigError(f"profile {path}: no 't' column in the header {fields}; "
                                  "write a header like 't,p_brake'")
            others = [f for f in fields if f != "t"]
            col = column if column is not None else (others[0] if others else None)
            if col is None or col not in fields:
                raise ConfigError(f"profile {path}: no value column {col!r} in the header {fields}; "
                                  "write a header like 't,p_brake'")
            ts: list[float] = []
            vs: list[float] = []
            for lineno, row in enumerate(reader, start=2):
                row = {(k or "").strip(): v for k, v in row.items()}
                try:
                    t = float(row["t"])
                    v = float(row[col])
                except (TypeError, ValueError):
                    raise ConfigError(f"profile {path} line {lineno}: t and {col} must be numbers") from None
                if not (math.isfinite(t) and math.isfinite(v)) or v < 0:
                    raise ConfigError(f"profile {path} line {lineno}: {col} = {v} is not a valid demand; "
                                      "give finite values >= 0 kg")
                ts.append(t)
                vs.append(v)
    except FileNotFoundError:
        raise ConfigError(f"profile file {path} not found; check the path") from None
    except IsADirectoryError:
        raise ConfigError(f"profile {path} is a folder; give a CSV file with columns t,p_brake") from None
    except (UnicodeDecodeError, csv.Error):
        raise ConfigError(f"profile {path} is not a text CSV file; give a CSV file with columns t,p_brake") from None
    except OSError as exc:
        raise ConfigError(f"profile {path}: {exc.strerror}; give a readable CSV file") from None
    if not ts:
        raise ConfigError(f"profile {path} has no data rows; add rows of t,{col}")
    return Profile(ts, vs, name=f"profile {path}")
