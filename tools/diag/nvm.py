"""The emulated NVM of an ECU: its fault memory, security attempt counter and written DIDs as one JSON file in the
run folder (nvm-abs.json, nvm-ema.json), rewritten (atomically) whenever it changes, so that it survives a
restart, a kill and the end of the run; `--nvm-from DIR` (or a campaign's `nvm_from`) starts a run's ECUs from
another run's files."""
from __future__ import annotations

import json
import os
from pathlib import Path

from firmware.ecu.dem import DemConfig, FaultMemory
from firmware.ecu.dtc import dtc_name, parse_dtc
from firmware.ecu.dids import SNAPSHOT
from tools.errors import UserError

FORMAT = "abs-hil-nvm 1"
ECUS = ("abs", "ema")


def nvm_path(out: str | Path, ecu: str) -> Path:
    return Path(out) / f"nvm-{ecu}.json"


def image(ecu: str, dem: DemConfig, mem: FaultMemory, uds_nvm: dict, tick: int) -> dict:
    """The file's content: the stored DTCs first (a reader's summary), then everything the ECU keeps."""
    exported = dem.export(mem)
    events = []
    for item in exported["events"]:
        snap = item["snapshot"]
        events.append({"dtc": dtc_name(item["dtc"]), "status": f"0x{item['status']:02X}",
                       "occurrences": item["occurrences"], "aging": item["aging"], "order": item["order"],
                       "snapshot": None if snap is None else {f"0x{d:04X}": v for d, v in zip(SNAPSHOT[ecu], snap)}})
    return {"format": FORMAT, "ecu": ecu, "tick": tick, "cycles": exported["cycles"],
            "stored": [dtc_name(dem.dtcs[i]) for i in dem.stored(mem)],
            "fault_memory": {"next_order": exported["next_order"], "events": events},
            "security": {"attempts": uds_nvm["attempts"], "locked_out": uds_nvm["locked_out"]},
            "dids": {f"{did:04X}": value.hex() for did, value in sorted(uds_nvm["dids"].items())}}


def write(path: Path, content: dict) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(content, indent=1))
    os.replace(tmp, path)


def read(path: Path) -> dict:
    """A file's content, checked: UserError (one line) if it is not an NVM image of this bench."""
    try:
        content = json.loads(Path(path).read_text())
    except OSError as exc:
        raise UserError(f"cannot read NVM file {path} ({exc.strerror}): give a run folder with nvm-abs.json / "
                        "nvm-ema.json") from exc
    except ValueError as exc:
        raise UserError(f"NVM file {path} is not JSON ({exc}): give the nvm-*.json an earlier run wrote") from exc
    if not isinstance(content, dict) or content.get("format") != FORMAT:
        raise UserError(f"{path} is not an NVM image of this bench (no \"format\": \"{FORMAT}\"): give the "
                        "nvm-*.json an earlier run wrote")
    try:
        for item in content["fault_memory"]["events"]:
            parse_dtc(item["dtc"])
            int(item["status"], 16)
    except (KeyError, TypeError, ValueError) as exc:
        raise UserError(f"NVM file {path}: a fault memory entry is damaged ({exc}); give an unchanged nvm-*.json") \
            from exc
    return content


def load_folder(folder: str | Path) -> dict[str, dict]:
    """The NVM images of the ECUs in a run folder (--nvm-from DIR): at least one must be there."""
    folder = Path(folder)
    if not folder.is_dir():
        raise UserError(f"--nvm-from {folder}: no such folder; give the folder of an earlier run")
    found = {ecu: read(nvm_path(folder, ecu)) for ecu in ECUS if nvm_path(folder, ecu).exists()}
    if not found:
        raise UserError(f"--nvm-from {folder}: no nvm-abs.json or nvm-ema.json there; give the folder of an "
                        "earlier run")
    return found


def dem_image(ecu: str, content: dict) -> dict:
    """The firmware's export format (DemConfig.restore) from a file's content."""
    fm = content["fault_memory"]
    events = []
    for item in fm["events"]:
        snap = item.get("snapshot")
        events.append({"dtc": parse_dtc(item["dtc"]), "status": int(item["status"], 16),
                       "occurrences": item.get("occurrences", 0), "aging": item.get("aging", 0),
                       "order": item.get("order", 0),
                       "snapshot": None if snap is None else [snap.get(f"0x{d:04X}", 0) for d in SNAPSHOT[ecu]]})
    return {"cycles": content.get("cycles", 0), "next_order": fm.get("next_order", 1), "events": events}


def uds_image(content: dict) -> dict:
    sec = content.get("security", {})
    return {"attempts": sec.get("attempts", 0), "locked_out": sec.get("locked_out", 0),
            "dids": {int(k, 16): v for k, v in content.get("dids", {}).items()}}


def stored_dtcs(folder: str | Path, ecu: str) -> list[str] | None:
    """The DTCs an ECU's fault memory holds at the end of a run (None: the run wrote no NVM for it)."""
    path = nvm_path(folder, ecu)
    if not path.exists():
        return None
    return list(read(path)["stored"])
