"""The same campaign on a Dask cluster (LocalCluster on 127.0.0.1): one scenario per task, same metrics."""
from __future__ import annotations

import textwrap

import pytest

from tools.campaign.runner import run_campaign
from tools.campaign.spec import load_campaign

distributed = pytest.importorskip("distributed")
pytestmark = pytest.mark.hil

CAMPAIGN = """
    [campaign]
    name = "dask"
    [defaults]
    speed = 40.0
    duration = 0.4
    criteria = ["frames_rejected == 0"]
    [[scenario]]
    id = "dry-mp"
    runway = "dry"
    [[scenario]]
    id = "icy-mil"
    runway = "icy"
    mil = true
    [[scenario]]
    id = "ema-mil"
    mil = true
    mode = "ema-bench"
    duration = 1.0
"""


@pytest.fixture(scope="module")
def cluster():
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as c:
        yield c


def test_dask_cluster_gives_the_local_metrics(tmp_path, cluster):
    p = tmp_path / "c.toml"
    p.write_text(textwrap.dedent(CAMPAIGN))
    camp = load_campaign(p)
    assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
    remote = run_campaign(camp, tmp_path / "dask", scheduler=cluster.scheduler_address, progress=False)
    assert remote["counts"] == {"pass": 3, "fail": 0, "error": 0}, remote["scenarios"]
    assert remote["scheduler"] == cluster.scheduler_address
    local = run_campaign(camp, tmp_path / "local", workers=2, progress=False)
    for a, b in zip(remote["scenarios"], local["scenarios"]):
        if a["id"].endswith("-mil"):       # one process: bit-exact
            strip = lambda m: {k: v for k, v in m.items() if k != "wall_time_s"}  # noqa: E731
            assert strip(a["metrics"]) == strip(b["metrics"]), a["id"]
        else:                              # multi-process lockstep: see test_campaign_run (frame order across buses)
            for k in ("max_slip", "mu_utilisation", "bus_load_brake", "lambda_max", "frames_rejected"):
                assert a["metrics"][k] == pytest.approx(b["metrics"][k], rel=0.01), (a["id"], k)
    assert (tmp_path / "dask" / "junit.xml").exists()
    again = run_campaign(camp, tmp_path / "dask", scheduler=cluster.scheduler_address, resume=True, progress=False)
    assert sorted(again["resumed"]) == sorted(s.id for s in camp.scenarios)


def test_unreachable_scheduler_is_a_user_error(tmp_path, monkeypatch):
    from tools.campaign import runner
    from tools.campaign.spec import CampaignError

    monkeypatch.setattr(runner, "CONNECT_TIMEOUT_S", 2.0)
    p = tmp_path / "c.toml"
    p.write_text("[[scenario]]\nid = 'a'\nmil = true\nduration = 0.2\n")
    with pytest.raises(CampaignError, match="cannot reach the Dask scheduler"):
        run_campaign(load_campaign(p), tmp_path / "o", scheduler="tcp://127.0.0.1:9", progress=False)


DESIGN = """
    [campaign]
    name = "dask-design"
    [defaults]
    mil = true
    record = "light"
    duration = 0.6
    abs_calibration = { runway = "auto" }
    criteria = ["deadline_misses == 0", "max_slip_all_speeds < 0.5", "failsafe_time_s == 0"]
    [[sweep]]
    id = "d"
    [sweep.design]
    method = "lhs"
    n = 3
    seed = 20
    [sweep.design.factors]
    speed = { set = { speed = [30.0, 50.0] } }
    mass = { set = { "plant.m" = [487.5, 812.5] } }
    tyre = { set = { "plant.wheels.2.r" = [0.1746, 0.1854] } }
    noise = { set = { "plant.wheels.1.omega_noise" = [0.0, 0.0033] } }
    surface = { choice = { runway = ["dry", "wet", "icy"] } }
    mu_star = { set = { "plant.runway.mu_star_scale" = [0.8, 1.2] } }
"""


def test_a_design_slice_on_dask_gives_the_local_verdicts_and_figures(tmp_path, cluster):
    """Issue 20: the fleet's kind of scenario (a design point, MIL, light recording, dispersed wheels and a seeded
    tachometer noise) on a cluster of 2 workers: the same verdicts and, per scenario, the same summary figures."""
    p = tmp_path / "d.toml"
    p.write_text(textwrap.dedent(DESIGN))
    camp = load_campaign(p)
    remote = run_campaign(camp, tmp_path / "dask", scheduler=cluster.scheduler_address, progress=False)
    local = run_campaign(camp, tmp_path / "local", workers=2, progress=False)
    assert remote["counts"] == local["counts"] and local["counts"]["error"] == 0
    strip = lambda m: {k: v for k, v in m.items() if k != "wall_time_s"}  # noqa: E731
    for a, b in zip(remote["scenarios"], local["scenarios"]):
        assert (a["id"], a["status"], a["design"]) == (b["id"], b["status"], b["design"])
        assert strip(a["metrics"]) == strip(b["metrics"]), a["id"]
        assert [(c["expr"], c["passed"], c["margin"]) for c in a["criteria"]] == \
            [(c["expr"], c["passed"], c["margin"]) for c in b["criteria"]]
