"""Run a campaign: every scenario in its own worker process on its own isolated bus, N at a time (or one
Dask task per scenario), with a progress bar, --resume, and the campaign's reports.

Isolation: a multi-process scenario starts its own default-bus server on a Unix socket in a private
temporary folder (tools.scenario.local_buses("") + start_server), a MIL scenario uses python-can virtual
channels with a random name inside its own process, so parallel scenarios never see each other's frames.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable, Iterable

from tools.campaign.spec import Campaign, CampaignError, Scenario, fingerprint
from tools.campaign.worker import SCENARIO_DIR, scenario_dir, write_atomic
from tools.lifecycle import child_env, interrupt_on_stop_signals, restore_signals
from tools.progress import CampaignProgress

POLL_S = 0.1
CONNECT_TIMEOUT_S = 10.0
STOP_GRACE_S = 15.0


# ----------------------------------------------------------------------------- finished scenarios
def finished_result(out_root: str | Path, sc: Scenario, same_criteria: bool = True) -> dict | None:
    """The kept result of a finished scenario: its summary.json parses, carries a complete campaign
    block of this very scenario (same fingerprint; with same_criteria=False the criteria may differ)
    with a verdict (pass/fail). Else None."""
    path = scenario_dir(out_root, sc) / "summary.json"
    try:
        block = json.loads(path.read_text()).get("campaign")
    except (OSError, ValueError, AttributeError):
        return None
    if not isinstance(block, dict) or not block.get("complete") or block.get("status") not in ("pass", "fail"):
        return None
    if block.get("fingerprint") != fingerprint(sc):
        if same_criteria or block.get("run_fingerprint") != fingerprint(sc, run_only=True):
            return None
    return block


def missing_result(sc: Scenario, why: str) -> dict:
    return {"id": sc.id, "slug": sc.slug, "fingerprint": fingerprint(sc), "scenario": sc.values,
            "status": "error", "criteria": [], "metrics": {}, "failure": why, "complete": False}


# ----------------------------------------------------------------------------- progress
Progress = CampaignProgress          # the bar of tools/progress.py (name kept for callers)


# ----------------------------------------------------------------------------- local pool
class WorkerProc:
    """One scenario's worker process (own session: Ctrl-C reaches only the campaign runner, which stops
    the workers with SIGTERM, each of which stops its run cleanly)."""

    def __init__(self, sc: Scenario, out_root: Path, server=None):
        self.sc = sc
        self.dir = scenario_dir(out_root, sc)
        self.dir.mkdir(parents=True, exist_ok=True)
        task = self.dir / "task.json"
        task.write_text(json.dumps({"scenario": sc.to_dict(), "out": str(out_root)}, default=str))
        self.log = None
        if server is not None:                 # forked from the warm server: a fresh process without start-up
            self.proc = server.start(str(task), str(self.dir / "worker.log"))
        else:
            self.log = open(self.dir / "worker.log", "w")
            self.proc = subprocess.Popen([sys.executable, "-m", "tools.campaign.worker", str(task)],
                                         stdout=self.log, stderr=subprocess.STDOUT, start_new_session=True,
                                         env=child_env({**os.environ, "PYTHONUNBUFFERED": "1"}))
        self.descendants: dict[int, float] = {}
        self._last_scan = 0.0

    def scan(self) -> None:
        """Remember the worker's descendants (node processes, bus server) so that they can be ended if the
        worker itself is killed (they live in their own sessions and would outlive it)."""
        now = time.monotonic()
        if now - self._last_scan < 0.5:
            return
        self._last_scan = now
        try:
            import psutil

            for child in psutil.Process(self.proc.pid).children(recursive=True):
                self.descendants[child.pid] = child.create_time()
        except Exception:  # noqa: BLE001 - psutil missing or the worker just ended
            pass

    def reap_orphans(self) -> None:
        try:
            import psutil
        except ImportError:
            return
        procs = []
        for pid, created in self.descendants.items():
            try:
                p = psutil.Process(pid)
                if p.create_time() == created:
                    p.terminate()
                    procs.append(p)
            except psutil.Error:
                pass
        _gone, alive = psutil.wait_procs(procs, timeout=5)
        for p in alive:
            try:
                p.kill()
            except psutil.Error:
                pass

    def stop(self) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.send_signal(signal.SIGTERM)
            except ProcessLookupError:
                pass

    def result(self, out_root: Path) -> dict:
        if self.log is not None:
            self.log.close()
        kept = finished_result(out_root, self.sc)
        if kept is not None:
            return kept
        try:
            block = json.loads((self.dir / "summary.json").read_text()).get("campaign")
            if isinstance(block, dict) and block.get("complete"):
                return block
        except (OSError, ValueError, AttributeError):
            pass
        code = self.proc.returncode
        self.reap_orphans()
        why = "interrupted" if code == 130 else f"worker exited with code {code} before finishing; see {self.dir / 'worker.log'}"
        return missing_result(self.sc, why)


def _run_local(pending: list[Scenario], out_root: Path, workers: int, progress: Progress,
               on_result: Callable[[dict], None]) -> bool:
    """Returns True when interrupted (Ctrl-C / SIGTERM)."""
    queue = list(pending)
    running: list[WorkerProc] = []
    interrupted = False
    previous = interrupt_on_stop_signals()
    server = None
    try:
        if len(queue) > workers and os.environ.get("ABS_HIL_FORKSERVER", "1") != "0" and hasattr(os, "fork"):
            from tools.campaign.forkserver import ForkServer

            try:
                server = ForkServer()
            except (OSError, RuntimeError):    # no fork server: a fresh interpreter per scenario, as before
                server = None
        while queue or running:
            while queue and len(running) < workers:
                running.append(WorkerProc(queue.pop(0), out_root, server))
                progress.update(running=len(running))
            for w in list(running):
                w.scan()
                if w.proc.poll() is not None:
                    running.remove(w)
                    block = w.result(out_root)
                    on_result(block)
                    progress.update(block, running=len(running))
            progress.tick()
            time.sleep(POLL_S)
    except KeyboardInterrupt:
        interrupted = True
        for w in running:
            w.stop()
        deadline = time.monotonic() + STOP_GRACE_S
        for w in running:
            try:
                w.proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                w.proc.kill()
                w.proc.wait()
            block = w.result(out_root)
            if block.get("complete"):
                on_result(block)
    finally:
        restore_signals(previous)
        if server is not None:
            server.close()
    return interrupted


# ----------------------------------------------------------------------------- Dask
def dask_task(scenario: dict, out_root: str) -> dict:
    """One scenario on a Dask worker: in a fresh process (the launcher needs a main thread), on the
    worker's own isolated bus; returns the campaign block (the run folder is on the worker's disk)."""
    sc = Scenario.from_dict(scenario)
    run_dir = scenario_dir(out_root, sc)
    run_dir.mkdir(parents=True, exist_ok=True)
    task = run_dir / "task.json"
    task.write_text(json.dumps({"scenario": sc.to_dict(), "out": str(out_root)}, default=str))
    with open(run_dir / "worker.log", "w") as log:
        proc = subprocess.run([sys.executable, "-m", "tools.campaign.worker", str(task)],
                              stdout=log, stderr=subprocess.STDOUT,
                              env=child_env({**os.environ, "PYTHONUNBUFFERED": "1"}))
    try:
        block = json.loads((run_dir / "summary.json").read_text()).get("campaign")
        if isinstance(block, dict) and block.get("complete"):
            block["worker_host"] = os.uname().nodename
            return block
    except (OSError, ValueError, AttributeError):
        pass
    return missing_result(sc, f"worker exited with code {proc.returncode} before finishing; see {run_dir / 'worker.log'}")


def _run_dask(pending: list[Scenario], out_root: Path, scheduler, progress: Progress,
              on_result: Callable[[dict], None]) -> bool:
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise CampaignError("--scheduler needs dask.distributed: pip install 'abs-hil[campaign]'") from None
    own = not hasattr(scheduler, "submit")
    try:
        client = Client(scheduler, timeout=CONNECT_TIMEOUT_S) if own else scheduler
    except (OSError, TimeoutError) as exc:
        raise CampaignError(f"cannot reach the Dask scheduler {scheduler}: {exc}; start one "
                            "(dask scheduler --host 127.0.0.1) or check the address") from None
    futures = [client.submit(dask_task, sc.to_dict(), str(out_root.resolve()), key=f"abs-hil-{sc.slug}-{time.time_ns()}",
                             pure=False, retries=1) for sc in pending]
    by_key = {f.key: sc for f, sc in zip(futures, pending)}
    progress.update(running=len(futures))
    interrupted = False
    try:
        for fut in as_completed(futures):
            try:
                block = fut.result()
            except Exception as exc:  # noqa: BLE001 - a task that failed on the cluster
                block = missing_result(by_key[fut.key], f"Dask task failed: {type(exc).__name__}: {exc}")
            on_result(block)
            progress.update(block, running=sum(not f.done() for f in futures))
    except KeyboardInterrupt:
        interrupted = True
        client.cancel(futures)
    finally:
        if own:
            client.close()
    return interrupted


# ----------------------------------------------------------------------------- campaign
def remetric(out_root: Path, sc: Scenario, block: dict) -> dict:
    """Recompute a finished scenario's metrics and criteria from its run folder (after a change of metric
    definitions or criteria), rewriting its campaign block atomically."""
    from tools.campaign.metrics import extract
    from tools.campaign.worker import evaluate

    run_dir = scenario_dir(out_root, sc)
    summary = json.loads((run_dir / "summary.json").read_text())
    metrics = extract(run_dir, cache_dir=out_root / ".cache")
    block = {**block, "metrics": metrics, "criteria": evaluate(sc, metrics, run_dir)}
    block["status"] = "pass" if all(c["passed"] for c in block["criteria"]) else "fail"
    summary["campaign"] = block
    write_atomic(run_dir / "summary.json", json.dumps(summary, indent=2, default=str))
    return block


def run_campaign(campaign: Campaign, out: str | Path, workers: int | None = None, resume: bool = False,
                 scheduler=None, progress: bool = True, only: Iterable[str] | None = None,
                 recompute: bool = False) -> dict:
    """Run (the pending scenarios of) a campaign and write summary.json, report.md/html, junit.xml.
    Returns the campaign summary; its "exit_code" is 0 when every criterion passed, 1 when one failed or
    a scenario errored, 130 when interrupted."""
    from tools.campaign import report

    out_root = Path(out)
    try:
        (out_root / SCENARIO_DIR).mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CampaignError(f"cannot write to --out {out_root}: {exc.strerror}; pick a writable folder") from None
    workers = workers or campaign.workers or os.cpu_count() or 1
    _check_shared_buses(campaign, workers, scheduler)
    scenarios = campaign.scenarios if only is None else [s for s in campaign.scenarios if s.id in set(only)]
    results: dict[str, dict] = {}
    kept = []
    if resume or recompute:
        for sc in scenarios:
            block = finished_result(out_root, sc, same_criteria=not recompute)
            if block is not None:
                results[sc.id] = remetric(out_root, sc, block) if recompute else block
                kept.append(sc.id)
    pending = [sc for sc in scenarios if sc.id not in results]
    bar = Progress(len(scenarios), done=len(kept), enabled=progress)
    for sid in kept:
        bar.add_kept(results[sid])
    started = time.time()

    def on_result(block: dict) -> None:
        results[block["id"]] = block

    interrupted = False
    if pending:
        if scheduler is not None:
            interrupted = _run_dask(pending, out_root, scheduler, bar, on_result)
        else:
            interrupted = _run_local(pending, out_root, max(1, workers), bar, on_result)
    bar.close()
    ordered = [results.get(sc.id) or missing_result(sc, "not run (interrupted)" if interrupted else "not run")
               for sc in scenarios]
    summary = report.campaign_summary(campaign, ordered, kept=kept, interrupted=interrupted,
                                      wall_s=time.time() - started, workers=workers,
                                      scheduler=None if scheduler is None else str(getattr(scheduler, "scheduler", scheduler)))
    write_atomic(out_root / "summary.json", json.dumps(summary, indent=2, default=str))
    report.write_reports(summary, out_root)
    return summary


def _check_shared_buses(campaign: Campaign, workers: int, scheduler) -> None:
    shared = [sc for sc in campaign.scenarios if isinstance(sc.values.get("bus"), dict) and not sc.values["mil"]]
    if shared and (workers > 1 or scheduler is not None):
        raise CampaignError(f"{shared[0].source}: scenario '{shared[0].id}' uses the shared bus "
                            f"{shared[0].values['bus'].get('interface')} {shared[0].values['bus'].get('channel', '')}: "
                            "parallel scenarios would see each other's frames; run with --workers 1 or use bus = \"private\"")
