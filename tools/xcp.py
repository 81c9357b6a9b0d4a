"""The master side of XCP on our ECUs, with pyxcp underneath (the real master, as its users run it): a pyxcp
configuration file written from the DBC and the bus options, pyxcp's application made from it (pyxcp reads
sys.argv into a global singleton: both are handled here), values by name through the ECU's symbol table, and the
bench's seed-and-key function (`seed_and_key`, for pyxcp's c.General.seed_n_key_function)."""
from __future__ import annotations

import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path

from tools.errors import UserError
from tools.nodes.xcp_slave import can_ids, decode, encode, firmware_make

ECUS = ("abs", "ema")
RETRIES = 2                 # pyxcp retries a command this often (its default: forever, the XCP standard's)
CONNECT_RETRIES = 5
TIMEOUT_S = 2.0
# the A2L/pyxcp data type names of a measurement (size, signed) and of a characteristic kind
DAQ_TYPES = {(1, False): "U8", (1, True): "I8", (2, False): "U16", (2, True): "I16", (4, False): "U32",
             (4, True): "I32"}


def seed_and_key(resource: int, seed: bytes) -> bytes:
    """The key for a seed of the bench's ECUs (pyxcp: c.General.seed_n_key_function = seed_and_key)."""
    from firmware.ecu.xcp import xcp_key
    from tools.nodes.xcp_slave import load_secret

    return xcp_key(load_secret(), resource, bytes(seed))


def pyxcp_config(ecu: str, interface: str, channel, kwargs: dict | None = None, timeout_s: float = TIMEOUT_S,
                 retries: int = RETRIES, log_level: int = 30) -> str:
    """A pyxcp configuration file (pyxcp_conf.py, traitlets) for one ECU of the bench on a python-can bus."""
    ids = can_ids(ecu)
    lines = [
        f"# pyxcp configuration for the abs-hil {ecu.upper()} ECU (abs-hil xcp config; docs/xcp.md)",
        "from tools.xcp import seed_and_key",
        "",
        "c = get_config()  # noqa: F821",
        f"c.PyXCP.log_level = {log_level}                      # 30: warnings and errors",
        'c.Transport.layer = "CAN"',
        f"c.Transport.timeout = {timeout_s!r}",
        f"c.Transport.Can.interface = {interface!r}",
        f"c.Transport.Can.channel = {channel!r}",
        f"c.Transport.Can.can_id_master = 0x{ids['master']:03X}       # {ecu.upper()}_XCP_CMD",
        f"c.Transport.Can.can_id_slave = 0x{ids['slave']:03X}        # {ecu.upper()}_XCP_RES (and DAQ)",
        f"c.Transport.Can.can_id_broadcast = 0x{ids['broadcast']:03X}    # XCP_BROADCAST",
        "c.Transport.Can.max_dlc_required = True     # 8-byte frames, as the DBC says",
        "c.Transport.Can.padding_value = 0",
        "c.General.seed_n_key_function = seed_and_key",
        f"c.General.max_retries = {retries}               # pyxcp's default is to retry forever",
        f"c.General.connect_retries = {CONNECT_RETRIES}",
        "c.General.diagnostics_on_failure = False",
    ]
    if kwargs:
        lines.append(f"c.CanCustom.extra_params = {dict(kwargs)!r}")
    return "\n".join(lines) + "\n"


def quiet_pyxcp() -> None:
    """Importing pyxcp installs rich's traceback printer as the process's excepthook: ours stays (abs-hil prints
    one line per user error, tracebacks with --debug)."""
    hook = sys.excepthook
    try:
        import pyxcp  # noqa: F401
    except ImportError as exc:
        raise UserError("abs-hil xcp needs pyxcp, the XCP master: install it with pip install 'abs-hil[xcp]' "
                        "(in a checkout: pip install -e '.[xcp]')") from exc
    finally:
        sys.excepthook = hook


@contextmanager
def pyxcp_application(config_text: str):
    """pyxcp's application object made from `config_text`, as `pyxcp -c FILE` makes it: its command line is
    pyxcp's own (sys.argv is set for the call and restored), its global singleton is reset before and after."""
    quiet_pyxcp()
    from pyxcp.config import create_application, reset_application

    with tempfile.TemporaryDirectory(prefix="abs-hil-pyxcp-") as folder:
        path = Path(folder) / "pyxcp_conf.py"
        path.write_text(config_text)
        saved = sys.argv
        sys.argv = ["abs-hil-xcp", "-c", str(path)]
        reset_application()
        try:
            app = create_application()
        finally:
            sys.argv = saved
        try:
            yield app
        finally:
            reset_application()


@contextmanager
def master(config_text: str, policy=None):
    """A connected pyxcp Master. `policy`: a callable making pyxcp's DAQ policy, called once pyxcp's application
    exists (pyxcp's DAQ policies look the application up, and would otherwise make one from sys.argv)."""
    from pyxcp.master import Master

    with pyxcp_application(config_text) as app:
        with Master(app.transport.layer, config=app, policy=policy() if policy else None) as x:
            x.connect()
            yield x
            try:
                x.disconnect()
            except (Exception, SystemExit):  # noqa: BLE001 - the run ended: nothing to disconnect from (BusEnded)
                pass


def pack(c, value) -> bytes:
    """A characteristic's bytes (float32, int32, flag byte; Intel), as the slave's page holds them."""
    return encode(c, value)


def unpack(c, data: bytes):
    return decode(c, bytes(data[:c.size]))


def physical(m, data: bytes) -> float | int:
    """A measurement's physical value from its bytes."""
    return scaled(m, int.from_bytes(bytes(data[:m.size]), "little", signed=m.signed))


def scaled(m, raw: int) -> float | int:
    return raw if m.frac == 0 else m.physical(raw)        # an integer stays one (a count, an enumeration)


def ecu_symbols(ecu: str, calibration_file: str | None = None):
    """The ECU's symbol table with its characteristics, from its calibration (default file or the given one)."""
    from firmware.ecu.symbols import symbol_table
    from tools.nodes import build
    from tools.scenario import RunConfig

    if ecu not in ECUS:
        raise UserError(f"unknown ECU '{ecu}': use abs or ema")
    cfg = RunConfig(abs_calibration=calibration_file, ema_calibration=calibration_file)
    cal = build.abs_calibration(cfg) if ecu == "abs" else build.ema_calibration(cfg)
    return symbol_table(ecu, cal, firmware_make(ecu)), cal
