"""Progress of long commands (tools/progress.py): on a terminal only, off with --quiet, plain lines on request;
and a failure after partial work says how to continue."""
from __future__ import annotations

import fcntl
import io
import os
import struct
import termios

import pytest

from tools import progress


@pytest.fixture
def terminal():
    """A pseudo-terminal (stderr of a command in `script`, an ssh session without a size) and its width setter."""
    master, slave = os.openpty()
    stream = os.fdopen(slave, "w")

    def width(columns: int):
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, columns, 0, 0))
        return stream

    yield width
    stream.close()
    os.close(master)


def test_progress_is_on_only_on_a_terminal_and_off_with_quiet(monkeypatch, terminal):
    monkeypatch.delenv(progress.ENV, raising=False)
    assert progress.mode(stream=io.StringIO()) is None
    assert progress.mode(stream=terminal(100)) == "bar"
    assert progress.mode(quiet=True, stream=terminal(100)) is None
    monkeypatch.setenv(progress.ENV, "0")
    assert progress.mode(stream=terminal(100)) is None
    monkeypatch.setenv(progress.ENV, "plain")
    assert progress.mode(stream=io.StringIO()) == "plain"


def test_a_terminal_that_reports_no_width_gets_plain_lines(monkeypatch, terminal):
    """tqdm draws nothing on 0 columns: plain lines instead."""
    monkeypatch.delenv(progress.ENV, raising=False)
    assert progress.mode(stream=terminal(0)) == "plain"


def test_plain_progress_names_simulated_time_real_time_factor_and_eta(monkeypatch, tmp_path):
    target = tmp_path / "progress.txt"
    monkeypatch.setenv(progress.ENV, f"file:{target}")
    monkeypatch.setattr(progress, "PLAIN_EVERY_S", 0.0)
    bar = progress.sim_progress(10.0, "run")
    bar(2.5)
    bar.close()
    line = target.read_text()
    assert line.startswith("run: 2.5/10.0 s simulated, ") and "x real time, ETA" in line


def test_campaign_progress_counts_pass_fail_error_and_running(monkeypatch, capsys):
    monkeypatch.setenv(progress.ENV, "plain")
    bar = progress.CampaignProgress(3)
    bar.update(running=2)
    bar.update({"status": "pass", "id": "a"}, running=1)
    bar.update({"status": "fail", "id": "b"}, running=0)
    bar.close()
    err = capsys.readouterr().err
    assert "2/3 pass 1 fail 1 error 0 running 0" in err and "fail b" in err


def test_a_failure_after_partial_work_says_how_to_continue(capsys):
    with pytest.raises(SystemExit) as exc:
        with progress.resume_hint("abs-hil paper --out runs/paper --resume"):
            raise OSError("disk full")
    assert exc.value.code == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "continue with `abs-hil paper --out runs/paper --resume`" in err
