"""The data files the commands read and the package ships: the DBC (dbc/), the calibrations (calibration/), the
SecOC test keys (keys/) and the campaigns (campaigns/).

They stay in those folders of the repository, where the README's commands name them. pyproject.toml maps each
folder to a subpackage of `abs_hil_data` (one top-level name in site-packages, each folder's `__init__.py` makes
it a regular package, which an editable install resolves too): a wheel carries the files, an editable install
points at the checkout's folders, and importlib.resources finds them in either."""
from __future__ import annotations

from pathlib import Path

from tools.errors import UserError

PACKAGE = "abs_hil_data"
FOLDERS = ("dbc", "calibration", "keys", "campaigns")


def folder(name: str) -> Path:
    """The installed data folder `name` (one of FOLDERS), a real directory (the package is never zipped)."""
    from importlib.resources import files

    try:
        found = files(f"{PACKAGE}.{name}")
    except ModuleNotFoundError:
        raise UserError(f"the bench's data files ({PACKAGE}.{name}) are not installed: install the package again "
                        "(pip install -e . in a checkout: its layout changed; else pip install abs-hil)") from None
    return Path(str(found))


def data_file(relative: str) -> Path:
    """A shipped file by its path in the repository, e.g. "dbc/abs_hil.dbc"."""
    name, _, rest = relative.partition("/")
    return folder(name) / rest


def shipped(path: str | Path) -> Path | None:
    """The shipped file that a relative path such as "campaigns/smoke.toml" names, if there is one."""
    parts = Path(path).parts
    if Path(path).is_absolute() or len(parts) != 2 or parts[0] not in FOLDERS:
        return None
    found = folder(parts[0]) / parts[1]
    return found if found.is_file() else None


def listing(name: str, pattern: str = "*.toml") -> str:
    """The shipped files of folder `name` as "campaigns/a.toml, campaigns/b.toml" (for error messages)."""
    return ", ".join(f"{name}/{p.name}" for p in sorted(folder(name).glob(pattern)))
