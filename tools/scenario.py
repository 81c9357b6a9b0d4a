"""One run's settings, shared by the launcher and every node process (as a JSON file in the run folder)."""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

from tools.canbus import LOCAL_INTERFACE, BusSpec
from tools.errors import UserError

ABS_VARIANTS = ("blf", "pid")
EMA_VARIANTS = ("pftsmc-fuzzy", "pftsmc", "pid", "pid-discrete")
SIGNALS = ("sine", "triangle", "step")
PILOT_MAX_KG = 4000.0      # the pilot demand and the signal generator's range (the DBC's PilotDemand tops at 4095.9)
SAMPLES_PER_PERIOD = 10    # the EMA bench's signal needs this many PRESSURE_CMD frames per period
RECORDS = ("full", "light")  # what a run writes (RunConfig.record)
LIGHT_TRUTH_EVERY = 10       # a light run's plant.csv: every 10th tick (10 ms), for plots


@dataclass(frozen=True)
class Limit:
    """A run option's allowed values: (low, high], or [low, high] when `closed`; its CLI flag, campaign field."""

    low: float
    high: float
    closed: bool
    unit: str
    flag: str | None
    field: str | None
    what: str


def _limits() -> dict[str, Limit]:
    from plant_sim.plant import V0_MAX_MPS

    return {
        "speed": Limit(0.0, V0_MAX_MPS, False, "m/s", "--speed", "speed", "initial speed (the plant's limit)"),
        "duration": Limit(0.0, 3600.0, False, "s", "--duration", "duration", "simulated time"),
        "max_duration": Limit(0.0, 3600.0, False, "s", None, "max_duration", "cap of a run until standstill"),
        "pilot_demand_kg": Limit(0.0, PILOT_MAX_KG, True, "kg", "--pilot", "pilot_kg", "pilot brake demand"),
        "tick_timeout_s": Limit(0.0, 600.0, False, "s", "--tick-timeout", "tick_timeout",
                                "lockstep wait for the nodes' answers"),
        "freq": Limit(0.0, 1000.0, False, "Hz", "--freq", "freq", "signal frequency"),
        "low": Limit(0.0, PILOT_MAX_KG, True, "kg", "--low", "low", "signal low value"),
        "high": Limit(0.0, PILOT_MAX_KG, False, "kg", "--high", "high", "signal high value"),
    }


LIMITS = _limits()


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def limit_error(name: str, value, style: str = "cli") -> str | None:
    """None if `value` is allowed for RunConfig field `name`, else the one-line reason, naming the CLI flag
    (style "cli") or the campaign field (style "campaign"). The one check of the CLI, campaigns and the pytest
    fixture (which goes through campaigns)."""
    lim = LIMITS[name]
    label = (f"{lim.flag} {value!r}" if style == "cli" and lim.flag else
             f"field '{lim.field}' = {value!r}" if lim.field else f"{name} = {value!r}")
    span = f"{'[' if lim.closed else '('}{lim.low:g}, {lim.high:g}] {lim.unit}"
    if not _number(value) or not math.isfinite(value):
        return f"{label} is not a finite number: give the {lim.what} in {span}"
    if not ((lim.low <= value) if lim.closed else (lim.low < value)) or value > lim.high:
        return f"{label} is out of range: give the {lim.what} in {span}"
    return None


def bench_min_duration(freq: float) -> float:
    """The shortest EMA bench whose metrics window (after the settle time, tools/runmetrics.py) holds one period
    of the signal."""
    from tools.runmetrics import EMA_SETTLE_S

    period = 1.0 / freq
    return 2.0 * period if 2.0 * period < 2.0 * EMA_SETTLE_S else EMA_SETTLE_S + period


def bench_max_freq() -> float:
    """The highest signal frequency with SAMPLES_PER_PERIOD pressure commands per period (the DBC's cycle)."""
    from tools.frames import BASE_PERIOD_MS, BusDatabase

    cycle_s = BusDatabase.shared()["PRESSURE_CMD"].period_ticks * BASE_PERIOD_MS / 1000.0
    return 1.0 / (SAMPLES_PER_PERIOD * cycle_s)


def check_run_fields(values: dict, style: str = "cli", bench_window: bool = True) -> None:
    """Raise UserError (one line) for the first run option out of its limits; `values` has RunConfig field names
    (missing ones are not checked). `bench_window`: an EMA bench must be long enough for its metrics (the
    in-process benches of tests, which choose their own settle time, leave it out)."""
    for name in LIMITS:
        if name in values and values[name] is not None:
            error = limit_error(name, values[name], style)
            if error:
                raise UserError(error)
    def label(name: str) -> str:
        lim = LIMITS.get(name)
        if style == "cli":
            return f"{lim.flag if lim else '--' + name} {values[name]!r}"
        return f"field '{lim.field if lim else name}' = {values[name]!r}"

    mode = values.get("mode", "run")
    freq = values.get("freq")
    if mode == "ema-bench" and freq is not None:
        top = bench_max_freq()
        if freq > top:
            raise UserError(f"{label('freq')} Hz is too fast for the bench: the pressure command comes every "
                            f"{1000 / (SAMPLES_PER_PERIOD * top):g} ms, give at most {top:g} Hz "
                            f"({SAMPLES_PER_PERIOD} commands per period)")
        low, high = values.get("low"), values.get("high")
        if low is not None and high is not None and not high > low:
            raise UserError(f"{label('high')} must be above {label('low').replace('field ', '')} (kg)")
        duration = values.get("duration")
        if bench_window and duration is not None and duration < bench_min_duration(freq) - 1e-9:
            need = bench_min_duration(freq)
            raise UserError(f"{label('duration')} s is too short "
                            f"for the bench's metrics (they start after the settle time and need one period of "
                            f"the {freq:g} Hz signal): give at least {need:g} s")
    seed = values.get("seed")
    if seed is not None and (not isinstance(seed, int) or isinstance(seed, bool) or seed < 0):
        raise UserError(f"{label('seed')}: give a whole number >= 0")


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
    abs_law: str | None = None          # FILE.py:CLASS, a control law of the user's in place of the ABS firmware
    ema_law: str | None = None          # the same for the EMA
    bus_socket: str | None = None       # where the run's own default bus listens (--bus-socket; None: a private path)
    bus_host: str | None = None         # lockstep on the default bus: the plant hosts the relay at this socket
    bus_host_remove_dir: bool = True    # ... in a private folder of the launcher's, which goes with it
    bus_host_nodes: list = field(default_factory=list)   # ... and starts once these nodes have joined it
    calibrate: list = field(default_factory=list)   # calibration steps [{at, ecu, set}] (tools/nodes/xcp_master.py)
    nvm_seed: dict | None = None        # NVM images the ECUs start from, by role (--nvm-from DIR: tools/diag/nvm.py)
    diag: list = field(default_factory=list)    # a scripted tester's requests ([[scenario.diag]], tools/diag/tester.py)
    record: str = "full"                # "full": bus.log, signals.csv, plant.csv, bus load; "light": summary metrics
                                        # (from every tick) and plant.csv every LIGHT_TRUTH_EVERY ticks only
    recorder: str = "auto"              # where the recorder runs: "auto" (tools/nodes/build.py recorder_process),
                                        # "process", "inprocess" (a campaign worker: the workers fill the cores)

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

    def validate(self, bench_window: bool = True) -> None:
        if self.abs_variant not in ABS_VARIANTS:
            raise UserError(f"unknown ABS controller '{self.abs_variant}': use one of {', '.join(ABS_VARIANTS)}")
        if self.ema_variant not in EMA_VARIANTS:
            raise UserError(f"unknown EMA controller '{self.ema_variant}': use one of {', '.join(EMA_VARIANTS)}")
        if self.signal not in SIGNALS:
            raise UserError(f"unknown signal '{self.signal}': use one of {', '.join(SIGNALS)}")
        check_run_fields(asdict(self), bench_window=bench_window)
        if self.pilot_profile is not None:
            points = self.pilot_profile
            if not points or not all(isinstance(p, (list, tuple)) and len(p) == 2 for p in points):
                raise UserError("pilot profile: give [[t_s, kg], ...] points, e.g. [[0, 0], [1, 150]]")
            if any(not all(_number(x) and math.isfinite(x) for x in p) for p in points):
                raise UserError("pilot profile: times and demands must be finite numbers")
            if any(not 0 <= float(p[1]) <= PILOT_MAX_KG for p in points):
                raise UserError(f"pilot profile: demands must be within [0, {PILOT_MAX_KG:g}] kg")
            if any(float(b[0]) < float(a[0]) for a, b in zip(points, points[1:])):
                raise UserError("pilot profile: times must not decrease; sort the points by t")
        if Path(self.log_name).name != self.log_name or self.log_name in (".", ".."):
            raise UserError(f"--log-name {self.log_name}: give a plain file name, the bus log goes into --out "
                            "(e.g. --log-name bus.asc)")
        if self.record not in RECORDS:
            raise UserError(f"record = {self.record!r}: use one of {', '.join(RECORDS)}")
        if self.recorder not in ("auto", "process", "inprocess"):
            raise UserError(f"recorder = {self.recorder!r}: use auto, process or inprocess")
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
