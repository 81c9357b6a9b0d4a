"""Plant configuration: every Table 2 value in one typed, frozen dataclass, overridable from TOML.

Keys are named after the paper's symbols (m, a, b, h, n, I_w, r, C_L, rho_a, S_L, C_D, S_D, T, B_w,
k_b, k_T, k_emf, R, L, J, B_v, c_b, eta, L_0); the values the paper does not give are documented in
docs/model.md ("Deviations from the paper"). Units are SI except k_b (N·m per kg of clamp force,
because the paper's pressure unit is kg).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, fields
from typing import Any, Mapping, Sequence

from plant_sim.tyre import PRESETS, Runway, RunwaySegment, peak, scaled


class ConfigError(ValueError):
    """A bad plant configuration value or file (names the key)."""


@dataclass(frozen=True)
class SensorChannel:
    """One measured quantity: quantisation step, range, optional Gaussian noise and delay."""

    res: float          # quantisation step (physical units); 0 = none
    lo: float           # saturation range
    hi: float
    noise_std: float = 0.0   # Gaussian noise, 1 sigma (physical units), seeded RNG; 0 = off
    delay: int = 0           # delay in plant steps (samples); 0 = current value


def _ch(res: float, lo: float, hi: float) -> SensorChannel:
    return SensorChannel(res=res, lo=lo, hi=hi)


@dataclass(frozen=True)
class SensorConfig:
    """Defaults quantise exactly to the CAN formats of docs/contracts.md (checked by a test)."""

    omega: SensorChannel = field(default_factory=lambda: _ch(2.0**-6, 0.0, 65535 * 2.0**-6))           # Q10.6 rad/s
    v_x: SensorChannel = field(default_factory=lambda: _ch(2.0**-8, 0.0, 65535 * 2.0**-8))             # Q8.8 m/s
    pressure: SensorChannel = field(default_factory=lambda: _ch(2.0**-4, 0.0, 65535 * 2.0**-4))        # Q12.4 kg
    motor_current: SensorChannel = field(default_factory=lambda: _ch(2.0**-10, -32.0, 32767 * 2.0**-10))  # Q5.10 A
    motor_speed: SensorChannel = field(default_factory=lambda: _ch(2.0**-5, -1024.0, 32767 * 2.0**-5))  # Q10.5 rad/s


SENSOR_NAMES = tuple(f.name for f in fields(SensorConfig))


@dataclass(frozen=True)
class WheelConfig:
    """One back wheel where it differs from the nominal (None: the nominal r, I_w), and its tachometer."""

    r: float | None = None          # m, rolling radius (a worn or differently inflated tyre)
    I_w: float | None = None        # kg m^2
    mu_scale: float = 1.0           # -, the wheel's adhesion: mu of the runway's curve times this (split mu)
    omega_bias: float = 0.0         # -, tachometer gain error: it reads (1 + omega_bias) x omega
    omega_noise: float = 0.0        # -, tachometer noise, 1 sigma relative to the reading (Gaussian, seeded)


WHEEL_FIELDS = tuple(f.name for f in fields(WheelConfig))


@dataclass(frozen=True)
class PlantConfig:
    # --- aircraft (Eq 1, 2), Table 2 ---
    m: float = 650.0          # kg, mass ("weight of UAV")
    g: float = 9.8            # m/s^2
    a: float = 2.1            # m, front wheel to CG
    b: float = 1.6            # m, back wheel to CG
    h: float = 1.5            # m, CG height above runway
    n: int = 2                # number of back (braked) wheels
    C_L: float = 0.66         # lift coefficient
    rho_a: float = 1.2        # kg/m^3 (Table 2: 1.2 g/L)
    S_L: float = 5.1          # m^2, lift area
    C_D: float = 0.15         # drag coefficient (C_P in Eq 2)
    S_D: float = 3.7          # m^2, drag area (S_P in Eq 2)
    T: float = 0.0            # N, residual thrust (not given; 0)
    f_f: float = 0.0          # -, nose-wheel rolling-resistance coefficient, F_f = f_f * N_f (not given; 0)
    # --- back wheel (Eq 3, 4) ---
    I_w: float = 0.3          # kg·m^2
    r: float = 0.18           # m
    B_w: float = 0.01         # N·m·s/rad, axle friction (not given)
    k_b: float = 2.4          # N·m per kg of clamp force, T_b = k_b p (not given)
    # --- EMA (Eq 9-13), Table 2 ---
    k_T: float = 0.3          # N·m/A
    k_emf: float = 0.5        # V·s/rad
    R: float = 2.1            # ohm
    L: float = 1.2e-3         # H
    J: float = 2.0e-4         # kg·m^2, motor (+ reflected) inertia
    B_v: float = 0.02         # N·m·s/rad (Table 2 writes N·m/rad)
    c_b: float = 5.0e6        # N/m, brake disc stiffness
    eta: float = 21.0         # gear ratio
    L_0: float = 0.003        # m, ball-screw lead
    x_clearance: float = 1.0e-4   # m, running clearance before the pads touch
    x_ema0: float = 1.0e-4        # m, initial ball-screw position (at the contact point, zero force)
    U_supply: float = 48.0        # V, drive supply (|U_a| <= U_supply)
    I_max: float = 10.0           # A, current-command limit of the drive
    f_i: float = 1000.0           # Hz, current-loop bandwidth (PI: Kp = 2 pi f_i L, Ki = 2 pi f_i R)
    # --- simulation ---
    dt: float = 1.0e-3            # s, default plant step (the lockstep base tick)
    ema_substep: float = 5.0e-5   # s, EMA substep used whenever a nonlinearity is active in a step
    v_stop: float = 0.5           # m/s, `stopped` below this speed
    v_eps: float = 0.1            # m/s, slip denominator floor: lambda = (V - w r) / max(V, v_eps)
    wow_threshold: float = 20.0   # N per back wheel, weight-on-wheels threshold
    t_max: float = 600.0          # s, cap of a run "to standstill"
    # --- runway, sensors, per-wheel differences ---
    runway: Runway = field(default_factory=lambda: make_runway("dry"))
    sensors: SensorConfig = field(default_factory=SensorConfig)
    wheels: tuple[WheelConfig, ...] = ()      # [wheels.<k>] tables, k = 1..n; () = every wheel nominal

    def wheel(self, k: int) -> WheelConfig:
        """Back wheel k (0-based) with the nominal r and I_w filled in."""
        w = self.wheels[k] if k < len(self.wheels) else WheelConfig()
        return dataclasses.replace(w, r=self.r if w.r is None else w.r, I_w=self.I_w if w.I_w is None else w.I_w)

    # ---- derived values ----
    @property
    def kappa(self) -> float:
        """Ball-screw displacement per motor radian, L_0 / (2 pi eta), m/rad (Eq 12)."""
        return self.L_0 / (2.0 * math.pi * self.eta)

    @property
    def liftoff_speed(self) -> float:
        """Speed above which lift exceeds weight (wheels unloaded), m/s."""
        q = 0.5 * self.rho_a * self.C_L * self.S_L
        return math.inf if q <= 0.0 else math.sqrt(self.m * self.g / q)

    def static_loads(self) -> tuple[float, float]:
        """(N_f, N_b per back wheel) at V = 0 without braking, closed form of Eq 1."""
        w = self.m * self.g
        return w * self.b / (self.a + self.b), w * self.a / (self.n * (self.a + self.b))


SCALAR_KEYS = tuple(f.name for f in fields(PlantConfig) if f.name not in ("runway", "sensors", "wheels"))
INT_KEYS = {"n"}

# key -> (lower bound, strict) for validation
_POSITIVE = {"m", "g", "a", "b", "h", "I_w", "r", "k_T", "R", "L", "J", "c_b", "eta", "L_0", "U_supply",
             "I_max", "f_i", "dt", "ema_substep", "v_stop", "v_eps", "t_max", "rho_a", "n"}
_NONNEG = {"C_L", "S_L", "C_D", "S_D", "f_f", "B_w", "k_b", "k_emf", "B_v", "x_clearance", "x_ema0",
           "wow_threshold"}
_ANY = {"T"}
assert _POSITIVE | _NONNEG | _ANY == set(SCALAR_KEYS), set(SCALAR_KEYS) ^ (_POSITIVE | _NONNEG | _ANY)


def preset_list() -> str:
    return ", ".join(PRESETS)


def make_segment(x_start: float, name: str, coeffs: Mapping[str, Any] | None = None, key: str = "runway") -> RunwaySegment:
    if not isinstance(name, str) or name not in PRESETS:
        raise ConfigError(f"unknown runway preset {name!r} ({key}); valid presets: {preset_list()}")
    c1, c2, c3 = PRESETS[name]
    if coeffs:
        c1 = _num(coeffs.get("c1", c1), f"{key}.c1")
        c2 = _num(coeffs.get("c2", c2), f"{key}.c2")
        c3 = _num(coeffs.get("c3", c3), f"{key}.c3")
    for k, v, ok in (("c1", c1, c1 > 0), ("c2", c2, c2 > 0), ("c3", c3, c3 >= 0)):
        if not ok:
            raise ConfigError(f"{key}.{k} = {v} is not physical; use c1 > 0, c2 > 0, c3 >= 0")
    return RunwaySegment(float(x_start), name, float(c1), float(c2), float(c3))


def parse_runway_spec(spec: str) -> list[tuple[float, str]]:
    """'dry' or 'dry,400:icy' (preset from 0 m, then from 400 m on) -> [(x_start, preset), ...]."""
    out: list[tuple[float, str]] = []
    for i, part in enumerate(p.strip() for p in spec.split(",")):
        if ":" in part:
            xs, name = part.split(":", 1)
            try:
                x = float(xs)
            except ValueError:
                raise ConfigError(f"runway segment {part!r}: distance {xs!r} is not a number; "
                                  "write segments as PRESET,X:PRESET (e.g. dry,400:icy)") from None
        else:
            x, name = (0.0 if i == 0 else math.nan), part
            if i > 0:
                raise ConfigError(f"runway segment {part!r} has no start distance; "
                                  "write segments as PRESET,X:PRESET (e.g. dry,400:icy)")
        out.append((x, name.strip()))
    return out


def make_runway(spec: "str | Sequence[tuple[float, str]] | Runway", coeffs: Mapping[str, Any] | None = None,
                mu_star_scale: float = 1.0, lambda_star_scale: float = 1.0) -> Runway:
    """A runway from a preset, segments or custom coefficients; every segment's peak scaled by the two factors
    (`plant_sim.tyre.scaled`)."""
    if isinstance(spec, Runway):
        return spec
    if isinstance(spec, str):
        pairs = parse_runway_spec(spec)
    else:
        try:
            pairs = [(float(x), str(nm)) for x, nm in spec]
        except (TypeError, ValueError):
            raise ConfigError("runway.segments must be a list of [start distance m, preset] pairs, "
                              "e.g. [[0.0, \"dry\"], [400.0, \"icy\"]]") from None
    if not pairs:
        raise ConfigError(f"runway is empty; give a preset name ({preset_list()})")
    if coeffs and len(pairs) > 1:
        raise ConfigError("runway.c1/c2/c3 apply to a single-preset runway only; remove them or the segments")
    if pairs[0][0] != 0.0:
        raise ConfigError(f"the first runway segment starts at {pairs[0][0]:g} m; it must start at 0 m")
    for (x0, _), (x1, _) in zip(pairs, pairs[1:]):
        if x1 == x0:
            raise ConfigError(f"two runway segments start at {x0:g} m; give each segment its own start distance")
        if not x1 > x0:
            raise ConfigError(f"runway segments must start at increasing distances, but {x1:g} m follows {x0:g} m: "
                              "write them in order along the runway (e.g. dry,200:icy,300:dry)")
    segs = tuple(make_segment(x, nm, coeffs) for x, nm in pairs)
    if mu_star_scale == 1.0 and lambda_star_scale == 1.0:
        return Runway(segs)
    return Runway(tuple(scaled(s, mu_star_scale, lambda_star_scale) for s in segs), (mu_star_scale, lambda_star_scale),
                  segs)


def _num(v: Any, key: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{key} = {v!r} is not a number; give a numeric value")
    v = float(v)
    if not math.isfinite(v):
        raise ConfigError(f"{key} = {v} is not finite; give a finite number")
    return v


def _int(v: Any, key: str) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or float(v) != int(v):
        raise ConfigError(f"{key} = {v!r} is not an integer; give a whole number")
    return int(v)


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested mapping -> dotted keys; runway.segments stays a list."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


_SENSOR_FIELDS = tuple(f.name for f in fields(SensorChannel))
_RUNWAY_KEYS = ("runway.preset", "runway.c1", "runway.c2", "runway.c3", "runway.segments")
# the runway's dispersion (kept when a run names its runway: they scale whatever surface it has)
_RUNWAY_SCALES = ("runway.mu_star_scale", "runway.lambda_star_scale")
SCALE_RANGE = (0.2, 5.0)


def _known_keys_hint() -> str:
    return ("top-level keys are " + ", ".join(SCALAR_KEYS) + "; tables [runway] (preset, c1, c2, c3, segments, "
            "mu_star_scale, lambda_star_scale), [sensors.<" + "|".join(SENSOR_NAMES) + ">] ("
            + ", ".join(_SENSOR_FIELDS) + ") and [wheels.<k>] (k = 1..n: " + ", ".join(WHEEL_FIELDS) + ")")


def build_config(values: Mapping[str, Any]) -> PlantConfig:
    """Dotted-key mapping (see _flatten) -> validated PlantConfig. Unknown keys raise ConfigError."""
    scal: dict[str, Any] = {}
    sens: dict[str, dict[str, Any]] = {}
    run: dict[str, Any] = {}
    wheels: dict[int, dict[str, float]] = {}
    scales = {"mu_star_scale": 1.0, "lambda_star_scale": 1.0}
    for key, v in values.items():
        if key in SCALAR_KEYS:
            scal[key] = _int(v, key) if key in INT_KEYS else _num(v, key)
        elif key in _RUNWAY_KEYS:
            run[key.split(".", 1)[1]] = v
        elif key in _RUNWAY_SCALES:
            scales[key.split(".", 1)[1]] = f = _num(v, key)
            if not SCALE_RANGE[0] <= f <= SCALE_RANGE[1]:
                raise ConfigError(f"{key} = {f} is not physical; use a factor in [{SCALE_RANGE[0]:g}, {SCALE_RANGE[1]:g}]")
        elif key.startswith("wheels."):
            parts = key.split(".")
            if len(parts) != 3 or not parts[1].isdigit() or parts[2] not in WHEEL_FIELDS:
                raise ConfigError(f"unknown configuration key {key!r}; wheel keys are wheels.<k>.<"
                                  + "|".join(WHEEL_FIELDS) + "> with k = 1..n")
            wheels.setdefault(int(parts[1]), {})[parts[2]] = _num(v, key)
        elif key == "runway" and isinstance(v, str):  # shorthand: runway = "dry" or "dry,400:icy"
            pairs = parse_runway_spec(v)
            if len(pairs) == 1:
                run["preset"] = pairs[0][1]
            else:
                run["segments"] = pairs
        elif key.startswith("sensors."):
            parts = key.split(".")
            if len(parts) != 3 or parts[1] not in SENSOR_NAMES or parts[2] not in _SENSOR_FIELDS:
                raise ConfigError(f"unknown configuration key {key!r}; sensor keys are sensors.<"
                                  + "|".join(SENSOR_NAMES) + ">.<" + "|".join(_SENSOR_FIELDS) + ">")
            ch = parts[1]
            sens.setdefault(ch, {})[parts[2]] = _int(v, key) if parts[2] == "delay" else _num(v, key)
        else:
            raise ConfigError(f"unknown configuration key {key!r}; {_known_keys_hint()}")

    for key, v in scal.items():
        if key in _POSITIVE and not v > 0:
            raise ConfigError(f"{key} = {v} is not physical; it must be > 0")
        if key in _NONNEG and v < 0:
            raise ConfigError(f"{key} = {v} is not physical; it must be >= 0")

    # runway
    if "segments" in run:
        if "preset" in run:
            raise ConfigError("give either runway.preset or runway.segments, not both")
        runway = make_runway(run["segments"], None, **scales)
    else:
        coeffs = {k: run[k] for k in ("c1", "c2", "c3") if k in run}
        runway = make_runway(run.get("preset", "dry"), coeffs, **scales)

    # sensors
    base = SensorConfig()
    chans = {}
    for ch in SENSOR_NAMES:
        cur = getattr(base, ch)
        upd = sens.get(ch, {})
        for k, v in upd.items():
            if k in ("res", "noise_std", "delay") and v < 0:
                raise ConfigError(f"sensors.{ch}.{k} = {v} is not physical; it must be >= 0")
        cur = dataclasses.replace(cur, **upd)
        if not cur.hi > cur.lo:
            raise ConfigError(f"sensors.{ch}: hi = {cur.hi} must be greater than lo = {cur.lo}")
        chans[ch] = cur
    n = scal.get("n", PlantConfig.n)
    for k, upd in sorted(wheels.items()):
        if not 1 <= k <= n:
            raise ConfigError(f"wheels.{k}: there are n = {n} back wheels; number them 1..{n}")
        for f, v in upd.items():
            ok = {"r": v > 0, "I_w": v > 0, "mu_scale": 0 < v <= 5, "omega_bias": -0.5 < v < 0.5,
                  "omega_noise": 0 <= v < 0.5}[f]
            if not ok:
                raise ConfigError(f"wheels.{k}.{f} = {v} is not physical; use r, I_w > 0, 0 < mu_scale <= 5, "
                                  "|omega_bias| < 0.5, 0 <= omega_noise < 0.5")
    wheel_cfg = tuple(WheelConfig(**wheels.get(k, {})) for k in range(1, n + 1)) if wheels else ()
    cfg = PlantConfig(**scal, runway=runway, sensors=SensorConfig(**chans), wheels=wheel_cfg)

    # cross-checks
    if cfg.f_f * cfg.h >= cfg.a:
        raise ConfigError(f"f_f = {cfg.f_f} is not physical with h = {cfg.h} and a = {cfg.a}; it needs f_f*h < a")
    if cfg.dt > 0.01:
        raise ConfigError(f"dt = {cfg.dt} s is too large for the wheel dynamics; use dt <= 0.01 s (default 0.001)")
    if cfg.ema_substep > cfg.dt:
        raise ConfigError(f"ema_substep = {cfg.ema_substep} s exceeds dt = {cfg.dt} s; use ema_substep <= dt")
    if cfg.n > 16:
        raise ConfigError(f"n = {cfg.n} back wheels is not plausible; use 1..16")
    return cfg


def _read_toml(path: str) -> dict[str, Any]:
    from tools.errors import UserError
    from tools.tomlio import load_toml     # the project's one TOML loader (tomllib or tomli, every failure one line)

    try:
        return load_toml(path, f"plant config file {path}")
    except UserError as exc:
        raise ConfigError(str(exc)) from None


def load_config(path: str | None = None, runway: "str | Sequence[tuple[float, str]] | None" = None,
                overrides: Mapping[str, Any] | None = None) -> PlantConfig:
    """Defaults <- TOML file at `path` <- `overrides` (nested or dotted keys) <- `runway` (if given).

    `runway` is a preset name ('dry', 'icy', 'dry_asphalt', ...), a segment string 'dry,400:icy',
    or a list of (start distance m, preset) pairs. Without it the file's [runway] or 'dry' is used.
    Raises ConfigError naming the offending key.
    """
    values: dict[str, Any] = {}
    if path is not None:
        values.update(_flatten(_read_toml(str(path))))
    if overrides:
        values.update(_flatten(overrides))
    if runway is not None:
        for k in _RUNWAY_KEYS:                 # the named runway replaces the file's surface, not its dispersion
            values.pop(k, None)
        if isinstance(runway, str):
            pairs = parse_runway_spec(runway)
            if len(pairs) == 1:
                values["runway.preset"] = pairs[0][1]
            else:
                values["runway.segments"] = pairs
        else:
            values["runway.segments"] = list(runway)
    return build_config(values)


# ---------------------------------------------------------------- TOML dump
_UNITS = {
    "m": "kg", "g": "m/s^2", "a": "m", "b": "m", "h": "m", "n": "back wheels", "C_L": "-", "rho_a": "kg/m^3",
    "S_L": "m^2", "C_D": "-", "S_D": "m^2", "T": "N, residual thrust", "f_f": "-, nose-wheel rolling resistance",
    "I_w": "kg m^2", "r": "m", "B_w": "N m s/rad", "k_b": "N m per kg of clamp force", "k_T": "N m/A",
    "k_emf": "V s/rad", "R": "ohm", "L": "H", "J": "kg m^2", "B_v": "N m s/rad", "c_b": "N/m", "eta": "-",
    "L_0": "m", "x_clearance": "m", "x_ema0": "m", "U_supply": "V", "I_max": "A", "f_i": "Hz, current loop",
    "dt": "s", "ema_substep": "s", "v_stop": "m/s", "v_eps": "m/s", "wow_threshold": "N", "t_max": "s",
}


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        s = repr(v)
        return s if ("." in s or "e" in s or "inf" in s or "nan" in s) else s + ".0"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    raise TypeError(v)


def dump_toml(cfg: PlantConfig) -> str:
    """The effective configuration as TOML (loadable again with load_config(path=...))."""
    lines = ["# abs-hil plant configuration (keys = paper symbols, SI units except k_b)"]
    for k in SCALAR_KEYS:
        lines.append(f"{k} = {_fmt(getattr(cfg, k))}  # {_UNITS.get(k, '')}")
    lines.append("")
    lines.append("[runway]")
    segs = cfg.runway.base or cfg.runway.segments      # a scaled runway: its surfaces and the factors
    if cfg.runway.base is not None:
        lines.append(f"mu_star_scale = {_fmt(cfg.runway.scales[0])}")
        lines.append(f"lambda_star_scale = {_fmt(cfg.runway.scales[1])}")
    if len(segs) == 1:
        s = segs[0]
        ls, ms = peak(s.c1, s.c2, s.c3)
        lines.append(f"preset = {_fmt(s.preset)}")
        lines.append(f"c1 = {_fmt(s.c1)}")
        lines.append(f"c2 = {_fmt(s.c2)}")
        lines.append(f"c3 = {_fmt(s.c3)}")
        lines.append(f"# lambda* = {ls:.4g}, mu* = {ms:.4g}")
    else:
        lines.append("segments = [" + ", ".join(f"[{_fmt(s.x_start)}, {_fmt(s.preset)}]" for s in segs) + "]")
        for s in segs:
            ls, ms = peak(s.c1, s.c2, s.c3)
            lines.append(f"# from {s.x_start:g} m: {s.preset}: c1 = {s.c1!r}, c2 = {s.c2!r}, c3 = {s.c3!r}"
                         f"  (lambda* = {ls:.4g}, mu* = {ms:.4g})")
    for ch in SENSOR_NAMES:
        c = getattr(cfg.sensors, ch)
        lines.append("")
        lines.append(f"[sensors.{ch}]")
        for k in _SENSOR_FIELDS:
            lines.append(f"{k} = {_fmt(getattr(c, k))}")
    for k, w in enumerate(cfg.wheels, start=1):
        lines.append("")
        lines.append(f"[wheels.{k}]")
        for f in WHEEL_FIELDS:
            if getattr(w, f) is not None:
                lines.append(f"{f} = {_fmt(getattr(w, f))}")
    return "\n".join(lines) + "\n"
