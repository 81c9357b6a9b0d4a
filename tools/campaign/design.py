"""Space-filling designs of a sweep (`[sweep.design]`, docs/campaigns.md): Latin hypercube or scrambled Sobol
points in the unit hypercube (scipy.stats.qmc, reproducible by seed), one coordinate per factor, mapped onto
scenario fields.

Factor kinds (a factor is a table under `[sweep.design.factors]`):

- `{ set = { KEY = [at_0, at_1], ... } }`: every KEY linear in the factor's coordinate u (several keys may share
  one coordinate: a CG that moves along the wheelbase, `a` up and `b` down);
- `{ choice = { KEY = [v1, v2, ...], ... } }`: one of the values, the same index for every KEY;
- `share = s` with either: the factor acts in a share s of the points (u < s, the coordinate rescaled to u/s),
  elsewhere the fields keep their value (a split-mu wheel in a fifth of the landings);
- `{ jump = { share = s, to = [PRESETS], at = [lo, hi] } }`: in a share s of the points the runway changes to
  another of `to` (not the first segment's) at a fraction in [lo, hi] of the braked roll of that scenario's ideal
  stop (plant_sim.ideal: after the airborne coast, to standstill); two coordinates.

KEY is a scenario field or a dotted path (plant.*, abs_calibration.*, ema_calibration.*), as in a grid. Each
scenario records the values it got in its `design` field (the report's sensitivity plots read it).
"""
from __future__ import annotations

import math
from typing import Any, Callable, Mapping

METHODS = ("lhs", "sobol")
DESIGN_KEYS = ("method", "n", "seed", "factors")
FACTOR_KEYS = ("set", "choice", "share", "jump")
JUMP_KEYS = ("share", "to", "at")


class DesignError(ValueError):
    """A bad design table (the campaign loader turns it into its one-line CampaignError)."""


def _round(v: float) -> float:
    return float(f"{v:.6g}")


def unit_points(method: str, n: int, d: int, seed: int):
    """n points of the d-dimensional unit hypercube, space-filling, the same for the same arguments."""
    try:
        from scipy.stats import qmc
    except ImportError:
        raise DesignError("a space-filling design needs scipy: pip install 'abs-hil[campaign]'") from None
    import inspect

    engine = qmc.LatinHypercube if method == "lhs" else qmc.Sobol
    kwargs = {"rng" if "rng" in inspect.signature(engine).parameters else "seed": seed}
    if method == "sobol":
        import warnings

        with warnings.catch_warnings():                # a Sobol set of n not a power of 2 loses balance: allowed
            warnings.simplefilter("ignore")
            return engine(d, scramble=True, **kwargs).random(n).tolist()
    return engine(d, **kwargs).random(n).tolist()


def _dims(factor: Mapping) -> int:
    return 2 if "jump" in factor else 1


def check(design: Any, where: str, check_key: Callable[[str, Any], None]) -> dict:
    """Validate a design table; `check_key(key, value)` refuses a key that is not a scenario field or path."""
    if not isinstance(design, Mapping):
        raise DesignError(f"{where}: must be a table {{method = \"lhs\", n = 500, seed = 1, factors = {{...}}}}")
    for k in design:
        if k not in DESIGN_KEYS:
            raise DesignError(f"{where}: unknown field '{k}'; allowed: {', '.join(DESIGN_KEYS)}")
    method, n, seed = design.get("method", "lhs"), design.get("n"), design.get("seed", 0)
    if method not in METHODS:
        raise DesignError(f"{where}: method = {method!r}: use one of {', '.join(METHODS)}")
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise DesignError(f"{where}: n = {n!r}: give the number of points, an integer >= 1")
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise DesignError(f"{where}: seed = {seed!r}: give an integer >= 0")
    factors = design.get("factors")
    if not isinstance(factors, Mapping) or not factors:
        raise DesignError(f"{where}: factors must be a table of name = {{set = {{KEY = [low, high]}}}} (or choice, "
                          "share, jump)")
    for name, f in factors.items():
        w = f"{where}.factors.{name}"
        if not isinstance(f, Mapping):
            raise DesignError(f"{w}: must be a table with set, choice or jump")
        for k in f:
            if k not in FACTOR_KEYS:
                raise DesignError(f"{w}: unknown field '{k}'; allowed: {', '.join(FACTOR_KEYS)}")
        kinds = [k for k in ("set", "choice", "jump") if k in f]
        if len(kinds) != 1:
            raise DesignError(f"{w}: give exactly one of set, choice, jump")
        if "share" in f and not (_num(f["share"]) and 0 < f["share"] <= 1):
            raise DesignError(f"{w}: share = {f['share']!r}: give a fraction in (0, 1]")
        if "set" in f:
            if not isinstance(f["set"], Mapping) or not f["set"]:
                raise DesignError(f"{w}: set must be a table KEY = [value at 0, value at 1]")
            for key, span in f["set"].items():
                if not (isinstance(span, list) and len(span) == 2 and all(_num(x) for x in span)):
                    raise DesignError(f"{w}: set.{key} = {span!r}: give [value at 0, value at 1]")
                check_key(key, float(span[0]))
        elif "choice" in f:
            lists = f["choice"]
            if not isinstance(lists, Mapping) or not lists or not all(isinstance(v, list) and v for v in lists.values()):
                raise DesignError(f"{w}: choice must be a table KEY = [value, ...] (non-empty lists)")
            if len({len(v) for v in lists.values()}) != 1:
                raise DesignError(f"{w}: choice lists must have the same length (one index picks from all)")
            for key, vals in lists.items():
                check_key(key, vals[0])
        else:
            j = f["jump"]
            if not isinstance(j, Mapping) or set(j) - set(JUMP_KEYS) or "to" not in j:
                raise DesignError(f"{w}: jump must be a table {{share = 0.3, to = [\"dry\", \"icy\"], at = [0.1, 0.7]}}")
            share, at = j.get("share", 1.0), j.get("at", [0.1, 0.7])
            if not (_num(share) and 0 < share <= 1):
                raise DesignError(f"{w}: jump.share = {share!r}: give a fraction in (0, 1]")
            if not (isinstance(at, list) and len(at) == 2 and all(_num(x) for x in at) and 0 <= at[0] <= at[1] < 1):
                raise DesignError(f"{w}: jump.at = {at!r}: give [low, high], fractions of the braked roll in [0, 1)")
            if not isinstance(j["to"], list) or len(j["to"]) < 2:
                raise DesignError(f"{w}: jump.to = {j['to']!r}: give two or more runway presets")
            check_key("runway", j["to"][0])
    return {"method": method, "n": n, "seed": seed, "factors": dict(factors)}


def _num(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def points(design: Mapping) -> list[list[tuple[str, Mapping, list[float]]]]:
    """Per point, each factor's (name, table, coordinates)."""
    factors = list(design["factors"].items())
    d = sum(_dims(f) for _, f in factors)
    out = []
    for u in unit_points(design["method"], design["n"], d, design["seed"]):
        k, row = 0, []
        for name, f in factors:
            row.append((name, f, u[k:k + _dims(f)]))
            k += _dims(f)
        out.append(row)
    return out


def apply(row, values: dict, set_path: Callable[[dict, str, Any], None],
          braked_roll: Callable[[dict], tuple[float, float]]) -> dict:
    """Set a point's fields in `values` (a scenario's, mutated); returns the design record {parameter: value}.
    `braked_roll(values)` gives (start, end) m of the scenario's ideal braked roll (jumps are placed in it)."""
    record: dict[str, Any] = {}
    jumps = []
    for name, f, u in row:
        x = u[0]
        if "jump" in f:
            jumps.append((name, f["jump"], u))
            continue
        share = f.get("share", 1.0)
        if x >= share:
            continue                                   # outside the factor's share: the fields keep their value
        x /= share
        if "set" in f:
            for key, (v0, v1) in f["set"].items():
                v = _round(v0 + (v1 - v0) * x)
                set_path(values, key, v)
                record[key] = v
        else:
            lists = f["choice"]
            i = min(int(x * len(next(iter(lists.values())))), len(next(iter(lists.values()))) - 1)
            for key, vals in lists.items():
                set_path(values, key, vals[i])
                record[key] = vals[i]
    for name, j, (x, y) in jumps:
        share = j.get("share", 1.0)
        first = values["runway"] if isinstance(values["runway"], str) else values["runway"][0][1]
        first = first.split(",")[0].split(":")[-1].strip()
        if x >= share:
            record[f"{name}.to"] = "none"
            record[f"{name}.at_m"] = None
            continue
        others = [p for p in j["to"] if p != first]
        target = others[min(int(x / share * len(others)), len(others) - 1)]
        lo, hi = j.get("at", [0.1, 0.7])
        start, end = braked_roll(values)
        at_m = round(start + (lo + (hi - lo) * y) * (end - start), 1)
        values["runway"] = f"{first},{at_m:g}:{target}"
        record[f"{name}.to"] = target
        record[f"{name}.at_m"] = at_m
    return record
