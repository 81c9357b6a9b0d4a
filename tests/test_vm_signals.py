"""`abs-hil vm` ends the VM (qemu) when it gets SIGTERM (what `timeout` sends) or SIGHUP (a closed terminal)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from tools.vm import vm_unavailable_reason

psutil = pytest.importorskip("psutil")
WHY = vm_unavailable_reason()

pytestmark = [pytest.mark.vcan, pytest.mark.slow,
              pytest.mark.skipif(WHY is not None and not os.environ.get("ABS_HIL_REQUIRE_VCAN"),
                                 reason=f"no VM here: {WHY}")]


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_a_signal_to_abs_hil_vm_ends_qemu(tmp_path, sig):
    assert WHY is None, WHY
    proc = subprocess.Popen([sys.executable, "-m", "tools", "vm", "--rwdir", str(tmp_path), "--", "sleep 600"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    me = psutil.Process(proc.pid)
    qemu = []
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and not qemu:
        qemu = [p for p in me.children(recursive=True) if "qemu" in p.name()]
        time.sleep(0.5)
    assert qemu, "qemu did not start"
    time.sleep(2)
    proc.send_signal(sig)
    proc.wait(60)
    _gone, alive = psutil.wait_procs(qemu, timeout=20)
    for p in alive:
        p.kill()
    assert not alive, f"qemu still running after {sig.name} of abs-hil vm"
    assert b"Traceback" not in proc.stderr.read()
