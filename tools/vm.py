"""Run a shell command inside a throwaway VM that has SocketCAN (vcan0 and vcan1 up).

For machines whose kernel has no CAN support: virtme-ng (``vng``) boots a distro kernel that ships
``vcan.ko`` (Debian's ``linux-image-amd64``) under QEMU, with *this machine's own filesystem* as the
guest's root (read-only), so the guest sees the current working tree, this Python and the installed
project. Only ``rwdir`` is writable inside; the command's exit code and output come back through files
there (``<rwdir>/.abs-hil-vm/``). ``.ci/setup-vcan.sh`` installs everything this needs.

Facts this module relies on (measured with virtme-ng 1.42, kernel 6.1.0-58-amd64, no KVM):

* ``--disable-kvm`` always: KVM is present on the bench machines but hangs the guest. Under TCG the
  boot takes ~30 s and Python runs ~10x slower (``import can`` alone ~10 s).
* The guest starts with a minimal PATH (``/bin:/sbin:/usr/bin:...``) and none of the host's environment,
  so the generated guest script exports PATH (this Python's ``bin`` first) and any variables we pass.
* ``vng``'s own exit code does not reflect the command's; the guest script writes it to a file.
* Console output through ``--exec`` is best effort (early lines can be lost), so output goes to a file.
* No network device unless ``--network`` is given: we never give it.
"""
from __future__ import annotations

import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

from tools.errors import UserError

SETUP_HINT = "run `bash .ci/setup-vcan.sh` as root to install it"
VCAN_CHANNELS = ("vcan0", "vcan1")
TXQUEUELEN = 10000
DEFAULT_TIMEOUT = 600.0
DEFAULT_MEMORY = "2G"
DEFAULT_CPUS = 2
STATE_DIRNAME = ".abs-hil-vm"
# Exit code the guest script reports when vcan could not be set up (before the command ran).
VCAN_SETUP_FAILED = 125

_ARPHRD_CAN = 280
_IFF_UP = 0x1
_ENV_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


# --------------------------------------------------------------------------------------- native vcan
def native_vcan_available(channels: Sequence[str] = ("vcan0",)) -> bool:
    """True if every channel exists on this machine as an up CAN interface (e.g. after `modprobe vcan`).

    Tests use this to run natively (no VM) where vcan exists.
    """
    for name in channels:
        base = Path("/sys/class/net") / name
        try:
            if int((base / "type").read_text().strip()) != _ARPHRD_CAN:
                return False
            if not int((base / "flags").read_text().strip(), 16) & _IFF_UP:
                return False
        except (OSError, ValueError):
            return False
    return True


# --------------------------------------------------------------------------------------- discovery
def _version_key(ver: str) -> list:
    return [(0, int(p)) if p.isdigit() else (1, p) for p in re.split(r"[.\-+~_]", ver)]


def find_kernel(boot: Path = Path("/boot"), modules: Path = Path("/lib/modules")) -> tuple[Path, str]:
    """The newest ``/boot/vmlinuz-<ver>`` whose ``/lib/modules/<ver>`` has vcan.ko; (image, version)."""
    candidates = []
    for image in boot.glob("vmlinuz-*"):
        ver = image.name[len("vmlinuz-"):]
        moddir = modules / ver
        if moddir.is_dir() and any(moddir.rglob("vcan.ko*")):
            candidates.append((_version_key(ver), image, ver))
    if not candidates:
        raise UserError(f"no kernel image with vcan.ko in {boot} and {modules}; {SETUP_HINT}")
    _, image, ver = max(candidates, key=lambda c: c[0])
    if not os.access(image, os.R_OK):
        raise UserError(f"kernel image {image} is not readable by this user; run as root or `sudo chmod o+r {image}`")
    return image, ver


def find_vng() -> str:
    """Path of virtme-ng's ``vng``, preferring the one installed beside this Python."""
    local = Path(sys.executable).parent / "vng"
    if local.is_file() and os.access(local, os.X_OK):
        return str(local)
    found = shutil.which("vng")
    if not found:
        raise UserError(f"virtme-ng (`vng`) is not installed; {SETUP_HINT} (or `pip install -e '.[vm]'`)")
    return found


def find_qemu() -> str:
    found = shutil.which("qemu-system-x86_64")
    if not found:
        raise UserError(f"qemu-system-x86_64 is not installed; {SETUP_HINT}")
    return found


def vm_unavailable_reason() -> str | None:
    """None if the VM can be booted here, else the one-sentence reason (what is missing and the fix)."""
    try:
        find_kernel()
        find_vng()
        find_qemu()
        for tool in ("candump", "busybox"):
            if not shutil.which(tool):
                raise UserError(f"`{tool}` is not installed; {SETUP_HINT}")
    except UserError as exc:
        return str(exc)
    return None


# --------------------------------------------------------------------------------------- running
@dataclass
class VmResult:
    returncode: int            # the command's exit code inside the VM
    output: str                # the command's stdout+stderr
    rwdir: Path                # the writable folder (absolute)
    boot_seconds: float | None  # host start of vng -> guest script start
    wall_seconds: float        # whole vng run, boot and shutdown included
    kernel: str                # kernel version booted

    @property
    def state_dir(self) -> Path:
        return self.rwdir / STATE_DIRNAME


def _guest_script(command: str, *, state: Path, cwd: Path, env: Mapping[str, str]) -> str:
    q = shlex.quote
    exports = [f"export PATH={q(str(Path(sys.executable).parent))}:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"]
    exports.append(f"export ABS_HIL_IN_VM=1 ABS_HIL_PYTHON={q(sys.executable)}")
    for key, value in env.items():
        exports.append(f"export {key}={q(value)}")
    up = []
    for ch in VCAN_CHANNELS:
        up.append(f"ip link add dev {ch} type vcan && ip link set dev {ch} txqueuelen {TXQUEUELEN} && ip link set up dev {ch}")
    lines = [
        "#!/bin/bash",
        "# generated by tools/vm.py; runs inside the VM",
        f"date +%s.%N > {q(str(state / 'booted'))}",
        f"exec > {q(str(state / 'output.txt'))} 2>&1 < /dev/null",
        *exports,
        f"cd {q(str(cwd))} || {{ echo 'abs-hil vm: cannot cd to {cwd} in the VM'; echo {VCAN_SETUP_FAILED} > {q(str(state / 'rc'))}; exit 0; }}",
        "if ! { modprobe vcan && " + " && ".join(up) + "; } ; then",
        "    echo 'abs-hil vm: could not set up vcan0/vcan1 in the VM'",
        f"    echo {VCAN_SETUP_FAILED} > {q(str(state / 'rc.tmp'))}",
        "else",
        f"    bash -c {q(command)}",
        f"    echo $? > {q(str(state / 'rc.tmp'))}",
        "fi",
        "sync",
        f"mv {q(str(state / 'rc.tmp'))} {q(str(state / 'rc'))}",
        "sync",
    ]
    return "\n".join(lines) + "\n"


def run_in_vm(
    command: str | Sequence[str],
    *,
    rwdir: str | os.PathLike | None = None,
    timeout: float = DEFAULT_TIMEOUT,
    env: Mapping[str, str] | None = None,
    cwd: str | os.PathLike | None = None,
    memory: str = DEFAULT_MEMORY,
    cpus: int = DEFAULT_CPUS,
    progress=None,
) -> VmResult:
    """Boot the VM, bring vcan0/vcan1 up, run ``command`` (a shell string, or argv) in ``cwd``.

    ``rwdir`` (default ``./.vm``) is the only folder the command can write to; it is created if
    needed. The command's exit code and output are returned and kept in ``<rwdir>/.abs-hil-vm/``
    (``rc``, ``output.txt``; ``console.log`` has vng's own output, ``command.sh`` the guest script).
    Raises UserError when something is missing, the VM does not come up, or it times out. ``progress(phase,
    elapsed_s, line)``, if given, is called about once a second (phase "booting" or "running"; line: the
    command's latest progress line, tools/progress.py). SIGTERM and SIGHUP end the VM (qemu) as Ctrl-C does.
    """
    if not isinstance(command, str):
        command = shlex.join(list(command))
    if not command.strip():
        raise UserError("no command given to run in the VM; pass it after `--`, e.g. `abs-hil vm -- candump -L vcan0`")
    env = dict(env or {})
    for key in env:
        if not _ENV_NAME.match(key):
            raise UserError(f"bad environment variable name {key!r} for the VM; use letters, digits and _")
    image, kver = find_kernel()
    vng = find_vng()
    find_qemu()
    cwd_path = Path(cwd or os.getcwd()).resolve()
    rw = Path(rwdir if rwdir is not None else cwd_path / ".vm").resolve()
    try:
        rw.mkdir(parents=True, exist_ok=True)
        state = rw / STATE_DIRNAME
        state.mkdir(exist_ok=True)
        for name in ("rc", "rc.tmp", "booted", "output.txt", "progress.txt"):
            (state / name).unlink(missing_ok=True)
        script = state / "command.sh"
        guest_env = {"ABS_HIL_PROGRESS": f"file:{state / 'progress.txt'}", **env}
        script.write_text(_guest_script(command, state=state, cwd=cwd_path, env=guest_env))
    except OSError as exc:
        raise UserError(f"cannot use {rw} as the VM's writable folder ({exc.strerror}); pass a writable --rwdir") from exc

    _precompile(cwd_path)

    argv = [
        vng, "--disable-kvm", "--run", str(image), "--user", "root",
        "--memory", memory, "--cpus", str(cpus),
        "--cwd", str(cwd_path), "--rwdir", str(rw),
        "--exec", f"bash {shlex.quote(str(script))}",
    ]
    console_path = state / "console.log"
    started = time.time()
    with open(console_path, "wb") as console:
        proc = subprocess.Popen(argv, cwd=cwd_path, stdin=subprocess.DEVNULL, stdout=console,
                                stderr=subprocess.STDOUT, start_new_session=True)
        previous = _stop_on_signals()
        try:
            while True:
                try:
                    proc.wait(timeout=1.0)
                    break
                except subprocess.TimeoutExpired:
                    pass
                elapsed = time.time() - started
                if elapsed > timeout:
                    _kill_group(proc)
                    raise UserError(f"the VM did not finish within {timeout:g} s (see {console_path}); "
                                    "raise --timeout or shorten the command")
                if progress is not None:
                    booted = (state / "booted").exists()
                    progress("running" if booted else "booting", elapsed, _last_line(state / "progress.txt"))
        except BaseException:
            _kill_group(proc)
            raise
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
    wall = time.time() - started

    rc_file = state / "rc"
    if not rc_file.exists():
        tail = _tail(console_path)
        raise UserError(f"the VM exited (vng status {proc.returncode}) without running the command to the end; "
                        f"check {console_path}{': ' + tail if tail else ''}")
    try:
        returncode = int(rc_file.read_text().strip())
    except ValueError:
        raise UserError(f"the VM left an unreadable exit code in {rc_file}; rerun the command") from None
    output_file = state / "output.txt"
    output = output_file.read_text(errors="replace") if output_file.exists() else ""
    boot = None
    try:
        boot = float((state / "booted").read_text().strip()) - started
    except (OSError, ValueError):
        pass
    return VmResult(returncode=returncode, output=output, rwdir=rw, boot_seconds=boot, wall_seconds=wall, kernel=kver)


def _stop_on_signals() -> dict:
    """SIGTERM (what `timeout` sends) and SIGHUP (a closed terminal) raise KeyboardInterrupt while the VM runs, so
    that the VM is ended (qemu would go on at full CPU otherwise). Only from the main thread."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return {}

    def _raise(_signum, _frame):
        raise KeyboardInterrupt

    return {sig: signal.signal(sig, _raise) for sig in (signal.SIGTERM, signal.SIGHUP)}


def _last_line(path: Path) -> str:
    try:
        return path.read_text(errors="replace").strip().splitlines()[-1][:200]
    except (OSError, IndexError):
        return ""


def _precompile(root: Path) -> None:
    """Byte-compile the working tree's top-level packages on the host: the guest's filesystem is
    read-only and Python is ~10x slower there, so it should find fresh .pyc files instead of
    compiling every module at every start. Best effort (a read-only tree is simply skipped)."""
    import compileall

    for pkg in sorted(root.iterdir()):
        if pkg.is_dir() and (pkg / "__init__.py").is_file() and not pkg.name.startswith("."):
            try:
                compileall.compile_dir(str(pkg), quiet=2, workers=1)
            except OSError:
                pass


def _kill_group(proc: subprocess.Popen) -> None:
    """Stop the vng process we started and its children (qemu), by its own process group."""
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=10)
    except (ProcessLookupError, PermissionError):
        pass
    except subprocess.TimeoutExpired:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait()
    # qemu (vng's child, same process group) may outlive vng by a moment: wait for the group to empty.
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            os.killpg(proc.pid, 0)
        except (ProcessLookupError, PermissionError):
            return
        time.sleep(0.1)
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


def _tail(path: Path, lines: int = 3) -> str:
    try:
        text = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return " | ".join(line.strip() for line in text[-lines:] if line.strip())[:400]
