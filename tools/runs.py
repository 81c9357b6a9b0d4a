"""Run one RunConfig, whatever its mode: MIL in this process (tools/mil.py), or the nodes as processes
(tools/launcher.py), with the fault runner when it has faults (tools/faultrun.py). The one entry point of the
CLI, campaigns and the pytest plugin."""
from __future__ import annotations

from tools.scenario import RunConfig

IN_ONE_PROCESS = ("inprocess", "virtual")


def run(cfg: RunConfig, start_server: bool) -> dict:
    """Run `cfg` to its end; returns the summary (also written to OUT/summary.json)."""
    if any(spec.get("interface") in IN_ONE_PROCESS for spec in cfg.buses.values()):
        from tools.mil import run_mil

        return run_mil(cfg)
    if cfg.faults:
        from tools.faultrun import run_with_faults

        return run_with_faults(cfg, start_server)
    from tools.launcher import launch

    summary, _codes = launch(cfg, start_server)
    return summary
