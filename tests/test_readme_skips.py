"""The README test on a machine without can-utils (issue 17): every other block still runs, and the log2asc block
is skipped with a reason that names can-utils and its install command. Checked without running the blocks
(tests/test_readme.py does that, ABS_HIL_README=1)."""
from __future__ import annotations

import shutil

import pytest

import test_readme


def test_without_can_utils_the_log2asc_block_is_skipped_with_its_reason(monkeypatch, tmp_path):
    ran = []
    monkeypatch.setattr(test_readme, "check_block", lambda clone, first, script, timeout=3600: ran.append(first))
    real_which = shutil.which
    monkeypatch.setattr(shutil, "which", lambda cmd, *a, **k: None if cmd == "log2asc" else real_which(cmd, *a, **k))
    with pytest.raises(pytest.skip.Exception) as skipped:
        test_readme.test_readme_sh_blocks_run_as_written(tmp_path)
    log2asc = next(first for first in test_readme.NEEDS)
    assert log2asc not in ran and len(ran) == len(test_readme.blocks_in_order()) - 1
    assert "can-utils is not installed" in str(skipped.value) and "apt-get install -y can-utils" in str(skipped.value)
