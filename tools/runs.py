"""Run one RunConfig, whatever its mode: MIL in this process (tools/mil.py), or the nodes as processes
(tools/launcher.py), with the fault runner when it has faults (tools/faultrun.py). The one entry point of the
CLI, campaigns and the pytest plugin."""
from __future__ import annotations

from tools.scenario import RunConfig

IN_ONE_PROCESS = ("inprocess", "virtual")


def run(cfg: RunConfig, start_server: bool, progress=None, empty_out: bool = False) -> dict:
    """Run `cfg` to its end; returns the summary (also written to OUT/summary.json). `progress(simulated
    seconds)`, if given, is called as the run's time advances (every 0.1 s simulated); `empty_out`: empty OUT
    once the run's checks have passed (a command line's --overwrite, tools/outdir.py)."""
    if any(spec.get("interface") in IN_ONE_PROCESS for spec in cfg.buses.values()):
        from tools.mil import run_mil

        return run_mil(cfg, progress, empty_out)
    if cfg.faults:
        from tools.faultrun import run_with_faults

        return run_with_faults(cfg, start_server, progress, empty_out)
    from tools.launcher import launch

    summary, _codes = launch(cfg, start_server, progress=progress, empty_out=empty_out)
    return summary
