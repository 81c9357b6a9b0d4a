"""The bad inputs a new user met (issue 12), each as a separate `abs-hil` process: exit code 2, one line on
stderr, no traceback, and nothing started (no run folder, no node). The same limits hold for campaign fields
and the pytest fixture (one validation layer: tools/scenario.py)."""
from __future__ import annotations

import json
import os

import pytest

pytest_plugins = ["pytester"]
BINARY = bytes(range(256)) * 4


@pytest.fixture
def files(tmp_path):
    def write(name: str, content: str | bytes):
        path = tmp_path / name
        path.write_bytes(content if isinstance(content, bytes) else content.encode())
        return str(path)

    return {"binary": write("binary.dat", BINARY), "typo": write("typo.toml", '[[fault]]\ntype = "drop"\n'),
            "empty": write("empty.toml", ""), "three": write("three.toml", "faults = 3\n")}


CASES = [
    (["run", "--speed", "220"], "--speed"), (["run", "--speed", "250"], "--speed"),
    (["run", "--speed", "nan"], "--speed"), (["run", "--pilot", "-5"], "--pilot"),
    (["run", "--pilot", "1e6"], "--pilot"), (["run", "--tick-timeout", "0"], "--tick-timeout"),
    (["run", "--tick-timeout", "-1"], "--tick-timeout"), (["ema-bench", "--freq", "-2"], "--freq"),
    (["ema-bench", "--freq", "1e6"], "--freq"), (["ema-bench", "--freq", "200"], "too fast"),
    (["ema-bench", "--duration", "0.5"], "too short"), (["run", "--seed", "-1"], "--seed"),
    (["run", "--faults", "{typo}"], "unknown table(s) fault"), (["run", "--faults", "{empty}"], "no [[faults]]"),
    (["run", "--faults", "{three}"], "no [[faults]]"), (["run", "--faults", "{binary}"], "not a text file"),
    (["run", "--pilot-profile", "{binary}"], "not a text CSV file"),
    (["run", "--plant-config", "{binary}"], "not a text file"),
    (["run", "--abs-calibration", "{binary}"], "not a text file"),
    (["run", "--ema-calibration", "{binary}"], "not a text file"),
    (["run", "--secoc-keys", "{binary}"], "not a text file"),
    (["run", "--abs-law", "{binary}:Law"], "--abs-law"),
    (["campaign", "{empty}"], "is empty"), (["campaign", "{binary}"], "not a text file"),
    (["paper", "--out", "{binary}"], "is a file"), (["paper", "--out", "/proc/x"], "cannot write"),
    # issue 17
    (["run", "--runway", "dry,300:icy,200:dry"], "increasing distances, but 200 m follows 300 m"),
    (["run", "--mil", "--runway", "dry,300:icy,200:dry"], "increasing distances"),
    (["plant", "--runway", "dry,300:icy,200:dry"], "increasing distances"),
    (["run", "--log-name", "../x.log"], "plain file name"), (["run", "--log-name", "/tmp/x.log"], "plain file name"),
    (["ema-bench", "--log-name", "sub/x.log"], "plain file name"),
]


@pytest.mark.parametrize("argv, needle", CASES, ids=[" ".join(a) for a, _ in CASES])
def test_bad_input_is_one_line_and_exit_2_before_anything_starts(abs_hil, tmp_path, files, argv, needle):
    argv = [a.format(**files) for a in argv]
    out = tmp_path / "out"
    if "--out" not in argv:
        argv += ["--out", str(out)]
    before = sorted(tmp_path.rglob("*"))
    proc = abs_hil(*argv, env={"ABS_HIL_PROGRESS": "0"}, timeout=60)
    assert sorted(tmp_path.rglob("*")) == before, "the refused command wrote something"
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr + proc.stdout
    assert len(lines) == 1 and lines[0].startswith(f"abs-hil {argv[0]}: error: "), proc.stderr
    assert needle in lines[0], lines[0]
    assert not out.exists(), "the command started work before it refused its input"


@pytest.mark.parametrize("env, needle", [({"CAN_INTERFACE": "bogus"}, "CAN_INTERFACE names an unknown"),
                                         ({"HOME": "{canrc}"}, "names an unknown CAN interface 'nosuch'"),
                                         ({"HOME": "{binrc}"}, "cannot be read")])
def test_bad_python_can_configuration_is_an_error(abs_hil, tmp_path, env, needle):
    canrc, binrc = tmp_path / "canrc", tmp_path / "binrc"
    canrc.mkdir()
    binrc.mkdir()
    (canrc / ".canrc").write_text("[default]\ninterface = nosuch\nchannel = x\n")
    (binrc / ".canrc").write_bytes(BINARY)
    env = {k: v.format(canrc=canrc, binrc=binrc) for k, v in env.items()}
    proc = abs_hil("run", "--out", str(tmp_path / "out"), env=env, timeout=60)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert needle in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_out_at_an_earlier_run_refuses_unless_overwrite(abs_hil, tmp_path, stub_controllers):
    out = tmp_path / "run"
    args = ["run", "--mil", "--duration", "0.2", "--out", str(out), *stub_controllers]
    assert abs_hil(*args, "--log-name", "bus.asc").returncode == 0
    proc = abs_hil(*args)
    assert proc.returncode == 2 and "--overwrite" in proc.stderr and "Traceback" not in proc.stderr
    assert (out / "bus.asc").exists()
    assert abs_hil(*args, "--overwrite").returncode == 0
    assert (out / "bus.log").exists() and not (out / "bus.asc").exists(), "a stale log of the earlier run is left"


def test_ema_bench_of_one_second_has_finite_metrics(abs_hil, tmp_path):
    proc = abs_hil("ema-bench", "--mil", "--duration", "1", "--out", str(tmp_path / "b"))
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((tmp_path / "b" / "summary.json").read_text())
    for key in ("rms_error_kg", "max_error_kg", "chattering"):
        assert isinstance(summary[key], float), (key, summary.get(key))
    assert "metrics from 0.5 s" in proc.stdout


def test_bus_server_never_removes_a_file_that_is_not_its_socket(abs_hil, tmp_path):
    victim = tmp_path / "notes.txt"
    victim.write_text("keep me")
    proc = abs_hil("bus-server", str(victim), timeout=30)
    assert proc.returncode == 2 and "not a socket" in proc.stderr
    assert victim.read_text() == "keep me"


def test_campaign_fields_share_the_run_limits(tmp_path):
    from tools.campaign.spec import CampaignError, parse_campaign

    for field, value, needle in (("speed", 220.0, "field 'speed' = 220.0 is out of range"),
                                 ("pilot_kg", -5.0, "field 'pilot_kg'"), ("tick_timeout", 0.0, "tick_timeout")):
        with pytest.raises(CampaignError, match=needle.replace("(", r"\(")):
            parse_campaign({"scenario": [{"id": "x", field: value}]})
    with pytest.raises(CampaignError, match="too short"):
        parse_campaign({"scenario": [{"id": "b", "mode": "ema-bench", "duration": 0.5}]})


def test_pytest_fixture_shares_the_run_limits(pytester):
    pytester.makepyfile("""
        import pytest
        from tools.errors import UserError

        def test_fast(hil):
            with pytest.raises(UserError, match="field 'speed' = 220"):
                hil.run(speed=220.0)
    """)
    result = pytester.runpytest_subprocess("-q")
    result.assert_outcomes(passed=1)


@pytest.fixture(autouse=True)
def _no_progress(monkeypatch):
    monkeypatch.setenv("ABS_HIL_PROGRESS", "0")
    yield
    os.environ.pop("ABS_HIL_PROGRESS_UNUSED", None)


def test_busload_of_a_binary_log_is_one_line_before_any_output(abs_hil, tmp_path):
    for name, content in (("bus.log", BINARY), ("text.log", b"not a bus log\n"), ("bus.blf", b"garbage")):
        (tmp_path / name).write_bytes(content)
        proc = abs_hil("busload", "--log", tmp_path / name)
        assert proc.returncode == 2 and proc.stdout == "", (name, proc.stdout)
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and "is not a" in lines[0] and "Traceback" not in proc.stderr, proc.stderr


RAISING_LAW = """
class Boom:
    def init(self):
        return {"n": 0}

    def step(self, state, inputs):
        state["n"] += 1
        if state["n"] > 25:
            raise ZeroDivisionError("my law divided by zero")
        return state, {"PRESSURE_CMD": {"PressureCmd": 0}, "ABS_STATUS": {"Mode": 0, "Slip": 0, "SlipRef": 0}}
"""


@pytest.mark.parametrize("mode", [["--mil"], []], ids=["mil", "processes"])
def test_a_user_law_that_raises_is_one_line_and_a_summary(abs_hil, tmp_path, mode):
    (tmp_path / "boom.py").write_text(RAISING_LAW)
    out = tmp_path / "run"
    proc = abs_hil("run", *mode, "--abs-law", f"{tmp_path / 'boom.py'}:Boom", "--duration", "1", "--out", out)
    assert proc.returncode == 1, (proc.returncode, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr + proc.stdout, proc.stderr
    assert lines[0].startswith("run failed: node abs") and "step() raised ZeroDivisionError: my law divided by zero " \
        "(boom.py, line 9)" in lines[0], lines[0]
    summary = json.loads((out / "summary.json").read_text())
    assert "ZeroDivisionError" in summary["failure"]
    assert {n["name"]: n["exit_code"] for n in summary["nodes"]}["abs"] == 1


@pytest.mark.parametrize("argv, needle", [(["run", "--abs", "foo"], "argument --abs: invalid choice"),
                                          (["run", "--nope"], "unrecognized arguments: --nope"),
                                          (["bogus"], "invalid choice: 'bogus'"),
                                          (["campaign"], "required: file")])
def test_argparse_errors_are_one_line_with_the_help_hint(abs_hil, argv, needle):
    proc = abs_hil(*argv)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and needle in lines[0], proc.stderr
    command = "abs-hil" + (f" {argv[0]}" if argv[0] != "bogus" else "")
    assert lines[0].startswith(f"{command}: error: ") and lines[0].endswith(f"; see {command} --help"), lines[0]
