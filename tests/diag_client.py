"""The Must-show exchange of issue 18 with the real client library users have: udsoncan's `Client` over can-isotp's
`NotifierBasedCanStack`, set up as udsoncan's documentation does ("Using UDS over python-can"), on a python-can
bus of its own, against a live run (tests/test_diag_live.py on the default bus, tests/test_vcan.py on vcan0).

    python tests/diag_client.py RESULTS.json -i abs_hil_local -c brake --bus-kwargs socket=PATH [--slow]

The run it talks to brakes from a few m/s with EMA_STATUS dropped for a while; the script (1) enters the extended
session, (2) reads F195, (3) starts the BIT while rolling, (4) after the loss (`--loss-end`) reads the ABS's
confirmed DTCs, clears them and reads again, (5) sends wrong keys, (6) waits until the aircraft has been at rest
for 100 ms and starts the BITs again, and writes what it saw to RESULTS.json (the test asserts on it, `check`).
`--slow`: timeouts for a run that is much slower than real time (the VM). Only udsoncan, can-isotp and python-can
here, no code of the bench's.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
import traceback

import can
import isotp
import udsoncan
from udsoncan.client import Client
from udsoncan.connections import PythonIsoTpConnection
from udsoncan.exceptions import NegativeResponseException

ECUS = {"abs": (0x740, 0x748), "ema": (0x741, 0x749)}
DIDS = {0xF195: udsoncan.AsciiCodec(16), 0x0100: ">L", 0x0105: ">H", 0x0106: ">H", 0x0107: ">H", 0x0103: ">H",
        0x0101: ">B", 0x0108: ">B", 0x0110: ">H", 0x0111: ">H", 0x0112: ">h", 0x0114: ">B"}
ROUTINE_BIT = 0x0201
EMA_STATUS_LOST = 0xD14087          # U1140-87, docs/diagnostics.md


def security_algo(level, seed, params):
    """The bench's published test algorithm (docs/diagnostics.md), as a user's security DLL would be."""
    x = (int.from_bytes(seed, "big") ^ params["secret"]) & 0xFFFFFFFF
    x = ((x << 11) | (x >> 21)) & 0xFFFFFFFF
    return ((x + 0x9E3779B9) & 0xFFFFFFFF).to_bytes(4, "big")


def client_for(bus, notifier, ecu: str, slow: bool) -> Client:
    txid, rxid = ECUS[ecu]
    address = isotp.Address(isotp.AddressingMode.Normal_11bits, txid=txid, rxid=rxid)
    params = {"tx_padding": 0xCC, "tx_data_min_length": 8, "blocking_send": False}
    if slow:
        params.update(rx_flowcontrol_timeout=60_000, rx_consecutive_frame_timeout=60_000)
    stack = isotp.NotifierBasedCanStack(bus, notifier, address=address, params=params)
    config = dict(udsoncan.configs.default_client_config)
    config["data_identifiers"] = dict(DIDS)
    config["security_algo"] = security_algo
    config["security_algo_params"] = {"secret": {"abs": 0x41425331, "ema": 0x454D4131}[ecu]}
    config["extended_data_size"] = 1
    config["dtc_snapshot_did_size"] = 2
    # The ECU answers within P2 = 50 ms of simulated time; the client counts wall-clock time, and a run goes
    # faster or (loaded machine, VM) much slower than real time: generous timeouts instead of the server's.
    config["use_server_timing"] = False
    config["p2_timeout"] = 60.0 if slow else 3.0
    config["p2_star_timeout"] = 600.0 if slow else 30.0
    config["request_timeout"] = None if slow else 60.0
    return Client(PythonIsoTpConnection(stack), config=config)


def nrc_of(call) -> int | None:
    try:
        call()
    except NegativeResponseException as exc:
        return exc.response.code
    return None


def check(results: dict) -> None:
    """What the Must-show asks of the client's exchange (shared with the vcan test)."""
    assert "error" not in results, results.get("traceback") or results.get("error")
    assert results["session"]["positive"] and (results["session"]["p2"], results["session"]["p2_star"]) == (0.05, 5.0)
    assert results["f195"]["value"] == "ABS-FW 01.00.00 "
    rolling = results["bit_rolling"]
    assert rolling["speed_mps"] > 0.2, "the BIT was not asked while rolling (above the ECUs' 0.2 m/s at rest)"
    assert (rolling["abs_nrc"], rolling["ema_nrc"]) == (0x22, 0x22)
    after_loss = results["dtcs_after_loss"]
    assert [d for d, _status in after_loss["dtcs"]] == [EMA_STATUS_LOST] and after_loss["confirmed"] == [True]
    assert results["dtcs_after_clear"]["dtcs"] == []
    assert results["wrong_keys"]["nrcs"] == [0x35, 0x35, 0x36]
    assert results["wrong_keys"]["after"] == 0x37           # the delay after too many attempts
    assert results["right_key"]["unlocked"]
    bits = results["bit_standstill"]
    assert bits and all(record[:2] == "00" for record in bits.values()), bits      # result byte: 0 passed


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("results")
    ap.add_argument("-i", "--interface", required=True)
    ap.add_argument("-c", "--channel", required=True)
    ap.add_argument("--bus-kwargs", nargs="*", default=[])
    ap.add_argument("--loss-end", type=float, default=1.0, help="simulated s at which EMA_STATUS is back")
    ap.add_argument("--slow", action="store_true")
    ap.add_argument("--bits", default="abs,ema", help="whose BIT to run at standstill (comma-separated)")
    args = ap.parse_args(argv)
    kwargs = dict(item.split("=", 1) for item in args.bus_kwargs)
    if args.interface == "abs_hil_local":
        kwargs["connect_timeout"] = 120
    out: dict = {"steps": []}
    bus = can.Bus(interface=args.interface, channel=args.channel, **kwargs)
    ticks = can.BufferedReader()
    notifier = can.Notifier(bus, [ticks], timeout=0.1)
    try:
        sim_t = [0.0]

        def wait_for(t_s: float, limit_s: float) -> None:
            """Until the run's SIM_TICK passes t_s (the bus's time, from a listener of our own)."""
            deadline = time.monotonic() + limit_s
            while sim_t[0] < t_s:
                msg = ticks.get_message(0.5)
                if msg is not None and msg.arbitration_id == 0x010 and len(msg.data) >= 4:
                    sim_t[0] = int.from_bytes(msg.data[:4], "little") / 1000.0
                if time.monotonic() > deadline:
                    raise TimeoutError(f"the run's time did not reach {t_s} s (at {sim_t[0]} s)")

        def step(name: str, **values) -> None:
            out["steps"].append(name)
            out[name] = values

        limit = 3600.0 if args.slow else 120.0
        wait_for(0.02, limit)
        with client_for(bus, notifier, "abs", args.slow) as abs_, client_for(bus, notifier, "ema", args.slow) as ema:
            r = abs_.change_session(3)
            step("session", p2=r.service_data.p2_server_max, p2_star=r.service_data.p2_star_server_max,
                 positive=r.positive)
            ema.change_session(3)
            step("f195", value=abs_.read_data_by_identifier(0xF195).service_data.values[0xF195])
            speed = abs_.read_data_by_identifier(0x0105).service_data.values[0x0105][0] / 256.0
            step("bit_rolling", speed_mps=speed, abs_nrc=nrc_of(lambda: abs_.start_routine(ROUTINE_BIT)),
                 ema_nrc=nrc_of(lambda: ema.start_routine(ROUTINE_BIT)))
            wait_for(args.loss_end + 0.1, limit)
            found = abs_.get_dtc_by_status_mask(0x08).service_data.dtcs
            step("dtcs_after_loss", dtcs=[[d.id, d.status.get_byte_as_int()] for d in found],
                 confirmed=[d.status.confirmed for d in found])
            abs_.clear_dtc(0xFFFFFF)
            step("dtcs_after_clear", dtcs=[d.id for d in abs_.get_dtc_by_status_mask(0x08).service_data.dtcs])
            wrong = []
            for _ in range(3):
                seed = abs_.request_seed(1).service_data.seed
                wrong.append(nrc_of(lambda: abs_.send_key(2, bytes(a ^ 0xFF for a in security_algo(
                    1, seed, {"secret": 0x41425331})))))
            step("wrong_keys", nrcs=wrong, after=nrc_of(lambda: abs_.request_seed(1)))
            ema.unlock_security_access(1)
            step("right_key", unlocked=True)
            deadline = time.monotonic() + limit
            at_rest_since = None
            while True:              # at rest for 100 ms of simulated time; polling keeps the session (S3) alive
                values = abs_.read_data_by_identifier([0x0100, 0x0105, 0x0108]).service_data.values
                now_ms = values[0x0100][0]
                if values[0x0105][0] == 0 and values[0x0108][0] == 1:
                    at_rest_since = now_ms if at_rest_since is None else at_rest_since
                    if now_ms - at_rest_since >= 100:
                        break
                else:
                    at_rest_since = None
                if time.monotonic() > deadline:
                    raise TimeoutError("no standstill")
                time.sleep(0.05)
            ema.change_session(3)
            abs_.change_session(3)
            res = {}
            for name, client in (("abs", abs_), ("ema", ema)):
                if name not in args.bits.split(","):
                    continue
                r = client.start_routine(ROUTINE_BIT)
                res[name] = r.service_data.routine_status_record.hex()
            step("bit_standstill", **res)
    except Exception as exc:  # noqa: BLE001 - the test reports what went wrong
        out["error"] = f"{type(exc).__name__}: {exc}"
        out["traceback"] = traceback.format_exc()
    finally:
        notifier.stop()
        bus.shutdown()
        with open(args.results, "w") as f:
            json.dump(out, f, indent=1)
    return 1 if "error" in out else 0


if __name__ == "__main__":
    sys.exit(main())
