"""The paper's §4 experiments as a campaign; its Figs 8-11, a comparison table and the claims table from the run
folders.

    run_paper(out="runs/paper", workers=2)  -> OUT/fig8.png ... fig11.png, fig10/11-paper-calibration.png,
                                               OUT/table.md, claims.md, claims.json, campaign reports

Fig 8: EMA bench, 2 Hz sine 70-150 kg, PID vs proposed (PFTSMC + fuzzy). Fig 9: EMA bench, 2 Hz triangle
20-100 kg, PFTSMC without / with the fuzzy corrector. Both EMA figures' claims rest on the paper's own
gains, so each EMA run is made twice: with the default calibration (calibration/ema.toml, tuned for this
plant; the figures show these) and with the paper's published gains (calibration/ema-paper.toml, ids
ending in -paper-gains); Fig 8 also has the practitioner's discrete PID (pid-discrete), Fig 9 a
switching-dominated PFTSMC (ids ending in -switching). Fig 10: dry runway from 72 m/s, PID vs proposed (BLF)
ABS, panels a-f (speeds, slip, mu). Fig 11: the same on the icy runway. Both braking figures are run with
the default ABS calibration (calibration/abs.toml, both laws speed-scheduled) and with the paper's laws
(calibration/abs-paper.toml, ids ending in -paper-calibration). The claims: tools/campaign/claims.py.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

from tools.campaign import claims, spec
from tools.campaign.claims import MARGIN, PAPER
from tools.campaign.metrics import read_columns
from tools.campaign.worker import scenario_dir

EMA_DURATION_S = 3.0
QUICK = {"ema_duration": 1.2, "abs_speed": 40.0, "abs_duration": 1.0}
# the ABS's published laws (Eq 17 unscheduled, a fixed-gain PID): the Fig 10/11 runs ending in -paper-calibration
ABS_PAPER = "calibration/abs-paper.toml"
PAPER_SUFFIX = "-paper-calibration"
# Fig 9 where the switching term matters (docs/firmware.md "Fuzzy corrector"): it dominates k2 s2 while
# tracking, and the corrector may double it; default gains otherwise. Runs ending in -switching.
SWITCHING = {"ema_calibration": {"pftsmc": {"tau2": 1500.0}, "fuzzy": {"dtau1_max": 3000.0}}}


def paper_campaign_data(quick: bool = False, mil: bool = False) -> dict:
    ema_dur = QUICK["ema_duration"] if quick else EMA_DURATION_S
    abs_extra = {"speed": QUICK["abs_speed"], "duration": QUICK["abs_duration"]} if quick else {"speed": 72.0}
    sc = []
    fig8 = {"mode": "ema-bench", "signal": "sine", "freq": 2.0, "low": 70.0, "high": 150.0, "duration": ema_dur}
    fig9 = {"mode": "ema-bench", "signal": "triangle", "freq": 2.0, "low": 20.0, "high": 100.0, "duration": ema_dur}
    # The paper's figures' runs (default calibration) on the real bench, as separate processes; the further runs
    # the table and the claims need (paper gains and calibration, discrete PID, switching-dominated) in one
    # process: the same tick engine gives the same frames and traces (bus.log, plant.csv byte for byte) at a
    # third of the wall time (docs/reproduction.md "Run time")
    extra = {"mil": True}
    paper_gains = {"ema_calibration": {"base": "paper"}, **extra}
    # Eq 38's gains are the same in both calibrations: one "pid" run
    for variant, label in (("pid", "pid"), ("pid-discrete", "pid-discrete"), ("pftsmc-fuzzy", "proposed")):
        sc.append({"id": f"fig8/{label}", **fig8, "ema": variant, **(extra if variant == "pid-discrete" else {})})
    for variant, label in (("pid-discrete", "pid-discrete"), ("pftsmc-fuzzy", "proposed")):
        sc.append({"id": f"fig8/{label}-paper-gains", **fig8, "ema": variant, **paper_gains})
    for variant, label in (("pftsmc", "no-fuzzy"), ("pftsmc-fuzzy", "fuzzy")):
        sc.append({"id": f"fig9/{label}", **fig9, "ema": variant})
        sc.append({"id": f"fig9/{label}-paper-gains", **fig9, "ema": variant, **paper_gains})
        sc.append({"id": f"fig9/{label}-switching", **fig9, "ema": variant, **SWITCHING, **extra})
    braking = []
    for fig, runway in (("fig11", "icy"), ("fig10", "dry")):      # the longest runs first: 2 workers end together
        for variant, label in (("pid", "pid"), ("blf", "proposed")):
            s = {"id": f"{fig}/{label}", "mode": "run", "runway": runway, "abs": variant, "ema": "pftsmc-fuzzy",
                 "max_duration": 120.0, **abs_extra}
            if variant == "blf":
                s["criteria"] = ["max_slip_above_10ms < lambda_max"]
            braking.append(s)
            braking.append({**s, "id": f"{fig}/{label}{PAPER_SUFFIX}", "abs_calibration_file": ABS_PAPER, **extra})
    sc = braking + sc
    return {"campaign": {"name": "paper" + ("-quick" if quick else ""),
                         "description": "Paper section 4: Figs 8-11 (EMA bench and HIL braking runs)"},
            "defaults": {"mil": mil, "criteria": ["deadline_misses == 0", "frames_rejected == 0"]},
            "scenario": sc}


def run_paper(out: str | Path, workers: int | None = None, mil: bool = True, resume: bool = False,
              quick: bool = False, scheduler=None, progress: bool = True, recompute: bool = False) -> dict:
    from tools.campaign import tomlw
    from tools.campaign.runner import run_campaign

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    data = paper_campaign_data(quick=quick, mil=mil)
    for s in data["scenario"]:   # criteria lists are merged over the defaults' in this file
        s["criteria"] = data["defaults"]["criteria"] + s.get("criteria", [])
    (out / "paper_campaign.toml").write_text("# written by abs-hil paper: the campaign it ran\n" + tomlw.dumps(
        {"campaign": data["campaign"], "defaults": {"mil": mil}}) + "\n" + "".join(
        "\n[[scenario]]\n" + tomlw.dumps(s) for s in data["scenario"]))
    camp = spec.parse_campaign(data, str(out / "paper_campaign.toml"))
    summary = run_campaign(camp, out, workers=workers, resume=resume, scheduler=scheduler, progress=progress,
                           recompute=recompute)
    if summary["interrupted"]:
        return summary
    by_id = {sc.id: sc for sc in camp.scenarios}
    dirs = {sid: scenario_dir(out, sc) for sid, sc in by_id.items()}
    metrics = {r["id"]: (r.get("metrics") or {}) for r in summary["scenarios"]}
    figures = {}
    for name, fn, args in (("fig8", fig_ema, ()), ("fig9", fig_ema, ()), ("fig10", fig_abs, ()),
                           ("fig11", fig_abs, ()), ("fig10-paper-calibration", fig_abs, (PAPER_SUFFIX,)),
                           ("fig11-paper-calibration", fig_abs, (PAPER_SUFFIX,))):
        try:
            figures[name] = fn(name[:5], dirs, out / f"{name}.png", *args)
        except (OSError, ValueError, KeyError, IndexError) as exc:
            figures[name] = f"not drawn: {type(exc).__name__}: {exc}"
    (out / "table.md").write_text(table_md(metrics, summary, quick))
    summary["claims"] = claims.write(out, {sid: d.relative_to(out).as_posix() for sid, d in dirs.items()}, quick)
    summary["figures"] = figures
    return summary


# ----------------------------------------------------------------------------- figures
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _ema_trace(run_dir: Path) -> dict:
    p = read_columns(run_dir / "plant.csv", ["t", "p_brake"])
    s = read_columns(run_dir / "signals.csv", ["PRESSURE_CMD.PressureCmd"])
    n = min(len(p["t"]), len(s["PRESSURE_CMD.PressureCmd"]))
    ref = s["PRESSURE_CMD.PressureCmd"][:n]
    act = p["p_brake"][:n]
    return {"t": p["t"][:n], "ref": ref, "act": act,
            "err": [a - r if math.isfinite(r) else math.nan for a, r in zip(act, ref)]}


def fig_ema(name: str, dirs: dict, path: Path) -> str:
    plt = _plt()
    if name == "fig8":
        pair = (("fig8/pid", "PID control"), ("fig8/proposed", "proposed method"))
        title = "Fig 8: EMA, 2 Hz sine 70–150 kg"
    else:
        pair = (("fig9/no-fuzzy", "without the fuzzy corrector"), ("fig9/fuzzy", "with the fuzzy corrector"))
        title = "Fig 9: EMA (PFTSMC), 2 Hz triangle 20–100 kg"
    fig, axes = plt.subplots(2, 2, figsize=(10, 6.5), sharex=True)
    letters = "abcd"
    for col, (sid, label) in enumerate(pair):
        tr = _ema_trace(dirs[sid])
        ax = axes[0][col]
        ax.plot(tr["t"], tr["ref"], "k--", lw=1.0, label="reference pressure")
        ax.plot(tr["t"], tr["act"], "r", lw=1.0, label="actual pressure")
        ax.set_ylabel("braking pressure (kg)")
        ax.set_title(f"({letters[col]}) pressure, {label}", fontsize=10)
        ax.legend(fontsize=8, loc="upper right")
        ax = axes[1][col]
        ax.plot(tr["t"], tr["err"], "b", lw=0.8)
        ax.set_ylabel("pressure error (kg)")
        ax.set_xlabel("time (s)")
        ax.set_title(f"({letters[col + 2]}) error, {label}", fontsize=10)
    # error axes scaled to the steady part (after the first second); the start transient runs off scale
    lim = 0.0
    for ax in axes[1]:
        for line in ax.get_lines():
            lim = max([lim] + [abs(v) for t, v in zip(line.get_xdata(), line.get_ydata())
                               if t >= min(1.0, 0.3 * line.get_xdata()[-1]) and math.isfinite(v)])
    lim = 1.3 * lim or 1.0
    for ax in axes.flat:
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_ylim(-lim, lim)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def fig_abs(name: str, dirs: dict, path: Path, suffix: str = "") -> str:
    """Fig 10 or 11 of the runs f"{name}/pid{suffix}", f"{name}/proposed{suffix}"."""
    plt = _plt()
    runway = "dry" if name == "fig10" else "icy"
    pair = ((f"{name}/pid{suffix}", "PID control"), (f"{name}/proposed{suffix}", "proposed method"))
    fig, axes = plt.subplots(3, 2, figsize=(10, 9.5), sharex="col")
    letters = "abcdef"
    consts = {}
    for col, (sid, label) in enumerate(pair):
        run_dir = dirs[sid]
        cfg = json.loads((run_dir / "run_config.json").read_text())
        from tools.campaign.metrics import run_constants
        from tools.scenario import RunConfig

        consts = run_constants(RunConfig(**cfg))
        p = read_columns(run_dir / "plant.csv", ["t", "v_x", "omega", "slip", "mu"])
        from plant_sim import load_config

        r = load_config(path=cfg.get("plant_config"), runway=cfg["runway"]).r
        t = p["t"]
        ax = axes[0][col]
        ax.plot(t, p["v_x"], "k", lw=1.0, label="aircraft velocity")
        ax.plot(t, [w * r for w in p["omega"]], "r", lw=0.7, label="wheel velocity (ω·r)")
        ax.set_ylabel("velocity (m/s)")
        ax.set_title(f"({letters[col]}) velocities, {label}", fontsize=10)
        ax.legend(fontsize=8)
        ax = axes[1][col]
        ax.plot(t, p["slip"], "b", lw=0.7, label="slip ratio")
        if consts.get("lambda_star") is not None:
            ax.axhline(consts["lambda_star"], color="g", ls="--", lw=0.9, label=f"λ* = {consts['lambda_star']:g}")
        if consts.get("lambda_max") is not None:
            ax.axhline(consts["lambda_max"], color="r", ls=":", lw=0.9, label=f"λmax = {consts['lambda_max']:g}")
        ax.set_ylim(-0.02, max(0.3, 3 * (consts.get("lambda_max") or 0.1)) if runway == "dry" else 0.25)
        ax.set_ylabel("slip ratio")
        ax.set_title(f"({letters[col + 2]}) slip ratio, {label}", fontsize=10)
        ax.legend(fontsize=8, loc="upper right")
        ax = axes[2][col]
        ax.plot(t, p["mu"], "m", lw=0.7, label="adhesion μ")
        ax.axhline(consts["mu_star"], color="g", ls="--", lw=0.9, label=f"μ* = {consts['mu_star']:.4g}")
        ax.set_ylim(min(-0.02, min(v for v in p["mu"] if math.isfinite(v)) * 1.1), consts["mu_star"] * 1.3)
        ax.set_ylabel("adhesive coefficient")
        ax.set_xlabel("time (s)")
        ax.set_title(f"({letters[col + 4]}) adhesive coefficient, {label}", fontsize=10)
        ax.legend(fontsize=8, loc="lower right")
    for ax in axes.flat:
        ax.grid(alpha=0.3)
    fig.suptitle(f"Fig {name[3:]}: ABS on the {runway} runway from {cfg['speed']:g} m/s, "
                 + ("the paper's calibration (Eq 17 unscheduled, fixed-gain PID)" if suffix else
                    "default calibration (speed-scheduled laws)"))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


# ----------------------------------------------------------------------------- table
def _f(v, spec: str = "{:.4g}") -> str:
    return "–" if v is None else spec.format(v)


def _cmp(a, b) -> str:
    """Is b (the candidate) lower than a (the baseline)? The claims' rule (tools/campaign/claims.py MARGIN)."""
    if a is None or b is None:
        return "n/a"
    if b < (1.0 - MARGIN) * a:
        return "yes"
    if a < (1.0 - MARGIN) * b:
        return "**no**"
    return f"no difference (within {MARGIN:.0%})"


def table_md(m: dict, summary: dict, quick: bool) -> str:
    g = lambda sid, k: (m.get(sid) or {}).get(k)  # noqa: E731
    rows = ["# Paper §4 reproduction: metrics beside the paper's statements", "",
            f"Campaign `{summary['campaign']}`, {summary['total']} runs, {summary['wall_s']:.0f} s wall on "
            f"{summary['scheduler'] or str(summary['workers']) + ' worker(s)'}"
            + (f" ({len(summary['resumed'])} runs kept from a previous run: that time excludes them)." if summary["resumed"] else ".")
            + (" **Quick mode: short runs, not the paper's conditions.**" if quick else ""), "",
            "The paper gives no numeric results for Figs 8–11, only the test conditions and qualitative claims;"
            f" the 'reproduced?' columns compare two runs on one metric (lower by more than {MARGIN:.0%});"
            " each claim's verdict, with the runs behind it: claims.md (definitions: docs/campaigns.md).", ""]
    ema_rows = (("pressure_rms_error_kg", "pressure RMS error, kg"), ("pressure_max_error_kg", "pressure max error, kg"),
                ("phase_lag_ms", "phase lag, ms"), ("chattering_p_kg", "chattering index (pressure), kg"),
                ("chattering_i_a", "chattering index (current command), A"),
                ("chattering_i_excl_corners_a", "the same away from the reference's corners, A"),
                ("rms_current_a", "RMS motor current, A"), ("copper_loss_j", "copper loss, J"))
    cols8 = (("fig8/pid", "PID, Eq 38 gains"), ("fig8/pid-discrete", "discrete PID, tuned"),
             ("fig8/proposed", "proposed, tuned"), ("fig8/pid-discrete-paper-gains", "discrete PID, Eq 38 gains"),
             ("fig8/proposed-paper-gains", "proposed, paper gains"))
    rows += ["## Fig 8: EMA, 2 Hz sine 70–150 kg, PID vs proposed", "",
             "Tuned: calibration/ema.toml; paper gains: calibration/ema-paper.toml (the PID of Eq 38 has the "
             "paper's gains in both). Definitions: tools/metrics.py, docs/firmware.md.", "",
             "| metric | " + " | ".join(c for _, c in cols8) + " |", "|---" * (len(cols8) + 1) + "|"]
    for k, label in ema_rows:
        rows.append(f"| {label} | " + " | ".join(_f(g(sid, k)) for sid, _ in cols8) + " |")
    rows += ["", "| paper says | comparison | reproduced? |", "|---|---|---|"]
    for k, claim in (("pressure_rms_error_kg", "proposed: better tracking accuracy"),
                     ("pressure_max_error_kg", "proposed: smaller tracking error"),
                     ("phase_lag_ms", "proposed: smaller phase delay")):
        for pid, pro, what in (("fig8/pid", "fig8/proposed-paper-gains", "paper gains: proposed vs PID"),
                               ("fig8/pid", "fig8/proposed", "tuned proposed vs PID (Eq 38)"),
                               ("fig8/pid-discrete", "fig8/proposed", "tuned: proposed vs discrete PID")):
            a, b = g(pid, k), g(pro, k)
            if k == "phase_lag_ms" and a is not None and b is not None:
                a, b = abs(a), abs(b)
            rows.append(f"| {claim} ({k}) | {what} | {_cmp(a, b)} |")
    cols9 = (("fig9/no-fuzzy", "without fuzzy, tuned"), ("fig9/fuzzy", "with fuzzy, tuned"),
             ("fig9/no-fuzzy-paper-gains", "without fuzzy, paper gains"), ("fig9/fuzzy-paper-gains", "with fuzzy, paper gains"),
             ("fig9/no-fuzzy-switching", "without fuzzy, τ2 1500"), ("fig9/fuzzy-switching", "with fuzzy, τ2 1500"))
    rows += ["", "## Fig 9: EMA (PFTSMC), 2 Hz triangle 20–100 kg, without vs with fuzzy corrector", "",
             "| metric | " + " | ".join(c for _, c in cols9) + " |", "|---" * (len(cols9) + 1) + "|"]
    for k, label in ema_rows:
        rows.append(f"| {label} | " + " | ".join(_f(g(sid, k)) for sid, _ in cols9) + " |")
    rows += ["", "| paper says | comparison | reproduced? |", "|---|---|---|"]
    for k, claim in (("chattering_p_kg", "fuzzy reduces chattering"), ("chattering_i_a", "fuzzy reduces chattering"),
                     ("chattering_i_excl_corners_a", "fuzzy reduces chattering"),
                     ("pressure_rms_error_kg", "fuzzy reduces tracking error"),
                     ("pressure_max_error_kg", "fuzzy reduces tracking error")):
        for suffix, what in (("-paper-gains", "paper gains"), ("", "tuned"), ("-switching", "switching-dominated")):
            a, b = g(f"fig9/no-fuzzy{suffix}", k), g(f"fig9/fuzzy{suffix}", k)
            rows.append(f"| {claim} ({k}) | {what} | {_cmp(a, b)} |")
    for fig, runway in (("fig10", "dry"), ("fig11", "icy")):
        pv = PAPER[runway]
        cols = ((f"{fig}/pid", "PID"), (f"{fig}/proposed", "proposed (BLF)"),
                (f"{fig}/pid{PAPER_SUFFIX}", "PID, paper cal."), (f"{fig}/proposed{PAPER_SUFFIX}", "BLF, paper cal."))
        rows += ["", f"## Fig {fig[3:]}: {runway} runway from 72 m/s, PID vs proposed ABS", "",
                 "Default: calibration/abs.toml (both laws speed-scheduled); paper cal.: calibration/abs-paper.toml "
                 "(Eq 17 unscheduled, fixed-gain PID). EMA pftsmc-fuzzy, default gains, in every run. Verdicts: "
                 "claims.md.", "",
                 "| metric | " + " | ".join(c for _, c in cols) + " | paper says |", "|---" * (len(cols) + 2) + "|"]
        for k, label in (("lambda_star", "λ* (calibration)"), ("lambda_max", "λmax (calibration)"),
                         ("mu_star", "μ* (runway model)")):
            vals = [g(sid, k) for sid, _ in cols]
            same = all(v is not None and abs(v - pv[k]) < 5e-4 for v in vals)
            rows.append(f"| {label} | " + " | ".join(_f(v) for v in vals)
                        + f" | {pv[k]}: {'yes' if same else '**no**'} |")
        for k, label, claim in (
                ("max_slip_above_10ms", "max slip (v > 10 m/s)", "proposed: λ < λmax"),
                ("max_slip_active", f"max slip (v > ABS cut-out {_f(g(cols[1][0], 'v_cutout'))} m/s)",
                 "proposed: λ < λmax" + ("; PID cannot restrict the slip" if runway == "icy" else "")),
                ("time_above_lambda_max_s", "time above λmax (v > 10 m/s), s", "proposed constrains the slip"),
                ("time_above_lambda_max_active_s", "time above λmax (v > cut-out), s", "proposed constrains the slip"),
                ("slip_rms_error", "slip RMS error to λ*", "proposed: stable, smooth slip"),
                ("mu_utilisation", "μ utilisation (mean μ/μ*)", "proposed: better adhesion"),
                ("stop_distance_m", "stopping distance, m", "–"),
                ("ideal_stop_distance_m", "ideal stop (μ = μ*), m", "–"),
                ("distance_vs_ideal", "distance vs ideal", "maximum adhesion achieved"),
                ("stop_time_s", "stopping time, s", "–"),
                ("ideal_stop_time_s", "ideal stop time, s", "–"),
                ("time_vs_ideal", "time vs ideal (whole stop)", "maximum adhesion achieved"),
                ("time_vs_ideal_active", "time vs ideal down to the ABS cut-out", "maximum adhesion achieved"),
                ("pressure_rms_error_kg", "pressure tracking RMS, kg", "–"),
                ("deadline_misses", "deadline misses", "–"),
                ("bus_load_brake", "brake bus load", "–")):
            rows.append(f"| {label} | " + " | ".join(_f(g(sid, k)) for sid, _ in cols) + f" | {claim} |")
    rows += ["", "Discussion of the differences: docs/reproduction.md.", ""]
    return "\n".join(rows)
