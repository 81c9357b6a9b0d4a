"""`abs-hil run`: lockstep determinism (multi-process == multi-process == MIL, byte for byte), the run's
summary, and the output files as other tools read them (python-can, cantools, CSV readers)."""
from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import can
import pytest

from tools.frames import TICK_MESSAGES, BusDatabase
from tools.nodes.recorder import LOG_EPOCH_S

REPO = Path(__file__).resolve().parents[1]
DB = BusDatabase()
DURATION = 0.3
TICKS = int(round(DURATION * 1000)) + 1            # ticks 0..300, the last one carries StopRequest
PLANT_COLUMNS = ["t", "v_x", "omega", "slip", "mu", "n_b", "p_brake", "x"]
SUMMARY_KEYS = ("transport", "time_mode", "sim_time_s", "wall_time_s", "stop_time_s", "stop_distance_m",
                "max_slip", "max_slip_all_speeds", "max_slip_above_10ms", "max_slip_active", "deadline_misses",
                "frames_rejected", "nodes")
NODE_KEYS = ("name", "pid", "exit_code", "frames_tx", "frames_rx", "frames_rejected")

pytestmark = pytest.mark.usefixtures("stub_controllers")


def abs_hil_run(out: Path, *extra: str, cal: list[str]) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, "-m", "tools", "run", "--duration", str(DURATION), "--out", str(out),
                           *cal, *extra], cwd=REPO, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr
    return proc


@pytest.fixture(scope="module")
def runs_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("runs")


@pytest.fixture(scope="module")
def run_a(runs_dir, stub_controllers):
    abs_hil_run(runs_dir / "A", cal=stub_controllers)
    return runs_dir / "A"


@pytest.fixture(scope="module")
def run_b(runs_dir, stub_controllers, run_a):
    abs_hil_run(runs_dir / "B", cal=stub_controllers)
    return runs_dir / "B"


@pytest.fixture(scope="module")
def run_mil(runs_dir, stub_controllers):
    abs_hil_run(runs_dir / "MIL", "--mil", cal=stub_controllers)
    return runs_dir / "MIL"


@pytest.fixture(scope="module")
def run_mil_virtual(runs_dir, stub_controllers):
    abs_hil_run(runs_dir / "MIL-virtual", "--mil", "-i", "virtual", cal=stub_controllers)
    return runs_dir / "MIL-virtual"


@pytest.fixture(scope="module", params=["bus.asc", "bus.blf"])
def run_mil_other_log(request, runs_dir, stub_controllers):
    out = runs_dir / f"MIL-{request.param}"
    abs_hil_run(out, "--mil", "--log-name", request.param, cal=stub_controllers)
    return out / request.param


def frames_of(path: Path) -> list[can.Message]:
    return list(can.LogReader(str(path)))


def csv_rows(path: Path) -> tuple[list[str], list[dict]]:
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        return list(reader.fieldnames), list(reader)


# ------------------------------------------------------------------------------------------ determinism
@pytest.mark.hil
def test_two_lockstep_runs_give_byte_identical_outputs(run_a, run_b):
    for name in ("bus.log", "plant.csv", "signals.csv"):
        assert (run_a / name).read_bytes() == (run_b / name).read_bytes(), name
    assert (run_a / "bus.log").stat().st_size > 0


@pytest.mark.hil
def test_mil_gives_the_same_bus_log_as_separate_processes(run_a, run_mil):
    for name in ("bus.log", "plant.csv", "signals.csv"):
        assert (run_mil / name).read_bytes() == (run_a / name).read_bytes(), name


def test_mil_on_python_can_virtual_gives_the_same_outputs_as_the_in_process_router(run_mil, run_mil_virtual):
    """The transport only moves frames: the router and python-can's virtual interface give one run."""
    for name in ("bus.log", "plant.csv", "signals.csv"):
        assert (run_mil_virtual / name).read_bytes() == (run_mil / name).read_bytes(), name


# ------------------------------------------------------------------------------------------ summary
@pytest.mark.hil
def test_summary_of_a_multi_process_run(run_a):
    s = json.loads((run_a / "summary.json").read_text())
    for key in SUMMARY_KEYS:
        assert key in s, key
    assert s["transport"] == "abs_hil_local" and s["time_mode"] == "lockstep"
    assert s["sim_time_s"] == pytest.approx(DURATION) and s["wall_time_s"] > 0
    assert s["deadline_misses"] == 0 and s["frames_rejected"] == 0 and not s.get("failure")
    assert 0.0 <= s["max_slip_all_speeds"] <= 1.0
    assert s["max_slip"] == s["max_slip_all_speeds"]         # the old name, kept for one release
    nodes = {n["name"]: n for n in s["nodes"]}
    assert set(nodes) == {"plant", "abs", "ema"}
    for n in nodes.values():
        for key in NODE_KEYS:
            assert key in n, (n["name"], key)
        assert n["exit_code"] == 0 and n["frames_rejected"] == 0 and n["frames_tx"] > 0
    pids = [n["pid"] for n in nodes.values()]
    assert len(set(pids)) == 3 and os.getpid() not in pids and all(isinstance(p, int) for p in pids)
    # not stopped in 0.3 s from 72 m/s: the distance is where the aircraft is at the end
    _, plant = csv_rows(run_a / "plant.csv")
    assert s["stop_time_s"] is None
    assert s["stop_distance_m"] == pytest.approx(float(plant[-1]["x"]), rel=1e-6)


@pytest.mark.hil
def test_frame_counts_in_summary_add_up_with_the_bus_log(run_a):
    s = json.loads((run_a / "summary.json").read_text())
    nodes = {n["name"]: n for n in s["nodes"]}
    log = frames_of(run_a / "bus.log")
    tx = [m for m in log if not m.is_rx]
    assert len(tx) == nodes["plant"]["frames_tx"]
    # the bus lost nothing: the plant heard every frame the controllers sent
    assert nodes["plant"]["frames_rx"] == nodes["abs"]["frames_tx"] + nodes["ema"]["frames_tx"]
    assert len(log) == nodes["plant"]["frames_tx"] + nodes["plant"]["frames_rx"]
    own = {node: {c.frame_id for c in DB.sent_by(node.upper())} for node in ("abs", "ema")}
    heard = {"abs": [m for m in log if m.channel == "brake" and m.arbitration_id not in own["abs"]],
             "ema": [m for m in log if m.arbitration_id not in own["ema"]]}
    for node in ("abs", "ema"):
        # every frame on its buses but the last tick's replies (it may exit before they arrive)
        last_replies = [m for m in heard[node] if m.timestamp - LOG_EPOCH_S > DURATION]
        assert len(heard[node]) - len(last_replies) <= nodes[node]["frames_rx"] <= len(heard[node]), node


@pytest.mark.hil
def test_summary_log_frames_counts_every_logged_frame(run_a):
    s = json.loads((run_a / "summary.json").read_text())
    assert s["log_frames"] == len(frames_of(run_a / "bus.log"))


def test_summary_log_frames_counts_every_logged_frame_mil(run_mil):
    s = json.loads((run_mil / "summary.json").read_text())
    assert s["log_frames"] == len(frames_of(run_mil / "bus.log"))
    assert s["transport"] == "inprocess" and s["time_mode"] == "lockstep"


# ------------------------------------------------------------------------------------------ bus.log
def test_bus_log_frames_at_dbc_rates_with_intact_e2e(run_mil):
    log = frames_of(run_mil / "bus.log")
    by_id: dict[int, list[can.Message]] = {}
    for m in log:
        by_id.setdefault(m.arbitration_id, []).append(m)
    assert set(by_id) == {c.frame_id for c in DB.cyclic}, "a run without a tester or master sends no service frame"
    for fid, msgs in by_id.items():
        codec = DB.by_id[fid]
        period = codec.cycle_ms
        assert len(msgs) == len(range(0, TICKS, period)), codec.name
        assert all(m.channel == codec.bus for m in msgs), codec.name
        assert all(m.dlc == codec.length and not m.is_extended_id for m in msgs), codec.name
        if codec.e2e:
            assert all(codec.crc_ok(bytes(m.data)) for m in msgs), codec.name
            assert [m.data[1] & 0xF for m in msgs] == [k % 16 for k in range(len(msgs))], codec.name


def test_bus_log_is_in_simulated_time(run_mil):
    log = frames_of(run_mil / "bus.log")
    plant_ids = {c.frame_id for c in DB.sent_by("PLANT") + DB.sent_by("MOTOR_DRIVE")}
    ticks = [m for m in log if m.arbitration_id == DB[TICK_MESSAGES["brake"]].frame_id]
    assert [int.from_bytes(m.data[:4], "little") for m in ticks] == list(range(TICKS))
    assert [m.data[4] & 1 for m in ticks] == [0] * (TICKS - 1) + [1]          # stop on the last tick only
    assert log[0].timestamp == LOG_EPOCH_S              # a fixed, non-zero epoch (can-utils take 0 for unset)
    for m in log:
        t = m.timestamp - LOG_EPOCH_S
        k = round(t * 1000 - (0 if m.arbitration_id in plant_ids else 0.5))
        assert t == pytest.approx(k / 1000 + (0 if m.arbitration_id in plant_ids else 0.0005), abs=1e-6)
        assert m.is_rx == (m.arbitration_id not in plant_ids)               # T: the plant's own, R: replies
    assert [m.timestamp for m in log] == sorted(m.timestamp for m in log)


def test_bus_log_decodes_with_cantools_line_by_line(run_mil):
    text = (run_mil / "bus.log").read_text()
    proc = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", str(DB.path)],
                          input=text, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert len(lines) == len(text.splitlines()) > 0
    names = tuple(f":: {name}(" for name in DB.by_name)
    bad = [line for line in lines if not any(n in line for n in names)]
    assert not bad, bad[:3]


def test_bus_log_converts_with_python_can_logconvert(run_mil, tmp_path):
    out = tmp_path / "converted.asc"
    proc = subprocess.run([sys.executable, "-m", "can.logconvert", str(run_mil / "bus.log"), str(out)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    a, b = frames_of(run_mil / "bus.log"), frames_of(out)
    assert [(m.arbitration_id, bytes(m.data)) for m in a] == [(m.arbitration_id, bytes(m.data)) for m in b]


def _same_frames(log_path: Path, other: Path) -> None:
    a, b = frames_of(log_path), frames_of(other)
    assert len(b) == len(a) > 0
    for x, y in zip(a, b):
        assert (x.arbitration_id, bytes(x.data), x.dlc, x.is_extended_id, x.is_rx) == \
               (y.arbitration_id, bytes(y.data), y.dlc, y.is_extended_id, y.is_rx)
        # relative to the first frame: python-can's ASC reader gives times from the file's start
        assert y.timestamp - b[0].timestamp == pytest.approx(x.timestamp - a[0].timestamp, abs=1e-5)


def test_asc_and_blf_logs_hold_the_same_frames(run_mil, run_mil_other_log):
    _same_frames(run_mil / "bus.log", run_mil_other_log)


def test_asc_and_blf_logs_keep_the_two_buses_apart(run_mil_other_log):
    channels: dict[str, set] = {"brake": set(), "actuator": set()}
    for m in frames_of(run_mil_other_log):
        channels[DB.by_id[m.arbitration_id].bus].add(m.channel)
    assert len(channels["brake"]) == len(channels["actuator"]) == 1
    assert channels["brake"].isdisjoint(channels["actuator"])


def test_signals_csv_also_for_asc_and_blf_logs(run_mil_other_log):
    assert (run_mil_other_log.parent / "signals.csv").exists()


# ------------------------------------------------------------------------------------------ CSVs
def test_signals_csv_one_row_per_tick_with_message_signal_columns(run_mil):
    header, rows = csv_rows(run_mil / "signals.csv")
    expected = [f"{c.name}.{s}" for c in DB.cyclic
                if c.name not in TICK_MESSAGES.values() for s in c.signal_names + (("Counter",) if c.e2e else ())]
    assert header[:2] == ["t", "tick"] and sorted(header[2:]) == sorted(expected)
    assert len(rows) == TICKS
    assert [int(r["tick"]) for r in rows] == list(range(TICKS))
    assert all(float(r["t"]) == pytest.approx(int(r["tick"]) / 1000, abs=1e-9) for r in rows)
    assert all("Crc" not in col for col in header)


def test_signals_csv_physical_values_follow_the_plant(run_mil):
    _, sig = csv_rows(run_mil / "signals.csv")
    _, truth = csv_rows(run_mil / "plant.csv")
    assert len(sig) == len(truth)
    assert float(sig[0]["AIRCRAFT_SPEED.Vx"]) == pytest.approx(72.0)
    assert float(sig[0]["PILOT_BRAKE.PilotDemand"]) == pytest.approx(150.0)
    for s, p in zip(sig, truth):
        # the sensor on the bus tracks the truth to within its quantisation and one 2 ms cycle
        assert abs(float(s["AIRCRAFT_SPEED.Vx"]) - float(p["v_x"])) < 0.02
        assert abs(float(s["WHEEL_SPEED.Omega1"]) - float(p["omega"])) < 0.1


def test_plant_csv_columns_and_time_base(run_mil):
    header, rows = csv_rows(run_mil / "plant.csv")
    assert header[:8] == PLANT_COLUMNS
    assert len(rows) == TICKS
    t = [float(r["t"]) for r in rows]
    assert t[0] == 0.0 and t[-1] == pytest.approx(DURATION)
    assert all(b - a == pytest.approx(0.001, abs=1e-9) for a, b in zip(t, t[1:]))
    v = [float(r["v_x"]) for r in rows]
    x = [float(r["x"]) for r in rows]
    assert v[0] == 72.0 and all(b <= a for a, b in zip(v, v[1:]))              # no thrust: never speeds up
    assert x[0] == 0.0 and all(b > a for a, b in zip(x, x[1:]))
    # distance is the integral of speed (trapezoid, 1 ms steps)
    integral = sum(0.0005 * (a + b) for a, b in zip(v, v[1:]))
    assert x[-1] == pytest.approx(integral, rel=1e-3)
