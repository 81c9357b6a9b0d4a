"""Scenario and campaign files (TOML): format, validation on load, sweeps. Format: docs/campaigns.md.

Every error is a :class:`CampaignError` (a UserError: one line, exit 2) naming the file, the field and
what is allowed, raised before anything runs.
"""
from __future__ import annotations

import copy
import difflib
import functools
import hashlib
import itertools
import json
import math
import random
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from tools.campaign import criteria as crit
from tools.errors import UserError
from tools.tomlio import load_toml
from tools.scenario import ABS_VARIANTS, EMA_VARIANTS, RECORDS, SIGNALS

MODES = ("run", "ema-bench")
TIME_MODES = ("lockstep", "realtime")
DISTRIBUTIONS = {"uniform": ("low", "high"), "normal": ("mean", "std"), "choice": ("values",)}
BUS_KEYS = ("interface", "channel", "actuator_channel", "bitrate", "kwargs")


class CampaignError(UserError):
    """A campaign or scenario file the user must fix (names the file, the field and what is allowed)."""


# field -> (types, description); the scenario table of a campaign file
NUM = (int, float)
FIELDS: dict[str, tuple[tuple, str]] = {
    "id": ((str,), "a unique scenario name"),
    "description": ((str,), "free text"),
    "mode": ((str,), f"one of {', '.join(MODES)}"),
    "runway": ((str, list), "a preset (plant_sim.PRESETS), 'dry,400:icy', or [[0, \"dry\"], [400, \"icy\"]]"),
    "speed": (NUM, "initial speed in (0, 200] m/s"),
    "duration": (NUM, "simulated seconds in (0, 3600]; leave out to run until standstill"),
    "max_duration": (NUM, "cap of a run until standstill, s"),
    "abs": ((str,), f"ABS controller, one of {', '.join(ABS_VARIANTS)}"),
    "ema": ((str,), f"EMA controller, one of {', '.join(EMA_VARIANTS)}"),
    "pilot_kg": (NUM, "pilot brake demand, kg (constant), >= 0"),
    "pilot_profile": ((list,), "pilot brake demand over time, [[t_s, kg], ...] (piecewise linear; "
                               "overrides pilot_kg)"),
    "signal": ((str,), f"EMA bench signal generator, one of {', '.join(SIGNALS)}"),
    "freq": (NUM, "signal frequency, Hz > 0"),
    "low": (NUM, "signal low value, kg >= 0"),
    "high": (NUM, "signal high value, kg > low"),
    "time_mode": ((str,), f"one of {', '.join(TIME_MODES)}"),
    "mil": ((bool,), "true: all nodes in one process (model in the loop); false: separate processes"),
    "record": ((str,), "\"full\": bus.log, signals.csv, plant.csv, bus load; \"light\": the metrics (from every tick) "
                       "and plant.csv every 10 ms (lockstep frames are reproducible: re-run with record = \"full\")"),
    "bus": ((str, dict), "\"private\" (an isolated default bus per scenario) or a table "
                         "{interface, channel, actuator_channel, bitrate, kwargs}"),
    "tick_timeout": (NUM, "lockstep: seconds to wait for replies before a missed deadline, > 0"),
    "plant": ((dict,), "plant parameter overrides (plant_sim keys, e.g. m = 700)"),
    "abs_calibration": ((dict,), "overrides of calibration/abs.toml (nested tables)"),
    "abs_calibration_file": ((str,), "the ABS calibration file the overrides apply to: absolute, or a shipped one "
                                     "by its path in the repository (default calibration/abs.toml; "
                                     "calibration/abs-paper.toml: the paper's laws)"),
    "ema_calibration": ((dict,), "overrides of calibration/ema.toml (nested tables); base = \"paper\" starts "
                                 "from calibration/ema-paper.toml (the paper's gains) instead"),
    "criteria": ((list,), "a list of expressions over metrics, e.g. [\"max_slip_above_10ms < lambda_max\"]"),
    "seed": ((int,), "an integer seed (Monte-Carlo dispersions; the plant's noise when the runtime takes it)"),
    "seeds": ((list,), "a list of integer seeds: the scenario once per seed"),
    "calibrate": ((list,), "calibration steps over XCP while the run goes: [[scenario.calibrate]] tables with "
                           "at (simulated s), ecu (\"abs\" or \"ema\") and set (characteristics, e.g. "
                           "{ \"blf.k1\" = 45.0 }); docs/xcp.md"),
    "faults": ((list,), "a list of fault tables (tools/faults.py, docs/failsafe.md), e.g. "
                        "[{ type = \"drop\", message = \"WHEEL_SPEED\", start = 1.0, end = 1.3 }]"),
    "design": ((dict,), "the parameters a design sweep gave this scenario (set by [sweep.design]; the report's "
                        "sensitivity plots)"),
    "diag": ((list,), "a scripted tester's UDS requests, [[scenario.diag]] tables with at (s), ecu (abs, ema, all), "
                      "request (hex) and expect (hex prefix, \"..\" any byte, or \"none\") (docs/diagnostics.md)"),
    "fault_memory": ((dict,), "the DTCs each ECU's fault memory must hold at the end, exactly, e.g. "
                              "{ abs = [\"U1140-87\"], ema = [] } (docs/diagnostics.md)"),
    "nvm_from": ((str,), "a run folder whose nvm-abs.json / nvm-ema.json the ECUs start from (relative to the "
                         "campaign file)"),
}
DEFAULTS: dict[str, Any] = {
    "mode": "run", "runway": "dry", "speed": 72.0, "duration": None, "max_duration": 120.0, "abs": "blf",
    "ema": "pftsmc-fuzzy", "pilot_kg": 150.0, "signal": "sine", "freq": 2.0, "low": 70.0, "high": 150.0,
    "time_mode": "lockstep", "mil": False, "record": "full", "bus": "private", "tick_timeout": 2.0, "plant": {},
    "abs_calibration": {}, "abs_calibration_file": None, "ema_calibration": {}, "criteria": [], "seed": 0,
    "description": "",
    "faults": [], "pilot_profile": None, "calibrate": [], "diag": [], "fault_memory": None, "nvm_from": None,
    "design": {},
}
CAMPAIGN_KEYS = {"name": (str,), "description": (str,), "workers": (int,)}
TOP_KEYS = ("campaign", "defaults", "scenario", "sweep")
SWEEP_KEYS = ("id", "grid", "monte_carlo", "design")
MC_KEYS = ("n", "seed", "dispersions")


@dataclass
class Scenario:
    id: str
    values: dict                     # every field of FIELDS (defaults filled), validated
    source: str = ""                 # "file: scenario[2]" for messages

    @property
    def slug(self) -> str:
        return slug(self.id)

    def to_dict(self) -> dict:
        return {"id": self.id, "values": self.values, "source": self.source}

    @classmethod
    def from_dict(cls, d: Mapping) -> "Scenario":
        return cls(d["id"], dict(d["values"]), d.get("source", ""))


@dataclass
class Campaign:
    name: str
    scenarios: list[Scenario]
    path: str = "<memory>"
    description: str = ""
    workers: int | None = None
    root: str = "."                  # folder relative paths in the file are resolved against
    meta: dict = field(default_factory=dict)


def slug(text: str) -> str:
    """A stable folder name for a scenario id: readable prefix + 8 hex of its SHA-1 (no collisions)."""
    base = re.sub(r"[^a-z0-9._=+-]+", "-", text.lower()).strip("-.") or "scenario"
    return f"{base[:60]}-{hashlib.sha1(text.encode()).hexdigest()[:8]}"


# ----------------------------------------------------------------------------- loading
def load_campaign(path: str | Path, note=None) -> Campaign:
    """The campaign file at `path`; a relative path that names a shipped campaign ("campaigns/smoke.toml") and
    is not there is the shipped one, said through `note(text)`."""
    from tools.datafiles import listing, shipped

    p = Path(path)
    if not p.exists() and shipped(p) is not None:
        p = shipped(p)
        if note is not None:
            note(f"{path} is not in this folder: using the shipped campaign {p}")
    if not p.exists():
        raise CampaignError(f"campaign file {p} does not exist: give the path of a .toml campaign file (shipped: "
                            f"{listing('campaigns')})")
    try:
        data = load_toml(p, f"campaign file {p}")
    except UserError as exc:
        raise CampaignError(str(exc)) from None
    return parse_campaign(data, str(p), root=str(p.parent))


def _suggest(key: str, allowed) -> str:
    close = difflib.get_close_matches(key, list(allowed), n=1, cutoff=0.6)
    hint = f"did you mean '{close[0]}'? " if close else ""
    return f"{hint}allowed: {', '.join(sorted(allowed))}"


def _check_keys(d: Mapping, allowed, where: str) -> None:
    for k in d:
        if k not in allowed:
            raise CampaignError(f"{where}: unknown field '{k}'; {_suggest(k, allowed)}")


def parse_campaign(data: Mapping, path: str = "<memory>", root: str = ".") -> Campaign:
    """Validate a parsed campaign (or single-scenario) file and expand its sweeps into scenarios."""
    if not isinstance(data, Mapping):
        raise CampaignError(f"{path}: a campaign file is a TOML table")
    if not data:
        raise CampaignError(f"{path} is empty: add [[scenario]] tables (id = ..., runway = ...) or a [[sweep]] "
                            "(docs/campaigns.md)")
    if not any(k in data for k in TOP_KEYS):
        # a single scenario file: the scenario's fields at top level
        data = {"scenario": [dict(data, id=data.get("id", Path(path).stem))]}
    _check_keys(data, TOP_KEYS, path)
    head = data.get("campaign", {})
    if not isinstance(head, Mapping):
        raise CampaignError(f"{path}: [campaign] must be a table with {', '.join(CAMPAIGN_KEYS)}")
    _check_keys(head, CAMPAIGN_KEYS, f"{path}: [campaign]")
    for k, types in CAMPAIGN_KEYS.items():
        if k in head and (not isinstance(head[k], types) or isinstance(head[k], bool)):
            raise CampaignError(f"{path}: [campaign] {k} = {head[k]!r} has the wrong type; "
                                f"give a {types[0].__name__}")
    if "workers" in head and head["workers"] < 1:
        raise CampaignError(f"{path}: [campaign] workers = {head['workers']}: give 1 or more")
    defaults = data.get("defaults", {})
    if not isinstance(defaults, Mapping):
        raise CampaignError(f"{path}: [defaults] must be a table of scenario fields")
    _check_fields(defaults, f"{path}: [defaults]", partial=True, root=root)
    base = {**copy.deepcopy(DEFAULTS), **copy.deepcopy(dict(defaults))}
    scenarios: list[Scenario] = []
    tables = data.get("scenario", [])
    if not isinstance(tables, list):
        raise CampaignError(f"{path}: scenarios are an array of tables: write [[scenario]] (two brackets)")
    for i, table in enumerate(tables):
        where = f"{path}: scenario[{i}]" + (f" '{table.get('id')}'" if isinstance(table, Mapping) and "id" in table else "")
        if not isinstance(table, Mapping):
            raise CampaignError(f"{where}: must be a table of fields")
        if "id" not in table:
            raise CampaignError(f"{where}: field 'id' is missing; give each scenario a unique id = \"...\"")
        values = _merge(copy.deepcopy(base), table)
        scenarios.extend(_with_seeds(Scenario(str(table["id"]), values, where), root))
    sweeps = data.get("sweep", [])
    if not isinstance(sweeps, list):
        raise CampaignError(f"{path}: sweeps are an array of tables: write [[sweep]] (two brackets)")
    for i, table in enumerate(sweeps):
        where = f"{path}: sweep[{i}]" + (f" '{table.get('id')}'" if isinstance(table, Mapping) and "id" in table else "")
        if not isinstance(table, Mapping):
            raise CampaignError(f"{where}: must be a table")
        scenarios.extend(_expand_sweep(table, base, where, root))
    if not scenarios:
        raise CampaignError(f"{path}: no scenarios; add [[scenario]] tables (id = ..., runway = ...) or a [[sweep]]")
    seen: dict[str, str] = {}
    for sc in scenarios:
        if sc.id in seen:
            raise CampaignError(f"{sc.source}: id '{sc.id}' is used twice (also {seen[sc.id]}); give each scenario its own id")
        seen[sc.id] = sc.source
    for sc in scenarios:
        _check_fields(sc.values, sc.source, partial=False, root=root)
        if sc.values.get("nvm_from"):
            sc.values["nvm_from"] = str((Path(root) / sc.values["nvm_from"]).resolve())
    return Campaign(name=head.get("name", Path(path).stem), scenarios=scenarios, path=path,
                    description=head.get("description", ""), workers=head.get("workers"), root=root)


def _merge(base: dict, over: Mapping) -> dict:
    for k, v in over.items():
        if k in ("plant", "abs_calibration", "ema_calibration") and isinstance(v, Mapping) \
                and isinstance(base.get(k), dict):
            base[k] = _deep_merge(base[k], v)
        else:
            base[k] = copy.deepcopy(v)
    return base


def _deep_merge(base: dict, over: Mapping) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _with_seeds(sc: Scenario, root: str) -> list[Scenario]:
    seeds = sc.values.pop("seeds", None)
    if seeds is None:
        return [sc]
    if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds):
        raise CampaignError(f"{sc.source}: seeds = {seeds!r}: give a non-empty list of integers, e.g. [0, 1, 2]")
    return [Scenario(f"{sc.id}/seed={s}", {**copy.deepcopy(sc.values), "seed": s}, sc.source) for s in seeds]


# ----------------------------------------------------------------------------- sweeps
def _set_path(values: dict, key: str, value: Any, where: str) -> None:
    parts = key.split(".")
    if parts[0] not in FIELDS or parts[0] in ("id", "seeds", "criteria"):
        raise CampaignError(f"{where}: cannot sweep '{key}': its first part must be a scenario field; "
                            f"{_suggest(parts[0], [f for f in FIELDS if f not in ('id', 'seeds', 'criteria')])}")
    if len(parts) > 1 and parts[0] not in ("plant", "abs_calibration", "ema_calibration", "bus"):
        raise CampaignError(f"{where}: cannot sweep '{key}': only plant.*, abs_calibration.*, "
                            "ema_calibration.* take dotted keys")
    node = values
    for part in parts[:-1]:
        if not isinstance(node.get(part), dict):
            node[part] = {}
        node = node[part]
    node[parts[-1]] = value


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, list):
        return "+".join(_fmt(x) for x in v)
    return str(v)


def _expand_sweep(table: Mapping, base: dict, where: str, root: str) -> list[Scenario]:
    fields = {k: v for k, v in table.items() if k not in SWEEP_KEYS}
    _check_keys(fields, set(FIELDS) - {"id", "design"}, where + " (fields besides id, grid, monte_carlo, design)")
    if "id" not in table or not isinstance(table["id"], str):
        raise CampaignError(f"{where}: field 'id' is missing; give the sweep an id = \"...\" (scenario ids are ID/...)")
    sid = table["id"]
    start = _merge(copy.deepcopy(base), fields)
    grid = table.get("grid", {})
    mc = table.get("monte_carlo")
    design = table.get("design")
    if not isinstance(grid, Mapping):
        raise CampaignError(f"{where}: grid must be a table of field = [values], e.g. grid = {{ speed = [60, 72] }}")
    if not grid and mc is None and design is None:
        raise CampaignError(f"{where}: a sweep needs a grid table, a monte_carlo table, a design table, or a grid "
                            "with one of the other two")
    if mc is not None and design is not None:
        raise CampaignError(f"{where}: give either monte_carlo or design, not both")
    axes = []
    for key, vals in grid.items():
        if not isinstance(vals, list) or not vals:
            raise CampaignError(f"{where}: grid.{key} = {vals!r}: give a non-empty list of values, e.g. [1, 2]")
        _set_path(copy.deepcopy(start), key, vals[0], f"{where}: grid")
        axes.append((key, vals))
    points = [dict(zip([a[0] for a in axes], combo)) for combo in itertools.product(*[a[1] for a in axes])] or [{}]
    draws: list[dict] = [{}]
    if mc is not None:
        draws = _mc_draws(mc, start, f"{where}: monte_carlo")
    design_rows = _design_rows(design, start, f"{where}: design") if design is not None else None
    out = []
    for point in points:
        for j, draw in enumerate(draws if design_rows is None else design_rows):
            values = copy.deepcopy(start)
            for key, v in point.items():
                _set_path(values, key, v, where)
            name = ",".join(f"{k}={_fmt(v)}" for k, v in point.items())
            if mc is not None:
                for key, v in draw.items():
                    _set_path(values, key, v, where)
                name = f"{name},mc={j:03d}" if name else f"mc={j:03d}"
                values["seed"] = draw.get("seed", values.get("seed", 0))
            elif design_rows is not None:
                from tools.campaign.design import apply

                values["design"] = apply(draw, values, lambda v, k, x: _set_path(v, k, x, where), _braked_roll)
                values["seed"] = design.get("seed", 0) * 100003 + j
                name = f"{name},{j:03d}" if name else f"{j:03d}"
            out.extend(_with_seeds(Scenario(f"{sid}/{name}", values, f"{where} point '{sid}/{name}'"), root))
    return out


def _design_rows(design: Any, start: dict, where: str) -> list:
    """The points of a [sweep.design] table (tools/campaign/design.py), validated first."""
    from tools.campaign import design as dz

    try:
        checked = dz.check(design, where, lambda key, value: _set_path(copy.deepcopy(start), key, value, where))
        return dz.points(checked)
    except dz.DesignError as exc:
        raise CampaignError(str(exc)) from None


def _braked_roll(values: Mapping) -> tuple[float, float]:
    """(start, end) m of the ideal braked roll of a scenario: after the airborne coast (an initial speed above the
    lift-off speed) to the ideal stop, on its first runway segment with its plant (plant_sim.ideal)."""
    import dataclasses

    from plant_sim.config import ConfigError, load_config
    from plant_sim.ideal import ideal_stop

    first = runway_spec(values["runway"]).split(",")[0]
    try:
        cfg = load_config(runway=first, overrides=values.get("plant") or {})
    except ConfigError as exc:
        raise CampaignError(f"design: plant overrides {values.get('plant')}: {exc}") from None
    speed = float(values["speed"])
    _t, end = ideal_stop(cfg, speed)
    lift = cfg.liftoff_speed
    start = ideal_stop(dataclasses.replace(cfg, v_stop=lift), speed)[1] if speed > lift else 0.0
    if not math.isfinite(end):
        raise CampaignError(f"design: the scenario with {values.get('plant')} from {speed:g} m/s never stops")
    return start, end


def _mc_draws(mc: Any, start: dict, where: str) -> list[dict]:
    if not isinstance(mc, Mapping):
        raise CampaignError(f"{where}: must be a table {{n = 8, seed = 1, dispersions = {{...}}}}")
    _check_keys(mc, MC_KEYS, where)
    n, seed = mc.get("n"), mc.get("seed", 0)
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise CampaignError(f"{where}: n = {n!r}: give the number of draws, an integer >= 1")
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise CampaignError(f"{where}: seed = {seed!r}: give an integer")
    disp = mc.get("dispersions", {})
    if not isinstance(disp, Mapping) or not disp:
        raise CampaignError(f"{where}: dispersions must be a table of field = {{dist = \"normal\", mean = .., std = ..}}")
    checked = {}
    for key, d in disp.items():
        w = f"{where}.dispersions.{key}"
        if not isinstance(d, Mapping) or d.get("dist") not in DISTRIBUTIONS:
            raise CampaignError(f"{w}: give a table with dist = one of {', '.join(DISTRIBUTIONS)} "
                                "and its parameters (uniform: low, high; normal: mean, std; choice: values)")
        params = DISTRIBUTIONS[d["dist"]]
        _check_keys(d, ("dist",) + params, w)
        for prm in params:
            if prm not in d:
                raise CampaignError(f"{w}: {d['dist']} needs '{prm}' ({', '.join(params)})")
        if d["dist"] == "choice":
            if not isinstance(d["values"], list) or not d["values"]:
                raise CampaignError(f"{w}: values must be a non-empty list")
        else:
            for prm in params:
                if not isinstance(d[prm], NUM) or isinstance(d[prm], bool):
                    raise CampaignError(f"{w}: {prm} = {d[prm]!r} must be a number")
            if d["dist"] == "uniform" and not d["low"] <= d["high"]:
                raise CampaignError(f"{w}: low must be <= high")
            if d["dist"] == "normal" and d["std"] < 0:
                raise CampaignError(f"{w}: std must be >= 0")
        _set_path(copy.deepcopy(start), key, 0.0, where)
        checked[key] = d
    rng = random.Random(seed)
    draws = []
    for j in range(n):
        draw: dict = {}
        for key in sorted(checked):
            d = checked[key]
            if d["dist"] == "uniform":
                draw[key] = rng.uniform(d["low"], d["high"])
            elif d["dist"] == "normal":
                draw[key] = rng.gauss(d["mean"], d["std"])
            else:
                draw[key] = rng.choice(d["values"])
        draw["seed"] = seed * 100003 + j
        draws.append(draw)
    return draws


# ----------------------------------------------------------------------------- field checks
def runway_spec(value: Any) -> str:
    """The runway of a scenario as the runtime's spec string ('dry' or 'dry,400:icy')."""
    if isinstance(value, str):
        return value
    return ",".join(name if i == 0 else f"{x:g}:{name}" for i, (x, name) in enumerate(value))


def _type_error(where: str, key: str, value: Any) -> CampaignError:
    types, desc = FIELDS[key]
    names = " or ".join("number" if t in NUM else {"str": "string", "dict": "table", "list": "list",
                                                    "bool": "true/false"}.get(t.__name__, t.__name__)
                        for t in dict.fromkeys(int if t in NUM else t for t in types))
    return CampaignError(f"{where}: field '{key}' = {value!r} has the wrong type: give a {names} ({desc})")


def _check_fields(values: Mapping, where: str, partial: bool, root: str) -> None:
    from tools.campaign.metrics import names as metric_names

    _check_keys(values, FIELDS, where)
    for key, value in values.items():
        types, desc = FIELDS[key]
        if value is None and key in ("duration", "pilot_profile", "abs_calibration_file", "fault_memory", "nvm_from"):
            continue
        if isinstance(value, bool) and bool not in types:
            raise _type_error(where, key, value)
        if not isinstance(value, types):
            raise _type_error(where, key, value)
        if isinstance(value, float) and not math.isfinite(value):
            raise CampaignError(f"{where}: field '{key}' = {value}: give a finite number ({desc})")

    def bad(key: str, why: str) -> CampaignError:
        return CampaignError(f"{where}: field '{key}' = {values[key]!r} {why}")

    choices = {"mode": MODES, "abs": ABS_VARIANTS, "ema": EMA_VARIANTS, "signal": SIGNALS, "time_mode": TIME_MODES,
               "record": RECORDS}
    for key, allowed in choices.items():
        if key in values and values[key] not in allowed:
            close = difflib.get_close_matches(str(values[key]), allowed, n=1)
            raise bad(key, f"is not allowed; {'did you mean ' + repr(close[0]) + '? ' if close else ''}"
                           f"use one of {', '.join(allowed)}")
    from tools.scenario import LIMITS, check_run_fields, limit_error

    by_field = {lim.field: name for name, lim in LIMITS.items()}
    for key, name in by_field.items():
        if values.get(key) is not None:
            error = limit_error(name, values[key], style="campaign")
            if error:
                raise CampaignError(f"{where}: {error}")
    if not partial:
        run_values = {name: values.get(key) for key, name in by_field.items()}
        run_values.update(mode=values.get("mode"), seed=values.get("seed"))
        try:
            check_run_fields(run_values, style="campaign")
        except UserError as exc:
            raise CampaignError(f"{where}: {exc}") from None
    if values.get("pilot_profile") is not None:
        pts = values["pilot_profile"]
        ok = pts and all(isinstance(p, list) and len(p) == 2 and all(isinstance(x, NUM) and not isinstance(x, bool)
                                                                      for x in p) for p in pts)
        if not ok or any(not 0 <= p[1] <= 4000 for p in pts) or any(b[0] < a[0] for a, b in zip(pts, pts[1:])):
            raise bad("pilot_profile", "is not allowed: give [[t_s, kg], ...] with times not decreasing and "
                                       "demands in [0, 4000] kg, e.g. [[0, 0], [1.0, 150]]")
    if "runway" in values:
        _check_runway(values["runway"], where)
    if "bus" in values:
        bus = values["bus"]
        if isinstance(bus, str) and bus != "private":
            raise bad("bus", "is not allowed: write \"private\" or a table {interface = \"socketcan\", channel = \"vcan0\"}")
        if isinstance(bus, dict):
            _check_keys(bus, BUS_KEYS, f"{where}: bus")
            if "interface" not in bus:
                raise CampaignError(f"{where}: bus table needs interface = \"...\" (e.g. socketcan)")
    for key in ("seeds",):
        if key in values:
            v = values[key]
            if not v or not all(isinstance(s, int) and not isinstance(s, bool) for s in v):
                raise bad(key, "must be a non-empty list of integers")
    if "faults" in values:
        _check_faults(values["faults"], where)
    if values.get("diag") or values.get("fault_memory") or values.get("nvm_from"):
        _check_diag(values, where, root)
    if "criteria" in values:
        known = metric_names()
        for i, expr in enumerate(values["criteria"]):
            try:
                used = crit.names(expr)
            except crit.CriterionError as exc:
                raise CampaignError(f"{where}: criteria[{i}]: {exc}") from None
            for name in sorted(used - known):
                raise CampaignError(f"{where}: criteria[{i}] {expr!r}: unknown name '{name}'; "
                                    f"{_suggest(name, known)}")
    if partial:
        if "plant" in values:
            _check_plant(values["plant"], values.get("runway", "dry"), where)
        return
    v = values
    node_faults = sorted({f.get("type") for f in v["faults"] if isinstance(f, Mapping) and f.get("type") in
                          ("kill", "stop", "restart")})
    if node_faults and v["mil"]:
        raise CampaignError(f"{where}: field 'faults': faults of type {', '.join(node_faults)} need the nodes as "
                            "separate processes: set mil = false")
    _check_plant(v["plant"], v["runway"], where)
    _check_calibrations(v, where)
    _check_calibrate(v, where)


def _check_faults(faults: list, where: str) -> None:
    from tools.faults import parse_faults

    try:
        parse_faults(faults, f"{where}: field 'faults'")
    except CampaignError:
        raise
    except UserError as exc:
        raise CampaignError(str(exc)) from None


def _check_diag(values: Mapping, where: str, root: str) -> None:
    """The scripted tester's steps, the expected fault memory and the NVM seed (tools/diag)."""
    from tools.diag.checks import check_fault_memory
    from tools.diag.nvm import load_folder
    from tools.diag.tester import parse_steps

    try:
        if values.get("diag"):
            parse_steps(values["diag"], f"{where}: field 'diag'")
        if values.get("fault_memory") is not None:
            check_fault_memory(values["fault_memory"], f"{where}: field 'fault_memory'")
        if values.get("nvm_from"):
            load_folder(Path(root) / values["nvm_from"])
    except CampaignError:
        raise
    except UserError as exc:
        raise CampaignError(f"{where}: {exc}" if not str(exc).startswith(where) else str(exc)) from None


def _check_runway(value: Any, where: str) -> None:
    from plant_sim import PRESETS
    from plant_sim.config import ConfigError, make_runway

    names = []
    if isinstance(value, str):
        names = [part.split(":", 1)[-1].strip() for part in value.split(",")]
    elif isinstance(value, list):
        for seg in value:
            if not (isinstance(seg, list) and len(seg) == 2 and isinstance(seg[0], NUM) and isinstance(seg[1], str)):
                raise CampaignError(f"{where}: field 'runway' segments must be [start m, preset] pairs, "
                                    f"e.g. [[0, \"dry\"], [400, \"icy\"]]; got {seg!r}")
            names.append(seg[1])
    for name in names:
        if name not in PRESETS:
            raise CampaignError(f"{where}: field 'runway': unknown runway '{name}'; "
                                f"{_suggest(name, PRESETS).replace('allowed', 'presets')}")
    try:
        make_runway(runway_spec(value))
    except ConfigError as exc:
        raise CampaignError(f"{where}: field 'runway': {exc}") from None


def _check_plant(overrides: Mapping, runway: Any, where: str) -> None:
    if not overrides:
        return
    from plant_sim.config import ConfigError, load_config

    try:
        load_config(runway=runway_spec(runway), overrides=overrides)
    except ConfigError as exc:
        raise CampaignError(f"{where}: field 'plant': {exc}") from None


def _check_calibrations(values: Mapping, where: str) -> None:
    """Build the controllers from the merged calibrations, so that a bad override is refused now."""
    try:
        from firmware.abs import make_abs
        from firmware.calibration import CalibrationError
        from firmware.ema import make_ema
    except ImportError:  # firmware not in this checkout stage: the nodes check at start
        return
    try:
        for make, cal in ((make_abs, abs_calibration(values)) if values["mode"] == "run" else (None, None),
                          (make_ema, ema_calibration(values))):
            key = json.dumps(cal, sort_keys=True, default=str) if make is not None else None
            if key is not None and key not in _CHECKED:         # 500 design points share one or two calibrations
                make(cal)
                _CHECKED.add(key)
    except CalibrationError as exc:
        raise CampaignError(f"{where}: calibration: {exc}") from None
    except CampaignError as exc:
        raise CampaignError(f"{where}: {exc}") from None


def _check_calibrate(values: Mapping, where: str) -> None:
    """Calibration steps: each at a time of the run, for an ECU of it, setting writable characteristics of that ECU
    to values its validation takes (each step on top of the ones before)."""
    from firmware.calibration import CalibrationError
    from firmware.ecu.symbols import symbol_table
    from tools.nodes.xcp_master import flat
    from tools.nodes.xcp_slave import firmware_make, with_key, within

    steps = values.get("calibrate") or []
    ecus = ("abs", "ema") if values["mode"] == "run" else ("ema",)
    cals = {"abs": abs_calibration(values) if values["mode"] == "run" else None, "ema": ema_calibration(values)}
    tables: dict = {}
    for i, step in enumerate(steps):
        at = f"{where}: calibrate[{i}]"
        if not isinstance(step, Mapping):
            raise CampaignError(f"{at}: give a table {{ at = 12.0, ecu = \"abs\", set = {{ \"blf.k1\" = 45.0 }} }}")
        _check_keys(step, ("at", "ecu", "set"), at)
        t, ecu, changes = step.get("at"), step.get("ecu"), step.get("set")
        if not isinstance(t, NUM) or isinstance(t, bool) or not math.isfinite(t) or t < 0 \
                or (values["duration"] is not None and t >= values["duration"]):
            raise CampaignError(f"{at}: at = {t!r}: give the simulated time in s, >= 0"
                                + (f" and below the duration {values['duration']:g} s" if values["duration"] else ""))
        if ecu not in ecus:
            raise CampaignError(f"{at}: ecu = {ecu!r}: use one of {', '.join(map(repr, ecus))}")
        if not isinstance(changes, Mapping) or not changes:
            raise CampaignError(f"{at}: set: give a table of characteristics, e.g. {{ \"blf.k1\" = 45.0 }}")
        table = tables.get(ecu) or tables.setdefault(ecu, symbol_table(ecu, cals[ecu], firmware_make(ecu)))
        for name, value in flat(dict(changes)).items():
            c = table.calibration.get(name)
            if c is None:
                raise CampaignError(f"{at}: set: {ecu.upper()} has no characteristic '{name}'; "
                                    f"{_suggest(name, table.calibration)}")
            if c.read_only:
                raise CampaignError(f"{at}: set: {name} is fixed while the node runs (read-only)")
            if isinstance(value, bool) != (c.kind == "flag") or not isinstance(value, NUM) \
                    or (c.kind == "integer" and not isinstance(value, int)):
                kind = {"flag": "true or false", "integer": "an integer", "num": "a number"}[c.kind]
                raise CampaignError(f"{at}: set: {name} = {value!r}: give {kind}")
            if not within(c, float(value) if c.kind == "num" else value):
                raise CampaignError(f"{at}: set: {name} = {value!r} is outside its limits [{c.lo:g}, {c.hi:g}]")
            cals[ecu] = with_key(cals[ecu], name, value)
        try:
            firmware_make(ecu)(cals[ecu])
        except CalibrationError as exc:
            raise CampaignError(f"{at}: set: {exc}") from None


_CHECKED: set[str] = set()          # calibrations built once already (in this process)


# ----------------------------------------------------------------------------- calibrations of a scenario
def _base_calibration(node: str, file: str | None = None) -> dict:
    from tools.datafiles import data_file, listing, shipped

    if file is not None:
        path = Path(file) if Path(file).is_absolute() else shipped(file)
        if path is None or not path.is_file():
            raise CampaignError(f"field 'abs_calibration_file' = {file!r}: no such file (an absolute path, or a shipped "
                                f"calibration by its path in the repository: {listing('calibration')})")
        try:
            return load_toml(path, f"field 'abs_calibration_file' = {file!r}")
        except UserError as exc:
            raise CampaignError(str(exc)) from None
    path = data_file(f"calibration/{node}.toml")
    return copy.deepcopy(_parsed(str(path))) if path.exists() else {}


@functools.lru_cache(maxsize=8)
def _parsed(path: str) -> dict:
    """A calibration file as parsed once per process (callers get a deep copy)."""
    return load_toml(Path(path))


def abs_calibration(values: Mapping) -> dict:
    """calibration/abs.toml (or abs_calibration_file) with the scenario's controller, runway and overrides (a runway of
    several surfaces: "auto" unless the overrides name one). A preset the calibration has no table for gets one from the
    plant's curve: lambda_ref = its peak, lambda_max = 1.25 lambda_ref
    (the paper's ratios are 0.2/0.161 = 1.24 dry and 0.07/0.054 = 1.30 icy)."""
    from plant_sim.config import make_runway

    cal = _base_calibration("abs", values.get("abs_calibration_file"))
    segments = make_runway(runway_spec(values["runway"])).segments
    first = segments[0]
    cal["variant"] = values["abs"]
    cal["runway"] = first.preset if len(segments) == 1 else "auto"      # several surfaces: as abs-hil run (build.abs_runway)
    cal.setdefault("runways", {})
    cal = _deep_merge(cal, values.get("abs_calibration", {}))
    if cal.get("runway") == first.preset and first.preset not in cal["runways"]:     # told the surface: its table
        cal["runways"][first.preset] = {"c1": first.c1, "c2": first.c2, "c3": first.c3,
                                        "lambda_ref": round(first.lambda_star, 4),
                                        "lambda_max": round(1.25 * first.lambda_star, 4)}
    return cal


EMA_CALIBRATIONS = {"default": "ema", "paper": "ema-paper"}     # ema_calibration.base -> calibration/<file>.toml


def ema_calibration(values: Mapping) -> dict:
    over = dict(values.get("ema_calibration", {}))
    base = over.pop("base", "default")
    if base not in EMA_CALIBRATIONS:
        raise CampaignError(f"ema_calibration.base = {base!r}: use one of {', '.join(map(repr, EMA_CALIBRATIONS))}")
    cal = _base_calibration(EMA_CALIBRATIONS[base])
    cal["variant"] = values["ema"]
    return _deep_merge(cal, over)


def constants(values: Mapping) -> dict:
    """The names a criterion may use besides metrics, for one scenario (before it runs)."""
    from plant_sim.config import make_runway

    first = make_runway(runway_spec(values["runway"])).segments[0]
    out = {"v0": float(values["speed"]), "mu_star": first.mu_star, "lambda_star": None, "lambda_max": None,
           "lambda_star_calibration": None, "lambda_max_calibration": None, "v_cutout": None}
    if values["mode"] == "run":
        cal = abs_calibration(values)
        table = cal["runways"].get(cal["runway"], {})
        out["lambda_star"], out["lambda_max"] = first.lambda_star, first.lambda_max     # the surface's (first segment)
        out["lambda_star_calibration"] = table.get("lambda_ref")
        out["lambda_max_calibration"] = table.get("lambda_max")
        out["v_cutout"] = cal.get("logic", {}).get("v_cutout_mps")
    return out


def fingerprint(sc: Scenario, run_only: bool = False) -> str:
    """A hash of everything that defines a scenario (resume refuses a changed scenario's old result);
    run_only: of what defines its run (not its criteria or description)."""
    values = {k: v for k, v in sc.values.items() if not run_only or k not in ("criteria", "description")}
    return hashlib.sha1(json.dumps({"id": sc.id, "values": values}, sort_keys=True, default=str).encode()).hexdigest()[:16]
