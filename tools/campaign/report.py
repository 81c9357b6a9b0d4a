"""Campaign outputs: summary.json, report.md, report.html (table + embedded plots), junit.xml."""
from __future__ import annotations

import base64
import html
import io
import math
import time
from pathlib import Path
from xml.sax.saxutils import escape, quoteattr

from tools.campaign.spec import Campaign
from tools.campaign.worker import SCENARIO_DIR, write_atomic

TABLE_METRICS = [
    ("stop_distance_m", "stop m", "{:.1f}"), ("stop_time_s", "stop s", "{:.2f}"), ("max_slip_above_10ms", "max slip > 10 m/s", "{:.4f}"),
    ("lambda_max", "λmax", "{:.3f}"), ("time_above_lambda_max_s", "t>λmax s", "{:.3f}"),
    ("mu_utilisation", "μ/μ*", "{:.3f}"), ("pressure_rms_error_kg", "p RMS kg", "{:.2f}"),
    ("phase_lag_ms", "lag ms", "{:.1f}"), ("chattering_p_kg", "chatter kg", "{:.4f}"),
    ("deadline_misses", "missed", "{}"), ("frames_rejected", "rejected", "{}"),
    ("bus_load_brake", "load brake", "{:.3f}"), ("wall_time_s", "wall s", "{:.1f}"),
]
# added when some scenario ran with faults (tools/campaign/metrics.py FAULT_METRICS)
FAULT_TABLE_METRICS = [
    ("fault_detector", "detected by", "{}"), ("detection_latency_ms", "latency ms", "{:.1f}"),
    ("fault_reaction", "reaction", "{}"), ("fault_max_pressure_kg", "fault max p kg", "{:.1f}"),
    ("fault_max_slip", "fault max slip", "{:.4f}"), ("fault_rejected_by_reason", "rejected by reason", "{}"),
    ("frames_lost", "lost", "{}"), ("airborne_max_pressure_kg", "airborne max p kg", "{:.2f}"),
]
MAX_TRACE_PLOTS = 24


def table_metrics(summary: dict) -> list[tuple[str, str, str]]:
    """The report table's columns: TABLE_METRICS, plus FAULT_TABLE_METRICS when some scenario had faults."""
    faults = any((r.get("metrics") or {}).get("frames_lost") is not None for r in summary["scenarios"])
    return TABLE_METRICS + (FAULT_TABLE_METRICS if faults else [])


def fmt(v, spec: str = "{:.4g}") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    try:
        return spec.format(v)
    except (ValueError, TypeError):
        return str(v)


def campaign_summary(campaign: Campaign, results: list[dict], kept: list[str], interrupted: bool,
                     wall_s: float, workers: int, scheduler: str | None) -> dict:
    counts = {"pass": 0, "fail": 0, "error": 0}
    for r in results:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    exit_code = 130 if interrupted else (0 if counts["fail"] == 0 and counts["error"] == 0 else 1)
    return {
        "campaign": campaign.name, "file": campaign.path, "description": campaign.description,
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "wall_s": round(wall_s, 3), "workers": workers,
        "scheduler": scheduler, "interrupted": interrupted, "counts": counts, "total": len(results),
        "resumed": kept, "exit_code": exit_code,
        "scenarios": [{k: r.get(k) for k in ("id", "slug", "status", "failure", "criteria", "metrics", "wall_s",
                                             "fingerprint", "worker_host")} | {"folder": f"{SCENARIO_DIR}/{r['slug']}"}
                      for r in results],
    }


def write_reports(summary: dict, out: Path) -> None:
    write_atomic(out / "report.md", markdown(summary))
    write_atomic(out / "junit.xml", junit(summary))
    write_atomic(out / "report.html", html_report(summary, out))


def _failed(r: dict) -> str:
    if r.get("failure"):
        return str(r["failure"]).splitlines()[0]
    return "; ".join(f"{c['expr']} ({c['detail']})" for c in r.get("criteria", []) if not c["passed"])


def markdown(summary: dict) -> str:
    c = summary["counts"]
    cols = table_metrics(summary)
    lines = [f"# Campaign {summary['campaign']}", "",
             f"{summary['total']} scenarios: **{c['pass']} pass, {c['fail']} fail, {c['error']} error**"
             f"{' (interrupted)' if summary['interrupted'] else ''}; {summary['wall_s']:.1f} s wall on "
             f"{summary['scheduler'] or str(summary['workers']) + ' worker(s)'}"
             f"{'; ' + str(len(summary['resumed'])) + ' kept from a previous run' if summary['resumed'] else ''}.", "",
             "| scenario | status | " + " | ".join(h for _, h, _ in cols) + " |",
             "|---|---|" + "---|" * len(cols)]
    for r in summary["scenarios"]:
        m = r.get("metrics") or {}
        lines.append(f"| [{r['id']}]({r['folder']}/) | {r['status']} | "
                     + " | ".join(fmt(m.get(k), f) for k, _, f in cols) + " |")
    bad = [r for r in summary["scenarios"] if r["status"] != "pass"]
    if bad:
        lines += ["", "## Not passed", ""]
        lines += [f"- **{r['id']}** ({r['status']}): {_failed(r)}" for r in bad]
    crit = [(r["id"], cr) for r in summary["scenarios"] for cr in r.get("criteria") or []]
    if crit:
        lines += ["", "## Criteria", "", "| scenario | criterion | result | values |", "|---|---|---|---|"]
        lines += [f"| {sid} | `{cr['expr']}` | {'pass' if cr['passed'] else 'FAIL'} | {cr['detail']} |" for sid, cr in crit]
    return "\n".join(lines) + "\n"


def junit(summary: dict) -> str:
    c = summary["counts"]
    name = quoteattr(f"abs-hil campaign {summary['campaign']}")
    out = ['<?xml version="1.0" encoding="UTF-8"?>',
           f'<testsuites name={name} tests="{summary["total"]}" failures="{c["fail"]}" errors="{c["error"]}" '
           f'time="{summary["wall_s"]:.3f}">',
           f'  <testsuite name={name} tests="{summary["total"]}" failures="{c["fail"]}" errors="{c["error"]}" '
           f'skipped="0" time="{summary["wall_s"]:.3f}">']
    for r in summary["scenarios"]:
        wall = (r.get("metrics") or {}).get("wall_time_s") or r.get("wall_s") or 0.0
        out.append(f'    <testcase classname={quoteattr("campaign." + summary["campaign"])} name={quoteattr(r["id"])} '
                   f'time="{float(wall):.3f}">')
        if r["status"] == "fail":
            msg = _failed(r)
            out.append(f'      <failure message={quoteattr(msg)} type="CriterionFailed">{escape(msg)}</failure>')
        elif r["status"] == "error":
            msg = str(r.get("failure") or "error")
            out.append(f'      <error message={quoteattr(msg.splitlines()[0] if msg else "")} type="ScenarioError">'
                       f'{escape(msg)}</error>')
        out.append(f'      <system-out>{escape("run folder: " + r["folder"])}</system-out>')
        out.append("    </testcase>")
    out += ["  </testsuite>", "</testsuites>"]
    return "\n".join(out) + "\n"


def _png_b64(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=72, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def html_report(summary: dict, out: Path) -> str:
    esc = html.escape
    c = summary["counts"]
    cols = table_metrics(summary)
    rows = []
    for r in summary["scenarios"]:
        m = r.get("metrics") or {}
        cls = {"pass": "ok", "fail": "bad", "error": "err"}.get(r["status"], "")
        rows.append(f"<tr class='{cls}'><td><a href='{esc(r['folder'])}/'>{esc(r['id'])}</a></td><td>{r['status']}</td>"
                    + "".join(f"<td>{esc(fmt(m.get(k), f))}</td>" for k, _, f in cols)
                    + f"<td>{esc(_failed(r)) if r['status'] != 'pass' else ''}</td></tr>")
    head = "".join(f"<th>{esc(h)}</th>" for _, h, _ in cols)
    plots = []
    try:
        from tools.campaign import plots as pl

        overview = pl.overview_figure(summary)
        if overview is not None:
            plots.append(f"<h2>Overview</h2><img alt='overview' src='data:image/png;base64,{_png_b64(overview)}'>")
        traces = []
        for r in summary["scenarios"][:MAX_TRACE_PLOTS]:
            fig = pl.trace_figure(out / r["folder"], title=r["id"])
            if fig is not None:
                traces.append(f"<figure><img alt='{esc(r['id'])}' src='data:image/png;base64,{_png_b64(fig)}'>"
                              f"<figcaption>{esc(r['id'])} ({r['status']})</figcaption></figure>")
        if traces:
            more = len(summary["scenarios"]) - MAX_TRACE_PLOTS
            plots.append("<h2>Traces</h2>" + "".join(traces)
                         + (f"<p>{more} more scenarios: see their folders.</p>" if more > 0 else ""))
    except ImportError:
        plots.append("<p>Plots need matplotlib: pip install 'abs-hil[campaign]'.</p>")
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><title>Campaign {esc(summary['campaign'])}</title>
<style>body{{font-family:sans-serif;margin:1.5em}}table{{border-collapse:collapse;font-size:90%}}
td,th{{border:1px solid #ccc;padding:2px 6px;text-align:right}}td:first-child,td:last-child{{text-align:left}}
tr.ok td:nth-child(2){{color:#070}}tr.bad td:nth-child(2){{color:#b00;font-weight:bold}}
tr.err td:nth-child(2){{color:#a50;font-weight:bold}}figure{{display:inline-block;margin:4px}}
figcaption{{font-size:80%}}</style></head><body>
<h1>Campaign {esc(summary['campaign'])}</h1>
<p>{summary['total']} scenarios: <b>{c['pass']} pass, {c['fail']} fail, {c['error']} error</b>
{'(interrupted)' if summary['interrupted'] else ''}; {summary['wall_s']:.1f} s wall;
{esc(summary['scheduler'] or str(summary['workers']) + ' worker(s)')}; file {esc(str(summary['file']))}.</p>
<table><tr><th>scenario</th><th>status</th>{head}<th>not passed</th></tr>
{''.join(rows)}
</table>
{''.join(plots)}
</body></html>
"""
