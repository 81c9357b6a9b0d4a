"""Regenerate the stored short-run bus log (tests/test_reference_log.py) on purpose, after a change that is
meant to change frames (firmware, DBC, plant), in a commit of its own:

    python tests/data/make_reference.py
"""
from __future__ import annotations

import gzip
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ARGS = ["run", "--runway", "dry", "--speed", "30", "--duration", "1.5", "--mil"]
REFERENCE = HERE / "short_run.bus.log.gz"


def run(out: Path) -> bytes:
    subprocess.run([sys.executable, "-m", "tools", *ARGS, "--out", str(out)], check=True, cwd=HERE.parents[1],
                   stdout=subprocess.DEVNULL)
    return (out / "bus.log").read_bytes()


if __name__ == "__main__":
    with tempfile.TemporaryDirectory() as tmp:
        REFERENCE.write_bytes(gzip.compress(run(Path(tmp) / "run"), compresslevel=9, mtime=0))
    print(f"wrote {REFERENCE}")
