"""The one TOML loading function of the project (every input file: calibrations, plant overrides, faults,
campaigns, keys): Python 3.11's tomllib or, on 3.10, tomli; every failure is one UserError sentence."""
from __future__ import annotations

import sys
from pathlib import Path

from tools.errors import UserError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10
    import tomli as tomllib

TOMLDecodeError = tomllib.TOMLDecodeError


def load_toml(path: str | Path, what: str | None = None) -> dict:
    """The TOML file at `path` as a dict; `what` names it in the error ("faults file x.toml", ...)."""
    what = what or f"TOML file {path}"
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UserError(f"{what} not found: check the path") from None
    except IsADirectoryError:
        raise UserError(f"{what} is a folder: give a TOML file") from None
    except UnicodeDecodeError:
        raise UserError(f"{what} is not a text file (not UTF-8): give a TOML file") from None
    except OSError as exc:
        raise UserError(f"{what}: {exc.strerror}; give an existing, readable TOML file") from exc
    return loads_toml(text, what)


def loads_toml(text: str, what: str = "TOML text") -> dict:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{what} is not valid TOML ({exc}): fix the line it names") from exc
