"""The XCP master session of tests/test_xcp_live.py (default bus) and tests/test_vcan.py (vcan0 in the VM): pyxcp as
its users run it, against a live lockstep run it starts, everything it saw written to OUT/xcp.json for the tests
to check against the run's own files.

    python tests/xcp_master_scenario.py OUT [--interface socketcan --channel vcan0]

The user's side, as pyxcp's documentation has it: a pyxcp_conf.py (traitlets) with the transport, the CAN ids of
the DBC, 8-byte frames, the seed-and-key function and bounded retries; `ArgumentParser(...).run()` reading it from
the command line (`-c FILE`: pyxcp parses sys.argv, so the script's own arguments go before it is called); its own
python-can bus instance; DAQ through pyxcp's DaqOnlinePolicy.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

DURATION_S = 14.0          # simulated: ANTISKID from ~7.9 s (lift-off), the DAQ list over the first 10 s
DAQ_S = 10.0
CALIBRATE_AT_S = 9.5       # the BLF gain's DOWNLOAD, mid-braking
K1_NEW, K1_OUT_OF_LIMITS, WRONG_KEY = 10000.0, 20000.0, b"\x00" * 6
DAQ_NAMES = ["ABS_STATUS.Mode", "ABS_STATUS.Slip", "ABS_STATUS.SlipRef", "PRESSURE_CMD.PressureCmd", "state.lam_r"]
SHORT_UPLOADS = 10

CONFIG = """\
# pyxcp_conf.py of the ABS ECU, as a user writes it (docs/xcp.md)
from tools.xcp import seed_and_key

c = get_config()  # noqa: F821
c.PyXCP.log_level = 30
c.Transport.layer = "CAN"
c.Transport.timeout = {timeout}
c.Transport.Can.interface = {interface!r}
c.Transport.Can.channel = {channel!r}
c.Transport.Can.can_id_master = 0x600
c.Transport.Can.can_id_slave = 0x601
c.Transport.Can.can_id_broadcast = 0x6FF
c.Transport.Can.max_dlc_required = True
c.General.seed_n_key_function = seed_and_key
c.General.max_retries = 2
c.General.connect_retries = 3
"""


def xcp_error(exc) -> int | None:
    """The XCP error code behind a pyxcp exception (its error handler's SystemExit, or XcpResponseError)."""
    code = getattr(exc, "error_code", None)
    if code is None and hasattr(exc, "get_error_code"):
        code = exc.get_error_code()
    return None if code is None else int(getattr(code, "intvalue", code))


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("out")
    p.add_argument("--interface", default="abs_hil_local")
    p.add_argument("--channel", default="brake")
    p.add_argument("--timeout", type=float, default=2.0)
    args = p.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    run_args = ["run", "--duration", str(DURATION_S), "--out", str(out / "run"), "--overwrite", "-q"]
    if args.interface == "abs_hil_local":
        sock = out / "bus.sock"
        run_args += ["--bus-socket", str(sock)]
        extra = f"c.CanCustom.extra_params = {{'socket': {str(sock)!r}}}\n"
    else:
        run_args += ["-i", args.interface, "-c", args.channel]
        extra = ""
    conf = out / "pyxcp_conf.py"
    conf.write_text(CONFIG.format(timeout=args.timeout, interface=args.interface, channel=args.channel) + extra)
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    # the folder of an earlier attempt (a master killed by a signal in the VM, tests/test_vcan.py) holds a bus.log
    # that would pass for this run's start (started() below) while the new run is still importing: it goes first
    shutil.rmtree(out / "run", ignore_errors=True)
    run = subprocess.Popen([sys.executable, "-m", "tools", *run_args], cwd=REPO, env=env,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    result: dict = {"errors": {}}
    try:
        started(out / "run" / "bus.log", run)
        result.update(session(conf, args))
    except Exception as exc:  # noqa: BLE001 - what failed goes to the test's report
        import traceback

        result["failure"] = traceback.format_exc()
        print(f"xcp master failed: {exc!r}", file=sys.stderr)
    finally:
        try:
            _, err = run.communicate(timeout=900)
        except subprocess.TimeoutExpired:
            run.kill()
            _, err = run.communicate()
        result["run_returncode"] = run.returncode
        result["run_stderr"] = err[-3000:]
        (out / "xcp.json").write_text(json.dumps(result, indent=1))
    return 0


def started(log: Path, run: subprocess.Popen, wait_s: float = 900.0) -> None:
    """Until the run's time has started (its bus.log has frames): the nodes' start-up (long in the VM) is not
    CONNECT's to wait for, which keeps its retries few."""
    deadline = time.monotonic() + wait_s
    while not (log.exists() and log.stat().st_size > 0):
        if run.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"the run did not start (exit code {run.poll()})")
        time.sleep(0.05)


def session(conf: Path, args) -> dict:
    from pyxcp.cmdline import ArgumentParser
    from pyxcp.config import get_application, reset_application
    from pyxcp.daq_stim import DaqList, DaqOnlinePolicy
    from pyxcp.master import errorhandler

    from tools.xcp import DAQ_TYPES, ecu_symbols, pack, unpack

    table, _ = ecu_symbols("abs")
    rows: list = []

    class Recorder(DaqOnlinePolicy):
        def on_daq_list(self, daq_list, timestamp0, timestamp1, payload):
            rows.append((int(timestamp1), [int(v) for v in payload]))

    sys.argv = [sys.argv[0], "-c", str(conf)]            # pyxcp's command line, read by its first use:
    reset_application()
    parser = ArgumentParser(description="abs-hil XCP live test")
    get_application()                                    # ... here, before the DAQ policy (which looks it up)
    measurements = [(n, table[n].address, 0, DAQ_TYPES[(table[n].size, table[n].signed)]) for n in DAQ_NAMES]
    daq = Recorder([DaqList("abs_task", 0, False, True, measurements)])
    res: dict = {"daq_names": DAQ_NAMES, "errors": {}}
    k1 = table.calibration["blf.k1"]
    period = table.calibration["period_us"]
    mode = table["ABS_STATUS.Mode"]
    with parser.run(policy=daq) as x:
        started = time.monotonic()
        x.connect()
        res["connect_s"] = round(time.monotonic() - started, 3)
        x.cond_unlock()                                  # CAL/PAG and DAQ, with the configured key function
        daq.setup()
        daq.start()
        while not rows or rows[-1][0] < CALIBRATE_AT_S * 1e9:
            time.sleep(0.01)
        x.setMta(k1.address)
        x.download(pack(k1, K1_NEW))
        x.setMta(k1.address)
        res["k1_after"] = unpack(k1, x.upload(k1.size))
        while rows[-1][0] - rows[0][0] < DAQ_S * 1e9:
            time.sleep(0.01)
        daq.stop()
        res["daq"] = list(rows)
        res["daq_headers"] = [h[0] for h in daq.daq_lists[0].headers]       # the payload's order (pyxcp's layout)
        # SHORT_UPLOAD of ABS_STATUS.Mode .. ABS_STATUS.Slip (4 bytes: Mode, a gap, Slip), in ANTISKID
        res["short_uploads"] = [x.shortUpload(4, mode.address).hex() for _ in range(SHORT_UPLOADS)]
        for name, c, value in (("out_of_limits", k1, K1_OUT_OF_LIMITS), ("read_only", period, 1000)):
            x.setMta(c.address)
            try:
                x.download(pack(c, value))
                res["errors"][name] = 0
            except Exception as exc:  # noqa: BLE001 - pyxcp reports the slave's error code this way
                res["errors"][name] = xcp_error(exc)
        x.setMta(k1.address)
        res["k1_after_refused"] = unpack(k1, x.upload(k1.size))
        # a wrong key: refused, the slave disconnects; connected again, CAL/PAG is still locked
        x.disconnect()
        x.connect()
        x.getSeed(0, 0x01)
        try:
            x.unlock(6, WRONG_KEY)
            res["errors"]["wrong_key"] = 0
        except Exception as exc:  # noqa: BLE001
            res["errors"]["wrong_key"] = xcp_error(exc)
        x.connect()
        res["calpag_locked"] = bool(x.getStatus().resourceProtectionStatus.calpag)
        errorhandler.disable_error_handling(True)        # the raw answer (pyxcp would try to unlock on its own)
        try:
            x.setMta(k1.address)
            x.download(pack(k1, 1.0))
            res["errors"]["locked_download"] = 0
        except Exception as exc:  # noqa: BLE001
            res["errors"]["locked_download"] = xcp_error(exc)
        finally:
            errorhandler.disable_error_handling(False)
        x.setMta(k1.address)
        res["k1_after_locked"] = unpack(k1, x.upload(k1.size))
        x.disconnect()
    reset_application()
    return res


if __name__ == "__main__":
    sys.exit(main())
