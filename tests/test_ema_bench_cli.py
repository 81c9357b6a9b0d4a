"""`abs-hil ema-bench` over the bus: the §4.1 bench (signal generator node -> EMA node -> EMA plant)."""
import json


from tools.cli import main


def test_sine_bench_compares_controllers_side_by_side(tmp_path, capsys):
    out = tmp_path / "sine"
    code = main(["ema-bench", "--signal", "sine", "--low", "70", "--high", "150", "--ema", "pid,pftsmc",
                 "--duration", "2", "--mil", "--out", str(out)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "pid" in printed and "pftsmc" in printed and "rms_error_kg" in printed
    pid, smc = (json.loads((out / v / "summary.json").read_text()) for v in ("pid", "pftsmc"))
    for s in (pid, smc):
        assert s["mode"] == "ema-bench" and s["deadline_misses"] == 0 and s["frames_rejected"] == 0
        # Tracking within a few kg of a 40 kg-amplitude 2 Hz sine, lag of a few ms at most (the pressure
        # may lead the 2 ms staircase of PRESSURE_CMD by up to its half period).
        assert 0 < s["rms_error_kg"] < 10 and -1.5 < s["phase_lag_ms"] < 30
        assert s["max_error_kg"] >= s["rms_error_kg"]
    # The sliding mode law drives the motor far more smoothly than the paper's PID gains do here.
    assert smc["chattering_current_a"] < pid["chattering_current_a"]


def test_unknown_controller_is_refused_in_one_line(tmp_path, capsys):
    assert main(["ema-bench", "--ema", "pid,nosuch", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "nosuch" in err and "pftsmc-fuzzy" in err and len(err.strip().splitlines()) == 1


ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]


def test_paper_calibration_file_selects_the_published_gains(tmp_path, capsys):
    """--ema-calibration calibration/ema-paper.toml: the paper's gains (k2* = 10) track with a lag the
    default (k2 = 200) does not have; the summary carries the effort metrics, in which the PID's relay
    shows (copper loss ~14x)."""
    runs = {}
    for name, extra in (("paper", ["--ema-calibration", str(ROOT / "calibration" / "ema-paper.toml")]), ("default", [])):
        out = tmp_path / name
        assert main(["ema-bench", "--ema", "pid,pftsmc-fuzzy", "--duration", "2", "--mil", "--out", str(out), *extra]) == 0
        runs[name] = {v: json.loads((out / v / "summary.json").read_text()) for v in ("pid", "pftsmc-fuzzy")}
    printed = capsys.readouterr().out
    assert "copper_loss_j" in printed and "chattering_current_excl_corners_a" in printed
    for cal in runs.values():
        for s in cal.values():
            assert s["rms_current_a"] > 0 and s["copper_loss_j"] > 0 and s["chattering_current_excl_corners_a"] >= 0
        # 1 s of metrics window: copper loss = R * RMS^2 * 1 s (R = 2.1 ohm)
        assert abs(cal["pid"]["copper_loss_j"] - 2.1 * cal["pid"]["rms_current_a"] ** 2) < 0.02 * cal["pid"]["copper_loss_j"]
        assert cal["pid"]["copper_loss_j"] > 5 * cal["pftsmc-fuzzy"]["copper_loss_j"]
    assert runs["paper"]["pftsmc-fuzzy"]["phase_lag_ms"] > 1.0 > abs(runs["default"]["pftsmc-fuzzy"]["phase_lag_ms"])
    assert runs["paper"]["pftsmc-fuzzy"]["rms_error_kg"] > 2 * runs["default"]["pftsmc-fuzzy"]["rms_error_kg"]
    assert runs["paper"]["pid"]["rms_error_kg"] == runs["default"]["pid"]["rms_error_kg"]      # Eq 38 in both
