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
# added when some scenario ran in real time (tools/hoststall.py)
REALTIME_TABLE_METRICS = [
    ("host_stalls", "host stalls", "{}"), ("failsafe_s", "failsafe s", "{:.3f}"),
    ("failsafe_after_host_stall_s", "of it after a host stall s", "{:.3f}"),
]
# added when some scenario's ECUs wrote a fault memory (tools/campaign/metrics.py DIAG_METRICS)
DIAG_TABLE_METRICS = [("dtcs_abs", "ABS DTCs", "{}"), ("dtcs_ema", "EMA DTCs", "{}")]
MAX_TRACE_PLOTS = 24
OVERVIEW_MAX = 60           # scenarios an overview bar chart still shows legibly (larger campaigns: sensitivity plots)
WORST_RUNS = 12             # runs the report lists (and plots) as the worst: the smallest margin to a criterion
PLOTS_DIR = "plots"


def table_metrics(summary: dict) -> list[tuple[str, str, str]]:
    """The report table's columns: TABLE_METRICS, plus FAULT_TABLE_METRICS when some scenario had faults,
    REALTIME_TABLE_METRICS when some ran in real time and DIAG_TABLE_METRICS when some ECU wrote a fault memory."""
    def some(name: str) -> bool:
        return any((r.get("metrics") or {}).get(name) is not None for r in summary["scenarios"])

    return TABLE_METRICS + (FAULT_TABLE_METRICS if some("frames_lost") else []) + \
        (REALTIME_TABLE_METRICS if some("host_stalls") else []) + (DIAG_TABLE_METRICS if some("dtcs_stored") else [])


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
    ran = sum(1 for r in results if r["id"] not in kept and r.get("complete", True))   # run now, to the end
    return {
        "campaign": campaign.name, "file": campaign.path, "description": campaign.description,
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "wall_s": round(wall_s, 3), "workers": workers,
        "scheduler": scheduler, "interrupted": interrupted, "counts": counts, "total": len(results),
        "resumed": kept, "exit_code": exit_code, "scenarios_run": ran,
        "scenarios_per_min": round(60.0 * ran / wall_s, 2) if wall_s > 0 and ran else None,
        "scenarios": [{k: r.get(k) for k in ("id", "slug", "status", "failure", "criteria", "metrics", "wall_s",
                                             "fingerprint", "worker_host")}
                      | {"folder": f"{SCENARIO_DIR}/{r['slug']}", "design": (r.get("scenario") or {}).get("design") or {}}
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


def run_margin(r: dict) -> float | None:
    """A scenario's smallest relative margin over its criteria (negative: failed); None if none has one."""
    rel = [c.get("relative_margin") for c in r.get("criteria") or [] if c.get("relative_margin") is not None]
    if r["status"] == "error":
        return -math.inf
    return min(rel) if rel else None


def worst_runs(summary: dict, n: int = WORST_RUNS) -> list[dict]:
    """The n scenarios closest to (or past) a criterion's limit: errors first, then by their smallest relative margin."""
    ranked = [(run_margin(r), r) for r in summary["scenarios"]]
    ranked = [(m, r) for m, r in ranked if m is not None or r["status"] != "pass"]
    ranked.sort(key=lambda p: -math.inf if p[0] is None else p[0])
    return [r for _, r in ranked[:n]]


def worst_margins(summary: dict) -> list[dict]:
    """Per criterion (by its text): the scenario with the smallest margin, its margin and detail."""
    worst: dict[str, dict] = {}
    for r in summary["scenarios"]:
        for c in r.get("criteria") or []:
            m = c.get("margin")
            if m is None:
                m = -math.inf if not c["passed"] else None
            if m is None:
                continue
            w = worst.get(c["expr"])
            if w is None or m < w["margin"]:
                worst[c["expr"]] = {"expr": c["expr"], "margin": m, "relative_margin": c.get("relative_margin"),
                                    "id": r["id"], "folder": r["folder"], "detail": c["detail"], "passed": c["passed"]}
    return list(worst.values())


def margin_lines(summary: dict) -> list[str]:
    """The worst margins, one line per criterion (the campaign command prints them)."""
    out = []
    for w in worst_margins(summary):
        rel = f" ({w['relative_margin']:.1%} of the limit)" if w["relative_margin"] not in (None, -math.inf) else ""
        m = "no value" if w["margin"] == -math.inf else f"{w['margin']:.4g}"
        out.append(f"{w['expr']}: worst margin {m}{rel} in {w['id']} ({w['detail']})")
    return out


def pass_rate(summary: dict) -> str:
    c = summary["counts"]
    return f"{c['pass']}/{summary['total']} ({c['pass'] / summary['total']:.1%})" if summary["total"] else "0/0"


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


def _png_file(fig, out: Path, name: str, tight: bool = True) -> str:
    """Save a figure as OUT/plots/NAME.png; returns its path relative to OUT (for report.html). `tight=False`: a
    figure laid out by its maker (the sensitivity plots: a bounding-box pass per figure costs more than the draw)."""
    import matplotlib.pyplot as plt

    (out / PLOTS_DIR).mkdir(exist_ok=True)
    rel = f"{PLOTS_DIR}/{name}.png"
    fig.savefig(out / rel, format="png", dpi=72, bbox_inches="tight" if tight else None)
    plt.close(fig)
    return rel


def _design_cell(design: dict) -> str:
    return ", ".join(f"{k.replace('plant.', '')}={fmt(v, '{:.4g}')}" for k, v in design.items() if v is not None)


def _qualification(summary: dict, out: Path) -> str:
    """The sections a qualification engineer reads first: pass rate, the worst margin per criterion, the worst runs
    with their parameters and links, sensitivity plots of every dispersed parameter (PNG files in OUT/plots/)."""
    esc = html.escape
    c = summary["counts"]
    parts = [f"<h2>Pass rate</h2><p><b>{pass_rate(summary)}</b> scenarios pass every criterion "
             f"({c['fail']} fail, {c['error']} error).</p>"]
    rows = []
    for w in worst_margins(summary):
        rel = fmt(w["relative_margin"], "{:.1%}") if w["relative_margin"] != -math.inf else "–"
        rows.append(f"<tr class='{'ok' if w['passed'] else 'bad'}'><td><code>{esc(w['expr'])}</code></td>"
                    f"<td>{esc(fmt(w['margin']))}</td><td>{esc(rel)}</td>"
                    f"<td><a href='{esc(w['folder'])}/'>{esc(w['id'])}</a></td><td>{esc(w['detail'])}</td></tr>")
    if rows:
        parts.append("<h2>Worst margin per criterion</h2><table><tr><th>criterion</th><th>margin</th>"
                     "<th>of the limit</th><th>scenario</th><th>values</th></tr>" + "".join(rows) + "</table>")
    worst = worst_runs(summary)
    if worst:
        rows = []
        for r in worst:
            m = r.get("metrics") or {}
            rows.append(f"<tr class='{ {'pass': 'ok', 'fail': 'bad'}.get(r['status'], 'err')}'>"
                        f"<td><a href='{esc(r['folder'])}/'>{esc(r['id'])}</a></td><td>{r['status']}</td>"
                        f"<td>{esc(fmt(run_margin(r), '{:.1%}'))}</td>"
                        f"<td>{esc(fmt(_stop_ratio(m), '{:.4f}'))}</td><td>{esc(fmt(_slip_ratio(m), '{:.3f}'))}</td>"
                        f"<td style='text-align:left'>{esc(_design_cell(r.get('design') or {}))}</td>"
                        f"<td>{esc(_failed(r)) if r['status'] != 'pass' else ''}</td></tr>")
        parts.append(f"<h2>The {len(worst)} worst runs</h2><p>Smallest margin to any criterion first (the margin "
                     "relative to the criterion's limit).</p><table><tr><th>scenario</th><th>status</th>"
                     "<th>margin</th><th>stop / ideal</th><th>peak slip / λmax</th><th>parameters</th>"
                     "<th>not passed</th></tr>" + "".join(rows) + "</table>")
    try:
        from tools.campaign import plots as pl

        figs = pl.sensitivity_figures(summary, _stop_ratio, _slip_ratio)
        if any(r.get("design") for r in summary["scenarios"]):
            parts.append("<h2>Sensitivity</h2><p>Every dispersed parameter against the stop distance over the ideal "
                         "(limit 1.03 dashed) and the peak slip over the surface's λmax (above the cut-out, after a "
                         "jump's recovery; limit 1). Red: a failed scenario.</p>")
            for name, fig in figs:
                rel = _png_file(fig, out, f"sensitivity-{name}", tight=False)
                parts.append(f"<figure><img alt='{esc(name)}' src='{esc(rel)}'><figcaption>{esc(name)}</figcaption>"
                             "</figure>")
        traces = []
        for r in worst:
            fig = pl.trace_figure(out / r["folder"], title=r["id"])
            if fig is not None:
                rel = _png_file(fig, out, f"trace-{r['slug']}")
                traces.append(f"<figure><img alt='{esc(r['id'])}' src='{esc(rel)}'>"
                              f"<figcaption>{esc(r['id'])} ({r['status']})</figcaption></figure>")
        if traces:
            parts.append("<h2>Traces of the worst runs</h2>" + "".join(traces))
    except ImportError:
        parts.append("<p>Plots need matplotlib: pip install 'abs-hil[campaign]'.</p>")
    return "".join(parts)


def _stop_ratio(m: dict):
    d = m.get("distance_vs_ideal")
    return None if d is None else 1.0 + d


def _slip_ratio(m: dict):
    """Peak slip over the bound of the surface under the aircraft (settled after a jump's recovery); the worst segment."""
    segs = m.get("segments") or [{"max_slip_settled_active": m.get("max_slip_settled_active"),
                                  "lambda_max": m.get("lambda_max")}]
    vals = [s["max_slip_settled_active"] / s["lambda_max"] for s in segs
            if s.get("max_slip_settled_active") is not None and s.get("lambda_max")]
    return max(vals) if vals else None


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
    qualification = _qualification(summary, out) if any(r.get("design") for r in summary["scenarios"]) \
        or summary["total"] > OVERVIEW_MAX else ""
    plots = []
    try:
        from tools.campaign import plots as pl

        overview = pl.overview_figure(summary) if summary["total"] <= OVERVIEW_MAX else None
        if overview is not None:
            plots.append(f"<h2>Overview</h2><img alt='overview' src='data:image/png;base64,{_png_b64(overview)}'>")
        traces = []
        for r in ([] if qualification else summary["scenarios"][:MAX_TRACE_PLOTS]):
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
    speed = summary.get("scenarios_per_min")
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><title>Campaign {esc(summary['campaign'])}</title>
<style>body{{font-family:sans-serif;margin:1.5em}}table{{border-collapse:collapse;font-size:90%}}
td,th{{border:1px solid #ccc;padding:2px 6px;text-align:right}}td:first-child,td:last-child{{text-align:left}}
tr.ok td:nth-child(2){{color:#070}}tr.bad td:nth-child(2){{color:#b00;font-weight:bold}}
tr.err td:nth-child(2){{color:#a50;font-weight:bold}}figure{{display:inline-block;margin:4px}}
figcaption{{font-size:80%}}</style></head><body>
<h1>Campaign {esc(summary['campaign'])}</h1>
<p>{esc(summary.get('description') or '')}</p>
<p>{summary['total']} scenarios: <b>{c['pass']} pass, {c['fail']} fail, {c['error']} error</b>
{'(interrupted)' if summary['interrupted'] else ''}; {summary['wall_s']:.1f} s wall{f', {speed:.1f} scenarios/min' if speed else ''};
{esc(summary['scheduler'] or str(summary['workers']) + ' worker(s)')}; file {esc(str(summary['file']))}.</p>
{qualification}
<h2>Every scenario</h2>
<table><tr><th>scenario</th><th>status</th>{head}<th>not passed</th></tr>
{''.join(rows)}
</table>
{''.join(plots)}
</body></html>
"""
