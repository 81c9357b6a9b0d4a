"""What the live XCP sessions must show (issue 19), checked on what the master saw (OUT/xcp.json of
tests/xcp_master_scenario.py) against the run's own files (bus.log, signals.csv, summary.json): used by
tests/test_xcp_live.py (default bus) and tests/test_vcan.py (vcan0)."""
from __future__ import annotations

import csv
import json
from pathlib import Path

from firmware.ecu import xcp
from tools.frames import BusDatabase
from tools.nodes.recorder import LOG_EPOCH_S

DB = BusDatabase.shared()
ABS_STATUS, PRESSURE_CMD = DB["ABS_STATUS"], DB["PRESSURE_CMD"]
CMD, RES = 0x600, 0x601
ANTISKID = 1
TASK_US = 2000


def log_frames(path: Path) -> list[tuple[int, int, bytes]]:
    """(tick, id, data) of every brake-bus frame of a lockstep bus.log, in its order (the plant's frames at
    E + k dt, the answers at E + k dt + 0.5 ms)."""
    out = []
    for line in path.read_text().splitlines():
        stamp, channel, frame = line.split()[:3]
        if channel not in ("brake", "vcan0"):
            continue
        fid, _, data = frame.partition("#")
        tick = round((float(stamp.strip("()")) - LOG_EPOCH_S) * 1000 - 0.25)
        out.append((tick, int(fid, 16), bytes.fromhex(data)))
    return out


def load(out: Path) -> dict:
    res = json.loads((out / "xcp.json").read_text())
    assert "failure" not in res, res["failure"]
    assert res["run_returncode"] == 0, res["run_stderr"]
    return res


def check_short_uploads(res: dict, frames) -> None:
    """Each SHORT_UPLOAD of ABS_STATUS.Mode..Slip answers what ABS_STATUS carried from the same task: the ABS task
    of the tick the answer is logged in (every 2 ms, ABS_STATUS sent at its end; an answer the plant did not wait
    for may be logged a tick later, still that task's), in ANTISKID. pyxcp's i-th result is found on the bus as
    the first answer with its bytes after the i-th SHORT_UPLOAD command (a log sorts a tick's frames by id, so
    a command can stand before the answer to the one before it)."""
    status = {tick: ABS_STATUS.decode(data) for tick, fid, data in frames if fid == ABS_STATUS.frame_id}
    commands = [i for i, (_, fid, data) in enumerate(frames) if fid == CMD and data[0] == xcp.SHORT_UPLOAD]
    results = res["short_uploads"]
    assert len(commands) >= len(results), "fewer SHORT_UPLOAD commands on the bus than pyxcp sent"
    for start, result in zip(commands[-len(results):], results):
        answer = bytes([xcp.PID_RES]) + bytes.fromhex(result)
        tick = next((t for t, fid, data in frames[start:] if fid == RES and data[:5] == answer), None)
        assert tick is not None, f"pyxcp's SHORT_UPLOAD result {result} is not an answer on the bus"
        sent = status[tick - tick % (TASK_US // 1000)]
        mode, slip = answer[1], int.from_bytes(answer[3:5], "little")
        assert (mode, slip) == (sent["Mode"], sent["Slip"]), \
            f"tick {tick}: SHORT_UPLOAD gave mode {mode}, slip {slip}; ABS_STATUS of its task {sent}"
    assert all(int(a[:2], 16) == ANTISKID for a in results), "not taken while braking"
    assert len(set(results)) > 1, "the slip did not change between the uploads"


def check_daq(res: dict, frames, seconds: float) -> None:
    """The DAQ list at the ABS task's event delivered every sample of `seconds` of simulated time, in order,
    stamped with simulated time, each equal to the ABS's frames of the same task (the task its stamp names)."""
    stamps, by_tick = [], {}
    status = {}
    for tick, fid, data in frames:
        if fid == RES and data[0] == 0:                       # the list's first ODT: PID 0 and the timestamp
            stamps.append((tick, int.from_bytes(data[1:5], "little")))
        elif fid in (ABS_STATUS.frame_id, PRESSURE_CMD.frame_id):
            status.setdefault(tick, {}).update(DB.by_id[fid].decode(data))
    assert stamps, "no DAQ packet on the bus"
    # the simulated time of the tick it was sent in: logged then, or (SocketCAN: the plant does not wait for DAQ
    # packets) within the ABS's task period after
    assert all(0 <= tick * 1000 - ts <= TASK_US for tick, ts in stamps), "DAQ timestamps are not simulated time"
    stamps = [(ts // 1000, ts) for _, ts in stamps]
    us = [ts for _, ts in stamps]
    assert all(b - a == TASK_US for a, b in zip(us, us[1:])), "a DAQ sample is missing or out of order"
    rows = res["daq"]
    assert len(rows) == len(stamps), f"pyxcp got {len(rows)} samples, the slave sent {len(stamps)}"
    assert [r[0] for r in rows] == [(u - us[0]) * 1000 for u in us], "pyxcp's timestamps are not the slave's"
    assert us[-1] - us[0] >= seconds * 1e6 - TASK_US, f"the DAQ list covered {(us[-1] - us[0]) / 1e6:.3f} s"
    assert len(rows) >= seconds * 1e6 / TASK_US
    names = res["daq_headers"]
    assert sorted(names) == sorted(res["daq_names"]), names
    moving = 0
    for (tick, _), (_, values) in zip(stamps, rows):
        sample = dict(zip(names, values))
        sent = status[tick]
        for name in ("ABS_STATUS.Mode", "ABS_STATUS.Slip", "ABS_STATUS.SlipRef", "PRESSURE_CMD.PressureCmd"):
            assert sample[name] == sent[name.split(".")[1]], f"tick {tick}: {name} {sample[name]} vs {sent}"
        moving += sample["ABS_STATUS.Mode"] == ANTISKID
    assert moving > 100, "the DAQ list never saw the ABS braking"


def slip_by_tick(path: Path) -> dict[int, float]:
    with open(path) as f:
        return {int(r["tick"]): float(r["ABS_STATUS.Slip"]) for r in csv.DictReader(f) if r["ABS_STATUS.Slip"]}


def check_calibration(res: dict, run: Path, reference: Path, k1_new: float) -> None:
    """The BLF gain's DOWNLOAD: in calibration_changes, taken mid-braking, and the slip trace is the reference
    run's exactly up to it and measurably different after it."""
    summary = json.loads((run / "summary.json").read_text())
    changes = summary["calibration_changes"]
    assert [(c["ecu"], c["name"], c["old"], c["new"], c["who"]) for c in changes] == \
        [("abs", "blf.k1", 60.0, k1_new, "xcp")], changes
    at = changes[0]["tick"]
    assert res["k1_after"] == k1_new
    ours, ref = slip_by_tick(run / "signals.csv"), slip_by_tick(reference / "signals.csv")
    assert ours[at] > 0, "the change was not taken while braking"
    before = [t for t in ours if t <= at + 2 and t in ref]      # the new gain acts from the next task on
    assert all(ours[t] == ref[t] for t in before), "the master changed the run before its DOWNLOAD"
    after = [abs(ours[t] - ref[t]) for t in ours if t > at and t in ref]
    assert max(after) >= 3e-4, f"the slip trace did not change measurably: at most {max(after):.6f}"
    abs_node = next(n for n in summary["nodes"] if n["name"] == "abs")
    assert abs_node["xcp"]["errors"] == {"ERR_ACCESS_LOCKED": 2, "ERR_OUT_OF_RANGE": 1,
                                         "ERR_WRITE_PROTECTED": 1}, abs_node["xcp"]


def check_refusals(res: dict, k1_new: float) -> None:
    errors = res["errors"]
    assert errors["out_of_limits"] == xcp.ERR_OUT_OF_RANGE, errors
    assert errors["read_only"] == xcp.ERR_WRITE_PROTECTED, errors
    assert res["k1_after_refused"] == k1_new, "a refused DOWNLOAD changed the value"
    assert errors["wrong_key"] == xcp.ERR_ACCESS_LOCKED, errors
    assert res["calpag_locked"], "a wrong key unlocked CAL/PAG"
    assert errors["locked_download"] == xcp.ERR_ACCESS_LOCKED, errors
    assert res["k1_after_locked"] == k1_new, "a DOWNLOAD to the locked resource changed the value"
