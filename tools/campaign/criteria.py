"""Pass/fail criteria: expressions over metric names and constants, parsed with `ast` and evaluated by a
small interpreter. Allowed: names, numbers, comparisons (chains too), and/or/not, + - * / // % **, unary
-/+, abs(), min(), max(). Nothing else (no attributes, calls of other functions, subscripts, strings)."""
from __future__ import annotations

import ast
import math
import operator
from typing import Mapping

_BIN = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul, ast.Div: operator.truediv,
        ast.FloorDiv: operator.floordiv, ast.Mod: operator.mod, ast.Pow: operator.pow}
_CMP = {ast.Lt: operator.lt, ast.LtE: operator.le, ast.Gt: operator.gt, ast.GtE: operator.ge,
        ast.Eq: operator.eq, ast.NotEq: operator.ne}
_UNARY = {ast.USub: operator.neg, ast.UAdd: operator.pos, ast.Not: operator.not_}
_FUNCS = {"abs": abs, "min": min, "max": max}


class CriterionError(ValueError):
    """A criterion that is not a valid expression (message says what is allowed)."""


class MissingMetric(Exception):
    """A metric the criterion needs has no value in this run (e.g. no stop within the duration)."""

    def __init__(self, name: str):
        super().__init__(name)
        self.name = name


def parse(expr: str) -> ast.Expression:
    if not isinstance(expr, str) or not expr.strip():
        raise CriterionError("a criterion must be a non-empty string, e.g. \"max_slip_above_10ms < lambda_max\"")
    try:
        tree = ast.parse(expr.strip(), mode="eval")
    except SyntaxError as exc:
        raise CriterionError(f"criterion {expr!r} is not a valid expression ({exc.msg}); "
                             "write e.g. \"max_slip_above_10ms < lambda_max and stop_distance_m < 1500\"") from None
    for node in ast.walk(tree):
        if isinstance(node, (ast.Expression, ast.Name, ast.Load, ast.BoolOp, ast.And, ast.Or, ast.Compare,
                             ast.BinOp, ast.UnaryOp)) or type(node) in _BIN or type(node) in _CMP \
                or type(node) in _UNARY:
            continue
        if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)) \
                and not isinstance(node.value, bool):
            continue
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in _FUNCS \
                and not node.keywords:
            continue
        raise CriterionError(f"criterion {expr!r}: {type(node).__name__} is not allowed; use metric names, "
                             "numbers, comparisons, and/or/not, arithmetic and abs/min/max")
    return tree


def names(expr: str) -> set[str]:
    tree = parse(expr)
    called = {id(n.func) for n in ast.walk(tree) if isinstance(n, ast.Call)}
    return {n.id for n in ast.walk(tree) if isinstance(n, ast.Name) and id(n) not in called}


def evaluate(expr: str, values: Mapping[str, object]) -> bool:
    """True/False; raises MissingMetric when a needed name is None or NaN in `values`."""
    return bool(_eval(parse(expr).body, values))


def _eval(node: ast.AST, env: Mapping[str, object]):
    if isinstance(node, ast.Constant):
        return node.value
    if isinstance(node, ast.Name):
        if node.id not in env:
            raise MissingMetric(node.id)
        v = env[node.id]
        if v is None or (isinstance(v, float) and math.isnan(v)):
            raise MissingMetric(node.id)
        return v
    if isinstance(node, ast.BoolOp):
        if isinstance(node.op, ast.And):
            return all(_eval(v, env) for v in node.values)
        return any(_eval(v, env) for v in node.values)
    if isinstance(node, ast.UnaryOp):
        return _UNARY[type(node.op)](_eval(node.operand, env))
    if isinstance(node, ast.BinOp):
        left, right = _eval(node.left, env), _eval(node.right, env)
        if isinstance(node.op, ast.Pow) and abs(right) > 100:
            raise CriterionError("exponent too large in a criterion")
        return _BIN[type(node.op)](left, right)
    if isinstance(node, ast.Compare):
        left = _eval(node.left, env)
        for op, comp in zip(node.ops, node.comparators):
            right = _eval(comp, env)
            if not _CMP[type(op)](left, right):
                return False
            left = right
        return True
    if isinstance(node, ast.Call):
        return _FUNCS[node.func.id](*(_eval(a, env) for a in node.args))
    raise CriterionError(f"{type(node).__name__} is not allowed in a criterion")


def margin(expr: str, values: Mapping[str, object]) -> tuple[float | None, float | None]:
    """(margin, relative margin) of a criterion: how far it is from failing, in the units of its left side: `a <= b`,
    `a < b`: b - a; `a >= b`, `a > b`: a - b; `a == b`: -|a - b| (0 when it holds exactly); `x and y`: the smaller;
    relative: the margin over |b| (None when b is 0). (None, None) for anything else (or, not, chains)."""
    return _margin(parse(expr).body, values)


def _margin(node: ast.AST, env: Mapping[str, object]) -> tuple[float | None, float | None]:
    if isinstance(node, ast.BoolOp) and isinstance(node.op, ast.And):
        parts = [_margin(v, env) for v in node.values]
        if any(m is None for m, _ in parts):
            return None, None
        worst = min(parts, key=lambda p: p[0] if p[1] is None else p[1])
        return worst
    if not (isinstance(node, ast.Compare) and len(node.ops) == 1):
        return None, None
    try:
        a, b = float(_eval(node.left, env)), float(_eval(node.comparators[0], env))
    except (MissingMetric, TypeError, ValueError):
        return None, None
    op = type(node.ops[0])
    m = {ast.Lt: b - a, ast.LtE: b - a, ast.Gt: a - b, ast.GtE: a - b, ast.Eq: 0.0 - abs(a - b)}.get(op)
    if m is None:
        return None, None
    return m, (m / abs(b) if b != 0 else None)
