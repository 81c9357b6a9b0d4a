"""The A2L (ASAM MCD-2 MC, ASAP2 1.71) of an ECU, written from its symbol table (firmware/ecu/symbols.py) and
the DBC's XCP identifiers: MOD_COMMON, MOD_PAR with the two memory segments (the calibration area's two pages),
one COMPU_METHOD per Q format and unit, every MEASUREMENT with its range, every CHARACTERISTIC with the limits of
the calibration's validation, and the XCP IF_DATA (protocol layer, DAQ with one EVENT per event channel, PAG,
XCP_ON_CAN with the ids), with the A2ML that describes it (the part of ASAM's XCP A2ML this file uses)."""
from __future__ import annotations

from firmware.ecu import xcp
from firmware.ecu.symbols import CAL_TYPES, CALIBRATION_BASE, MEASUREMENT_BASE, xcp_events
from tools.frames import BusDatabase

A2L_TYPES = {(1, False): "UBYTE", (1, True): "SBYTE", (2, False): "UWORD", (2, True): "SWORD", (4, False): "ULONG",
             (4, True): "SLONG"}
OPTIONAL_COMMANDS = (
    ("GET_COMM_MODE_INFO", 251), ("GET_ID", 250), ("SET_REQUEST", 249), ("GET_SEED", 248), ("UNLOCK", 247),
    ("SET_MTA", 246), ("UPLOAD", 245), ("SHORT_UPLOAD", 244), ("TRANSPORT_LAYER_CMD", 242), ("DOWNLOAD", 240),
    ("SET_CAL_PAGE", 235), ("GET_CAL_PAGE", 234), ("GET_PAG_PROCESSOR_INFO", 233), ("SET_DAQ_PTR", 226),
    ("WRITE_DAQ", 225), ("SET_DAQ_LIST_MODE", 224), ("START_STOP_DAQ_LIST", 222), ("START_STOP_SYNCH", 221),
    ("GET_DAQ_CLOCK", 220), ("GET_DAQ_PROCESSOR_INFO", 218), ("GET_DAQ_RESOLUTION_INFO", 217),
    ("GET_DAQ_EVENT_INFO", 215), ("FREE_DAQ", 214), ("ALLOC_DAQ", 213), ("ALLOC_ODT", 212),
    ("ALLOC_ODT_ENTRY", 211))

A2ML = """    /begin A2ML
      struct Protocol_Layer {
        uint; uint; uint; uint; uint; uint; uint; uint;  /* version, T1..T7 [ms] */
        uchar;                                            /* MAX_CTO */
        uint;                                             /* MAX_DTO */
        enum { "BYTE_ORDER_MSB_LAST" = 0, "BYTE_ORDER_MSB_FIRST" = 1 };
        enum { "ADDRESS_GRANULARITY_BYTE" = 1, "ADDRESS_GRANULARITY_WORD" = 2, "ADDRESS_GRANULARITY_DWORD" = 4 };
        taggedstruct {
          ("OPTIONAL_CMD" enum { OPTIONS })*;
          "COMMUNICATION_MODE_SUPPORTED" taggedunion {
            "BLOCK" taggedstruct { "SLAVE"; "MASTER" struct { uchar; uchar; }; };
            "INTERLEAVED" uchar;
          };
          "SEED_AND_KEY_EXTERNAL_FUNCTION" char[256];
        };
      };
      struct Daq {
        enum { "STATIC" = 0, "DYNAMIC" = 1 };
        uint;                                             /* MAX_DAQ */
        uint;                                             /* MAX_EVENT_CHANNEL */
        uchar;                                            /* MIN_DAQ */
        enum { "OPTIMISATION_TYPE_DEFAULT" = 0, "OPTIMISATION_TYPE_ODT_TYPE_16" = 1,
               "OPTIMISATION_TYPE_ODT_TYPE_32" = 2, "OPTIMISATION_TYPE_ODT_TYPE_64" = 3,
               "OPTIMISATION_TYPE_ODT_TYPE_ALIGNMENT" = 4, "OPTIMISATION_TYPE_MAX_ENTRY_SIZE" = 5 };
        enum { "ADDRESS_EXTENSION_FREE" = 0, "ADDRESS_EXTENSION_ODT" = 1, "ADDRESS_EXTENSION_DAQ" = 3 };
        enum { "IDENTIFICATION_FIELD_TYPE_ABSOLUTE" = 0, "IDENTIFICATION_FIELD_TYPE_RELATIVE_BYTE" = 1,
               "IDENTIFICATION_FIELD_TYPE_RELATIVE_WORD" = 2,
               "IDENTIFICATION_FIELD_TYPE_RELATIVE_WORD_ALIGNED" = 3 };
        enum { "GRANULARITY_ODT_ENTRY_SIZE_DAQ_BYTE" = 1, "GRANULARITY_ODT_ENTRY_SIZE_DAQ_WORD" = 2,
               "GRANULARITY_ODT_ENTRY_SIZE_DAQ_DWORD" = 4, "GRANULARITY_ODT_ENTRY_SIZE_DAQ_DLONG" = 8 };
        uchar;                                            /* MAX_ODT_ENTRY_SIZE_DAQ */
        enum { "NO_OVERLOAD_INDICATION" = 0, "OVERLOAD_INDICATION_PID" = 1, "OVERLOAD_INDICATION_EVENT" = 2 };
        taggedstruct {
          "PRESCALER_SUPPORTED";
          block "TIMESTAMP_SUPPORTED" struct {
            uint;                                         /* TIMESTAMP_TICKS */
            enum { "NO_TIME_STAMP" = 0, "SIZE_BYTE" = 1, "SIZE_WORD" = 2, "SIZE_DWORD" = 4 };
            enum { "UNIT_1NS" = 0, "UNIT_10NS" = 1, "UNIT_100NS" = 2, "UNIT_1US" = 3, "UNIT_10US" = 4,
                   "UNIT_100US" = 5, "UNIT_1MS" = 6, "UNIT_10MS" = 7, "UNIT_100MS" = 8, "UNIT_1S" = 9 };
            taggedstruct { "TIMESTAMP_FIXED"; };
          };
          (block "EVENT" struct {
            char[101];                                    /* EVENT_CHANNEL_NAME */
            char[9];                                      /* EVENT_CHANNEL_SHORT_NAME */
            uint;                                         /* EVENT_CHANNEL_NUMBER */
            enum { "DAQ" = 1, "STIM" = 2, "DAQ_STIM" = 3 };
            uchar;                                        /* MAX_DAQ_LIST */
            uchar;                                        /* TIME_CYCLE */
            uchar;                                        /* TIME_UNIT */
            uchar;                                        /* PRIORITY */
            taggedstruct { "CONSISTENCY" enum { "DAQ" = 0, "EVENT" = 1, "ODT" = 2, "NONE" = 3 }; };
          })*;
        };
      };
      struct Pag {
        uchar;                                            /* MAX_SEGMENTS */
        taggedstruct { "FREEZE_SUPPORTED"; };
      };
      struct Segment {
        uchar; uchar; uchar; uchar; uchar;  /* SEGMENT_NUMBER, pages, address extension, compression, encryption */
        taggedstruct {
          "DEFAULT_PAGE_NUMBER" uchar;
          (block "PAGE" struct {
            uchar;                                        /* PAGE_NUMBER */
            enum { "ECU_ACCESS_NOT_ALLOWED" = 0, "ECU_ACCESS_WITHOUT_XCP_ONLY" = 1,
                   "ECU_ACCESS_WITH_XCP_ONLY" = 2, "ECU_ACCESS_DONT_CARE" = 3 };
            enum { "XCP_READ_ACCESS_NOT_ALLOWED" = 0, "XCP_READ_ACCESS_WITHOUT_ECU_ONLY" = 1,
                   "XCP_READ_ACCESS_WITH_ECU_ONLY" = 2, "XCP_READ_ACCESS_DONT_CARE" = 3 };
            enum { "XCP_WRITE_ACCESS_NOT_ALLOWED" = 0, "XCP_WRITE_ACCESS_WITHOUT_ECU_ONLY" = 1,
                   "XCP_WRITE_ACCESS_WITH_ECU_ONLY" = 2, "XCP_WRITE_ACCESS_DONT_CARE" = 3 };
            taggedstruct { "INIT_SEGMENT" uchar; };
          })*;
        };
      };
      taggedstruct Common_Parameters {
        block "PROTOCOL_LAYER" struct Protocol_Layer;
        block "SEGMENT" struct Segment;
        block "DAQ" struct Daq;
        block "PAG" struct Pag;
      };
      struct CAN_Parameters {
        uint;                                             /* XCP on CAN version */
        taggedstruct {
          "CAN_ID_BROADCAST" ulong;
          "CAN_ID_MASTER" ulong;
          "CAN_ID_SLAVE" ulong;
          "BAUDRATE" ulong;
          "MAX_DLC_REQUIRED";
        };
      };
      block "IF_DATA" taggedunion if_data {
        "XCP" struct {
          taggedstruct Common_Parameters;
          taggedstruct {
            block "XCP_ON_CAN" struct {
              struct CAN_Parameters;
              taggedstruct Common_Parameters;
            };
          };
        };
      };
    /end A2ML
"""


def _q(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _num(v: float) -> str:
    return repr(float(v)) if v != int(v) or abs(v) >= 1e15 else str(int(v))


def compu_name(frac: int, unit: str) -> str:
    tag = "".join(ch if ch.isalnum() else "_" for ch in unit) or "1"
    return f"CM_Q{frac}_{tag}" if frac >= 0 else f"CM_QM{-frac}_{tag}"


def a2l_text(table, period_ticks: int, db: BusDatabase | None = None, version: str = "") -> str:
    """The A2L of the ECU of `table` (a symbol table with its characteristics)."""
    from tools.nodes.xcp_slave import can_ids

    db = db or BusDatabase.shared()
    ecu = table.ecu
    ids = can_ids(ecu, db)
    baud = int(db.db.dbc.attributes["Baudrate"].value) if "Baudrate" in db.db.dbc.attributes else 1_000_000
    out = ["ASAP2_VERSION 1 71", f"/begin PROJECT abs_hil {_q('abs-hil: UAV anti-skid braking bench')}",
           f"  /begin HEADER {_q(f'written by abs-hil a2l from the symbol table of the {ecu.upper()} ECU')}",
           f"    VERSION {_q(version or 'abs-hil')}", "  /end HEADER",
           f"  /begin MODULE {ecu.upper()} {_q(f'{ecu.upper()} ECU (XCP on CAN)')}",
           A2ML.replace("OPTIONS", ", ".join(f'"{n}" = {v}' for n, v in OPTIONAL_COMMANDS)).rstrip("\n")]
    out += ["    /begin MOD_COMMON \"\"", "      BYTE_ORDER MSB_LAST", "      ALIGNMENT_BYTE 1",
            "      ALIGNMENT_WORD 2", "      ALIGNMENT_LONG 4", "      ALIGNMENT_FLOAT32_IEEE 4",
            "      ALIGNMENT_FLOAT64_IEEE 8", "    /end MOD_COMMON"]
    meas_end = max(m.address + m.size for m in table.measurements)
    chars = table.characteristics
    cal_end = chars[-1].address + chars[-1].size
    out += [f"    /begin MOD_PAR {_q(f'abs-hil {ecu.upper()} ECU')}",
            f"      /begin MEMORY_SEGMENT RAM {_q('measurement area: state and last outputs')} DATA RAM INTERN "
            f"0x{MEASUREMENT_BASE:X} 0x{meas_end - MEASUREMENT_BASE:X} -1 -1 -1 -1 -1",
            "      /end MEMORY_SEGMENT",
            f"      /begin MEMORY_SEGMENT CAL {_q('calibration area: page 0 working (RAM), page 1 reference')} "
            f"DATA FLASH INTERN 0x{CALIBRATION_BASE:X} 0x{cal_end - CALIBRATION_BASE:X} -1 -1 -1 -1 -1",
            "        /begin IF_DATA XCP", "          /begin SEGMENT 0 2 0 0 0", "            DEFAULT_PAGE_NUMBER 0",
            "            /begin PAGE 0 ECU_ACCESS_DONT_CARE XCP_READ_ACCESS_DONT_CARE XCP_WRITE_ACCESS_DONT_CARE",
            "            /end PAGE",
            "            /begin PAGE 1 ECU_ACCESS_DONT_CARE XCP_READ_ACCESS_DONT_CARE XCP_WRITE_ACCESS_NOT_ALLOWED",
            "            /end PAGE", "          /end SEGMENT", "        /end IF_DATA", "      /end MEMORY_SEGMENT",
            "    /end MOD_PAR"]
    out += _if_data(ecu, period_ticks, ids, baud)
    methods: dict[str, tuple[int, str]] = {}
    for m in table.measurements:
        methods.setdefault(compu_name(m.frac, m.unit), (m.frac, m.unit))
    for c in chars:
        methods.setdefault(compu_name(0, c.unit), (0, c.unit))
    for name, (frac, unit) in sorted(methods.items()):
        out += [f"    /begin COMPU_METHOD {name} {_q(f'Q{frac}: physical = raw * 2^-{frac}')} LINEAR "
                f"{_q('%.9')} {_q(unit)}", f"      COEFFS_LINEAR {_num(2.0 ** -frac)} 0", "    /end COMPU_METHOD"]
    for kind, (dtype, _size) in CAL_TYPES.items():
        out += [f"    /begin RECORD_LAYOUT RL_{dtype} FNC_VALUES 1 {dtype} COLUMN_DIR DIRECT", "    /end RECORD_LAYOUT"]
    for m in table.measurements:
        dtype = A2L_TYPES[(m.size, m.signed)]
        out += [f"    /begin MEASUREMENT {m.name} {_q(m.description or m.name)}",
                f"      {dtype} {compu_name(m.frac, m.unit)} 0 0 {_num(m.lo)} {_num(m.hi)}",
                f"      ECU_ADDRESS 0x{m.address:X}", "    /end MEASUREMENT"]
    for c in chars:
        dtype = CAL_TYPES[c.kind][0]
        ends = "".join((" (lower limit excluded)" if c.lo_open else "", " (upper limit excluded)" if c.hi_open else ""))
        text = f"calibration key {c.name}{ends}" + (" (fixed when the node is built)" if c.read_only else "")
        out += [f"    /begin CHARACTERISTIC {c.name} {_q(text)} VALUE 0x{c.address:X} RL_{dtype} 0 "
                f"{compu_name(0, c.unit)} {_num(c.lo)} {_num(c.hi)}"]
        if c.read_only:
            out.append("      READ_ONLY")
        out.append("    /end CHARACTERISTIC")
    out += ["  /end MODULE", "/end PROJECT", ""]
    return "\n".join(out)


def _if_data(ecu: str, period_ticks: int, ids: dict, baud: int) -> list[str]:
    lines = ["    /begin IF_DATA XCP", "      /begin PROTOCOL_LAYER",
             f"        0x0104 2000 2000 2000 2000 2000 2000 2000 {xcp.MAX_CTO} {xcp.MAX_DTO} BYTE_ORDER_MSB_LAST "
             "ADDRESS_GRANULARITY_BYTE"]
    lines += [f"        OPTIONAL_CMD {name}" for name, _ in OPTIONAL_COMMANDS]
    lines += ["        COMMUNICATION_MODE_SUPPORTED BLOCK SLAVE", "      /end PROTOCOL_LAYER", "      /begin DAQ",
              f"        DYNAMIC {xcp.MAX_DAQ} {len(xcp_events(ecu, period_ticks))} 0 OPTIMISATION_TYPE_DEFAULT "
              "ADDRESS_EXTENSION_FREE IDENTIFICATION_FIELD_TYPE_ABSOLUTE GRANULARITY_ODT_ENTRY_SIZE_DAQ_BYTE "
              f"{xcp.MAX_ODT_ENTRY_SIZE} NO_OVERLOAD_INDICATION",
              "        PRESCALER_SUPPORTED",
              "        /begin TIMESTAMP_SUPPORTED 1 SIZE_DWORD UNIT_1US", "        /end TIMESTAMP_SUPPORTED"]
    for number, (name, ticks) in enumerate(xcp_events(ecu, period_ticks)):
        short = "task" if number == 0 else "10ms"
        lines += [f"        /begin EVENT {_q(name)} {_q(short)} {number} DAQ 255 {ticks} 6 0",
                  "          CONSISTENCY DAQ", "        /end EVENT"]
    lines += ["      /end DAQ", "      /begin PAG 1", "      /end PAG", "      /begin XCP_ON_CAN", "        0x0100",
              f"        CAN_ID_BROADCAST 0x{ids['broadcast']:X}", f"        CAN_ID_MASTER 0x{ids['master']:X}",
              f"        CAN_ID_SLAVE 0x{ids['slave']:X}", f"        BAUDRATE {baud}", "        MAX_DLC_REQUIRED",
              "      /end XCP_ON_CAN", "    /end IF_DATA"]
    return lines
