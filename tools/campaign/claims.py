"""The paper's claims, each checked on the runs of `abs-hil paper` that back it: claims.json and claims.md.

    write(out_dir, run_dirs)                 -> out_dir/claims.json, claims.md (from each run's summary.json)
    evaluate(metrics, status, run_dirs)      -> the claims.json rows       (metrics: scenario id -> campaign metrics)

A claim is checked in one or more *cases*: the same statement on the runs of one calibration, e.g. the
paper's published laws or gains (the reproduction) and the default calibration (tuned for this plant and
loop rate). Each case is a list of checks on named runs' metrics (`Bound`, `Lower`); it holds
when every check does. Where every case agrees the claim is one row, "holds" or "does not hold"; where
they differ, one row per case: "holds with <its condition>" or "does not hold".

A case whose run has no value for a metric (the run errored, or a quick run that does not stop) does not
hold: the claim is not backed there, and its evidence says why. Nothing here knows a result in advance:
the only constants are the paper's own numbers (PAPER, with where the paper gives them) and the bench's
tolerances (MARGIN, STOP_TOLERANCE).
"""
from __future__ import annotations

import json
from dataclasses import dataclass

# the paper's stated numbers, the only numeric values it gives for the experiments: §4.2 (dry: "λ* = 0.161, when
# ... μ ... reaches the maximum value of 0.746, ... λmax = 0.2") and §4.3 (icy: 0.054, 0.2068, 0.07)
PAPER = {
    "dry": {"lambda_star": 0.161, "mu_star": 0.746, "lambda_max": 0.2},
    "icy": {"lambda_star": 0.054, "mu_star": 0.2068, "lambda_max": 0.07},
}
# "A better than B" needs A lower by more than this fraction of B: MIL and separate-process runs agree to
# about 1 % (docs/reproduction.md), so a smaller difference is no finding
MARGIN = 0.01
# "near the ideal stop": the bench's bound for a stop (tests/test_abs_calibrations.py: <= 1.02 x ideal)
STOP_TOLERANCE = 0.02
VERDICTS = ("holds", "does not hold")        # or "holds with <condition>"


def is_verdict(text: str) -> bool:
    return text in VERDICTS or (text.startswith("holds with ") and len(text) > len("holds with "))


# ----------------------------------------------------------------------------- checks on run metrics
def _fmt(v) -> str:
    return "none" if v is None else f"{v:.4g}"


@dataclass(frozen=True)
class Bound:
    """run's metric below `bound` (a number the paper gives, or a tolerance), or at least it with at_least=True."""
    run: str
    metric: str
    bound: float
    at_least: bool = False

    def evaluate(self, m: dict) -> tuple[bool | None, str]:
        v = (m.get(self.run) or {}).get(self.metric)
        if v is None:
            return None, f"{self.run}: no {self.metric}"
        below = v < self.bound
        ok = not below if self.at_least else below
        return ok, f"{self.metric} {_fmt(v)} {'<' if below else '>='} {self.bound:g}"


@dataclass(frozen=True)
class Lower:
    """run's metric lower than other's by more than MARGIN of other's (magnitudes with absolute=True)."""
    run: str
    other: str
    metric: str
    absolute: bool = False

    def evaluate(self, m: dict) -> tuple[bool | None, str]:
        a, b = (m.get(self.run) or {}).get(self.metric), (m.get(self.other) or {}).get(self.metric)
        if a is None or b is None:
            return None, f"{self.run if a is None else self.other}: no {self.metric}"
        if self.absolute:
            a, b = abs(a), abs(b)
        ok = a < (1.0 - MARGIN) * b
        change = f"{(a / b - 1.0) * 100:+.0f} %" if b else "n/a"
        name = f"|{self.metric}|" if self.absolute else self.metric
        return ok, f"{name} {_fmt(a)} vs {_fmt(b)} ({change})"


@dataclass(frozen=True)
class Case:
    label: str              # "paper calibration"
    condition: str          # what "holds with ..." names, e.g. "the default calibration (k2 = 200)"
    checks: tuple
    show: tuple = ()        # (run, metric) shown beside the checked values, as context

    def runs(self) -> list[str]:
        out = []
        for c in self.checks:
            out += [c.run] + ([c.other] if isinstance(c, Lower) else [])
        return list(dict.fromkeys(out + [r for r, _ in self.show]))


@dataclass(frozen=True)
class Claim:
    id: str
    claim: str              # the paper's sentence, short, with where it says it
    metric: str             # what the verdict is computed from (and over which speed range)
    paper: float | None     # the paper's number the claim is checked against, None where it gives none
    paper_note: str         # where in the paper, and what it gives
    cases: tuple


def verdict(outcomes: list[tuple[Case, bool | None]]) -> str:
    """The claim's verdict over its cases (a case without a value does not hold: it is not backed)."""
    held = [case for case, ok in outcomes if ok]
    if len(held) == len(outcomes):
        return "holds"
    if not held:
        return "does not hold"
    return "holds with " + " and ".join(case.condition for case in held)


# ----------------------------------------------------------------------------- the claims
def _abs(fig: str, law: str) -> tuple[str, str]:
    """(paper calibration, default calibration) run ids of a braking figure's law."""
    return f"{fig}/{law}-paper-calibration", f"{fig}/{law}"


ABS_RANGE = "above the ABS's 4 m/s cut-out (max_slip_active), i.e. the ABS's whole range"
PAPER_BLF = "the paper's calibration (Eq 17, barrier unscheduled)"
DEFAULT_BLF = "the default calibration (barrier speed-scheduled, loop gain <= 32 1/s)"


def _blf_limit(fig: str, runway: str) -> Claim:
    pv = PAPER[runway]
    lam = pv["lambda_max"]
    paper_run, default_run = _abs(fig, "proposed")
    return Claim(
        id=f"blf-slip-below-lambda-max-{runway}",
        claim=f"The BLF ABS keeps the slip below λmax on the {runway} runway (§4.{2 if runway == 'dry' else 3}, "
              f"Fig {fig[3:]}d)",
        metric=f"max_slip_active < {lam:g}, slip {ABS_RANGE}; max_slip_above_10ms (v > 10 m/s) and "
               "time_above_lambda_max_active_s shown",
        paper=lam,
        paper_note=f"§4.{2 if runway == 'dry' else 3}: λmax = {lam:g} (λ* = {pv['lambda_star']:g}, "
                   f"μ* = {pv['mu_star']:g}), from 72 m/s; no measured slip",
        cases=tuple(Case(label, cond, (Bound(run, "max_slip_active", lam),),
                         ((run, "max_slip_above_10ms"), (run, "time_above_lambda_max_active_s")))
                    for label, cond, run in (("paper calibration", PAPER_BLF, paper_run),
                                             ("default calibration", DEFAULT_BLF, default_run))))


STOP_NOTE = "§5 (\"ensure the achievement of the maximum adhesive coefficient\"): no number, no stop distance or time"
IDEAL = "the ideal stop: μ = μ* whenever the wheels carry load, plant_sim.ideal"


def _stop(fig: str, runway: str, what: str) -> Claim:
    paper_run, default_run = _abs(fig, "proposed")
    if what == "distance":
        metric = f"distance_vs_ideal < {STOP_TOLERANCE:g}: stop distance (to 0.5 m/s) / {IDEAL} − 1"
        key, show = "distance_vs_ideal", ("stop_distance_m", "ideal_stop_distance_m")
    else:
        metric = (f"time_vs_ideal_active < {STOP_TOLERANCE:g}: time down to the ABS's 4 m/s cut-out / the ideal's "
                  "to the same speed − 1. The whole-stop time_vs_ideal is shown: below the cut-out the pilot brakes "
                  "alone and the wheels lock, by design, which the ABS's claim does not cover")
        key, show = "time_vs_ideal_active", ("cutout_time_s", "ideal_cutout_time_s", "time_vs_ideal")
    return Claim(
        id=f"blf-stop-{what}-near-ideal-{runway}",
        claim=f"The ABS achieves the maximum adhesive coefficient: it stops about as {'short' if what == 'distance' else 'fast'} "
              f"as the ideal stop, {runway} runway (§5, Fig {fig[3:]})",
        metric=metric, paper=None, paper_note=STOP_NOTE,
        cases=tuple(Case(label, cond, (Bound(run, key, STOP_TOLERANCE),), tuple((run, k) for k in show))
                    for label, cond, run in (("paper calibration", PAPER_BLF, paper_run),
                                             ("default calibration", DEFAULT_BLF, default_run))))


def _fig8(cid: str, claim: str, metric: str, text: str, absolute: bool = False) -> Claim:
    return Claim(
        id=cid, claim=claim, metric=text,
        paper=None,
        paper_note="§4.1, Fig 8: 2 Hz sine 70–150 kg; PID of Eq 38 (Kp 18 / Ki 0.2 / Kd 0.5 rising, "
                   "12 / 0.13 / 0.2 falling); no measured error or lag",
        cases=(Case("paper gains", "the paper's gains (k2 = 10)",
                    (Lower("fig8/proposed-paper-gains", "fig8/pid", metric, absolute),)),
               Case("default gains", "the default gains (k2 = 200)",
                    (Lower("fig8/proposed", "fig8/pid", metric, absolute),))))


FIG9_CASES = (("paper gains", "the paper's gains (k2 = 10)", "-paper-gains"),
              ("default gains", "the default gains (k2 = 200)", ""),
              ("switching-dominated", "a switching-dominated PFTSMC (τ2 = 1500, Δτ1 <= 3000)", "-switching"))


def _fig9(cid: str, claim: str, metric: str, text: str, show: tuple) -> Claim:
    return Claim(
        id=cid, claim=claim, metric=text,
        paper=None,
        paper_note="§4.1, Fig 9: 2 Hz triangle 20–100 kg; no measured chattering or error (the fuzzy scalings "
                   "are not given)",
        cases=tuple(Case(label, cond, (Lower(f"fig9/fuzzy{sfx}", f"fig9/no-fuzzy{sfx}", metric),),
                         tuple((f"fig9/{r}{sfx}", k) for k in show for r in ("no-fuzzy", "fuzzy")))
                    for label, cond, sfx in FIG9_CASES))


CLAIMS: tuple[Claim, ...] = (
    _blf_limit("fig10", "dry"),
    _blf_limit("fig11", "icy"),
    Claim(id="pid-exceeds-lambda-max-icy",
          claim="The traditional PID cannot restrict the slip on the icy runway: it exceeds λmax (§4.3, Fig 11c)",
          metric=f"max_slip_active >= 0.07, slip {ABS_RANGE}; max_slip_above_10ms (v > 10 m/s) shown",
          paper=PAPER["icy"]["lambda_max"],
          paper_note="§4.3: λmax = 0.07; the paper gives no ABS PID gains and no measured slip",
          cases=tuple(Case(label, cond, (Bound(run, "max_slip_active", PAPER["icy"]["lambda_max"], at_least=True),),
                           ((run, "max_slip_above_10ms"), (run, "time_above_lambda_max_active_s")))
                      for label, cond, run in (
                          ("paper calibration", "the paper's calibration (fixed-gain PID)", _abs("fig11", "pid")[0]),
                          ("default calibration", "the default calibration (speed-scheduled PID)",
                           _abs("fig11", "pid")[1])))),
    _fig8("pftsmc-tracks-sine-better-than-pid",
          "The proposed EMA controller (PFTSMC + fuzzy) tracks the 2 Hz sine with a smaller error than the PID "
          "(§4.1, Fig 8)",
          "pressure_rms_error_kg",
          f"pressure_rms_error_kg (after the first second), proposed lower than the PID's by > {MARGIN:.0%}"),
    _fig8("pftsmc-smaller-phase-lag-than-pid",
          "The proposed EMA controller has smaller phase delays than the PID on the 2 Hz sine (§4.1, Fig 8a,b)",
          "phase_lag_ms", f"|phase_lag_ms|, proposed lower than the PID's by > {MARGIN:.0%}", absolute=True),
    _fig9("fuzzy-reduces-chattering",
          "The fuzzy corrector reduces the chattering of the braking pressure, especially where its direction "
          "changes (§4.1, Fig 9)",
          "chattering_p_kg",
          f"chattering_p_kg (true pressure, RMS 2nd difference per 1 ms), with the corrector lower by > {MARGIN:.0%}; "
          "the current command's chattering_i_a shown",
          ("chattering_i_a",)),
    _fig9("fuzzy-reduces-tracking-error",
          "The fuzzy corrector reduces the tracking error significantly (§4.1, Fig 9c,d)",
          "pressure_rms_error_kg",
          f"pressure_rms_error_kg (after the first second), with the corrector lower by > {MARGIN:.0%}",
          ("pressure_max_error_kg",)),
    _stop("fig10", "dry", "distance"),
    _stop("fig10", "dry", "time"),
    _stop("fig11", "icy", "distance"),
    _stop("fig11", "icy", "time"),
)
CLAIM_IDS = tuple(c.id for c in CLAIMS)


def runs_needed() -> set[str]:
    return {r for c in CLAIMS for case in c.cases for r in case.runs()}


# ----------------------------------------------------------------------------- evaluation and output
def _value(m: dict, run: str, metric: str):
    return (m.get(run) or {}).get(metric)


def evaluate(metrics: dict, status: dict | None = None, run_dirs: dict | None = None, claims=CLAIMS) -> list[dict]:
    """Every claim against the runs' campaign metrics (scenario id -> metrics). Returns the claims.json rows.

    status (id -> pass/fail/error) is reported beside each run; run_dirs (id -> the run's folder inside the paper's
    output folder, e.g. "scenarios/fig10-proposed-1a2b3c4d") names the folders a row rests on ("runs"; a run
    without a folder is left out and its run_status says "missing"). A claim whose cases agree is one row
    ("holds" / "does not hold"; "ours" from the default case); where they differ (e.g. the paper's published
    gains and the default calibration), one row per case, id "<claim>/<case>", verdict "holds with <condition>"
    or "does not hold". "cases" carries every case's checks, values and evidence."""
    status, run_dirs = status or {}, run_dirs or {}

    def folders(ids):
        return [run_dirs[r] for r in ids if run_dirs.get(r)]

    rows = []
    for c in claims:
        details = []
        for case in c.cases:
            results = [chk.evaluate(metrics) for chk in case.checks]
            ok = None if any(r is None for r, _ in results) else all(r for r, _ in results)
            values = {}
            for chk in case.checks:
                for run in ([chk.run, chk.other] if isinstance(chk, Lower) else [chk.run]):
                    values.setdefault(run, {})[chk.metric] = _value(metrics, run, chk.metric)
            for run, k in case.show:
                values.setdefault(run, {})[k] = _value(metrics, run, k)
            head = case.checks[0]
            ids = case.runs()
            details.append({"case": case.label, "condition": case.condition, "holds": ok,
                            "ours": _value(metrics, head.run, head.metric),
                            "compared_with": _value(metrics, head.other, head.metric) if isinstance(head, Lower) else None,
                            "evidence": "; ".join(text for _, text in results), "values": values,
                            "scenarios": ids, "runs": folders(ids),
                            "run_status": {r: status.get(r, "missing") for r in ids}})
        base = {"claim_id": c.id, "metric": c.metric, "paper": c.paper, "paper_note": c.paper_note}
        if all(d["holds"] for d in details) or not any(d["holds"] for d in details):
            main = next((d for d in details if d["case"].startswith("default")), details[0])
            ids = list(dict.fromkeys(r for d in details for r in d["scenarios"]))
            rows.append({"id": c.id, "claim": c.claim, **base, "ours": main["ours"],
                         "compared_with": main["compared_with"],
                         "verdict": verdict([(case, d["holds"]) for case, d in zip(c.cases, details)]),
                         "case": "every case", "condition": None, "scenarios": ids, "runs": folders(ids),
                         "cases": details})
            continue
        for case, d in zip(c.cases, details):
            rows.append({"id": f"{c.id}/{case.label.replace(' ', '-')}", "claim": f"{c.claim} [{case.label}]", **base,
                         "ours": d["ours"], "compared_with": d["compared_with"],
                         "verdict": f"holds with {case.condition}" if d["holds"] else "does not hold",
                         "case": case.label, "condition": case.condition, "scenarios": d["scenarios"],
                         "runs": d["runs"], "cases": [d]})
    return rows


MARK = {True: "✓", False: "✗", None: "– (no value)"}


def metrics_of(claims: list[dict]) -> dict:
    """The run metrics a claims.json list carries (scenario id -> {metric: value}): evaluate() of them gives
    its rows again (tests check the stored docs table that way)."""
    m: dict = {}
    for c in claims:
        for o in c["cases"]:
            for run, values in o["values"].items():
                m.setdefault(run, {}).update(values)
    return m


def claims_md(claims: list[dict], quick: bool = False) -> str:
    rows = ["# The paper's claims, checked on the runs of `abs-hil paper`", "",
            "Each claim is checked in cases: the paper's published calibration or gains (calibration/abs-paper.toml, "
            "calibration/ema-paper.toml: the reproduction) and the default calibration (tuned for this plant and loop "
            "rate). Where the cases agree the claim is one row (`holds` / `does not hold`, ours: the default case's "
            "value); where they differ, one row per case (`holds with <condition>` / `does not hold`). A case whose "
            "run has no value does not hold (not backed). Every number is read from the runs' summary.json in this "
            f"folder; metrics: docs/campaigns.md. \"Lower\" means lower by more than {MARGIN:.0%}.", ""]
    if quick:
        rows += ["**Quick mode: short runs, not the paper's conditions; these verdicts check the tooling only.**", ""]
    rows += ["| id | claim (paper) | metric | ours | paper | verdict | evidence (runs) |",
             "|---|---|---|---|---|---|---|"]
    for c in claims:
        ours = _fmt(c["ours"]) + ("" if c["compared_with"] is None else f" vs {_fmt(c['compared_with'])}")
        paper = ("–" if c["paper"] is None else f"{c['paper']:g}") + f" ({c['paper_note']})"
        evidence = "<br>".join(f"{MARK[o['holds']]} {o['case']} ({', '.join(f'`{r}`' for r in o['scenarios'])}): "
                               f"{o['evidence']}" for o in c["cases"])
        cells = (f"`{c['id']}`", c["claim"], c["metric"], ours, paper, f"**{c['verdict']}**", evidence)
        rows.append("| " + " | ".join(t.replace("|", "\\|") for t in cells) + " |")
    folders = dict(kv for c in claims for o in c["cases"] for kv in zip(o["scenarios"], o["runs"])
                   if len(o["scenarios"]) == len(o["runs"]))
    if folders:
        rows += ["", "Run folders (inside this folder) behind the verdicts: "
                 + ", ".join(f"`{sid}` {folders[sid]}" for sid in sorted(folders)) + "."]
    rows += ["", "The same as JSON: claims.json. Discussion: docs/reproduction.md.", ""]
    return "\n".join(rows)


def run_metrics(run_dirs: dict, out_dir) -> tuple[dict, dict]:
    """Each run's campaign metrics and status as its own summary.json holds them ("campaign" block, written by
    the worker from that run): (id -> metrics, id -> status); a run without a readable summary is absent."""
    from pathlib import Path

    metrics, status = {}, {}
    for sid, rel in run_dirs.items():
        try:
            block = json.loads((Path(out_dir) / rel / "summary.json").read_text()).get("campaign") or {}
        except (OSError, ValueError):
            continue
        if isinstance(block, dict) and block.get("metrics") is not None:
            metrics[sid], status[sid] = block["metrics"], block.get("status")
    return metrics, status


def write(out_dir, run_dirs: dict, quick: bool = False) -> list[dict]:
    """claims.json and claims.md in out_dir from the runs in run_dirs (scenario id -> folder inside out_dir)."""
    from pathlib import Path

    out_dir = Path(out_dir)
    metrics, status = run_metrics(run_dirs, out_dir)
    claims = evaluate(metrics, status, {sid: rel for sid, rel in run_dirs.items() if sid in metrics})
    (out_dir / "claims.json").write_text(json.dumps(claims, indent=2, ensure_ascii=False) + "\n")
    (out_dir / "claims.md").write_text(claims_md(claims, quick))
    return claims
