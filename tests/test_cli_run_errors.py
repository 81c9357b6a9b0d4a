"""Bad input to `abs-hil run` / `abs-hil bus-server`: one clear line on stderr naming the fix, exit code 2,
no traceback, and no half-run (no summary printed as if the run had happened)."""
from __future__ import annotations

import os
import select
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tools.cli import main

pytestmark = pytest.mark.usefixtures("stub_controllers")

HAS_VCAN0 = Path("/sys/class/net/vcan0").exists()


def user_error(capfd, argv: list[str], needle: str | tuple[str, ...]) -> str:
    rc = main(argv)
    out, err = capfd.readouterr()
    assert rc == 2, f"exit code {rc}\nstdout: {out}\nstderr: {err}"
    assert "Traceback" not in err + out
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"abs-hil {argv[0]}: error: "), lines[0]
    needles = (needle,) if isinstance(needle, str) else needle
    assert any(n in lines[0] for n in needles), lines[0]
    assert "run failed" not in out and "sim " not in out, out
    return lines[0]


@pytest.fixture
def run_args(run_dir, stub_controllers):
    return ["run", "--duration", "0.3", "--out", str(run_dir), *stub_controllers]


@pytest.fixture(autouse=True)
def no_python_can_config(monkeypatch):
    # the CLI consults python-can's config/environment for a default interface: keep it out
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)


def test_unknown_interface(capfd, run_args):
    line = user_error(capfd, run_args + ["-i", "nosuch"], "unknown CAN interface 'nosuch'")
    assert "socketcan" in line and "leave out -i" in line


def test_unknown_interface_with_channel(capfd, run_args):
    user_error(capfd, run_args + ["-i", "nosuch", "-c", "can9"], "unknown CAN interface 'nosuch'")


@pytest.mark.skipif(HAS_VCAN0, reason="this machine has vcan0: the error case needs a kernel without it")
def test_socketcan_without_vcan0(capfd, run_args, run_dir):
    user_error(capfd, run_args + ["-i", "socketcan", "-c", "vcan0"],
                      ("ip link add dev vcan0 type vcan", "leave out -i to use the default bus"))
    assert not (run_dir / "summary.json").exists() and not list(run_dir.glob("node-*.stderr.log")), \
        "node processes were started although the bus cannot be opened"


def test_virtual_interface_between_processes(capfd, run_args):
    user_error(capfd, run_args + ["-i", "virtual", "-c", "x"], "--mil")


def test_invalid_calibration_toml(capfd, run_args, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("gain = = 1\n")
    argv = run_args[:]
    argv[argv.index("--ema-calibration") + 1] = str(bad)
    line = user_error(capfd, argv, "is not valid TOML")
    assert str(bad) in line and "line 1" in line


def test_missing_calibration_file(capfd, run_args, tmp_path):
    argv = run_args[:]
    argv[argv.index("--abs-calibration") + 1] = str(tmp_path / "nope.toml")
    user_error(capfd, argv, "does not exist")


def test_out_under_a_non_writable_path(capfd, run_args):
    argv = run_args[:]
    argv[argv.index("--out") + 1] = "/proc/x"
    user_error(capfd, argv, ("cannot write to --out /proc/x", "pick a writable folder"))


def test_out_that_is_a_file(capfd, run_args, tmp_path):
    afile = tmp_path / "file"
    afile.write_text("x")
    argv = run_args[:]
    argv[argv.index("--out") + 1] = str(afile / "sub")
    user_error(capfd, argv, "pick a writable folder")


def test_channel_without_interface(capfd, run_args):
    user_error(capfd, run_args + ["-c", "vcan0"], "-c/--channel needs -i/--interface")


def test_channel_without_interface_from_the_real_entry_point(abs_hil, run_args):
    proc = abs_hil(*run_args, "-c", "vcan0", timeout=60)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines() == [
        "abs-hil run: error: -c/--channel needs -i/--interface (e.g. -i socketcan -c vcan0): the run's own default "
        "bus names its channels brake and actuator"]


@pytest.mark.parametrize("item", ["socket", "=x", "nokey"])
def test_bad_bus_kwargs_item(capfd, run_args, item):
    line = user_error(capfd, run_args + ["--bus-kwargs", item], "is not KEY=VALUE")
    assert f"'{item}'" in line


def test_unknown_log_format(capfd, run_args):
    user_error(capfd, run_args + ["--log-name", "bus.txt"], "use .log, .asc or .blf")


def test_mil_with_an_interface(capfd, run_args):
    user_error(capfd, run_args + ["--mil", "-i", "socketcan"], "leave out -i")


def test_bus_server_on_a_path_in_use(capfd, bus_server):
    line = user_error(capfd, ["bus-server", bus_server.path], "in use")
    assert bus_server.path in line
    assert os.path.exists(bus_server.path), "the running server's socket was removed"


def test_bus_server_in_a_missing_folder(capfd, tmp_path):
    user_error(capfd, ["bus-server", str(tmp_path / "no" / "such" / "bus.sock")], "does not exist")


def test_bus_server_takes_over_a_stale_socket(tmp_path):
    """A socket file left by a dead server is not 'in use': the new server replaces it and serves."""
    path = tmp_path / "stale.sock"
    dead = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    dead.bind(str(path))
    dead.close()                                   # the file stays, nobody listens
    proc = subprocess.Popen([sys.executable, "-m", "tools", "bus-server", str(path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ready, _, _ = select.select([proc.stdout], [], [], 30)
        assert ready, "the bus server printed nothing"
        assert "serving on" in proc.stdout.readline()
        import can

        from tools.canbus import LocalBus

        deadline = time.monotonic() + 5              # the line may come just before the bind (see below)
        while True:
            try:
                bus = LocalBus("brake", socket=str(path))      # connects: it is a live server now
                break
            except can.CanInitializationError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)
        bus.shutdown()
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(10)
    assert proc.returncode == 0 and "Traceback" not in proc.stderr.read()
    assert not path.exists(), "a stopped server leaves its socket behind"


def test_bus_server_announces_only_once_listening(monkeypatch, capsys, tmp_path):
    import tools.busserver

    printed_before_listen = []

    def fake_serve(path, *args, **kwargs):
        printed_before_listen.append("serving on" in capsys.readouterr().out)

    monkeypatch.setattr(tools.busserver, "serve", fake_serve)
    assert main(["bus-server", str(tmp_path / "bus.sock")]) == 0
    assert printed_before_listen == [False]
