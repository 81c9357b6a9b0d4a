"""Build node objects from a RunConfig: calibrations, controllers and their schedules, the plant and its
recorder. The same builders serve every mode: node processes, MIL, and the in-process loops of tests and
benches (tools/closedloop.py), which pass calibration dicts, plant overrides and a pilot function instead of
files."""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from tools.errors import UserError
from tools.frames import BusDatabase
from tools.nodes.controller_node import ControllerNode
from tools.nodes.plant_node import PlantNode
from tools.nodes.schedule import task_schedule
from tools.scenario import RunConfig
from tools.tomlio import load_toml

ROLES = ("plant", "abs", "ema", "siggen", "intruder")


@dataclass
class InProcess:
    """What an in-process run gives instead of files (tools/closedloop.py): calibration dicts (already merged),
    plant overrides, a pilot demand function, the EMA bench's settle time; `write_files` for MIL runs."""

    abs_calibration: dict | None = None
    ema_calibration: dict | None = None
    plant_overrides: dict | None = None
    pilot: Callable[[float], float] | None = None
    write_files: bool = False
    bench_settle_s: float | None = None


def load_calibration(path: str | None, node: str) -> dict:
    from tools.datafiles import data_file, folder, listing

    file = Path(path) if path else data_file(f"calibration/{node}.toml")
    if not file.exists():
        if path:
            raise UserError(f"calibration file {file} does not exist: give an existing TOML file (shipped: "
                            f"{listing('calibration')}, in {folder('calibration')})")
        return {}
    return load_toml(file, f"calibration file {file}")


def abs_runway(cfg: RunConfig, cal: dict) -> str:
    """The runway the ABS is calibrated for: --abs-runway; else "auto" (estimated online) when the plant's runway has
    more than one surface (a calibration told the first segment would be wrong by construction after the first jump);
    else the plant's runway when the ABS calibration has a table for it."""
    if cfg.abs_runway:
        return cfg.abs_runway
    if "," in cfg.runway:
        return "auto"
    known = sorted(cal.get("runways", {}))
    first = cfg.runway.split(",")[0].split(":")[-1].strip()
    if not known or first in known:
        return first
    raise UserError(f"the ABS calibration has no runway '{first}' (it has {', '.join(known)}): pass "
                    f"--abs-runway {'|'.join(known + ['auto'])} or add a [runways.{first}] table to the ABS calibration")


def abs_runway_line(cfg: RunConfig) -> str | None:
    """What the run's line says about the ABS's knowledge of the runway (None when there is no ABS)."""
    if cfg.mode != "run" or cfg.abs_law or "abs" not in cfg.controller_roles:
        return None
    try:
        name = abs_calibration(cfg)["runway"]
    except UserError:
        return None
    if name != "auto":
        return f"ABS runway {name} (known)"
    why = ("--abs-runway auto" if cfg.abs_runway else
           f"the runway has {cfg.runway.count(',') + 1} surfaces and the ABS was told none")
    return f"ABS runway auto (estimated online: {why})"


def abs_calibration(cfg: RunConfig, inproc: InProcess | None = None) -> dict:
    if inproc is not None and inproc.abs_calibration is not None:
        return inproc.abs_calibration
    cal = load_calibration(cfg.abs_calibration, "abs")
    cal["variant"] = cfg.abs_variant
    cal["runway"] = abs_runway(cfg, cal)
    return cal


def ema_calibration(cfg: RunConfig, inproc: InProcess | None = None) -> dict:
    if inproc is not None and inproc.ema_calibration is not None:
        return inproc.ema_calibration
    cal = load_calibration(cfg.ema_calibration, "ema")
    cal["variant"] = cfg.ema_variant
    return cal


def user_law(spec: str, kind: str):
    """A control law of the user's, `FILE.py:CLASS` (a class with init() -> state and step(state, inputs) ->
    (state, outputs) on raw integers, docs/contracts.md), instantiated without arguments: it replaces the
    firmware in the node, whose runner keeps E2E, SecOC and the task schedule."""
    import importlib.util

    path, sep, name = spec.rpartition(":")
    if not sep or not path or not name:
        raise UserError(f"--{kind}-law {spec}: write FILE.py:CLASS, e.g. examples/my_abs.py:MyAbs")
    file = Path(path)
    if not file.is_file():
        raise UserError(f"--{kind}-law {spec}: no file {file}")
    from importlib.machinery import SourceFileLoader

    loader = SourceFileLoader(f"abs_hil_user_{kind}_law", str(file))
    module = importlib.util.module_from_spec(importlib.util.spec_from_loader(loader.name, loader))
    try:
        loader.exec_module(module)
    except Exception as exc:  # noqa: BLE001 - the user's file: one line, not a traceback
        raise UserError(f"--{kind}-law {spec}: importing {file} failed ({type(exc).__name__}: {exc})") from exc
    cls = getattr(module, name, None)
    if cls is None:
        raise UserError(f"--{kind}-law {spec}: {file} has no {name}")
    try:
        law = cls()
    except Exception as exc:  # noqa: BLE001 - the user's class
        raise UserError(f"--{kind}-law {spec}: {name}() raised {_raised(exc)}") from exc
    if not callable(getattr(law, "init", None)) or not callable(getattr(law, "step", None)):
        raise UserError(f"--{kind}-law {spec}: {name} needs init() and step(state, inputs) methods "
                        "(docs/contracts.md)")
    return UserLaw(law, kind, f"--{kind}-law {spec}")


class LawFailed(Exception):
    """A user's control law raised in step(): one line naming the law, the exception and where it was raised;
    `role` the node it runs in."""

    def __init__(self, message: str, role: str) -> None:
        super().__init__(message)
        self.role = role


class UserLaw:
    """A user's control law as the node runs it: what it raises is said in one line (in init(), before the run
    starts, a user error; in step(), LawFailed, which ends the run as a failed one, in MIL as in processes)."""

    def __init__(self, law, role: str, flag: str) -> None:
        self.law, self.role, self.flag = law, role, flag

    def init(self):
        try:
            return self.law.init()
        except Exception as exc:  # noqa: BLE001 - the user's code
            raise UserError(f"{self.flag}: init() raised {_raised(exc)}") from exc

    def step(self, state, inputs):
        try:
            return self.law.step(state, inputs)
        except Exception as exc:  # noqa: BLE001 - the user's code
            raise LawFailed(f"{self.flag}: step() raised {_raised(exc)}", self.role) from exc


def _raised(exc: BaseException) -> str:
    import traceback

    where = traceback.extract_tb(exc.__traceback__)[-1]
    return f"{type(exc).__name__}: {exc} ({Path(where.filename).name}, line {where.lineno})"


def _firmware_controller(kind: str, cal: dict, law: str | None = None):
    if law:
        return user_law(law, kind)
    if os.environ.get("ABS_HIL_STUB_LAWS"):
        # stub laws (tools/nodes/stub_laws.py), so that the runtime tests exercise the bus and the nodes
        # independently of the firmware
        from tools.nodes import stub_laws

        return stub_laws.PilotPassThrough() if kind == "abs" else stub_laws.ProportionalPressure()
    if kind == "abs":
        from firmware.abs import make_abs

        return make_abs(cal)
    from firmware.ema import make_ema

    return make_ema(cal)


def secoc_keys(cfg: RunConfig) -> dict:
    from tools.secoc import load_keys

    return load_keys(cfg.secoc_keys)


def node_options(cfg: RunConfig) -> dict:
    """What every controller node gets besides its controller: E2E state machine, SecOC keys, faults."""
    from tools.frames import E2EConfig

    return {"e2e": E2EConfig.from_dict(cfg.e2e), "secoc_keys": secoc_keys(cfg), "faults": cfg.faults,
            "seed": cfg.seed}


def controller_node(db: BusDatabase, role: str, dbc_node: str, controller, cfg: RunConfig,
                    tx_names: list[str] | None = None, source: str = "calibration",
                    calibration: dict | None = None, nvm_dir: Path | None = None) -> ControllerNode:
    """A controller node with its task period derived once (calibration period_us, else the DBC) and checked
    against the DBC cycle times of what it sends. With the `calibration` its firmware was made from, the node is
    an ECU with an XCP slave (tools/nodes/xcp_slave.py), which saves its working page in `nvm_dir`; the ABS and the
    EMA also serve diagnostics (tools/diag/ecu.py), their fault memory in `nvm_dir` too."""
    tx = [db[n] for n in tx_names] if tx_names else db.sent_by(dbc_node)
    schedule = task_schedule(role, tx, getattr(controller, "period_us", None), source)
    services = []
    if calibration is not None:
        from tools.nodes.xcp_slave import XcpService, firmware_make

        services.append(XcpService(db, dbc_node, role, calibration, firmware_make(role), schedule.period_ticks,
                                   nvm_dir))
    diag = diag_services(db, role, dbc_node, schedule.period_ticks, cfg, calibration, nvm_dir)
    node = ControllerNode(db, role, dbc_node, controller, schedule.period_ticks, tx_names=tx_names,
                          lockstep=not cfg.realtime, services=services + diag, **node_options(cfg))
    for service in diag:
        service.attach(node)
    return node


def diag_services(db: BusDatabase, role: str, dbc_node: str, period_ticks: int, cfg: RunConfig,
                  calibration: dict | None, nvm_dir: Path | None) -> list:
    """The ABS's and the EMA's diagnostic service (tools/diag/ecu.py): UDS, fault memory, NVM (in `nvm_dir`). Its
    NVM starts from the run's seed (--nvm-from), or, for a node started again by a restart fault, from its own
    file."""
    if role not in ("abs", "ema"):
        return []
    from tools.diag import nvm
    from tools.diag.ecu import DiagService
    from tools.faults import RESTART_BOOT_MS

    image = (cfg.nvm_seed or {}).get(role)
    if nvm_dir is not None and os.environ.get("ABS_HIL_RESTART") and nvm.nvm_path(nvm_dir, role).exists():
        image = nvm.read(nvm.nvm_path(nvm_dir, role))
    return [DiagService(db, role, dbc_node, period_ticks, calibration, image, nvm_dir, RESTART_BOOT_MS)]


def firmware_calibration(cal: dict, law: str | None) -> dict | None:
    """The calibration the node's firmware is made from (its XCP calibration area), or None for a law of the
    user's or the runtime tests' stub laws."""
    return None if law or os.environ.get("ABS_HIL_STUB_LAWS") else cal


def make_controller_node(role: str, cfg: RunConfig, db: BusDatabase, inproc: InProcess | None = None):
    nvm = Path(cfg.out) if (inproc is None or inproc.write_files) and Path(cfg.out).is_dir() else None
    if role == "intruder":
        from tools.nodes.intruder import IntruderNode

        return IntruderNode(db, cfg.faults, cfg.seed, lockstep=not cfg.realtime)
    if role == "abs":
        cal = abs_calibration(cfg, inproc)
        return controller_node(db, "abs", "ABS", _firmware_controller("abs", cal, cfg.abs_law), cfg,
                               source=f"ABS calibration {cfg.abs_calibration or 'calibration/abs.toml'}",
                               calibration=firmware_calibration(cal, cfg.abs_law), nvm_dir=nvm)
    if role == "ema":
        cal = ema_calibration(cfg, inproc)
        return controller_node(db, "ema", "EMA", _firmware_controller("ema", cal, cfg.ema_law), cfg,
                               source=f"EMA calibration {cfg.ema_calibration or 'calibration/ema.toml'}",
                               calibration=firmware_calibration(cal, cfg.ema_law), nvm_dir=nvm)
    if role == "siggen":
        from tools.nodes.siggen import SignalGenerator

        codec = db["PRESSURE_CMD"]
        gen = SignalGenerator(cfg.signal, cfg.freq, cfg.low, cfg.high, codec.period_ticks,
                              codec.scales["PressureCmd"])
        return controller_node(db, "siggen", "ABS", gen, cfg, tx_names=["PRESSURE_CMD"], source="DBC")
    if role == "actuator":
        from tools.nodes.ideal_actuator import IdealActuator

        return controller_node(db, "actuator", "EMA", IdealActuator(), cfg, tx_names=["EMA_STATUS"], source="DBC")
    raise UserError(f"unknown node '{role}': use one of {', '.join(ROLES)}")


def expected_replies(cfg: RunConfig, db: BusDatabase, roles: tuple[str, ...]) -> tuple[list[str], dict[str, str]]:
    """The frames the plant waits for each tick, and which node sends each."""
    senders: dict[str, str] = {}
    if "siggen" in roles:
        senders["PRESSURE_CMD"] = "siggen"
    if "abs" in roles:
        senders.update({c.name: "abs" for c in db.sent_by("ABS")})
    if "ema" in roles:
        senders.update({c.name: "ema" for c in db.sent_by("EMA")})
    if "actuator" in roles:
        senders["EMA_STATUS"] = "actuator"
    # Frames a fault may drop, hold back or corrupt are not waited for (their node's other frames are).
    from tools.faults import FRAME_TYPES

    faulty = {f["message"] for f in cfg.faults if f["type"] in FRAME_TYPES and f["type"] != "duplicate"}
    expected = [n for n in senders if n not in faulty]
    for node in set(senders.values()):
        if not any(senders[n] == node for n in expected):
            raise UserError(f"the faults leave no frame of node {node} for the plant to wait for: "
                            "inject frame faults on at most all but one of a node's messages")
    return expected, senders


def run_limits(cfg: RunConfig, inproc: InProcess | None = None) -> dict:
    """What the metrics compare against: the ABS calibration's lambda*, lambda_max and cut-out speed."""
    if cfg.mode != "run" or "abs" not in cfg.controller_roles:
        return {"lambda_star": None, "lambda_max": None, "v_cutout": None}
    try:
        cal = abs_calibration(cfg, inproc)
    except UserError:
        return {"lambda_star": None, "lambda_max": None, "v_cutout": None}
    table = cal.get("runways", {}).get(cal.get("runway"), {})
    return {"lambda_star": table.get("lambda_ref"), "lambda_max": table.get("lambda_max"),
            "v_cutout": cal.get("logic", {}).get("v_cutout_mps")}


def recorder_process(inproc: InProcess | None, realtime: bool = False, choice: str = "auto") -> bool:
    """Where the recorder runs: beside an in-process run (MIL: its loop keeps one core busy, the writer gets the
    other) and beside a real-time plant (its batched work, e.g. the bus load's vectorised count every 10,000
    frames, would stop the plant's clock for tens of ms); inside the plant node's process in a lockstep run of
    processes (three busy processes share the cores already). ABS_HIL_RECORDER=process|inprocess overrides it
    (developers)."""
    choice = os.environ.get("ABS_HIL_RECORDER") or choice
    if choice in ("process", "inprocess"):
        return choice == "process"
    return inproc is not None or realtime


def make_plant_node(cfg: RunConfig, db: BusDatabase, log_channels: dict[str, str],
                    inproc: InProcess | None = None) -> PlantNode:
    from plant_sim import Plant, load_config
    from plant_sim.pilot import Profile, constant
    from tools.faults import runway_with_jumps
    from tools.nodes.recorder import RunRecorder
    from tools.runmetrics import EMA_SETTLE_S, BenchMetrics, BrakingMetrics
    from tools.scenario import LIGHT_TRUTH_EVERY

    plant_cfg = load_config(path=cfg.plant_config, runway=runway_with_jumps(cfg.runway, cfg.faults),
                            overrides=inproc.plant_overrides if inproc is not None else None)
    v0 = cfg.speed if cfg.mode == "run" else 0.0
    plant = Plant(plant_cfg, v0=v0, seed=cfg.seed)
    if inproc is not None and inproc.pilot is not None:
        pilot = inproc.pilot
    elif cfg.pilot_profile:
        pilot = Profile([p[0] for p in cfg.pilot_profile], [p[1] for p in cfg.pilot_profile], "pilot profile")
    else:
        pilot = constant(cfg.pilot_demand_kg)
    roles = cfg.controller_roles
    expected, senders = expected_replies(cfg, db, roles)
    ema_only = cfg.mode == "ema-bench"
    if ema_only:
        settle = inproc.bench_settle_s if inproc is not None else None
        if settle is None:           # the start transient: the first second, or half of a bench shorter than 2 s
            settle = min(EMA_SETTLE_S, 0.5 * cfg.duration) if cfg.duration else EMA_SETTLE_S
        metrics = BenchMetrics(settle, r_ohm=plant_cfg.R)
    else:
        limits = run_limits(cfg, inproc)
        metrics = BrakingMetrics(plant_cfg.runway, limits["lambda_star"], limits["lambda_max"], limits["v_cutout"])
    files = inproc is None or inproc.write_files
    out = Path(cfg.out)
    keys = secoc_keys(cfg)
    full = cfg.record == "full"
    paths = {"log_path": out / cfg.log_name if full else None, "signals_path": out / "signals.csv" if full else None,
             "truth_path": out / "plant.csv", "busload": full, "truth_every": 1 if full else LIGHT_TRUTH_EVERY}
    if files and recorder_process(inproc, cfg.realtime, cfg.recorder):
        from tools.nodes.writer import RecorderPipe

        recorder = RecorderPipe({"dbc": str(db.path), **paths, "log_channels": log_channels, "secoc_keys": keys,
                                 "metrics": metrics, "dt": 0.001, "host_watch": cfg.realtime})
    elif files:
        recorder = RunRecorder(db, paths["log_path"], paths["signals_path"], paths["truth_path"], log_channels, keys,
                               metrics=metrics, busload=paths["busload"], truth_every=paths["truth_every"],
                               host_watch=cfg.realtime)
    else:
        recorder = RunRecorder(db, None, None, None, log_channels, keys, metrics=metrics, busload=False)
    scripted = []
    if cfg.calibrate:
        from tools.nodes.xcp_master import calibration_steps

        cals = {"abs": abs_calibration(cfg, inproc) if "abs" in roles else None, "ema": ema_calibration(cfg, inproc)}
        scripted.append(calibration_steps(cfg.calibrate, cals, db))
    if cfg.diag:
        from tools.diag.tester import ScriptedTester

        scripted.append(ScriptedTester(db, cfg.diag, out if files else None,
                                       tuple(r for r in roles if r in ("abs", "ema"))))
    return PlantNode(db, plant, pilot, expected, senders, recorder, ema_only=ema_only, scripted=scripted,
                     stop_at_standstill=not ema_only, duration=cfg.duration, max_duration=cfg.max_duration,
                     faults=cfg.faults, seed=cfg.seed, secoc_keys=keys,
                     linger_s=0.5 if cfg.fault_nodes else 0.2 if cfg.faults else 0.0,
                     actuator="ideal" if "actuator" in roles else "ema")
