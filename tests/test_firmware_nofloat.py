"""Firmware rules (design.md): no Python float in any step, no I/O/clock/bus imports, int-only state/outputs."""
import ast
from pathlib import Path

import pytest
from hypothesis import given, settings, strategies as st

from firmware.abs import make_abs, VARIANTS as ABS_VARIANTS
from firmware.ema import make_ema, VARIANTS as EMA_VARIANTS
from tools.closedloop import load_calibration

FW = Path(__file__).resolve().parents[1] / "firmware"
MAKE_TIME_ONLY = {"calibration.py", "signal_formats.py"}       # conversion of TOML floats; generated constants
FORBIDDEN_IMPORTS = {"can", "time", "os", "socket", "plant_sim", "tools", "numpy", "random", "threading",
                     "subprocess", "asyncio", "design_models", "sys", "io", "pathlib"}


def _is_make_time(fn) -> bool:
    return any((isinstance(d, ast.Name) and d.id == "make_time") or
               (isinstance(d, ast.Attribute) and d.attr == "make_time") for d in fn.decorator_list)


def _violations(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(), str(path))
    out: list[str] = []

    def visit(node, in_make: bool):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and _is_make_time(node):
            in_make = True
        if not in_make:
            where = f"{path.name}:{getattr(node, 'lineno', '?')}"
            if isinstance(node, ast.Constant) and isinstance(node.value, float):
                out.append(f"{where}: float literal {node.value!r}")
            elif isinstance(node, ast.BinOp) and isinstance(node.op, ast.Div):
                out.append(f"{where}: true division")
            elif isinstance(node, ast.AugAssign) and isinstance(node.op, ast.Div):
                out.append(f"{where}: true division")
            elif isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in ("float", "round", "complex"):
                out.append(f"{where}: call of {node.func.id}()")
            elif isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "math":
                out.append(f"{where}: math.{node.attr}")
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] in FORBIDDEN_IMPORTS:
                    out.append(f"{path.name}:{node.lineno}: import {a.name}")
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] in FORBIDDEN_IMPORTS:
            out.append(f"{path.name}:{node.lineno}: from {node.module} import")
        for ch in ast.iter_child_nodes(node):
            visit(ch, in_make)

    visit(tree, path.name in MAKE_TIME_ONLY)
    return out


FILES = sorted(p for p in FW.rglob("*.py"))


@pytest.mark.parametrize("path", FILES, ids=lambda p: str(p.relative_to(FW)))
def test_no_float_no_io_in_firmware(path):
    assert _violations(path) == []


def test_scanner_catches_floats(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("import time\ndef step(x):\n    return x / 2 + 0.5 + float(x)\n")
    v = _violations(bad)
    assert len(v) == 4, v


def _all_int(obj, where="") -> list[str]:
    bad = []
    if isinstance(obj, dict):
        for k, v in obj.items():
            bad += _all_int(v, f"{where}.{k}")
    elif isinstance(obj, (tuple, list)):
        for i, v in enumerate(obj):
            bad += _all_int(v, f"{where}[{i}]")
    elif hasattr(type(obj), "__slots__") and not isinstance(obj, int):
        for s in type(obj).__slots__:             # a preallocated sub-state (the friction estimator's)
            bad += _all_int(getattr(obj, s), f"{where}.{s}")
    elif type(obj) is not int:
        bad.append(f"{where}: {type(obj).__name__}")
    return bad


def _state_ints(st_obj) -> list[str]:
    return _all_int({s: getattr(st_obj, s) for s in type(st_obj).__slots__})


u16 = st.integers(0, 65535)
s16 = st.integers(-32768, 32767)
b01 = st.integers(0, 1)


@settings(max_examples=150, deadline=None)
@given(st.sampled_from(ABS_VARIANTS), st.sampled_from(["dry", "icy", "auto"]),
       st.lists(st.tuples(u16, u16, u16, b01, u16, u16, st.booleans(), st.booleans()), min_size=1, max_size=40))
def test_abs_state_and_outputs_are_int(variant, runway, seq):
    ctl = make_abs(load_calibration("abs", overrides={"variant": variant, "runway": runway}))
    s = ctl.init()
    for w1, w2, vx, wow, pd, pfb, v_ws, v_pb in seq:
        inp = {"WHEEL_SPEED": {"Omega1": w1, "Omega2": w2}, "AIRCRAFT_SPEED": {"Vx": vx, "WeightOnWheels": wow},
               "PILOT_BRAKE": {"PilotDemand": pd},
               "EMA_STATUS": {"PressureFb": pfb, "MotorCurrent": 0, "FltCmdTimeout": 0, "FltMotorFb": 0,
                              "FltOverCurrent": 0, "FltOverPressure": 0},
               "valid": {"WHEEL_SPEED": v_ws, "AIRCRAFT_SPEED": True, "PILOT_BRAKE": v_pb, "EMA_STATUS": True}}
        s2, out = ctl.step(s, inp)
        assert s2 is s                     # preallocated, mutated in place
        assert _all_int(out) == [] and _state_ints(s) == []
        assert 0 <= out["PRESSURE_CMD"]["PressureCmd"] <= 65535


EMA_CALS = (None, FW.parent / "calibration" / "ema-paper.toml")


@settings(max_examples=150, deadline=None)
@given(st.sampled_from(EMA_VARIANTS), st.sampled_from(EMA_CALS), st.sampled_from(["tracking", "filter"]),
       st.lists(st.tuples(u16, s16, s16, u16, st.booleans(), st.booleans()), min_size=1, max_size=40))
def test_ema_state_and_outputs_are_int(variant, cal_path, diff, seq):
    ctl = make_ema(load_calibration("ema", cal_path, overrides={"variant": variant, "differentiator": {"kind": diff}}))
    s = ctl.init()
    for pc, cur, w, ps, v_pc, v_fb in seq:
        inp = {"PRESSURE_CMD": {"PressureCmd": pc}, "MOTOR_FB": {"MotorCurrent": cur, "MotorSpeed": w, "PressureSensor": ps},
               "valid": {"PRESSURE_CMD": v_pc, "MOTOR_FB": v_fb}}
        s2, out = ctl.step(s, inp)
        assert s2 is s
        assert _all_int(out) == [] and _state_ints(s) == []
        assert -32768 <= out["MOTOR_CMD"]["CurrentCmd"] <= 32767
