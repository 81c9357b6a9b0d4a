"""Campaign checks on a run folder's diagnostics (files only: nvm-*.json, diag.json): the fault memory each ECU
holds at the end of the run (`fault_memory = { abs = ["U1140-87"], ema = [] }`: exactly these DTCs stored,
i.e. confirmed), and the scripted tester's exchanges (each expect, and the ECU's P2 / P2* timing)."""
from __future__ import annotations

import json
from pathlib import Path

from firmware.ecu.dtc import dtc_name, events, parse_dtc
from tools.diag.nvm import ECUS, stored_dtcs
from tools.errors import UserError


def check_fault_memory(table, where: str) -> dict[str, list[str]]:
    """A scenario's `fault_memory`: ECU -> the DTCs of its table it must hold (normalised 'U1140-87' names)."""
    if not isinstance(table, dict):
        raise UserError(f"{where}: give a table of ECU = [DTCs], e.g. {{ abs = [\"U1140-87\"], ema = [] }}")
    out = {}
    for ecu, dtcs in table.items():
        if ecu not in ECUS:
            raise UserError(f"{where}: unknown ECU '{ecu}': use {' or '.join(ECUS)}")
        if not isinstance(dtcs, list):
            raise UserError(f"{where}.{ecu}: give a list of DTCs, e.g. [\"U1140-87\"] ([] for none)")
        known = {e.dtc for e in events(ecu)}
        names = []
        for text in dtcs:
            try:
                code = parse_dtc(str(text))
            except ValueError:
                raise UserError(f"{where}.{ecu}: {text!r} is not a DTC; write e.g. \"U1140-87\"") from None
            if code not in known:
                raise UserError(f"{where}.{ecu}: {dtc_name(code)} is not a DTC of the {ecu.upper()} "
                                f"(docs/diagnostics.md): {', '.join(e.code for e in events(ecu))}")
            names.append(dtc_name(code))
        out[ecu] = names
    return out


def diag_results(run_dir: str | Path, values: dict) -> list[dict]:
    """Criterion-like results (expr, passed, detail) of the scenario's fault-memory and tester checks."""
    run_dir = Path(run_dir)
    results = []
    expected = values.get("fault_memory")
    if expected is not None:
        for ecu, want in check_fault_memory(expected, "fault_memory").items():
            got = stored_dtcs(run_dir, ecu)
            results.append({"expr": f"fault_memory {ecu} == [{', '.join(want)}]",
                             "passed": got is not None and sorted(got) == sorted(want),
                             "detail": "no NVM written" if got is None else f"stored: [{', '.join(got)}]"})
    path = run_dir / "diag.json"
    if values.get("diag") and path.exists():
        for i, ex in enumerate(json.loads(path.read_text())):
            got = "; ".join(f"{r['ecu']} {r['response']} at {r['tick']} ms" for r in ex.get("responses", [])) \
                or ex.get("not_sent") or "no response"
            timing = "" if ex.get("timing_ok", True) else " (later than the announced P2/P2*)"
            results.append({"expr": f"diag[{i}] {ex['at']:g} s {ex['ecu']} {ex['request']}"
                                    + (f" -> {ex['expect']}" if "expect" in ex else ""),
                            "passed": bool(ex.get("passed")), "detail": got + timing})
    elif values.get("diag"):
        results.append({"expr": "diag", "passed": False, "detail": "the run wrote no diag.json"})
    return results


def diag_metrics(run_dir: str | Path) -> dict:
    """Campaign metrics of the diagnostics: the DTCs stored per ECU (text and count), the tester's exchanges."""
    run_dir = Path(run_dir)
    out = {}
    total = None
    for ecu in ECUS:
        got = stored_dtcs(run_dir, ecu)
        out[f"dtcs_{ecu}"] = None if got is None else (", ".join(got) or "none")
        if got is not None:
            total = (total or 0) + len(got)
    out["dtcs_stored"] = total
    for ecu in ECUS:
        node = run_dir / f"node-{ecu}.json"
        stats = json.loads(node.read_text()).get("diag") if node.exists() else None
        if stats:
            out["diag_rejected_frames"] = out.get("diag_rejected_frames", 0) + stats["frames_rejected"]
            out["diag_negative"] = out.get("diag_negative", 0) + stats["uds"]["negative"]
    path = run_dir / "diag.json"
    if path.exists():
        exchanges = json.loads(path.read_text())
        out["diag_failed"] = sum(1 for ex in exchanges if not ex.get("passed"))
        times = [t for ex in exchanges for t in ex.get("response_ms", [])]
        out["diag_max_response_ms"] = max(times, default=None)
    return out
