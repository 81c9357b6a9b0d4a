"""The boundaries of ../shared/design.md, checked on the source: no import cycles between the project's modules
(lazy imports inside functions included), tools/canbus.py the only importer of `can`, firmware free of the
runtime."""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("tools", "firmware", "plant_sim", "design_models")


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
            out[name.removesuffix(".__init__")] = path
    return out


def imports(path: Path, known: dict) -> set[str]:
    """Every module of ours `path` imports, at the top or inside a function."""
    deps = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            for alias in node.names:
                sub = f"{node.module}.{alias.name}"
                deps.add(sub if sub in known else node.module)
        elif isinstance(node, ast.Import):
            deps.update(alias.name for alias in node.names)
    return deps


def test_no_import_cycles():
    known = modules()
    graph = {m: {d for d in imports(p, known) if d in known and d != m} for m, p in known.items()}
    cycles = []
    state: dict[str, int] = {}          # 1 on the current path, 2 done

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for d in sorted(graph[m]):
            if state.get(d) == 1:
                cycles.append(path[path.index(d):] + [d])
            elif d not in state:
                visit(d, path + [d])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_only_tools_canbus_imports_can():
    known = modules()
    importers = sorted(m for m, p in known.items()
                       if any(d == "can" or d.startswith("can.") for d in imports(p, {})))
    assert importers == ["tools.canbus"]


def test_firmware_imports_only_firmware():
    known = modules()
    for m, p in known.items():
        if m.startswith("firmware"):
            ours = {d.split(".")[0] for d in imports(p, known) if d.split(".")[0] in PACKAGES}
            assert ours <= {"firmware"}, (m, ours)
