"""Fuzzing: hypothesis on every decoder and validator (no crash, every bad frame counted), and (hil) a short
version of benchmarks/fuzz_bus.py against running nodes (the long one: `python benchmarks/fuzz_bus.py`)."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tools.frames import E2EConfig, BusDatabase, Frame, RxValidator
from tools.secoc import SecocRx, load_keys, secured_pdus

DB = BusDatabase()
KEYS = load_keys(None)
frames = st.builds(Frame, st.integers(0, 0x7FF), st.binary(max_size=8), st.integers(0, 15), st.sampled_from(["brake", "actuator"]),
                   st.just(0.0), st.booleans(), st.booleans(), st.booleans())


@pytest.mark.parametrize("name", sorted(DB.by_name))
@settings(max_examples=100, deadline=None)
@given(data=st.binary(min_size=0, max_size=8))
def test_every_decoder_takes_any_bytes_of_its_length(name, data):
    codec = DB[name]
    payload = (data + bytes(8))[: codec.length]
    raw = codec.decode(payload)
    assert set(codec.signal_names) <= set(raw)
    codec.crc_ok(payload)


@settings(max_examples=300, deadline=None)
@given(batch=st.lists(frames, max_size=30), tick=st.integers(0, 10**5))
def test_validators_never_crash_and_count_every_rejection(batch, tick):
    for node in ("ABS", "EMA", ("PLANT", "MOTOR_DRIVE")):
        names = list(secured_pdus(DB))
        rx = RxValidator(DB, node, e2e=E2EConfig(), secoc=SecocRx(DB, KEYS, names))
        accepted = 0
        for k, f in enumerate(batch):
            if rx.accept(f, tick + k) is not None:
                accepted += 1
            for msg in {e.codec.name for e in rx.rx.values()}:
                rx.valid(msg, tick + k)
        assert sum(rx.rejected_by_reason().values()) == rx.frames_rejected
        assert accepted + rx.frames_rejected <= len(batch) + sum(len(e.pending) for e in rx.rx.values()) + len(batch)


@pytest.mark.hil
def test_short_fuzz_is_reproducible(tmp_path):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import fuzz_bus

    r = fuzz_bus.fuzz_run(tmp_path / "fuzz", frames=4000, seed=2, per_tick=20)
    assert r["injected"] >= 4000
    assert r["crashes"] == 0 and r["out_of_range_commands"] == 0, r
    assert r["all_rejections_counted"] and r["frames_lost"] == 0, r
    r2 = fuzz_bus.fuzz_run(tmp_path / "again", frames=4000, seed=2, per_tick=20)
    assert {k: v for k, v in r2.items() if k != "wall_s"} == {k: v for k, v in r.items() if k != "wall_s"}
    assert (tmp_path / "again" / "bus.log").read_bytes() == (tmp_path / "fuzz" / "bus.log").read_bytes()


@pytest.mark.hil
def test_short_fuzz_against_node_processes(tmp_path):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import fuzz_bus

    r = fuzz_bus.fuzz_run(tmp_path / "fuzz", frames=4000, seed=2, per_tick=20, processes=True)
    assert r["injected"] >= 4000
    assert r["crashes"] == 0 and r["out_of_range_commands"] == 0, r
    assert r["all_rejections_counted"] and r["frames_lost"] == 0, r
