"""Real SocketCAN tests: frames over vcan0/vcan1 captured with `candump -L` and checked against the DBC.

Runs natively where vcan0 and vcan1 are up (docs/vcan.md), else in ONE throwaway VM boot per session
(tools/vm.py, ~30 s boot, Python ~10x slower inside): a session fixture writes a scenario script into a
temporary folder, runs every scenario there, and the tests below assert on the files it left.

Skipped (with the reason) where neither is possible, unless ABS_HIL_REQUIRE_VCAN=1 (CI), then they fail.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path

import pytest

pytestmark = pytest.mark.vcan

REPO = Path(__file__).resolve().parents[1]
DBC = REPO / "dbc" / "abs_hil.dbc"
SENDER_FRAMES_PER_BUS = 100
# from 1 m/s: at rest after 0.56 s simulated, so that the tester's BIT (50 ms) is done within the second
RUN_ARGS = ["run", "-i", "socketcan", "-c", "vcan0", "--actuator-channel", "vcan1", "--speed", "1", "--duration", "1.0"]
RUN_FLAGS = ("-i", "-c", "--actuator-channel", "--duration", "--out")

# --------------------------------------------------------------------------- what runs on the bus side
SCENARIO_SH = r"""#!/bin/bash
# Every vcan scenario, in one go (inside the VM or natively). $1: output folder. $2: "closedloop" or "".
set -u
OUT=$1
WANT_CLOSED_LOOP=${2:-}
PY=${ABS_HIL_PYTHON:-python}
mkdir -p "$OUT/env" "$OUT/sender" "$OUT/closedloop"

now() { date +%s.%N; }
echo "start $(now)" > "$OUT/timings"
ip -details link show vcan0 > "$OUT/env/ip-vcan0.txt" 2>&1
ip -details link show vcan1 > "$OUT/env/ip-vcan1.txt" 2>&1

CAP=
start_capture() {  # one candump for both buses: keeps channel names; per-bus order is what we compare
    candump -L vcan0 vcan1 > "$1/candump.log" 2> "$1/candump.err" &
    CAP=$!
    for _ in $(seq 200); do  # wait until candump holds its two sockets (bound right after)
        [ "$(ls -l /proc/$CAP/fd 2>/dev/null | grep -c 'socket:')" -ge 2 ] && break
        sleep 0.05
    done
    sleep 0.3
}
stop_capture() {
    sleep 0.5
    kill -INT "$CAP" 2>/dev/null
    wait "$CAP" 2>/dev/null
}

# 1) python-can sender: DBC-encoded frames on vcan0 and vcan1 (also records the interpreter it ran on).
start_capture "$OUT/sender"
"$PY" "$OUT/sender.py" "$OUT/sender" > "$OUT/sender/sender.out" 2>&1
echo $? > "$OUT/sender/rc"
stop_capture
echo "sender $(now)" >> "$OUT/timings"

# 2) the closed loop over real SocketCAN (abs-hil run), EMA_STATUS lost 0.1-0.2 s, with a tester on vcan0 meanwhile:
#    udsoncan over can-isotp (tests/diag_client.py, the ABS's BIT only: the VM is slow)
if [ "$WANT_CLOSED_LOOP" = closedloop ]; then
    start_capture "$OUT/closedloop"
    printf '[[faults]]\ntype = "drop"\nmessage = "EMA_STATUS"\nstart = 0.1\nend = 0.2\n' > "$OUT/closedloop/loss.toml"
    abs-hil RUN_ARGS --faults "$OUT/closedloop/loss.toml" --out "$OUT/closedloop/run" > "$OUT/closedloop/run.out" 2>&1 &
    RUN=$!
    "$PY" TESTER_CLIENT "$OUT/closedloop/tester.json" -i socketcan -c vcan0 --slow --loss-end 0.2 --bits abs \
        > "$OUT/closedloop/tester.out" 2>&1
    echo $? > "$OUT/closedloop/tester_rc"
    wait $RUN
    echo $? > "$OUT/closedloop/rc"
    stop_capture
    echo "closedloop $(now)" >> "$OUT/timings"
fi
# 3) pyxcp against a live run on vcan0 (tests/xcp_master_scenario.py; checked by tests/xcp_checks.py). A master
#    killed by a signal is tried again, up to three times in all (pyxcp 0.29.20 segfaulted in two CI runs under the
#    VM's emulated CPU, exit 139, in the master's own process, never on this machine's VM runs): its output stays
#    in xcp.crash.out with faulthandler's stacks, the test says so, and its orphaned run is ended first (the run's
#    folder is in its command line; the next attempt removes that folder before it starts its own run).
if [ "$WANT_CLOSED_LOOP" = closedloop ]; then
    for attempt in 1 2 3; do
        "$PY" -X faulthandler tests/xcp_master_scenario.py "$OUT/xcp" --interface socketcan --channel vcan0 \
            --timeout 10 > "$OUT/xcp.out" 2>&1
        rc=$?
        echo "$rc" >> "$OUT/xcp.attempts"
        [ "$rc" -lt 128 ] && break
        cat "$OUT/xcp.out" >> "$OUT/xcp.crash.out"
        pkill -f -- "$OUT/xcp/run" 2>/dev/null
        sleep 2
    done
    echo $rc > "$OUT/xcp.rc"
    echo "xcp $(now)" >> "$OUT/timings"
fi
echo done > "$OUT/done"
""".replace("RUN_ARGS", " ".join(RUN_ARGS)).replace("TESTER_CLIENT", str(Path(__file__).resolve().parent / "diag_client.py"))

SENDER_PY = textwrap.dedent(
    f"""
    import json, math, os, random, sys, time
    import can, cantools, tools

    out = sys.argv[1]
    db = cantools.database.load_file({str(DBC)!r})
    rng = random.Random(1234)

    def raw_range(sig):
        lo, hi = (-(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1) if sig.is_signed else (0, (1 << sig.length) - 1)
        if sig.minimum is not None:
            lo = max(lo, math.ceil((sig.minimum - sig.offset) / sig.scale - 1e-9))
        if sig.maximum is not None:
            hi = min(hi, math.floor((sig.maximum - sig.offset) / sig.scale + 1e-9))
        return lo, hi

    frames = []
    for i in range({SENDER_FRAMES_PER_BUS}):
        for channel in ("vcan0", "vcan1"):
            msg = db.messages[(i + (channel == "vcan1") * 3) % len(db.messages)]
            raw = {{s.name: rng.randint(*raw_range(s)) for s in msg.signals}}
            data = msg.encode(raw, scaling=False, strict=False)
            frames.append((channel, msg.frame_id, msg.is_extended_frame, data, raw))

    buses = {{ch: can.Bus(interface="socketcan", channel=ch) for ch in ("vcan0", "vcan1")}}
    sent = []
    try:
        for channel, fid, ext, data, raw in frames:
            buses[channel].send(can.Message(arbitration_id=fid, is_extended_id=ext, data=data))
            sent.append({{"channel": channel, "id": fid, "data": data.hex().upper(), "raw": raw}})
    finally:
        for bus in buses.values():
            bus.shutdown()
    with open(os.path.join(out, "sent.json"), "w") as f:
        json.dump({{"python": sys.executable, "tools": tools.__file__, "can": can.__version__,
                   "cantools": cantools.__version__, "frames": sent}}, f)
    print("sent", len(sent))
    """
)


# --------------------------------------------------------------------------- helpers
# `(ts) channel ID#DATA`, optionally followed by python-can's direction flag (` T` sent / ` R` received).
_LINE = re.compile(r"^\((?P<ts>[0-9.]+)\)\s+(?P<ch>\S+)\s+(?P<id>[0-9A-Fa-f]+)#(?P<rest>\S*)(?:\s+[TR])?$")


def parse_candump(path: Path) -> list[tuple[str, int, bytes]]:
    """`candump -L` lines -> [(channel, arbitration id, data)]; CAN FD (`##`) and remote (`R`) handled."""
    frames = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line:
            continue
        m = _LINE.match(line)
        assert m, f"{path.name}:{n}: not a candump -L line: {line!r}"
        rest = m["rest"]
        if rest.startswith("#"):  # CAN FD: ##<flags nibble><data>
            rest = rest[2:]
        if rest.upper().startswith("R"):
            data = b""
        else:
            assert len(rest) % 2 == 0, f"{path.name}:{n}: odd number of data digits: {line!r}"
            data = bytes.fromhex(rest)
        frames.append((m["ch"], int(m["id"], 16), data))
    return frames


def per_channel(frames) -> dict[str, list[tuple[int, bytes]]]:
    out: dict[str, list[tuple[int, bytes]]] = {}
    for ch, fid, data in frames:
        out.setdefault(ch, []).append((fid, data))
    return out


def per_id(frames) -> dict[int, list[bytes]]:
    out: dict[int, list[bytes]] = {}
    for fid, data in frames:
        out.setdefault(fid, []).append(data)
    return out


def _ids(by_id) -> str:
    return ", ".join(f"0x{i:03X}" for i in sorted(by_id))


def first_difference(a, b) -> str:
    for i, (x, y) in enumerate(zip(a, b)):
        if x != y:
            return f"frame {i}: capture {x[0]:03X}#{x[1].hex().upper()} vs bus.log {y[0]:03X}#{y[1].hex().upper()}"
    return f"lengths differ: capture {len(a)} frames, bus.log {len(b)} frames"


def assert_decodes_with_dbc(db, frames, where: str):
    known = {m.frame_id for m in db.messages}
    unknown = sorted({fid for _, fid, _ in frames if fid not in known})
    assert not unknown, f"{where}: ids not in the DBC: {', '.join(f'0x{i:03X}' for i in unknown)}"
    for ch, fid, data in frames:
        try:
            db.decode_message(fid, data, decode_choices=False)
        except Exception as exc:  # cantools raises several types
            pytest.fail(f"{where}: {ch} 0x{fid:03X}#{data.hex().upper()} does not decode with the DBC: {exc}")


def abs_hil_run_status() -> str | None:
    """None if `abs-hil run` exists with the flags the closed-loop test uses, else why not."""
    exe = shutil.which("abs-hil", path=str(Path(sys.executable).parent) + os.pathsep + os.environ.get("PATH", ""))
    argv = [exe] if exe else [sys.executable, "-m", "tools"]
    try:
        proc = subprocess.run(argv + ["run", "--help"], capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"`abs-hil run --help` could not run ({exc})"
    if proc.returncode != 0:
        err = (proc.stderr or proc.stdout).strip().splitlines()
        return f"`abs-hil run --help` exited {proc.returncode}: {err[-1] if err else ''}"
    missing = [f for f in RUN_FLAGS if f not in proc.stdout]
    if missing:
        return f"`abs-hil run --help` does not list {', '.join(missing)}"
    return None


@dataclass
class VcanSession:
    mode: str                 # "native" or "vm"
    out: Path
    run_problem: str | None   # why the closed loop was not run (abs-hil run missing), else None
    boot_seconds: float | None
    wall_seconds: float
    returncode: int
    output: str


def _unavailable(reason: str):
    if os.environ.get("ABS_HIL_REQUIRE_VCAN") == "1":
        pytest.fail(f"ABS_HIL_REQUIRE_VCAN=1 but SocketCAN cannot be used here: {reason}", pytrace=False)
    pytest.skip(reason)


@pytest.fixture(scope="session")
def vcan_session(tmp_path_factory) -> VcanSession:
    import time

    from tools import vm

    if vm.native_vcan_available(("vcan0", "vcan1")):
        mode = "native"
    else:
        reason = vm.vm_unavailable_reason()
        if reason:
            _unavailable(f"no native vcan0/vcan1 (see docs/vcan.md) and no VM: {reason}")
        mode = "vm"

    out = tmp_path_factory.mktemp("vcan")
    (out / "scenarios.sh").write_text(SCENARIO_SH)
    (out / "sender.py").write_text(SENDER_PY)
    run_problem = abs_hil_run_status()
    command = f"bash {out / 'scenarios.sh'} {out} {'' if run_problem else 'closedloop'}"
    env = {"ABS_HIL_PYTHON": sys.executable, "PYTHONDONTWRITEBYTECODE": "1"}

    if mode == "native":
        started = time.time()
        proc = subprocess.run(command, shell=True, cwd=REPO, capture_output=True, text=True,
                              env={**os.environ, **env}, timeout=600)
        session = VcanSession(mode, out, run_problem, None, time.time() - started, proc.returncode,
                              proc.stdout + proc.stderr)
    else:
        # through the user's command, `abs-hil vm` (the README's VM block, which the README test leaves to this one)
        timeout = float(os.environ.get("ABS_HIL_VM_TIMEOUT", "2400"))
        argv = [sys.executable, "-m", "tools", "vm", "--rwdir", str(out), "--timeout", f"{timeout:g}", "-q", "-v",
                *[f"--env={k}={v}" for k, v in env.items()], "--", command]
        started = time.time()
        proc = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=timeout + 120)
        ended = re.search(r"abs-hil vm: kernel .*?, boot (\S+)", proc.stderr)   # -v: the VM came up and ended
        if not ended:
            pytest.fail(f"the vcan VM failed (exit {proc.returncode}): {proc.stderr.strip()[-2000:]}", pytrace=False)
        boot = float(ended.group(1)) if ended.group(1) != "unknown" else None
        session = VcanSession(mode, out, run_problem, boot, time.time() - started, proc.returncode,
                              proc.stdout + proc.stderr)
    if session.returncode != 0 or not (out / "done").exists():
        pytest.fail(f"vcan scenarios ({mode}) exited {session.returncode}: {session.output[-2000:]}", pytrace=False)
    boot = f", boot {session.boot_seconds:.1f} s" if session.boot_seconds is not None else ""
    print(f"\nvcan scenarios ran {mode}{boot}, {session.wall_seconds:.1f} s in all ({_scenario_times(out)}); files in {out}")
    return session


def _scenario_times(out: Path) -> str:
    try:
        marks = [line.split() for line in (out / "timings").read_text().splitlines()]
        return ", ".join(f"{name} {float(t1) - float(t0):.1f} s" for (_, t0), (name, t1) in zip(marks, marks[1:]))
    except (OSError, ValueError):
        return "no timings"


@pytest.fixture(scope="session")
def db():
    import cantools

    return cantools.database.load_file(str(DBC))


# --------------------------------------------------------------------------- tests
def test_vcan_interfaces_up_with_large_txqueue(vcan_session):
    for ch in ("vcan0", "vcan1"):
        text = (vcan_session.out / "env" / f"ip-{ch}.txt").read_text()
        assert "vcan" in text and "UP" in text, f"{ch} is not an up vcan interface: {text}"
        if vcan_session.mode == "vm":
            assert "qlen 10000" in text, f"{ch} should have txqueuelen 10000 in the VM: {text}"


def test_sender_runs_this_python_with_project_importable(vcan_session):
    sender = vcan_session.out / "sender"
    rc = (sender / "rc").read_text().strip()
    assert rc == "0", f"python-can sender exited {rc}: {(sender / 'sender.out').read_text()[-2000:]}"
    info = json.loads((sender / "sent.json").read_text())
    assert info["python"] == sys.executable
    assert Path(info["tools"]).resolve().is_relative_to(REPO)


def test_python_can_frames_arrive_intact_and_decode(vcan_session, db):
    sender = vcan_session.out / "sender"
    assert (sender / "rc").read_text().strip() == "0", (sender / "sender.out").read_text()[-2000:]
    sent = json.loads((sender / "sent.json").read_text())["frames"]
    captured = parse_candump(sender / "candump.log")
    assert captured, f"candump captured nothing: {(sender / 'candump.err').read_text()}"
    assert_decodes_with_dbc(db, captured, "sender capture")

    want = per_channel((f["channel"], f["id"], bytes.fromhex(f["data"])) for f in sent)
    got = per_channel(captured)
    assert set(got) == {"vcan0", "vcan1"}
    for ch in ("vcan0", "vcan1"):
        assert len(want[ch]) == SENDER_FRAMES_PER_BUS
        assert got[ch] == want[ch], f"{ch}: {first_difference(got[ch], want[ch])}"
    # and the signals survive the trip: decode raw values back from the captured bytes
    by_channel = {ch: iter(v) for ch, v in got.items()}
    for f in sent:
        fid, data = next(by_channel[f["channel"]])
        assert db.decode_message(fid, data, decode_choices=False, scaling=False) == f["raw"]


def test_closed_loop_capture_matches_bus_log(vcan_session, db):
    if vcan_session.run_problem:
        pytest.fail(
            f"the closed-loop vcan test needs `abs-hil {' '.join(RUN_ARGS)} --out DIR` (writing DIR/bus.log and "
            f"DIR/summary.json), which is not available yet: "
            f"{vcan_session.run_problem}",
            pytrace=False,
        )
    cl = vcan_session.out / "closedloop"
    rc = (cl / "rc").read_text().strip()
    assert rc == "0", f"abs-hil run over vcan exited {rc}: {(cl / 'run.out').read_text()[-3000:]}"
    bus_log = cl / "run" / "bus.log"
    assert bus_log.exists(), f"abs-hil run wrote no {bus_log.name}: {(cl / 'run.out').read_text()[-2000:]}"
    summary = json.loads((cl / "run" / "summary.json").read_text())
    assert isinstance(summary, dict)

    captured = parse_candump(cl / "candump.log")
    logged = parse_candump(bus_log)
    assert captured, f"candump captured nothing on vcan0/vcan1: {(cl / 'candump.err').read_text()}"
    assert_decodes_with_dbc(db, captured, "closed-loop capture")
    assert_decodes_with_dbc(db, logged, "bus.log")

    got, want = per_channel(captured), per_channel(logged)
    assert set(want) <= {"vcan0", "vcan1"}, f"bus.log channel names should be vcan0/vcan1, got {sorted(want)}"
    for ch in ("vcan0", "vcan1"):
        assert got.get(ch), f"no traffic captured on {ch}"
        assert len(got[ch]) == len(want.get(ch, [])), f"{ch}: {first_difference(got[ch], want.get(ch, []))}"
        # Every message (id) has one sender, so its payload sequence is fixed on the wire; how frames of
        # different senders interleave within a tick is not (bus.log lists a tick's received frames in
        # the plant's order, candump in arrival order), so compare per id, in order.
        got_ids, want_ids = per_id(got[ch]), per_id(want.get(ch, []))
        assert sorted(got_ids) == sorted(want_ids), f"{ch}: ids captured {_ids(got_ids)} vs bus.log {_ids(want_ids)}"
        for fid in sorted(got_ids):
            a, b = got_ids[fid], want_ids[fid]
            assert a == b, f"{ch} 0x{fid:03X}: {first_difference([(fid, d) for d in a], [(fid, d) for d in b])}"


def test_udsoncan_client_against_a_run_over_vcan(vcan_session):
    """Issue 18's Must-show over real SocketCAN: the exchange of tests/diag_client.py (as on the default bus,
    tests/test_diag_live.py; the ABS's BIT only) against the closed loop's `abs-hil run -i socketcan -c vcan0`,
    EMA_STATUS lost 0.1-0.2 s."""
    from diag_client import check

    if vcan_session.run_problem:
        pytest.fail(f"the tester needs `abs-hil run` over SocketCAN: {vcan_session.run_problem}", pytrace=False)
    cl = vcan_session.out / "closedloop"
    assert (cl / "tester.json").exists(), (cl / "tester.out").read_text()[-3000:]
    check(json.loads((cl / "tester.json").read_text()))
    assert (cl / "tester_rc").read_text().strip() == "0", (cl / "tester.out").read_text()[-3000:]


def _xcp_session(vcan_session):
    if vcan_session.run_problem:
        pytest.fail(f"the XCP test needs abs-hil run: {vcan_session.run_problem}", pytrace=False)
    rc = (vcan_session.out / "xcp.rc").read_text().strip()
    assert rc == "0", f"the XCP master scenario exited {rc}: {(vcan_session.out / 'xcp.out').read_text()[-3000:]}"
    crash = vcan_session.out / "xcp.crash.out"
    if crash.exists():
        import warnings

        codes = (vcan_session.out / "xcp.attempts").read_text().split()
        warnings.warn(f"the XCP master was killed by a signal (exit codes {codes}) and passed when tried again; "
                      f"the thread that crashed: {_crashed_thread(crash.read_text())}")
    return vcan_session.out / "xcp"


def _crashed_thread(text: str) -> str:
    """faulthandler's stack of the thread that took the signal ("Current thread ..."), with the extension modules
    it lists: the part of a crash report that says where it happened."""
    at = text.find("Current thread")
    if at < 0:
        return text[-1500:]
    end = text.find("\n\n", at)
    modules = text.find("Extension modules:", at)
    return text[at:end if end > 0 else at + 2000] + ("\n" + text[modules:modules + 800] if modules > 0 else "")


def test_pyxcp_on_vcan0_uploads_records_and_is_refused_as_on_the_default_bus(vcan_session):
    import xcp_checks as checks
    from xcp_master_scenario import DAQ_S, K1_NEW

    out = _xcp_session(vcan_session)
    res = checks.load(out)
    frames = checks.log_frames(out / "run" / "bus.log")
    checks.check_short_uploads(res, frames)
    checks.check_daq(res, frames, DAQ_S)
    checks.check_refusals(res, K1_NEW)


def test_pyxcp_on_vcan0_calibrates_mid_braking(vcan_session, tmp_path):
    import xcp_checks as checks
    from xcp_master_scenario import DURATION_S, K1_NEW

    out = _xcp_session(vcan_session)
    reference = tmp_path / "reference"
    proc = subprocess.run([sys.executable, "-m", "tools", "run", "--mil", "--duration", str(DURATION_S), "--out",
                           str(reference), "-q"], capture_output=True, text=True, timeout=600, cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    checks.check_calibration(checks.load(out), out / "run", reference, K1_NEW)
