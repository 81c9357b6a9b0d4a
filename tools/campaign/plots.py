"""Plots of campaign runs, from the run folders (matplotlib, Agg backend)."""
from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from tools.campaign.metrics import read_columns  # noqa: E402


def _mode(run_dir: Path) -> str:
    try:
        return json.loads((run_dir / "run_config.json").read_text()).get("mode", "run")
    except (OSError, ValueError):
        return "run"


def trace_figure(run_dir: Path, title: str = ""):
    """A small figure of one run: speeds and slip (braking run) or pressure tracking (EMA bench)."""
    run_dir = Path(run_dir)
    if not (run_dir / "plant.csv").exists():
        return None
    p = read_columns(run_dir / "plant.csv", ["t", "v_x", "omega", "slip", "p_brake"])
    step = max(1, len(p["t"]) // 2000)
    t = p["t"][::step]
    fig, axes = plt.subplots(1, 2, figsize=(7.5, 2.4))
    if _mode(run_dir) == "ema-bench":
        s = read_columns(run_dir / "signals.csv", ["PRESSURE_CMD.PressureCmd"]) if (run_dir / "signals.csv").exists() else None
        axes[0].plot(t, p["p_brake"][::step], label="actual")
        if s:
            axes[0].plot(t, s["PRESSURE_CMD.PressureCmd"][::step][:len(t)], "--", label="reference")
        axes[0].set_ylabel("pressure, kg")
        axes[0].legend(fontsize=7)
        if s:
            n = min(len(p["p_brake"]), len(s["PRESSURE_CMD.PressureCmd"]))
            err = [a - b for a, b in zip(p["p_brake"][:n], s["PRESSURE_CMD.PressureCmd"][:n])]
            axes[1].plot(p["t"][:n:step], err[::step])
        axes[1].set_ylabel("error, kg")
    else:
        r = 0.18
        axes[0].plot(t, p["v_x"][::step], label="aircraft")
        axes[0].plot(t, [w * r for w in p["omega"][::step]], label="wheel ω·r", lw=0.8)
        axes[0].set_ylabel("speed, m/s")
        axes[0].legend(fontsize=7)
        axes[1].plot(t, p["slip"][::step], lw=0.8)
        axes[1].set_ylabel("slip")
        axes[1].set_ylim(-0.05, 1.0)
    for ax in axes:
        ax.set_xlabel("t, s")
        ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    return fig


def overview_figure(summary: dict):
    """Bars of the key metrics per scenario (max slip against lambda_max; stop distance; pressure RMS)."""
    sc = [s for s in summary["scenarios"] if s.get("metrics")]
    if not sc:
        return None
    ids = [s["id"] for s in sc]
    panels = []
    for key, label in (("max_slip_above_10ms", "max slip above 10 m/s"), ("stop_distance_m", "stop distance, m"),
                       ("pressure_rms_error_kg", "pressure RMS error, kg")):
        vals = [s["metrics"].get(key) for s in sc]
        if any(v is not None for v in vals):
            panels.append((key, label, [v if v is not None else 0.0 for v in vals]))
    if not panels:
        return None
    fig, axes = plt.subplots(1, len(panels), figsize=(3.4 * len(panels), 0.6 + 0.22 * len(ids)), squeeze=False)
    colours = ["tab:green" if s["status"] == "pass" else "tab:red" if s["status"] == "fail" else "tab:orange" for s in sc]
    for ax, (key, label, vals) in zip(axes[0], panels):
        y = range(len(ids))
        ax.barh(list(y), vals, color=colours)
        if key == "max_slip_above_10ms":
            lm = [s["metrics"].get("lambda_max") for s in sc]
            ax.scatter([v if v is not None else float("nan") for v in lm], list(y), marker="|", color="k",
                       s=80, label="λmax")
            ax.legend(fontsize=7)
        ax.set_yticks(list(y))
        ax.set_yticklabels(ids if ax is axes[0][0] else [""] * len(ids), fontsize=7)
        ax.invert_yaxis()
        ax.set_xlabel(label, fontsize=8)
        ax.grid(alpha=0.3, axis="x")
    fig.tight_layout()
    return fig


def sensitivity_figures(summary: dict, stop_ratio, slip_ratio):
    """One figure per dispersed parameter (the scenarios' `design` records): the parameter against the stop over the
    ideal (left) and the peak slip over lambda_max (right), every scenario a dot, failed ones red. Yields (name,
    figure) one at a time (the caller saves and closes each before the next is drawn)."""
    sc = [s for s in summary["scenarios"] if s.get("design")]
    names = list(dict.fromkeys(k for s in sc for k in s["design"]))
    ys = [(stop_ratio(s.get("metrics") or {}), slip_ratio(s.get("metrics") or {})) for s in sc]
    colours = ["tab:green" if s["status"] == "pass" else "tab:red" if s["status"] == "fail" else "tab:orange" for s in sc]
    for name in names:
        xs = [s["design"].get(name) for s in sc]
        categories = sorted({x for x in xs if isinstance(x, str)})
        if categories:
            pos = {c: i for i, c in enumerate(categories)}
            xs = [None if x is None else pos[x] + 0.3 * (((i * 7919) % 101) / 101 - 0.5) if isinstance(x, str) else None
                  for i, x in enumerate(xs)]
        fig, axes = plt.subplots(1, 2, figsize=(7.5, 2.4))
        for ax, k, label, limit in ((axes[0], 0, "stop / ideal", 1.03), (axes[1], 1, "peak slip / λmax", 1.0)):
            pts = [(x, y[k], c) for x, y, c in zip(xs, ys, colours) if x is not None and y[k] is not None]
            if pts:
                ax.scatter([p[0] for p in pts], [p[1] for p in pts], c=[p[2] for p in pts], s=6)
            ax.axhline(limit, ls="--", color="k", lw=0.8)
            ax.set_ylabel(label, fontsize=8)
            ax.set_xlabel(name, fontsize=8)
            if categories:
                ax.set_xticks(range(len(categories)))
                ax.set_xticklabels(categories, fontsize=7)
            ax.grid(alpha=0.3)
        fig.subplots_adjust(left=0.09, right=0.99, bottom=0.2, top=0.96, wspace=0.28)   # fixed: no layout pass
        yield name.replace("plant.", "").replace(".", "-"), fig
