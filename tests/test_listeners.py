"""python-can's own tools join a lockstep run's hosted bus as listeners (README "Buses"): the run starts when
the nodes it launched have joined, whoever else is on the bus, so a listener that joins before tick 0 or at any
later tick leaves bus.log byte for byte as in an unobserved run; and when the run ends the tool sees a clean end
of bus (its own exit, code 0, no traceback)."""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from tools.canbus import LOCAL_INTERFACE

pytestmark = pytest.mark.hil

DURATION = "2"          # simulated seconds: ~1-2 s of wall time as processes


def abs_hil(*args, **kwargs) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "tools", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kwargs)


def can_logger(sock: Path, log: Path) -> subprocess.Popen:
    """python-can's logger as a user starts it (it waits up to 10 s for the socket to appear)."""
    return subprocess.Popen([sys.executable, "-m", "can.logger", "-i", LOCAL_INTERFACE, "-c", "brake,actuator",
                             "--bus-kwargs", f"socket={sock}", "-f", str(log)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def ticks_in(log: Path) -> list[int]:
    """The SIM_TICK numbers a candump log holds, in order."""
    out = []
    for line in log.read_text().splitlines():
        frame = line.split()[2]
        fid, _, data = frame.partition("#")
        if fid == "010":
            out.append(int.from_bytes(bytes.fromhex(data)[:4], "little"))
    return out


@pytest.fixture(scope="module")
def unobserved(tmp_path_factory) -> bytes:
    out = tmp_path_factory.mktemp("unobserved") / "run"
    run = abs_hil("run", "--duration", DURATION, "--out", out, "-q")
    _, err = run.communicate(timeout=300)
    assert run.returncode == 0, err
    return (out / "bus.log").read_bytes()


def finish(run: subprocess.Popen, logger: subprocess.Popen) -> tuple[str, str]:
    _, run_err = run.communicate(timeout=300)
    assert run.returncode == 0, run_err
    _, log_err = logger.communicate(timeout=30)
    assert logger.returncode == 0, f"can.logger exited {logger.returncode}: {log_err}"
    assert "Traceback" not in log_err, log_err
    return run_err, log_err


def test_a_logger_that_joins_before_tick_0_changes_nothing(unobserved, tmp_path):
    # The logger starts first, as the user did, and waits for the socket; the run's nodes start after it,
    # so it is on the bus before time starts, unless the machine is so loaded that its imports outlast the
    # nodes' (then it joined at a later tick: the test is about the early join, so that attempt is repeated).
    for attempt in range(3):
        sock = tmp_path / f"bus{attempt}.sock"
        listener_log = tmp_path / f"listener{attempt}.log"
        logger = can_logger(sock, listener_log)
        time.sleep(1.0 + 2.0 * attempt)
        run = abs_hil("run", "--duration", DURATION, "--out", tmp_path / f"run{attempt}", "-q", "--bus-socket", sock)
        _, log_err = finish(run, logger)
        assert (tmp_path / f"run{attempt}" / "bus.log").read_bytes() == unobserved
        assert "is over" in log_err, "the logger was not told the run ended"
        assert not sock.exists(), "the run left its socket behind"
        ticks = ticks_in(listener_log)
        if ticks[0] == 0:
            break
    else:
        pytest.fail(f"the logger never joined before tick 0 in 3 attempts (last: at tick {ticks[0]})")
    assert ticks == list(range(len(ticks))), "the listener missed or reordered tick frames"
    assert len(listener_log.read_text().splitlines()) == len(unobserved.splitlines()), \
        "the listener did not receive every frame of the run"


def test_a_logger_that_joins_mid_run_changes_nothing(tmp_path):
    sock = tmp_path / "bus.sock"
    listener_log = tmp_path / "listener.log"
    duration = "6"
    reference = tmp_path / "reference"
    ref = abs_hil("run", "--duration", duration, "--out", reference, "-q")
    assert ref.wait(300) == 0, ref.stderr.read()
    run = abs_hil("run", "--duration", duration, "--out", tmp_path / "run", "-q", "--bus-socket", sock)
    # a probe of our own (a listener too, leaving mid-run) waits until time has run for 0.5 s
    probe = can.Bus(interface=LOCAL_INTERFACE, channel="brake", socket=str(sock), connect_timeout=60)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            msg = probe.recv(1.0)
            if msg is not None and msg.arbitration_id == 0x010 and int.from_bytes(msg.data[:4], "little") >= 500:
                break
        else:
            pytest.fail("the run's time did not reach 0.5 s")
    finally:
        probe.shutdown()
    logger = can_logger(sock, listener_log)
    finish(run, logger)
    assert (tmp_path / "run" / "bus.log").read_bytes() == (reference / "bus.log").read_bytes()
    ticks = ticks_in(listener_log)
    assert ticks and ticks[0] > 500, "the logger did not join mid-run"
    assert ticks == list(range(ticks[0], ticks[0] + len(ticks))), "the listener missed or reordered tick frames"


def test_a_bus_socket_in_use_is_refused_before_anything_starts(tmp_path):
    from tools.launcher import BusServer

    server = BusServer(path=str(tmp_path / "bus.sock"))
    try:
        run = abs_hil("run", "--duration", "1", "--out", tmp_path / "run", "--bus-socket", server.path)
        _, err = run.communicate(timeout=60)
    finally:
        server.stop()
    assert run.returncode == 2
    assert err.strip().splitlines() == [f"abs-hil run: error: bus socket {server.path} is in use by a running bus: "
                                        "pick another path or stop it"]
    assert not (tmp_path / "run").exists()


def test_python_can_tools_see_a_clean_end_of_a_hand_started_bus(tmp_path):
    """`abs-hil bus-server` stopped by Ctrl-C/SIGTERM ends its bus in order too: can.logger exits 0."""
    sock = tmp_path / "bus.sock"
    server = abs_hil("bus-server", sock)
    logger = None
    try:
        assert "serving" in server.stdout.readline()
        logger = can_logger(sock, tmp_path / "listener.log")
        assert "Connected" in logger.stdout.readline()
        sender = can.Bus(interface=LOCAL_INTERFACE, channel="brake", socket=str(sock))
        sender.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))
        sender.shutdown()
        time.sleep(0.3)
    finally:
        server.terminate()
        server.wait(10)
    _, err = logger.communicate(timeout=30)
    assert logger.returncode == 0 and "Traceback" not in err, err
    assert "123#0102" in (tmp_path / "listener.log").read_text()


def test_a_script_can_ask_for_an_error_instead_of_an_exit(tmp_path):
    from tools.launcher import BusServer

    server = BusServer()
    bus = can.Bus(interface=LOCAL_INTERFACE, channel="brake", socket=server.path, on_end="error")
    try:
        server.stop()
        with pytest.raises(can.CanOperationError, match="is over"):
            bus.recv(5.0)
        with pytest.raises(can.CanOperationError, match="is over"):
            bus.send(can.Message(arbitration_id=1, data=b"", is_extended_id=False))
    finally:
        bus.shutdown()


def test_a_notifier_thread_ends_silently_with_the_bus(tmp_path):
    """A Notifier-based tool (can-isotp's NotifierBasedCanStack, udsoncan) sees its reader thread end without a
    traceback when the run ends."""
    script = f"""
import can, time
from tools.launcher import BusServer
server = BusServer()
bus = can.Bus(interface="{LOCAL_INTERFACE}", channel="brake", socket=server.path)
notifier = can.Notifier(bus, [can.Printer()], timeout=0.1)
server.stop()
time.sleep(1.0)
print("thread alive:", any(t.is_alive() for t in notifier._readers))
notifier.stop()
bus.shutdown()
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60,
                          cwd=Path(__file__).resolve().parents[1], env={**os.environ})
    assert done.returncode == 0, done.stderr
    assert "thread alive: False" in done.stdout
    assert "Traceback" not in done.stderr and "Exception in thread" not in done.stderr, done.stderr
