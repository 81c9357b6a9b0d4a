"""Generate `firmware/signal_formats.py` from the DBC, as a DBC-to-C-header generator would.

The firmware may not read files, so the DBC's scaling reaches it as generated constants:
for every signal its width, signedness and binary point (factor = 2**-frac_bits). A test
checks that the committed file is what this generator makes from the committed DBC.
"""
from __future__ import annotations

import math
from importlib.resources import files
from pathlib import Path

import cantools

from firmware.ecu.symbols import snake
from tools.frames import default_dbc

FORMATS_PATH = Path(str(files("firmware"))) / "signal_formats.py"


def frac_bits_of(scale: float, name: str) -> int:
    bits = -math.log2(scale)
    if abs(bits - round(bits)) > 1e-12:
        raise ValueError(f"signal {name}: factor {scale} is not a power of two, no Q format")
    return int(round(bits))


def render(dbc_path: Path | None = None) -> str:
    db = cantools.database.load_file(str(dbc_path or default_dbc()))
    lines = [
        '"""Raw signal formats of the bus, generated from dbc/abs_hil.dbc by `abs-hil codegen`.',
        "",
        "Do not edit: change the DBC and regenerate. NAME = (bits, signed, frac_bits, raw_min, raw_max);",
        'the physical value is raw * 2**-frac_bits."""',
        "",
    ]
    for msg in sorted(db.messages, key=lambda m: m.frame_id):
        lines.append(f"# {msg.name} 0x{msg.frame_id:03X}, {msg.length} bytes, every {msg.cycle_time} ms")
        for sig in msg.signals:
            fb = frac_bits_of(sig.scale, sig.name)
            if sig.is_signed:
                lo, hi = -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
            else:
                lo, hi = 0, (1 << sig.length) - 1
            const = f"{msg.name}_{snake(sig.name)}".upper()
            lines.append(f"{const} = ({sig.length}, {sig.is_signed}, {fb}, {lo}, {hi})")
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def write(path: Path = FORMATS_PATH) -> Path:
    path.write_text(render())
    return path
