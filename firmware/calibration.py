"""Calibration validation and the one-time float -> Q-integer conversion (make time, never in a step).

The node runner loads one TOML file per node (calibration/abs.toml, calibration/ema.toml) and hands
the resulting dict to ``make_abs`` / ``make_ema``. Those validate every key they use through
:class:`Cal` and convert it to integers once. A bad value raises :class:`CalibrationError` with one
sentence naming the key and what is allowed.

This is the only firmware module that touches Python floats (the TOML values); nothing in it runs
inside a controller step.
"""
from __future__ import annotations

import math
from contextlib import contextmanager
from typing import Any, Iterator, Mapping


class CalibrationError(ValueError):
    """A bad calibration value (the message names the key and what is allowed)."""


_MISSING = object()
_recorders: list[dict] = []


@contextmanager
def recording_checks() -> Iterator[dict]:
    """Collect every numeric key the validation checks while the block runs (a make-time conversion such as
    make_abs), as {key: Check}: the limits the ECU's symbol table gives its characteristics, so that the
    validation stays their one source."""
    found: dict[str, Check] = {}
    _recorders.append(found)
    try:
        yield found
    finally:
        _recorders.remove(found)


class Check:
    """One validated key: `kind` "num" | "integer" | "flag", its limits (None: unbounded), open ends, the value
    it had (or its default)."""

    __slots__ = ("kind", "lo", "hi", "lo_open", "hi_open", "value")

    def __init__(self, kind: str, lo, hi, lo_open: bool, hi_open: bool, value) -> None:
        self.kind, self.lo, self.hi, self.lo_open, self.hi_open, self.value = kind, lo, hi, lo_open, hi_open, value


def _note(key: str, check: Check) -> None:
    for found in _recorders:
        old = found.get(key)
        if old is None or (old.lo is None and old.hi is None):     # a repeated read without limits keeps them
            found[key] = check


def make_time(fn):
    """Mark a function as make-time only (calibration conversion, table building): it may use floats.

    The float-free test (tests/test_firmware_nofloat.py) scans every other function of firmware/.
    """
    fn.__make_time__ = True
    return fn


class Cal:
    """Typed access to a nested calibration dict by dotted key, with range checks."""

    def __init__(self, data: Mapping[str, Any], source: str = "calibration"):
        if not isinstance(data, Mapping):
            raise CalibrationError(f"{source}: the calibration must be a table of keys, got {type(data).__name__}")
        self.data = data
        self.source = source

    def raw(self, key: str, default: Any = _MISSING) -> Any:
        node: Any = self.data
        for part in key.split("."):
            if not isinstance(node, Mapping) or part not in node:
                if default is not _MISSING:
                    return default
                raise CalibrationError(f"{self.source}: key '{key}' is missing")
            node = node[part]
        return node

    def num(self, key: str, lo: float | None = None, hi: float | None = None, *,
            lo_open: bool = False, hi_open: bool = False, default: Any = _MISSING) -> float:
        v = self.raw(key, default)
        lo_s = "(" if lo_open else "["
        hi_s = ")" if hi_open else "]"
        rng = f"{lo_s}{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}{hi_s}"
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise CalibrationError(f"{self.source}: key '{key}' must be a finite number in {rng}, got {v!r}")
        if (lo is not None and (v < lo or (lo_open and v == lo))) or \
           (hi is not None and (v > hi or (hi_open and v == hi))):
            raise CalibrationError(f"{self.source}: key '{key}' must be in {rng}, got {v!r}")
        if _recorders:
            _note(key, Check("num", lo, hi, lo_open, hi_open, float(v)))
        return float(v)

    def integer(self, key: str, lo: int, hi: int, default: Any = _MISSING) -> int:
        v = self.raw(key, default)
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise CalibrationError(f"{self.source}: key '{key}' must be an integer in [{lo}, {hi}], got {v!r}")
        if _recorders:
            _note(key, Check("integer", lo, hi, False, False, v))
        return v

    def choice(self, key: str, allowed: tuple[str, ...], default: Any = _MISSING) -> str:
        v = self.raw(key, default)
        if v not in allowed:
            raise CalibrationError(f"{self.source}: key '{key}' must be one of {', '.join(repr(a) for a in allowed)}, got {v!r}")
        return v

    def flag(self, key: str, default: Any = _MISSING) -> bool:
        v = self.raw(key, default)
        if not isinstance(v, bool):
            raise CalibrationError(f"{self.source}: key '{key}' must be true or false, got {v!r}")
        if _recorders:
            _note(key, Check("flag", 0, 1, False, False, v))
        return v

    def table(self, key: str) -> Mapping[str, Any]:
        v = self.raw(key)
        if not isinstance(v, Mapping) or not v:
            raise CalibrationError(f"{self.source}: key '{key}' must be a non-empty table")
        return v

    def q(self, key: str, frac: int, lo: float | None = None, hi: float | None = None, **kw: Any) -> int:
        """Validated number converted to Q(frac), checked to fit int32."""
        return to_q(self.num(key, lo, hi, **kw), frac, key, self.source)


def to_q(value: float, frac: int, key: str = "value", source: str = "calibration") -> int:
    """round(value * 2**frac), rejected if it does not fit int32 (make time only)."""
    q = int(round(value * (1 << frac))) if frac >= 0 else int(round(value / (1 << -frac)))
    if not -(1 << 31) <= q < (1 << 31):
        raise CalibrationError(f"{source}: key '{key}' = {value!r} does not fit its fixed-point format Q{frac} in int32")
    return q


def from_q(raw: int, frac: int) -> float:
    """Physical value of a Q(frac) integer (test and tool side)."""
    return raw / (1 << frac)


def burckhardt(c1: float, c2: float, c3: float, lam: float) -> float:
    """mu(lambda) of Eq 37 (make-time helper, e.g. for checks of the runway table)."""
    return c1 * (1.0 - math.exp(-c2 * lam)) - c3 * lam
