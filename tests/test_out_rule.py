"""One rule for every command that writes (issue 17): run, ema-bench, node, campaign, paper and plant refuse a
non-empty --out that holds earlier work unless --overwrite (campaign and paper: or --resume), never use a
non-empty folder that holds no earlier work, and delete nothing before every check has passed. Each refusal: exit
2, one line, the folder exactly as it was (listed before and after)."""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import pytest

REPO = __import__("pathlib").Path(__file__).resolve().parents[1]


def listing(folder) -> dict:
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(folder.rglob("*"))}


@pytest.fixture
def earlier(tmp_path):
    """A folder as an earlier run left it (what counts is what the commands write, not its content)."""
    out = tmp_path / "earlier"
    out.mkdir()
    (out / "summary.json").write_text(json.dumps({"stop_distance_m": 1168.0}))
    (out / "bus.log").write_text("(946684800.000000) brake 010#0000000000\n")
    (out / "scenarios").mkdir()
    (out / "scenarios" / "kept.txt").write_text("earlier scenario")
    (out / "node-ema.json").write_text(json.dumps({"name": "ema", "earlier": True}))
    return out


def refused(abs_hil, folder, *argv, needle: str, timeout: float = 60):
    if argv[0] == "node" and "-i" not in argv:        # a bus it would join (refused before it connects)
        argv = (*argv, "-i", "abs_hil_local", "--bus-kwargs", f"socket={folder}.sock")
    before = listing(folder)
    proc = abs_hil(*argv, env={"ABS_HIL_PROGRESS": "0"}, timeout=timeout)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in proc.stderr, proc.stderr
    assert listing(folder) == before, "the refused command wrote or deleted something"
    return lines[0]


@pytest.mark.parametrize("command", [["run", "--mil", "--duration", "0.2"], ["ema-bench", "--mil"],
                                     ["ema-bench", "--mil", "--ema", "pid,pftsmc"], ["node", "ema"],
                                     ["campaign", "campaigns/smoke.toml"], ["paper", "--quick"]],
                         ids=lambda c: " ".join(c))
def test_earlier_work_is_refused_without_overwrite(abs_hil, earlier, command):
    line = refused(abs_hil, earlier, *command, "--out", earlier, needle="holds earlier work: add --overwrite")
    assert ("--resume" in line) == (command[0] in ("campaign", "paper"))


def test_ema_bench_of_several_controllers_recognises_its_earlier_folders(abs_hil, tmp_path):
    out = tmp_path / "bench"
    (out / "pid").mkdir(parents=True)
    (out / "pid" / "summary.json").write_text("{}")
    refused(abs_hil, out, "ema-bench", "--mil", "--ema", "pid,pftsmc", "--out", out, needle="holds earlier work")


@pytest.mark.parametrize("command", [["run", "--mil"], ["ema-bench", "--mil"], ["node", "abs"],
                                     ["campaign", "campaigns/smoke.toml"], ["paper"]], ids=lambda c: " ".join(c))
def test_a_folder_of_other_files_is_never_used_even_with_overwrite(abs_hil, tmp_path, command):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("months of work")
    refused(abs_hil, mine, *command, "--out", mine, "--overwrite", needle="holds no earlier abs-hil output")


@pytest.mark.parametrize("bad, needle", [(["--abs-calibration", "{bad}"], "is not valid TOML"),
                                         (["--runway", "dry,300:icy,200:dry"], "increasing distances"),
                                         (["--abs-law", "{bad}:Law"], "importing")],
                         ids=["calibration", "runway", "law"])
def test_overwrite_deletes_nothing_before_every_check_has_passed(abs_hil, earlier, tmp_path, bad, needle):
    (tmp_path / "bad.toml").write_text("[[\n")
    argv = [a.format(bad=tmp_path / "bad.toml") for a in bad]
    refused(abs_hil, earlier, "run", "--mil", "--out", earlier, "--overwrite", *argv, needle=needle)


def test_node_with_overwrite_keeps_the_earlier_work_when_its_bus_fails(abs_hil, earlier, tmp_path):
    refused(abs_hil, earlier, "node", "plant", "-i", "abs_hil_local", "--bus-kwargs", f"socket={tmp_path}/none.sock",
            "connect_timeout=1", "--out", earlier, "--overwrite", needle="no abs-hil bus server")


def test_a_controller_shares_the_folder_the_plant_is_writing(abs_hil, tmp_path):
    """README's nodes by hand share one --out: a controller that starts after the plant has opened its log there
    (a loaded machine) is not refused for the plant's files, only for its own earlier stats and NVM."""
    out = tmp_path / "hand"
    out.mkdir()
    for name in ("bus.log", "signals.csv", "plant.csv"):
        (out / name).write_text("")
    refused(abs_hil, out, "node", "abs", "-i", "abs_hil_local", "--bus-kwargs", f"socket={tmp_path}/none.sock",
            "connect_timeout=1", "--out", out, needle="no abs-hil bus server")
    (out / "node-abs.json").write_text("{}")
    refused(abs_hil, out, "node", "abs", "--out", out, needle="add --overwrite to replace this node's node-abs.json")


def test_controller_with_overwrite_replaces_only_its_own_stats(bus_server, earlier, stub_controllers):
    mine = earlier / "node-ema.json"
    proc = subprocess.Popen([sys.executable, "-m", "tools", "node", "ema", "-i", "abs_hil_local", "--bus-kwargs",
                             f"socket={bus_server.path}", "--out", str(earlier), "--overwrite", *stub_controllers],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while mine.exists() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.1)
        assert not mine.exists(), "the node's earlier stats are still there"
    finally:
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=30)
    assert proc.returncode == 0, stderr
    assert sorted(p.name for p in earlier.iterdir()) == ["bus.log", "node-ema.json", "scenarios", "summary.json"]
    assert "earlier" not in json.loads(mine.read_text()), "the stats are the earlier run's"


def test_plant_with_overwrite_empties_the_folder_once_connected(bus_server, earlier, stub_controllers):
    proc = subprocess.run([sys.executable, "-m", "tools", "node", "plant", "-i", "abs_hil_local", "--bus-kwargs",
                           f"socket={bus_server.path}", "--out", str(earlier), "--overwrite", "--duration", "0.05",
                           *stub_controllers], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and "plant: lost" in proc.stderr, proc.stderr     # alone: no controllers came
    assert sorted(p.name for p in earlier.iterdir()) == ["bus.log", "node-plant.json", "plant.csv", "signals.csv"]
    assert len((earlier / "bus.log").read_text().splitlines()) > 1, "the log is the earlier run's"


def test_overwrite_and_resume_together_are_refused(abs_hil, earlier):
    refused(abs_hil, earlier, "campaign", "campaigns/smoke.toml", "--out", earlier, "--overwrite", "--resume",
            needle="give one of them")


def test_campaign_overwrite_replaces_the_earlier_work(abs_hil, earlier, tmp_path):
    (tmp_path / "one.toml").write_text('[defaults]\nduration = 0.2\nmil = true\n[[scenario]]\nid = "a"\n')
    proc = abs_hil("campaign", tmp_path / "one.toml", "--out", earlier, "--overwrite", "-q", timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert not (earlier / "bus.log").exists() and not (earlier / "scenarios" / "kept.txt").exists()
    assert json.loads((earlier / "summary.json").read_text())["counts"]["pass"] == 1


def test_plant_refuses_to_overwrite_a_csv(abs_hil, tmp_path):
    trace = tmp_path / "trace.csv"
    trace.write_text("t,v_x\n0,72\n")
    refused(abs_hil, tmp_path, "plant", "--duration", "0.1", "--out", trace, needle="exists: add --overwrite")
    proc = abs_hil("plant", "--duration", "0.1", "--out", trace, "--overwrite")
    assert proc.returncode == 0 and trace.read_text().startswith("t,v_x,omega"), proc.stderr
