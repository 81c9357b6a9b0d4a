"""Regression: a short stored scenario (dry, 30 m/s, 1.5 s, the real firmware) gives the stored bus.log byte
for byte, in MIL and as separate processes. A runtime change must not change a single frame; a change meant
to change frames regenerates the reference in its own commit (tests/data/make_reference.py)."""
from __future__ import annotations

import gzip
import sys

import pytest

sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent / "data"))
from make_reference import ARGS, REFERENCE  # noqa: E402


@pytest.mark.parametrize("mode", ["mil", "processes"])
def test_stored_short_run_bus_log_is_reproduced_byte_for_byte(abs_hil, tmp_path, mode):
    args = ARGS if mode == "mil" else [a for a in ARGS if a != "--mil"]
    proc = abs_hil(*args, "--out", tmp_path / "run")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    got = (tmp_path / "run" / "bus.log").read_bytes()
    want = gzip.decompress(REFERENCE.read_bytes())
    if got != want:
        a, b = got.splitlines(), want.splitlines()
        first = next((i for i, (x, y) in enumerate(zip(a, b)) if x != y), min(len(a), len(b)))
        pytest.fail(f"bus.log differs from the stored reference from line {first + 1} ({len(a)} vs {len(b)} lines); "
                    "if the change is meant to change frames, regenerate it: python tests/data/make_reference.py")
