"""One run's settings, shared by the launcher and every node process (as a JSON file in the run folder)."""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from tools.canbus import LOCAL_INTERFACE, BusSpec
from tools.errors import UserError

ABS_VARIANTS = ("blf", "pid")
EMA_VARIANTS = ("pftsmc-fuzzy", "pftsmc", "pid", "pid-discrete")
SIGNALS = ("sine", "triangle", "step")


@dataclass
class RunConfig:
    out: str = "run"
    runway: str = "dry"
    speed: float = 72.0
    duration: float | None = None       # None: until standstill (capped by max_duration)
    max_duration: float = 120.0
    realtime: bool = False
    mode: str = "run"                   # "run" (plant+ABS+EMA) or "ema-bench" (signal generator+EMA+EMA plant)
    abs_variant: str = "blf"
    abs_runway: str | None = None       # runway of the ABS's on-board model (default: the plant's, if calibrated)
    ema_variant: str = "pftsmc-fuzzy"
    pilot_demand_kg: float = 150.0
    pilot_profile: list | None = None   # [[t_s, kg], ...] piecewise linear; overrides pilot_demand_kg
    plant_config: str | None = None     # TOML overrides of the plant
    abs_calibration: str | None = None
    ema_calibration: str | None = None
    signal: str = "sine"
    freq: float = 2.0
    low: float = 70.0
    high: float = 150.0
    tick_timeout_s: float = 2.0         # lockstep: wall-clock wait for replies before a missed deadline
    log_name: str = "bus.log"
    buses: dict = field(default_factory=dict)   # bus name -> BusSpec fields
    seed: int = 0                       # plant sensor noise and fault injection RNG
    faults: list = field(default_factory=list)  # fault injection tables (tools/faults.py, docs/failsafe.md)
    secoc_keys: str | None = None       # SecOC key file (default: keys/secoc_test_keys.toml, TEST keys)
    e2e: dict | None = field(default_factory=lambda: {"window": 10, "max_errors": 2, "recovery": 3})
    actuator: str = "ema"               # "ema": the EMA node drives the motor; "ideal": EMA bypassed (in-process)

    def bus_spec(self, name: str) -> BusSpec:
        return BusSpec(**self.buses[name])

    @property
    def controller_roles(self) -> tuple[str, ...]:
        """The controller nodes of this run (the plant's peers), in start order."""
        if self.mode == "ema-bench":
            return ("siggen", "ema")
        return ("abs", "actuator") if self.actuator == "ideal" else ("abs", "ema")

    @property
    def controller_nodes(self) -> tuple[str, ...]:
        return tuple(r.upper() for r in self.controller_roles)

    def validate(self) -> None:
        if self.abs_variant not in ABS_VARIANTS:
            raise UserError(f"unknown ABS controller '{self.abs_variant}': use one of {', '.join(ABS_VARIANTS)}")
        if self.ema_variant not in EMA_VARIANTS:
            raise UserError(f"unknown EMA controller '{self.ema_variant}': use one of {', '.join(EMA_VARIANTS)}")
        if self.signal not in SIGNALS:
            raise UserError(f"unknown signal '{self.signal}': use one of {', '.join(SIGNALS)}")
        if self.speed <= 0 or self.speed > 250:
            raise UserError(f"--speed {self.speed} is out of range: give an initial speed in (0, 250] m/s")
        if self.duration is not None and not 0 < self.duration <= 3600:
            raise UserError(f"--duration {self.duration} is out of range: give (0, 3600] seconds")
        if self.pilot_profile is not None:
            points = self.pilot_profile
            if not points or not all(isinstance(p, (list, tuple)) and len(p) == 2 for p in points):
                raise UserError("pilot profile: give [[t_s, kg], ...] points, e.g. [[0, 0], [1, 150]]")
            if any(not 0 <= float(p[1]) <= 4000 for p in points):
                raise UserError("pilot profile: demands must be within [0, 4000] kg")
            if any(float(b[0]) < float(a[0]) for a, b in zip(points, points[1:])):
                raise UserError("pilot profile: times must not decrease; sort the points by t")
        if not self.log_name.endswith((".log", ".asc", ".blf")):
            raise UserError(f"bus log name {self.log_name} has an unknown format: use .log, .asc or .blf")
        if self.faults:
            from tools.faults import parse_faults

            self.faults = parse_faults(self.faults, "faults")
        from tools.frames import E2EConfig

        E2EConfig.from_dict(self.e2e)

    @property
    def fault_nodes(self) -> tuple[str, ...]:
        """Extra bus nodes the faults need (the intruder: spoofing, replay, babbling, fuzzing)."""
        from tools.faults import INTRUDER_TYPES

        return ("intruder",) if any(f["type"] in INTRUDER_TYPES for f in self.faults) else ()

    def save(self, path: Path) -> None:
        path.write_text(json.dumps(asdict(self), indent=2))

    @classmethod
    def load(cls, path: Path) -> "RunConfig":
        return cls(**json.loads(Path(path).read_text()))


def local_buses(socket_path: str) -> dict:
    return {name: asdict(BusSpec(LOCAL_INTERFACE, name, None, {"socket": socket_path}))
            for name in ("brake", "actuator")}
