"""`abs-hil a2l --ecu abs|ema --out FILE`: the A2L is parsed without errors by a2ltool (docs/xcp.md: why this
library), and what a2ltool parsed holds every symbol of the symbol table with its address, limits and conversion,
and the DBC's XCP identifiers."""
from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tools.xcp import can_ids, ecu_symbols

A2LTOOL = shutil.which("a2ltool", path=str(Path(sys.executable).parent)) or shutil.which("a2ltool")
BLOCK = re.compile(r"^\s*(Measurement|Characteristic|CompuMethod) \{$", re.M)


def parsed_items(text: str) -> dict[str, dict[str, dict]]:
    """a2ltool's parse of the file (its --debug-print dump): kind -> name -> fields."""
    out: dict[str, dict[str, dict]] = {"Measurement": {}, "Characteristic": {}, "CompuMethod": {}}
    starts = [(m.start(), m.group(1)) for m in BLOCK.finditer(text)]
    for (start, kind), (end, _) in zip(starts, starts[1:] + [(len(text), None)]):
        chunk = text[start:end]
        fields: dict = {}
        for key, value in re.findall(r"^\s*(\w+): ([^{\n]+?),?$", chunk, re.M):
            fields.setdefault(key, value)                 # the item's own fields come first
        fields["read_only"] = "ReadOnly" in chunk
        address = re.search(r"address: (\d+)", chunk)
        fields["address"] = int(address.group(1)) if address else None
        factor = re.search(r"a: ([-\d.e]+)", chunk)
        fields["a"] = float(factor.group(1)) if factor else None
        out[kind][fields["name"].strip('"')] = fields
    return out


@pytest.fixture(scope="module", params=["abs", "ema"])
def a2l(request, tmp_path_factory):
    if A2LTOOL is None:
        pytest.fail("a2ltool is not installed: pip install -e '.[test]'", pytrace=False)
    out = tmp_path_factory.mktemp("a2l") / f"{request.param}.a2l"
    proc = subprocess.run([sys.executable, "-m", "tools", "a2l", "--ecu", request.param, "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return request.param, out


def test_a2ltool_parses_it_strictly_without_a_problem(a2l):
    _, path = a2l
    proc = subprocess.run([A2LTOOL, "--strict", "--check", str(path)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "No problems found" in proc.stdout, proc.stdout + proc.stderr


def test_every_symbol_with_its_address_limits_and_conversion(a2l):
    ecu, path = a2l
    dump = subprocess.run([A2LTOOL, "--debug-print", str(path)], capture_output=True, text=True, timeout=120)
    assert dump.returncode == 0, dump.stderr
    items = parsed_items(dump.stdout)
    table, _ = ecu_symbols(ecu)
    compu = items["CompuMethod"]
    assert len(items["Measurement"]) == len(table.measurements)
    for m in table.measurements:
        got = items["Measurement"][m.name]
        assert got["address"] == m.address, m.name
        assert (float(got["lower_limit"]), float(got["upper_limit"])) == (m.lo, m.hi), m.name
        conversion = compu[got["conversion"].strip('"')]
        assert conversion["a"] == 2.0 ** -m.frac and conversion["unit"].strip('"') == m.unit, m.name
    assert len(items["Characteristic"]) == len(table.characteristics)
    for c in table.characteristics:
        got = items["Characteristic"][c.name]
        assert got["address"] == c.address, c.name
        assert (float(got["lower_limit"]), float(got["upper_limit"])) == (c.lo, c.hi), c.name
        assert got["read_only"] == c.read_only, c.name
        assert compu[got["conversion"].strip('"')]["a"] == 1.0, c.name
    blf_k1 = items["Characteristic"].get("blf.k1") if ecu == "abs" else items["Characteristic"]["pftsmc.k2"]
    assert float(blf_k1["upper_limit"]) == 10000.0


def test_the_xcp_identifiers_are_the_dbcs(a2l):
    ecu, path = a2l
    proc = subprocess.run([A2LTOOL, str(path), "--show-xcp"], capture_output=True, text=True, timeout=120)
    ids = can_ids(ecu)
    shown = dict(re.findall(r"CAN id (master|slave): 0x([0-9a-fA-F]+)", proc.stdout))
    assert {k: int(v, 16) for k, v in shown.items()} == {"master": ids["master"], "slave": ids["slave"]}, \
        proc.stdout
