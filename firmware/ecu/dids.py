"""The data identifiers (UDS 0x22 / 0x2E) of each ECU: identification strings, the writable records kept in NVM,
the operating time, and live values taken from the ECU's symbol table (firmware/ecu/symbols.py, their one
source: size, sign and format are the measurement's). Values go out big-endian; strings are ASCII, padded with
spaces to their fixed length. The snapshot of a DTC (0x19 04, record 0x01) is the list SNAPSHOT of DIDs, read
when the DTC is confirmed.
"""
from __future__ import annotations

from dataclasses import dataclass

from firmware.calibration import make_time
from firmware.ecu.symbols import symbol_table

OPERATING_TIME = 0x0100          # ms since the operation cycle began (uint32)

# identification: DID -> (key, length); the runner supplies the strings
IDENTIFICATION = {0xF187: ("spare_part_number", 16), 0xF18C: ("serial_number", 10),
                  0xF195: ("software_version", 16), 0xF804: ("calibration_id", 16)}
# writable (extended session, security unlocked), kept in NVM: DID -> (key, length)
WRITABLE = {0xF190: ("aircraft_id", 17), 0xF198: ("repair_shop_code", 10)}

LIVE = {
    "abs": {0x0101: "ABS_STATUS.Mode", 0x0102: "ABS_STATUS.Slip", 0x0103: "PRESSURE_CMD.PressureCmd",
            0x0104: "ABS_FRICTION.MuStarEst", 0x0105: "AIRCRAFT_SPEED.Vx", 0x0106: "WHEEL_SPEED.Omega1",
            0x0107: "WHEEL_SPEED.Omega2", 0x0108: "AIRCRAFT_SPEED.WeightOnWheels",
            0x0109: "ABS_FRICTION.LambdaStarEst", 0x010A: "ABS_FRICTION.Surface"},
    "ema": {0x0105: "AIRCRAFT_SPEED.Vx", 0x0108: "AIRCRAFT_SPEED.WeightOnWheels",
            0x0110: "PRESSURE_CMD.PressureCmd", 0x0111: "EMA_STATUS.PressureFb", 0x0112: "EMA_STATUS.MotorCurrent",
            0x0113: "MOTOR_CMD.CurrentCmd", 0x0114: "MOTOR_CMD.DriveEnable"},
}
SNAPSHOT = {"abs": (OPERATING_TIME, 0x0105, 0x0106, 0x0107, 0x0103, 0x0101),
            "ema": (OPERATING_TIME, 0x0105, 0x0110, 0x0111, 0x0112, 0x0114)}
SW_VERSION = {"abs": "ABS-FW 01.00.00", "ema": "EMA-FW 01.00.00"}
PART_NUMBER = {"abs": "ABSHIL-BSCU-0001", "ema": "ABSHIL-EMAC-0001"}


@dataclass(frozen=True)
class Did:
    did: int
    name: str
    size: int
    signed: bool
    kind: str               # "ident" | "nvm" (writable) | "time" | "live"
    key: str                # identification/NVM key, or the symbol's name
    measurement: object = None

    @property
    def writable(self) -> bool:
        return self.kind == "nvm"


@make_time
def did_table(ecu: str) -> dict[int, Did]:
    """Every DID of the ECU, by number."""
    table = symbol_table(ecu)
    out: dict[int, Did] = {}
    for did, (key, size) in IDENTIFICATION.items():
        out[did] = Did(did, key, size, False, "ident", key)
    for did, (key, size) in WRITABLE.items():
        out[did] = Did(did, key, size, False, "nvm", key)
    out[OPERATING_TIME] = Did(OPERATING_TIME, "operating_time_ms", 4, False, "time", "")
    for did, name in LIVE[ecu].items():
        m = table[name]
        out[did] = Did(did, name, m.size, m.signed, "live", name, m)
    return dict(sorted(out.items()))


def encode(did: Did, raw: int) -> bytes:
    return (raw & ((1 << (8 * did.size)) - 1)).to_bytes(did.size, "big")


def text(value: str, size: int) -> bytes:
    """A fixed-length ASCII field (padded with spaces, cut to size)."""
    return value.encode("ascii", "replace")[:size].ljust(size, b" ")
