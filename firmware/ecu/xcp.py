"""The protocol layer of an XCP slave (ASAM MCD-1 XCP 1.x, on CAN: 8-byte CTO/DTO), as a pure step on bytes and
integers: `command(cto, tick)` takes one command packet and returns the packets to send; `sample(tick)` returns
the DAQ packets of the event channels that fire at the end of base tick `tick`. What the slave reads and writes
is the runner's `memory` (tools/nodes/xcp_slave.py: the symbol table's measurement area, the calibration pages,
read-only strings): `read(address, n) -> bytes | None` (None: not accessible), `write(address, data) -> error
code (0 ok)`, `page(mode) -> page`, `set_page(ecu, xcp, page) -> error code`, `store() -> error code`.

Commands: CONNECT, DISCONNECT, GET_STATUS, SYNCH, GET_COMM_MODE_INFO, GET_ID, GET_SEED, UNLOCK, SET_MTA, UPLOAD,
SHORT_UPLOAD, DOWNLOAD, SET_REQUEST (STORE_CAL_REQ), GET_CAL_PAGE, SET_CAL_PAGE, GET_PAG_PROCESSOR_INFO, dynamic
DAQ (FREE_DAQ, ALLOC_DAQ, ALLOC_ODT, ALLOC_ODT_ENTRY, SET_DAQ_PTR, WRITE_DAQ, SET_DAQ_LIST_MODE,
START_STOP_DAQ_LIST, START_STOP_SYNCH, GET_DAQ_CLOCK, GET_DAQ_PROCESSOR_INFO, GET_DAQ_RESOLUTION_INFO,
GET_DAQ_EVENT_INFO) and, on the broadcast id, TRANSPORT_LAYER_CMD GET_SLAVE_ID. Anything else is answered with
the error code the standard defines (ERR_CMD_UNKNOWN, ERR_CMD_SYNTAX, ...), counted, never raised. Multi-byte
parameters are Intel (little endian); the address granularity is one byte; UPLOAD of more than 7 bytes uses the
slave block mode (one response packet per 7 bytes).
"""
from __future__ import annotations

import hashlib
import hmac

# error codes (XCP protocol layer, "error codes")
ERR_CMD_SYNCH = 0x00
ERR_CMD_BUSY = 0x10
ERR_DAQ_ACTIVE = 0x11
ERR_CMD_UNKNOWN = 0x20
ERR_CMD_SYNTAX = 0x21
ERR_OUT_OF_RANGE = 0x22
ERR_WRITE_PROTECTED = 0x23
ERR_ACCESS_DENIED = 0x24
ERR_ACCESS_LOCKED = 0x25
ERR_PAGE_NOT_VALID = 0x26
ERR_MODE_NOT_VALID = 0x27
ERR_SEGMENT_NOT_VALID = 0x28
ERR_SEQUENCE = 0x29
ERR_DAQ_CONFIG = 0x2A
ERR_MEMORY_OVERFLOW = 0x30
ERR_GENERIC = 0x31
ERROR_NAMES = {v: k for k, v in globals().items() if k.startswith("ERR_")}

PID_RES, PID_ERR = 0xFF, 0xFE
RES_CALPAG, RES_DAQ = 0x01, 0x04          # resource bits (CONNECT, GET_STATUS, GET_SEED, UNLOCK)
MAX_CTO = MAX_DTO = 8
SEED_LEN = KEY_LEN = 6                    # one GET_SEED response, one UNLOCK command
# dynamic DAQ resources
MAX_DAQ = 8                               # DAQ lists
MAX_ODT = 64                              # ODTs in all lists (absolute ODT numbers 0..63 are the PIDs)
MAX_ODT_ENTRIES = 7                       # entries per ODT (a DTO has 7 data bytes)
MAX_ENTRIES = 256                         # ODT entries in all lists
MAX_ODT_ENTRY_SIZE = MAX_DTO - 1
TS_SIZE = 4                               # DAQ timestamp: 4 bytes, 1 us per tick of the timestamp, simulated time
MAX_COMMANDS_PER_TICK = 16

# command codes
CONNECT, DISCONNECT, GET_STATUS, SYNCH, GET_COMM_MODE_INFO, GET_ID = 0xFF, 0xFE, 0xFD, 0xFC, 0xFB, 0xFA
SET_REQUEST, GET_SEED, UNLOCK, SET_MTA, UPLOAD, SHORT_UPLOAD = 0xF9, 0xF8, 0xF7, 0xF6, 0xF5, 0xF4
TRANSPORT_LAYER_CMD, DOWNLOAD, SET_CAL_PAGE, GET_CAL_PAGE, GET_PAG_PROCESSOR_INFO = 0xF2, 0xF0, 0xEB, 0xEA, 0xE9
SET_DAQ_PTR, WRITE_DAQ, SET_DAQ_LIST_MODE, START_STOP_DAQ_LIST, START_STOP_SYNCH = 0xE2, 0xE1, 0xE0, 0xDE, 0xDD
GET_DAQ_CLOCK, GET_DAQ_PROCESSOR_INFO, GET_DAQ_RESOLUTION_INFO, GET_DAQ_EVENT_INFO = 0xDC, 0xDA, 0xD9, 0xD7
FREE_DAQ, ALLOC_DAQ, ALLOC_ODT, ALLOC_ODT_ENTRY = 0xD6, 0xD5, 0xD4, 0xD3
# the shortest packet of each command (ERR_CMD_SYNTAX below)
MIN_LENGTH = {CONNECT: 2, DISCONNECT: 1, GET_STATUS: 1, SYNCH: 1, GET_COMM_MODE_INFO: 1, GET_ID: 2, SET_REQUEST: 4,
              GET_SEED: 3, UNLOCK: 2, SET_MTA: 8, UPLOAD: 2, SHORT_UPLOAD: 8, TRANSPORT_LAYER_CMD: 2, DOWNLOAD: 2,
              SET_CAL_PAGE: 4, GET_CAL_PAGE: 3, GET_PAG_PROCESSOR_INFO: 1, SET_DAQ_PTR: 6, WRITE_DAQ: 8,
              SET_DAQ_LIST_MODE: 8, START_STOP_DAQ_LIST: 4, START_STOP_SYNCH: 2, GET_DAQ_CLOCK: 1,
              GET_DAQ_PROCESSOR_INFO: 1, GET_DAQ_RESOLUTION_INFO: 1, GET_DAQ_EVENT_INFO: 4, FREE_DAQ: 1,
              ALLOC_DAQ: 4, ALLOC_ODT: 5, ALLOC_ODT_ENTRY: 6}
PROTECTED = {DOWNLOAD: RES_CALPAG, SET_CAL_PAGE: RES_CALPAG, GET_CAL_PAGE: RES_CALPAG, SET_REQUEST: RES_CALPAG,
             **dict.fromkeys((SET_DAQ_PTR, WRITE_DAQ, SET_DAQ_LIST_MODE, START_STOP_DAQ_LIST, START_STOP_SYNCH,
                              GET_DAQ_CLOCK, FREE_DAQ, ALLOC_DAQ, ALLOC_ODT, ALLOC_ODT_ENTRY), RES_DAQ)}
# DAQ list mode bits (SET_DAQ_LIST_MODE)
MODE_DIRECTION_STIM, MODE_TIMESTAMP, MODE_PID_OFF = 0x02, 0x10, 0x20
STATUS_DAQ_RUNNING = 0x40


def xcp_key(secret: bytes, resource: int, seed: bytes) -> bytes:
    """The key the bench's seed-and-key algorithm gives for `seed` of `resource`: HMAC-SHA256 over the resource
    byte and the seed, truncated (the master side: tools.xcp.seed_and_key, pyxcp's seed_n_key_function)."""
    return hmac.new(secret, bytes([resource]) + bytes(seed), hashlib.sha256).digest()[:KEY_LEN]


def _pad(packet: bytes) -> bytes:
    return packet + bytes(MAX_DTO - len(packet)) if len(packet) < MAX_DTO else packet


def _u16(data, i: int) -> int:
    return data[i] | (data[i + 1] << 8)


def _u32(data, i: int) -> int:
    return data[i] | (data[i + 1] << 8) | (data[i + 2] << 16) | (data[i + 3] << 24)


class DaqList:
    __slots__ = ("odts", "mode", "event", "prescaler", "countdown", "selected", "running", "first_pid")

    def __init__(self) -> None:
        self.odts: list[list[tuple[int, int] | None]] = []     # entries (address, size); None: not written yet
        self.mode = 0
        self.event = None
        self.prescaler = 1
        self.countdown = 0
        self.selected = False
        self.running = False
        self.first_pid = 0


class XcpSlave:
    """One ECU's XCP slave. `events`: (name, period in base ticks) per event channel; `tick_us` the base tick's
    length (the DAQ timestamps count simulated microseconds); `ident`: the ECU's GET_ID answers
    {type: address, length} of strings the memory holds; `secret`: the seed-and-key secret; `cmd_id`: the CAN id
    the slave listens on (its GET_SLAVE_ID answer)."""

    def __init__(self, memory, events: list[tuple[str, int]], event_names: list[tuple[int, int]], tick_us: int,
                 ident: dict[int, tuple[int, int]], secret: bytes, cmd_id: int) -> None:
        self.memory = memory
        self.events = events
        self.event_names = event_names          # (address, length) of each event's name
        self.tick_us = tick_us
        self.ident = ident
        self.secret = secret
        self.cmd_id = cmd_id
        self.connected = False
        self.protection = RES_CALPAG | RES_DAQ
        self.mta = 0
        self.seed: bytes | None = None
        self.seed_resource = 0
        self.seeds_given = 0
        self.lists: list[DaqList] = []
        self.alloc_stage = 0                    # 0 free, 1 DAQ lists, 2 ODTs, 3 ODT entries allocated
        self.entries_used = 0
        self.daq_ptr: tuple[int, int, int] | None = None
        self.running = 0                        # DAQ lists running
        self.commands = 0
        self.ignored = 0                        # packets a disconnected slave does not answer
        self.errors: dict[str, int] = {}
        self.dtos = 0

    # ----------------------------------------------------------------------------------------- commands
    def command(self, cto: bytes, tick: int) -> list[bytes]:
        """One command packet in (any length: judging it is ours); the response packets out (padded to 8)."""
        self.commands += 1
        if not cto:
            return self._err(ERR_CMD_SYNTAX)
        pid = cto[0]
        if not self.connected and pid != CONNECT:
            self.ignored += 1                   # a disconnected slave answers CONNECT only
            return []
        need = MIN_LENGTH.get(pid)
        if need is None:
            return self._err(ERR_CMD_UNKNOWN)
        if len(cto) < need:
            return self._err(ERR_CMD_SYNTAX)
        resource = PROTECTED.get(pid)
        if resource is not None and self.protection & resource:
            return self._err(ERR_ACCESS_LOCKED)
        handler = getattr(self, f"_cmd_{pid:02x}")
        return handler(cto, tick)

    def broadcast(self, cto: bytes, tick: int) -> list[bytes]:
        """A packet on the broadcast id: TRANSPORT_LAYER_CMD GET_SLAVE_ID ("XCP", mode 0: identify by echo) is
        answered in any state; anything else is not for a slave to answer."""
        if len(cto) >= 6 and cto[0] == TRANSPORT_LAYER_CMD and cto[1] == 0xFF and bytes(cto[2:5]) == b"XCP":
            return [_pad(bytes([PID_RES]) + b"XCP" + self.cmd_id.to_bytes(4, "little"))]
        self.ignored += 1
        return []

    def _ok(self, payload: bytes = b"") -> list[bytes]:
        return [_pad(bytes([PID_RES]) + payload)]

    def _err(self, code: int) -> list[bytes]:
        name = ERROR_NAMES[code]
        self.errors[name] = self.errors.get(name, 0) + 1
        return [_pad(bytes([PID_ERR, code]))]

    def _disconnect(self) -> None:
        self.connected = False
        self.protection = RES_CALPAG | RES_DAQ
        self.seed = None
        self._free_daq()

    def _cmd_ff(self, cto, tick):               # CONNECT
        if cto[1] > 1:
            return self._err(ERR_OUT_OF_RANGE)
        if not self.connected:
            self.connected = True
            self.protection = RES_CALPAG | RES_DAQ
        # resources CAL/PAG + DAQ; COMM_MODE_BASIC: optional info, slave block mode, byte granularity, Intel
        return self._ok(bytes([RES_CALPAG | RES_DAQ, 0xC0, MAX_CTO]) + MAX_DTO.to_bytes(2, "little") + b"\x01\x01")

    def _cmd_fe(self, cto, tick):               # DISCONNECT
        self._disconnect()
        return self._ok()

    def _cmd_fd(self, cto, tick):               # GET_STATUS
        return self._ok(bytes([STATUS_DAQ_RUNNING if self.running else 0, self.protection, 0, 0, 0]))

    def _cmd_fc(self, cto, tick):               # SYNCH: the standard's answer is ERR_CMD_SYNCH
        return [_pad(bytes([PID_ERR, ERR_CMD_SYNCH]))]

    def _cmd_fb(self, cto, tick):               # GET_COMM_MODE_INFO: no master block mode, no interleaving
        return self._ok(bytes([0, 0, 0, 0, 0, 0, 0x10]))

    def _cmd_fa(self, cto, tick):               # GET_ID: the string is uploaded from the MTA
        address, length = self.ident.get(cto[1], (0, 0))
        if length:
            self.mta = address
        return self._ok(bytes([0, 0, 0]) + length.to_bytes(4, "little"))

    def _cmd_f9(self, cto, tick):               # SET_REQUEST: STORE_CAL_REQ writes the working page to NVM
        mode = cto[1]
        if mode & ~0x01:
            return self._err(ERR_OUT_OF_RANGE)
        code = self.memory.store() if mode & 0x01 else 0
        return self._err(code) if code else self._ok()

    def _cmd_f8(self, cto, tick):               # GET_SEED
        mode, resource = cto[1], cto[2]
        if mode == 1:
            if self.seed is None:
                return self._err(ERR_SEQUENCE)
            return self._ok(bytes([0]))          # the whole seed fits the first part
        if mode != 0 or resource not in (RES_CALPAG, RES_DAQ):
            return self._err(ERR_OUT_OF_RANGE)
        if not self.protection & resource:
            self.seed = None
            return self._ok(bytes([0]))          # not protected: seed length 0
        self.seeds_given += 1
        # deterministic in simulated time (a lockstep run with a scripted master repeats byte for byte)
        material = self.secret + b"seed" + tick.to_bytes(8, "little") + self.seeds_given.to_bytes(4, "little")
        self.seed = hashlib.sha256(material).digest()[:SEED_LEN]
        self.seed_resource = resource
        return self._ok(bytes([SEED_LEN]) + self.seed)

    def _cmd_f7(self, cto, tick):               # UNLOCK
        if self.seed is None:
            return self._err(ERR_SEQUENCE)
        length = cto[1]
        if length != KEY_LEN or len(cto) < 2 + length:
            self.seed = None
            return self._err(ERR_OUT_OF_RANGE if length != KEY_LEN else ERR_CMD_SYNTAX)
        key = bytes(cto[2:2 + length])
        expected = xcp_key(self.secret, self.seed_resource, self.seed)
        self.seed = None
        if not hmac.compare_digest(key, expected):
            # the standard: a wrong key is refused and the slave goes to the disconnected state
            result = self._err(ERR_ACCESS_LOCKED)
            self._disconnect()
            return result
        self.protection &= ~self.seed_resource
        return self._ok(bytes([self.protection]))

    def _cmd_f6(self, cto, tick):               # SET_MTA
        if cto[3] != 0:
            return self._err(ERR_OUT_OF_RANGE)   # one address space: extension 0
        self.mta = _u32(cto, 4)
        return self._ok()

    def _cmd_f5(self, cto, tick):               # UPLOAD (slave block mode above 7 bytes)
        n = cto[1]
        if n == 0:
            return self._err(ERR_OUT_OF_RANGE)
        data = self.memory.read(self.mta, n)
        if data is None:
            return self._err(ERR_ACCESS_DENIED)
        self.mta += n
        step = MAX_CTO - 1
        return [_pad(bytes([PID_RES]) + data[i:i + step]) for i in range(0, n, step)]

    def _cmd_f4(self, cto, tick):               # SHORT_UPLOAD
        n = cto[1]
        if not 1 <= n <= MAX_CTO - 1 or cto[3] != 0:
            return self._err(ERR_OUT_OF_RANGE)
        address = _u32(cto, 4)
        data = self.memory.read(address, n)
        if data is None:
            return self._err(ERR_ACCESS_DENIED)
        self.mta = address + n
        return self._ok(data)

    def _cmd_f2(self, cto, tick):               # TRANSPORT_LAYER_CMD on the slave's own id
        if cto[1] == 0xFF and len(cto) >= 6 and bytes(cto[2:5]) == b"XCP":
            return self.broadcast(cto, tick)
        return self._err(ERR_CMD_UNKNOWN)

    def _cmd_f0(self, cto, tick):               # DOWNLOAD (no master block mode: at most MAX_CTO - 2 bytes)
        n = cto[1]
        if not 1 <= n <= MAX_CTO - 2:
            return self._err(ERR_OUT_OF_RANGE)
        if len(cto) < 2 + n:
            return self._err(ERR_CMD_SYNTAX)
        code = self.memory.write(self.mta, bytes(cto[2:2 + n]), tick)
        if code:
            return self._err(code)
        self.mta += n
        return self._ok()

    def _cmd_ea(self, cto, tick):               # GET_CAL_PAGE
        mode, segment = cto[1], cto[2]
        if mode not in (1, 2):
            return self._err(ERR_MODE_NOT_VALID)
        if segment != 0:
            return self._err(ERR_SEGMENT_NOT_VALID)
        return self._ok(bytes([0, 0, self.memory.page(mode)]))

    def _cmd_eb(self, cto, tick):               # SET_CAL_PAGE
        mode, segment, page = cto[1], cto[2], cto[3]
        if not mode & 0x03 or mode & ~0x83:
            return self._err(ERR_MODE_NOT_VALID)
        if segment != 0 and not mode & 0x80:
            return self._err(ERR_SEGMENT_NOT_VALID)
        if page > 1:
            return self._err(ERR_PAGE_NOT_VALID)
        code = self.memory.set_page(bool(mode & 0x01), bool(mode & 0x02), page, tick)
        return self._err(code) if code else self._ok()

    def _cmd_e9(self, cto, tick):               # GET_PAG_PROCESSOR_INFO: one segment, no freeze
        return self._ok(bytes([1, 0]))

    # ----------------------------------------------------------------------------------------- dynamic DAQ
    def _free_daq(self) -> None:
        self.lists = []
        self.alloc_stage = 0
        self.entries_used = 0
        self.daq_ptr = None
        self.running = 0

    def _cmd_d6(self, cto, tick):               # FREE_DAQ
        self._free_daq()
        return self._ok()

    def _cmd_d5(self, cto, tick):               # ALLOC_DAQ
        if self.alloc_stage not in (0, 1) or self.lists:
            return self._err(ERR_SEQUENCE)
        count = _u16(cto, 2)
        if count > MAX_DAQ:
            return self._err(ERR_MEMORY_OVERFLOW)
        self.lists = [DaqList() for _ in range(count)]
        self.alloc_stage = 1
        return self._ok()

    def _cmd_d4(self, cto, tick):               # ALLOC_ODT
        if self.alloc_stage not in (1, 2):
            return self._err(ERR_SEQUENCE)
        number, count = _u16(cto, 2), cto[4]
        if number >= len(self.lists):
            return self._err(ERR_OUT_OF_RANGE)
        daq = self.lists[number]
        if daq.odts:
            return self._err(ERR_SEQUENCE)
        if sum(len(d.odts) for d in self.lists) + count > MAX_ODT:
            return self._err(ERR_MEMORY_OVERFLOW)
        daq.first_pid = sum(len(d.odts) for d in self.lists[:number])
        daq.odts = [[] for _ in range(count)]
        for later in self.lists[number + 1:]:
            later.first_pid += count
        self.alloc_stage = 2
        return self._ok()

    def _cmd_d3(self, cto, tick):               # ALLOC_ODT_ENTRY
        if self.alloc_stage not in (2, 3):
            return self._err(ERR_SEQUENCE)
        number, odt, count = _u16(cto, 2), cto[4], cto[5]
        if number >= len(self.lists) or odt >= len(self.lists[number].odts):
            return self._err(ERR_OUT_OF_RANGE)
        entries = self.lists[number].odts[odt]
        if entries:
            return self._err(ERR_SEQUENCE)
        if count > MAX_ODT_ENTRIES or self.entries_used + count > MAX_ENTRIES:
            return self._err(ERR_MEMORY_OVERFLOW)
        entries.extend([None] * count)
        self.entries_used += count
        self.alloc_stage = 3
        return self._ok()

    def _cmd_e2(self, cto, tick):               # SET_DAQ_PTR
        number, odt, entry = _u16(cto, 2), cto[4], cto[5]
        if number >= len(self.lists) or odt >= len(self.lists[number].odts) \
                or entry >= len(self.lists[number].odts[odt]):
            return self._err(ERR_OUT_OF_RANGE)
        if self.lists[number].running:
            return self._err(ERR_DAQ_ACTIVE)
        self.daq_ptr = (number, odt, entry)
        return self._ok()

    def _cmd_e1(self, cto, tick):               # WRITE_DAQ
        if self.daq_ptr is None:
            return self._err(ERR_SEQUENCE)
        number, odt, entry = self.daq_ptr
        entries = self.lists[number].odts[odt]
        if entry >= len(entries):
            return self._err(ERR_OUT_OF_RANGE)  # written past the ODT's last entry
        bit, size, ext, address = cto[1], cto[2], cto[3], _u32(cto, 4)
        if bit != 0xFF or ext != 0 or not 1 <= size <= MAX_ODT_ENTRY_SIZE:
            return self._err(ERR_OUT_OF_RANGE)
        if self.memory.read(address, size) is None:
            return self._err(ERR_ACCESS_DENIED)
        entries[entry] = (address, size)
        self.daq_ptr = (number, odt, entry + 1)
        return self._ok()

    def _cmd_e0(self, cto, tick):               # SET_DAQ_LIST_MODE
        mode, number, event, prescaler = cto[1], _u16(cto, 2), _u16(cto, 4), cto[6]
        if number >= len(self.lists):
            return self._err(ERR_OUT_OF_RANGE)
        if mode & (MODE_DIRECTION_STIM | MODE_PID_OFF):
            return self._err(ERR_MODE_NOT_VALID)   # DAQ only, always with the identification field
        if event >= len(self.events) or prescaler == 0:
            return self._err(ERR_OUT_OF_RANGE)
        daq = self.lists[number]
        if daq.running:
            return self._err(ERR_DAQ_ACTIVE)
        daq.mode, daq.event, daq.prescaler = mode, event, prescaler
        return self._ok()

    def _check(self, daq: DaqList) -> bool:
        """A DAQ list that can run: an event, every entry written, every ODT fits one DTO."""
        if daq.event is None or not daq.odts:
            return False
        for i, entries in enumerate(daq.odts):
            if not entries or any(e is None for e in entries):
                return False
            room = MAX_DTO - 1 - (TS_SIZE if i == 0 and daq.mode & MODE_TIMESTAMP else 0)
            if sum(e[1] for e in entries) > room:
                return False
        return True

    def _cmd_de(self, cto, tick):               # START_STOP_DAQ_LIST
        mode, number = cto[1], _u16(cto, 2)
        if mode > 2:
            return self._err(ERR_MODE_NOT_VALID)
        if number >= len(self.lists):
            return self._err(ERR_OUT_OF_RANGE)
        daq = self.lists[number]
        if mode == 0:
            self._run(daq, False)
        elif not self._check(daq):
            return self._err(ERR_DAQ_CONFIG)
        elif mode == 1:
            self._run(daq, True)
        else:
            daq.selected = True
        return self._ok(bytes([daq.first_pid]))

    def _run(self, daq: DaqList, on: bool) -> None:
        if on and not daq.running:
            daq.countdown = 0
        daq.running = on
        self.running = sum(d.running for d in self.lists)

    def _cmd_dd(self, cto, tick):               # START_STOP_SYNCH
        mode = cto[1]
        if mode > 2:
            return self._err(ERR_MODE_NOT_VALID)
        for daq in self.lists:
            if mode == 0:
                self._run(daq, False)
            elif daq.selected:
                self._run(daq, mode == 1)
            daq.selected = False
        return self._ok()

    def _cmd_dc(self, cto, tick):               # GET_DAQ_CLOCK
        return self._ok(bytes([0, 0, 0]) + self._timestamp(tick))

    def _cmd_da(self, cto, tick):               # GET_DAQ_PROCESSOR_INFO: dynamic, timestamps, prescaler
        return self._ok(bytes([0x13]) + MAX_DAQ.to_bytes(2, "little") + len(self.events).to_bytes(2, "little")
                        + bytes([0, 0x00]))     # MIN_DAQ 0; key byte: absolute ODT number, default optimisation

    def _cmd_d9(self, cto, tick):               # GET_DAQ_RESOLUTION_INFO: 1 us timestamps of 4 bytes, not fixed
        return self._ok(bytes([1, MAX_ODT_ENTRY_SIZE, 1, 0, 0x30 | 0x04]) + (1).to_bytes(2, "little"))

    def _cmd_d7(self, cto, tick):               # GET_DAQ_EVENT_INFO
        event = _u16(cto, 2)
        if event >= len(self.events):
            return self._err(ERR_OUT_OF_RANGE)
        address, length = self.event_names[event]
        self.mta = address
        period = self.events[event][1] * self.tick_us
        cycle, unit = (period // 1000, 6) if period % 1000 == 0 and period // 1000 < 256 else (period // 100, 5)
        # DAQ, consistency per DAQ list (every ODT of a list is sampled at once); no list limit; priority 0
        return self._ok(bytes([0x44, 0xFF, length, cycle, unit, 0]))

    # ----------------------------------------------------------------------------------------- sampling
    def _timestamp(self, tick: int) -> bytes:
        return ((tick * self.tick_us) & 0xFFFFFFFF).to_bytes(4, "little")

    def sample(self, tick: int) -> list[bytes]:
        """The DTOs of every running DAQ list whose event fires at the end of `tick` (each ODT one packet:
        absolute PID, the timestamp in the first one when the list has it, the entries' bytes). Every entry is
        read here, after the task: the lists are consistent as a whole."""
        out: list[bytes] = []
        read = self.memory.read
        for daq in self.lists:
            if not daq.running:
                continue
            period = self.events[daq.event][1]
            if tick % period:
                continue
            if daq.countdown:
                daq.countdown -= 1
                continue
            daq.countdown = daq.prescaler - 1
            stamp = daq.mode & MODE_TIMESTAMP
            for i, entries in enumerate(daq.odts):
                packet = bytearray([daq.first_pid + i])
                if i == 0 and stamp:
                    packet += self._timestamp(tick)
                for address, size in entries:
                    packet += read(address, size) or bytes(size)
                out.append(_pad(bytes(packet)))
        self.dtos += len(out)
        return out

    def stats(self) -> dict:
        return {"commands": self.commands, "errors": dict(sorted(self.errors.items())), "ignored": self.ignored,
                "dtos": self.dtos}
