"""Fault injection: parsing, the frame injector, sensor faults, the E2E state machine, and (hil) a killed
EMA mid-braking detected by the ABS within the documented time, with an intact log and 0 frames lost."""
from __future__ import annotations

import json

import pytest

from tools.errors import UserError
from tools.faults import FaultInjector, SensorFaults, parse_faults, runway_with_jumps
from tools.frames import BusDatabase, E2EConfig, Frame, RxValidator

DB = BusDatabase()


def test_parse_names_the_table_and_field():
    with pytest.raises(UserError, match=r"faults\[0\]: type = 'explode'"):
        parse_faults([{"type": "explode"}])
    with pytest.raises(UserError, match="unknown field"):
        parse_faults([{"type": "drop", "message": "PRESSURE_CMD", "probabilty": 0.5}])
    with pytest.raises(UserError, match="message"):
        parse_faults([{"type": "drop", "message": "NOPE"}])
    f = parse_faults([{"type": "drop", "message": "PRESSURE_CMD", "start": 1.0}])[0]
    assert f["end"] is None and f["probability"] == 1.0


def test_injector_drop_duplicate_delay_reorder_corrupt_deterministic():
    fid = DB["PRESSURE_CMD"].frame_id
    names = {fid: "PRESSURE_CMD"}
    frame = lambda k: ("brake", fid, bytes([k] * 8))     # noqa: E731
    inj = FaultInjector(parse_faults([{"type": "drop", "message": "PRESSURE_CMD", "start": 0.002, "end": 0.004}]), "abs", names)
    assert [len(inj.apply(t, [frame(t)])) for t in range(6)] == [1, 1, 0, 0, 1, 1]
    inj = FaultInjector(parse_faults([{"type": "duplicate", "message": "PRESSURE_CMD"}]), "abs", names)
    assert inj.apply(0, [frame(0)]) == [frame(0), frame(0)]
    inj = FaultInjector(parse_faults([{"type": "delay", "message": "PRESSURE_CMD", "delay_ms": 3}]), "abs", names)
    assert inj.apply(0, [frame(0)]) == [] and inj.apply(3, [frame(3)]) == [frame(0)]
    inj = FaultInjector(parse_faults([{"type": "reorder", "message": "PRESSURE_CMD"}]), "abs", names)
    assert inj.apply(0, [frame(0)]) == [] and inj.apply(1, [frame(1)]) == [frame(1), frame(0)]
    runs = []
    for _ in range(2):
        inj = FaultInjector(parse_faults([{"type": "corrupt", "message": "PRESSURE_CMD", "probability": 0.5}]), "abs", names, seed=3)
        runs.append([inj.apply(t, [frame(t)]) for t in range(50)])
    assert runs[0] == runs[1] and any(r != [frame(t)] for t, r in enumerate(runs[0]))


def test_sensor_faults_change_values_before_encoding():
    sf = SensorFaults(parse_faults([{"type": "stuck", "sensor": "wheel_speed", "wheel": 1, "start": 0.001},
                                    {"type": "offset", "sensor": "pressure", "value": 100.0}]))
    v = sf.apply(0, {"WHEEL_SPEED": {"Omega1": 10.0, "Omega2": 10.0}, "MOTOR_FB": {"PressureSensor": 5.0, "MotorCurrent": 0.0}})
    assert v["MOTOR_FB"]["PressureSensor"] == 105.0 and v["WHEEL_SPEED"]["Omega1"] == 10.0
    sf.apply(1, {"WHEEL_SPEED": {"Omega1": 9.0, "Omega2": 9.0}})
    v = sf.apply(2, {"WHEEL_SPEED": {"Omega1": 8.0, "Omega2": 8.0}})
    assert v["WHEEL_SPEED"] == {"Omega1": 9.0, "Omega2": 8.0}


def test_mu_jump_is_a_runway_segment():
    assert runway_with_jumps("dry", parse_faults([{"type": "mu_jump", "at_m": 400, "to": "icy"}])) == "dry,400:icy"


def test_e2e_state_machine_error_window_and_recovery():
    rx = RxValidator(DB, "ABS", e2e=E2EConfig(window=10, max_errors=2, recovery=3))
    codec = DB["AIRCRAFT_SPEED"]
    good = lambda k: Frame(codec.frame_id, codec.encode({"Vx": 100}, k), codec.length, "brake")   # noqa: E731
    tick, k = 0, 0
    for _ in range(10):
        rx.accept(good(k), tick); k += 1; tick += 2
        assert rx.valid("AIRCRAFT_SPEED", tick)
    bad = Frame(codec.frame_id, bytes(4), 4, "brake")
    for _ in range(3):                                   # 3 cycles with only bad frames: > max_errors
        rx.accept(bad, tick); tick += 2
        rx.valid("AIRCRAFT_SPEED", tick)
    assert rx.state("AIRCRAFT_SPEED") == "INVALID" and not rx.valid("AIRCRAFT_SPEED", tick)
    states = []
    for _ in range(4):
        rx.accept(good(k), tick); k += 1; tick += 2
        states.append(rx.valid("AIRCRAFT_SPEED", tick))
    assert states == [False, False, True, True]          # recovery after 3 consecutive good cycles
    assert rx.rejected_by_reason()["crc"] == 3


@pytest.mark.hil
def test_killed_ema_is_detected_by_the_abs_and_the_log_is_complete(tmp_path, abs_hil):
    faults = tmp_path / "kill.toml"
    faults.write_text('[[faults]]\ntype = "kill"\nnode = "ema"\nstart = 0.6\n')
    out = tmp_path / "run"
    r = abs_hil("run", "--speed", "40", "--duration", "1.2", "--faults", faults, "--tick-timeout", "0.2",
                "--out", out, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "node ema" in r.stdout and "kill as planned" in r.stdout
    s = json.loads((out / "summary.json").read_text())
    row = s["faults_report"][1]
    assert row["detector"] == "ABS_STATUS.FltEmaStatus"
    assert row["detection_latency_ms"] is not None and row["detection_latency_ms"] <= 10
    assert s["faults_report"][0]["run"]["frames_lost"] == 0
    assert {n["name"]: n["exit_code"] for n in s["nodes"]}["ema"] == -9
    from tests.test_cli_run_faults import assert_log_intact

    assert_log_intact(out)


@pytest.mark.hil
@pytest.mark.slow
@pytest.mark.parametrize("message", ["EMA_STATUS", "WHEEL_SPEED", "AIRCRAFT_SPEED", "PRESSURE_CMD"])
def test_input_lost_in_the_air_no_pressure_before_touchdown_no_lock_after(tmp_path, abs_hil, message):
    """Issue 10: from 72 m/s the aircraft is airborne until 7.85 s; an input lost 1.0-3.0 s must not put the
    pilot's 150 kg on the wheels in the air (touchdown protection in every mode, failsafe included)."""
    from tools.campaign.metrics import read_columns

    faults = tmp_path / "drop.toml"
    faults.write_text(f'[[faults]]\ntype = "drop"\nmessage = "{message}"\nstart = 1.0\nend = 3.0\n')
    out = tmp_path / "run"
    r = abs_hil("run", "--runway", "dry", "--speed", "72", "--duration", "9.5", "--faults", faults, "--out", out,
                timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["faults_report"][1]["detector"] is not None          # the loss was seen
    p = read_columns(out / "plant.csv", ["t", "v_x", "slip", "slip2", "p_brake", "wow"])
    airborne = [pb for pb, w in zip(p["p_brake"], p["wow"]) if w < 0.5]
    assert len(airborne) > 7000 and max(airborne) <= 1.0
    after = [max(a, b) for a, b, w, v in zip(p["slip"], p["slip2"], p["wow"], p["v_x"]) if w >= 0.5 and v > 10]
    assert len(after) > 1500 and max(after) < 0.2                  # slip control after touchdown: no lock


@pytest.mark.hil
def test_spoofed_and_replayed_pressure_commands_never_accepted(tmp_path, abs_hil):
    faults = tmp_path / "spoof.toml"
    faults.write_text('[[faults]]\ntype = "spoof"\nmessage = "PRESSURE_CMD"\nstart = 0.3\n'
                      '[[faults]]\ntype = "replay"\nmessage = "PRESSURE_CMD"\nstart = 0.3\nlag_ticks = 20\n')
    out = tmp_path / "run"
    r = abs_hil("fault-run", "--speed", "40", "--duration", "1.0", "--faults", faults, "--out", out, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    ema = json.loads((out / "node-ema.json").read_text())
    abs_ = json.loads((out / "node-abs.json").read_text())
    rej = ema["rejected_by_reason"]
    sent = json.loads((out / "node-intruder.json").read_text())["frames_tx"]
    assert sent > 1000 and rej["mac"] + rej["replay"] >= sent - 20    # the last tick's may come after the EMA left
    # every PRESSURE_CMD the EMA accepted is one the ABS sent (the ABS sends one every 2 ticks)
    assert ema["e2e"]["PRESSURE_CMD"]["accepted"] <= abs_["frames_tx"] // 2 + 1


def _report(lost=0, latency=5.0):
    return [{"run": {"frames_tx_all_nodes": 100, "log_frames": 100 - lost, "frames_lost": lost, "frames_rejected": 3,
                     "rejected_by_reason": {"crc": 2, "mac": 1}, "exit_codes": {"plant": 0, "abs": 0, "ema": -9},
                     "max_pressure_cmd_over_pilot_kg": 0.0, "max_abs_current_cmd_a": 4.0}},
            {"index": 0, "type": "kill", "target": "ema", "onset_s": 1.0, "detector": "ABS_STATUS.FltEmaStatus",
             "detection_latency_ms": latency, "reaction": "FltEmaStatus=1; ABS mode FAILSAFE_PILOT",
             "max_pressure_kg": 44.0, "max_slip": 0.16}]


def test_campaign_metrics_carry_the_fault_report(tmp_path):
    from tools.campaign import report
    from tools.campaign.metrics import extract, names
    from tools.scenario import RunConfig

    RunConfig(out=str(tmp_path)).save(tmp_path / "run_config.json")
    (tmp_path / "summary.json").write_text(json.dumps({"faults_report": _report(), "frames_rejected": 3}))
    m = extract(tmp_path)
    assert m["frames_lost"] == 0 and m["detection_latency_ms"] == 5.0 and m["rejected_crc"] == 2
    assert m["fault_max_slip"] == 0.16 and m["fault_max_pressure_kg"] == 44.0 and m["nodes_crashed"] == 0
    assert m["fault_reaction"].startswith("FltEmaStatus=1") and m["fault_rejected_by_reason"] == "crc 2, mac 1"
    assert {"frames_lost", "detection_latency_ms", "rejected_spoof_replay", "fault_max_slip"} <= names()
    (tmp_path / "summary.json").write_text(json.dumps({"frames_rejected": 0}))
    assert extract(tmp_path)["frames_lost"] is None                      # no faults: no fault metrics
    summary = {"campaign": "c", "counts": {"pass": 1, "fail": 0, "error": 0}, "total": 1, "interrupted": False,
               "wall_s": 1.0, "scheduler": None, "workers": 1, "resumed": [],
               "scenarios": [{"id": "k", "status": "pass", "folder": "scenarios/k", "criteria": [], "metrics": m}]}
    md = report.markdown(summary)
    for head in ("latency ms", "reaction", "fault max p kg", "fault max slip", "rejected by reason", "lost"):
        assert f"| {head} |" in md or f" {head} |" in md, head
    assert "FltEmaStatus=1; ABS mode FAILSAFE_PILOT" in md and "crc 2, mac 1" in md
    summary["scenarios"][0]["metrics"] = {}
    assert "latency ms" not in report.markdown(summary)                  # other campaigns: table unchanged


def test_run_refuses_node_faults_in_mil_in_one_line(tmp_path, capsys):
    from tools.cli import main

    faults = tmp_path / "f.toml"
    faults.write_text('[[faults]]\ntype = "kill"\nnode = "abs"\nstart = 0.5\n')
    for cmd in ("run", "fault-run"):
        assert main([cmd, "--mil", "--faults", str(faults), "--out", str(tmp_path / "out")]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "need the nodes as separate processes" in err, err


def test_a_restarted_node_boots_for_a_fixed_simulated_time_the_plant_does_not_wait_through():
    """The outage a restart causes is boot_ms of simulated time, whatever the OS takes to start the process."""
    from tools.mil import build_nodes, inprocess_buses
    from tools.nodes.build import InProcess
    from tools.scenario import RunConfig

    (f,) = parse_faults([{"type": "restart", "node": "ema", "start": 0.5}])
    assert f["boot_ms"] == 50.0
    with pytest.raises(UserError, match="boot_ms"):
        parse_faults([{"type": "kill", "node": "ema", "boot_ms": 10}])
    with pytest.raises(UserError, match="boot_ms"):
        parse_faults([{"type": "restart", "node": "ema", "boot_ms": -1}])
    cfg = RunConfig(out="unused", duration=1.0, faults=[f])
    cfg.buses = inprocess_buses()
    plant, _ = build_nodes(cfg, DB, InProcess(write_files=False))
    due_ema = lambda tick: [n for n in plant.missing(tick) if plant.sender_of[n] == "ema"]   # noqa: E731
    assert due_ema(498) and not due_ema(500) and not due_ema(548) and due_ema(550)
