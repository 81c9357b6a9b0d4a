"""The diagnostic events of both ECUs and their trouble codes, in one place (docs/diagnostics.md prints this
table; tests/test_diagnostics.py holds the two equal).

A DTC is three bytes (ISO 14229-1 DTCFormatIdentifier 0x01, SAE J2012-DA style): the two bytes of a J2012 code
(U0121: letter P/C/B/U in the top two bits, then four hex digits) and a failure-type byte. Failure types used
here: 0x87 missing message, 0x82 alive/sequence counter incorrect, 0x83 value of signal protection calculation
incorrect (the E2E CRC), 0x81 invalid serial data received (a SecOC authenticator that does not verify: intact
but not authentic, kept apart from the CRC on the same message), 0x19 circuit current above threshold, 0x85
signal above allowable range, 0x96 component internal failure, 0x64 signal plausibility failure, 0x77 commanded
position not reachable. U0121/U0415 (the ABS) are SAE's; our other modules (the plant's sensor interfaces, the
EMA, the motor drive) have no SAE module code, so they get codes of the manufacturer-controlled range (U1xxx,
C1xxx).

Each event has one monitor, which the node runner evaluates once per control step (tools/diag/ecu.py):

| monitor | failed when | tested when |
|---|---|---|
| ("flag", message, signal, rx) | the ECU's own detection flag (an output signal) is 1 | enabled (below) |
| ("timeout", message) | the received message is not valid (age over 3 cycles or E2E state INVALID) | enabled |
| ("counter", message) | a frame of it was refused for its alive counter since the last step | a frame arrived |
| ("crc", message) | a frame of it was refused for its E2E CRC | a frame arrived |
| ("auth", pdu) | a SecOC authenticator failed to verify (MAC, replay, freshness) | a frame was authenticated |
| ("bit",) | the initiated built-in test (RoutineControl 0x0201) failed | the test completed |

Enable condition of "flag" and "timeout" (AUTOSAR Dem style): the message has been received once in this
operation cycle, or `POWER_UP_MS` have passed since the cycle started (the first frames of every node are
still on their way at power-up: that is no fault). For the ABS the Flt flags of its four received messages are
their timeout supervision (the flag is the message's validity), so each is one event, not two.

Debounce (counter based, AUTOSAR Dem style): a failed report steps the event's counter up, a passed one down;
`confirm_ms` of consecutive failed reports (the counter jumps to 0 when the result turns) confirm a flag or
timeout event (pendingDTC, confirmedDTC, an entry with its snapshot in the fault memory): LOST_MS = 40 ms for a
lost message, so a 20 ms dropout is a glitch and an ECU's 50 ms reboot is not. The frame-check events
accumulate instead (+4 per failed step, -1 per passed one, confirmed at +16): a lone counter jump after a lost
frame or a restart does not confirm, 4 bad steps in a row or a persistent rate of bad frames does.
"""
from __future__ import annotations

from dataclasses import dataclass

POWER_UP_MS = 500          # enable condition of flag/timeout monitors (= the firmware's power_up_ms)
AGING_CYCLES = 3           # fault-free operation cycles after which a confirmed DTC is cleared (aged out)

LETTERS = "PCBU"


def dtc_code(code: str, failure_type: int) -> int:
    """'U1140', 0x87 -> 0xD14087."""
    letter = LETTERS.index(code[0])
    return (letter << 22) | (int(code[1:], 16) << 8) | failure_type


def dtc_name(dtc: int) -> str:
    """0xD14087 -> 'U1140-87'."""
    return f"{LETTERS[dtc >> 22]}{(dtc >> 8) & 0x3FFF:04X}-{dtc & 0xFF:02X}"


def parse_dtc(text: str) -> int:
    """'U1140-87' (or '0xD14087', 'D14087') -> the 3-byte DTC; ValueError if it is neither."""
    text = text.strip().upper()
    if len(text) == 8 and text[0] in LETTERS and text[5] == "-":
        digits = text[1:5] + text[6:]
        int(digits, 16)
        if int(text[1], 16) > 3:
            raise ValueError(f"{text}: the first digit of a J2012 code is 0..3")
        return dtc_code(text[:5], int(text[6:], 16))
    value = int(text.removeprefix("0X"), 16)
    if not 0 < value <= 0xFFFFFF:
        raise ValueError(f"{text}: a DTC is 3 bytes")
    return value


@dataclass(frozen=True)
class Event:
    name: str              # "<what>.<detection>", e.g. "EMA_STATUS.lost"
    dtc: int
    monitor: tuple
    confirm_ms: int        # failed reports needed to confirm, in ms of the ECU's step (jump events: consecutive)
    jump: bool = True      # the counter jumps to 0 when the result turns (flags), else it accumulates (frames)
    warning: bool = False  # warningIndicatorRequested while confirmed and failing (the anti-skid caution)
    text: str = ""

    @property
    def code(self) -> str:
        return dtc_name(self.dtc)


U, C = dtc_code, dtc_code
LOST, COUNTER, CRC, AUTH = 0x87, 0x82, 0x83, 0x81
FRAME_CONFIRM_MS = 0       # frame checks: confirmed by the accumulating counter (FRAME_UP/FRAME_THRESHOLD)
FRAME_UP, FRAME_DOWN, FRAME_THRESHOLD = 4, 1, 16


def _frame_checks(message: str, invalid: str, source: str, secured: bool = False) -> list[Event]:
    out = [Event(f"{message}.counter", U(invalid, COUNTER), ("counter", message), FRAME_CONFIRM_MS, False,
                 text=f"{message} from the {source}: alive counter repeated or skipped"),
           Event(f"{message}.crc", U(invalid, CRC), ("crc", message), FRAME_CONFIRM_MS, False,
                 text=f"{message} from the {source}: E2E CRC wrong")]
    if secured:
        out.append(Event(f"{message}.auth", U(invalid, AUTH), ("auth", message), FRAME_CONFIRM_MS, False,
                         text=f"{message} from the {source}: SecOC authenticator does not verify (MAC, replay, "
                              "freshness)"))
    return out


LOST_MS = 40               # a message lost (its Flt flag / invalid) this long: confirmed


ABS_EVENTS: tuple[Event, ...] = (
    Event("WHEEL_SPEED.lost", U("U1110", LOST), ("flag", "ABS_STATUS", "FltWheelSpeed", "WHEEL_SPEED"), LOST_MS,
          warning=True, text="wheel speeds lost or invalid (FltWheelSpeed): anti-skid inoperative"),
    Event("AIRCRAFT_SPEED.lost", U("U1120", LOST), ("flag", "ABS_STATUS", "FltAircraftSpeed", "AIRCRAFT_SPEED"),
          LOST_MS, warning=True, text="aircraft speed / weight on wheels lost or invalid (FltAircraftSpeed)"),
    Event("PILOT_BRAKE.lost", U("U1130", LOST), ("flag", "ABS_STATUS", "FltPilot", "PILOT_BRAKE"), LOST_MS,
          text="pilot brake demand lost or invalid (FltPilot): last demand held"),
    Event("EMA_STATUS.lost", U("U1140", LOST), ("flag", "ABS_STATUS", "FltEmaStatus", "EMA_STATUS"), LOST_MS,
          warning=True, text="EMA status lost or invalid (FltEmaStatus): unmodulated pilot braking"),
    Event("EMA.fault_reported", C("C1200", 0x96), ("flag", "ABS_STATUS", "FltEmaReported", "EMA_STATUS"), LOST_MS,
          warning=True, text="the EMA reports a fault bit (FltEmaReported): unmodulated pilot braking"),
    *_frame_checks("WHEEL_SPEED", "U1410", "wheel speed sensor interface", secured=True),
    *_frame_checks("WHEEL_SPEED_MAC", "U1411", "wheel speed sensor interface (its SecOC PDU)"),
    *_frame_checks("AIRCRAFT_SPEED", "U1420", "INS"),
    *_frame_checks("PILOT_BRAKE", "U1430", "cockpit"),
    *_frame_checks("EMA_STATUS", "U1440", "EMA"),
    Event("BIT.failed", C("C1010", 0x64), ("bit",), 0, text="initiated BIT: sensor plausibility failed at standstill"),
)

EMA_EVENTS: tuple[Event, ...] = (
    Event("PRESSURE_CMD.lost", U("U0121", LOST), ("flag", "EMA_STATUS", "FltCmdTimeout", "PRESSURE_CMD"), LOST_MS,
          warning=True, text="lost communication with the ABS: pressure command lost or invalid (FltCmdTimeout)"),
    Event("MOTOR_FB.lost", U("U1150", LOST), ("flag", "EMA_STATUS", "FltMotorFb", "MOTOR_FB"), LOST_MS,
          warning=True, text="motor drive feedback lost or invalid (FltMotorFb): drive disabled"),
    Event("AIRCRAFT_SPEED.lost", U("U1120", LOST), ("timeout", "AIRCRAFT_SPEED"), LOST_MS,
          text="aircraft speed / weight on wheels lost or invalid (the BIT's preconditions unknown)"),
    Event("motor.over_current", C("C1210", 0x19), ("flag", "EMA_STATUS", "FltOverCurrent", None), 10, warning=True,
          text="motor over-current latched (FltOverCurrent): drive disabled"),
    Event("pressure.over_pressure", C("C0044", 0x85), ("flag", "EMA_STATUS", "FltOverPressure", None), 10,
          warning=True, text="brake pressure sensor above its limit (FltOverPressure): command clamped"),
    *_frame_checks("PRESSURE_CMD", "U0415", "ABS", secured=True),
    *_frame_checks("MOTOR_FB", "U1450", "motor drive"),
    *_frame_checks("AIRCRAFT_SPEED", "U1420", "INS"),
    Event("BIT.failed", C("C1230", 0x77), ("bit",), 0,
          text="initiated BIT: test force not reached or not released at standstill"),
)

EVENTS = {"abs": ABS_EVENTS, "ema": EMA_EVENTS}


def events(ecu: str) -> tuple[Event, ...]:
    try:
        return EVENTS[ecu]
    except KeyError:
        raise ValueError(f"unknown ECU {ecu!r}: abs or ema") from None
