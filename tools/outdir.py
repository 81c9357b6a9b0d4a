"""The one rule of every command that writes a folder (`run`, `ema-bench`, `node`, `campaign`, `paper`): a new or
empty `--out` is used as it is; one that holds earlier work (what these commands write) is refused unless
`--overwrite` (campaign and paper: or `--resume`), and then emptied only once every other check has passed; a
non-empty folder that holds no earlier work is never used, with or without `--overwrite` (emptying it would
delete the user's own files). Nodes started by hand share one folder: the plant's is this rule, a controller's
check_shared_out (its own files only)."""
from __future__ import annotations

import shutil
from pathlib import Path

from tools.errors import UserError

# what a run, a node, an EMA bench, a campaign or the paper leaves in its folder
WORK_FILES = ("summary.json", "run_config.json", "plant.csv", "signals.csv", "bus.log", "bus.asc", "bus.blf",
              "report.md", "scenarios")
WORK_PATTERNS = ("node-*.json", "nvm-*.json")


def holds_work(folder: Path, subfolders: tuple[str, ...] = ()) -> bool:
    """`folder` holds what these commands write, or one of its `subfolders` does (ema-bench's OUT/<controller>/)."""
    if any((folder / name).exists() for name in WORK_FILES) or any(any(folder.glob(p)) for p in WORK_PATTERNS):
        return True
    return any((folder / sub).is_dir() and holds_work(folder / sub) for sub in subfolders)


def check_out(out: Path, overwrite: bool, flag: str = "--out", keep_going: str = "",
              subfolders: tuple[str, ...] = ()) -> bool:
    """Before any work: raise a UserError unless `out` may be written. True when it holds earlier work that the
    command must clear (with `overwrite`) once its other checks have passed. `keep_going` names another way on
    (", or --resume to continue it"); `subfolders`: as in holds_work."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"{flag} {out} is a file: give a folder")
    from tools.progress import WRITE_PROBE

    try:
        if not out.is_dir() or not any(not p.name.startswith(WRITE_PROBE) for p in out.iterdir()):
            return False
        earlier = holds_work(out, subfolders)
    except OSError as exc:
        raise UserError(f"cannot read {flag} {out} ({exc.strerror}): pick a folder of yours") from None
    if not earlier:
        raise UserError(f"{flag} {out} is not empty and holds no earlier abs-hil output: give a new or empty folder "
                        "(--overwrite empties only a folder of earlier work)")
    if not overwrite:
        raise UserError(f"{flag} {out} holds earlier work: add --overwrite to replace it{keep_going}, or give "
                        "another folder")
    return True


def check_shared_out(out: Path, own: tuple[Path, ...], overwrite: bool, flag: str = "--out") -> list[Path]:
    """The rule for a controller node (`abs-hil node abs|ema|siggen`) in the folder it shares with the plant
    started beside it: the plant's files, being written or of an earlier run, are the plant's to check; what is
    refused without `overwrite` is this node's `own` files of an earlier run. Returns those that are there, to be
    removed (with `overwrite`, remove_files) once connected; a folder of other files is never used, as in check_out."""
    check_out(out, True, flag)                # a file, or a folder of the user's own files: refused
    present = [path for path in own if path.exists()]
    if present and not overwrite:
        raise UserError(f"{flag} {out} holds earlier work: add --overwrite to replace this node's "
                        f"{', '.join(p.name for p in present)}, or give another folder")
    return present


def remove_files(paths: list[Path]) -> None:
    for path in paths:
        path.unlink(missing_ok=True)


def clear_out(out: Path, keep: tuple[str, ...] = ()) -> None:
    """Empty `out` (but the names in `keep`), so that no file of the earlier work (a bus.asc beside the new
    bus.log, a scenario that is no longer in the campaign) is left in it."""
    if not Path(out).is_dir():
        return
    for entry in Path(out).iterdir():
        if entry.name in keep:
            continue
        try:
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink()
        except FileNotFoundError:
            pass                      # gone meanwhile (a node's write probe in a folder the nodes share)
        except OSError as exc:
            raise UserError(f"cannot clear {out} ({entry.name}: {exc.strerror}); remove it by hand") from exc


def check_out_file(path: Path, overwrite: bool, flag: str = "--out") -> None:
    """The same rule for a command that writes one file (`abs-hil plant --out trace.csv`)."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{flag} {path} is a folder: give a file name, e.g. {flag} trace.csv")
    if path.exists() and not overwrite:
        raise UserError(f"{flag} {path} exists: add --overwrite to replace it, or give another file name")
