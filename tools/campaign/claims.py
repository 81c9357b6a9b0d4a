"""The paper's claims, each checked on the runs of `abs-hil paper` that back it: claims.json and claims.md.

    evaluate(metrics, status) -> list of claim objects      (metrics: scenario id -> campaign metrics)

A claim is checked in one or more *cases*: the same statement on the runs of one calibration, e.g. the
paper's published laws or gains (the reproduction) and the default calibration (tuned for this plant and
loop rate). Each case is a list of checks on named runs' metrics (`Below`, `AtLeast`, `Lower`); it holds
when every check does. The verdict follows from the cases alone:

    every case holds -> "holds";  none -> "does not hold";  some -> "holds with <their conditions>".

A case whose run has no value for a metric (the run errored, or a quick run that does not stop) does not
hold: the claim is not backed there, and its evidence says why. Nothing here knows a result in advance.
"""
from __future__ import annotations

import json
from dataclasses import dataclass

# the paper's stated numbers (section 4), the only numeric values it gives for the experiments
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
class Below:
    """run's metric < bound (a number the paper gives, or a tolerance)."""
    run: str
    metric: str
    bound: float

    def evaluate(self, m: dict) -> tuple[bool | None, str]:
        v = (m.get(self.run) or {}).get(self.metric)
        if v is None:
            return None, f"{self.run}: no {self.metric}"
        return v < self.bound, f"{self.metric} {_fmt(v)} {'<' if v < self.bound else '>='} {self.bound:g}"


@dataclass(frozen=True)
class AtLeast:
    """run's metric >= bound."""
    run: str
    metric: str
    bound: float

    def evaluate(self, m: dict) -> tuple[bool | None, str]:
        v = (m.get(self.run) or {}).get(self.metric)
        if v is None:
            return None, f"{self.run}: no {self.metric}"
        return v >= self.bound, f"{self.metric} {_fmt(v)} {'>=' if v >= self.bound else '<'} {self.bound:g}"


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
    paper: str              # the paper's number(s), or that it gives none
    cases: tuple


def verdict(outcomes: list[tuple[Case, bool | None]]) -> str:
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
        claim=f"The BLF ABS keeps the slip below λmax on the {runway} runway (Fig {fig[3:]}d)",
        metric=f"max_slip_active < {lam:g}, slip {ABS_RANGE}; max_slip_above_10ms (v > 10 m/s) and "
               "time_above_lambda_max_active_s shown",
        paper=f"λmax = {lam:g} (λ* = {pv['lambda_star']:g}, μ* = {pv['mu_star']:g}), from 72 m/s; no measured slip",
        cases=tuple(Case(label, cond, (Below(run, "max_slip_active", lam),),
                         ((run, "max_slip_above_10ms"), (run, "time_above_lambda_max_active_s")))
                    for label, cond, run in (("paper calibration", PAPER_BLF, paper_run),
                                             ("default calibration", DEFAULT_BLF, default_run))))


def _stop(fig: str, runway: str) -> Claim:
    paper_run, default_run = _abs(fig, "proposed")
    return Claim(
        id=f"blf-stop-near-ideal-{runway}",
        claim="The ABS achieves the maximum adhesive coefficient (§5): it stops about as short and as fast as "
              f"the ideal stop, {runway} runway (Fig {fig[3:]})",
        metric=f"distance_vs_ideal < {STOP_TOLERANCE:g} and time_vs_ideal < {STOP_TOLERANCE:g} (stop at 0.5 m/s, "
               "whole roll; ideal: μ = μ* whenever the wheels carry load, plant_sim.ideal); "
               "the pilot brakes alone below the 4 m/s cut-out",
        paper="no number: the paper gives no stop distance or time (the ideal stop is the bench's reference)",
        cases=tuple(Case(label, cond, (Below(run, "distance_vs_ideal", STOP_TOLERANCE),
                                       Below(run, "time_vs_ideal", STOP_TOLERANCE)),
                         ((run, "stop_distance_m"), (run, "stop_time_s"), (run, "ideal_stop_distance_m"),
                          (run, "ideal_stop_time_s")))
                    for label, cond, run in (("paper calibration", PAPER_BLF, paper_run),
                                             ("default calibration", DEFAULT_BLF, default_run))))


def _fig8(cid: str, claim: str, metric: str, text: str, absolute: bool = False) -> Claim:
    return Claim(
        id=cid, claim=claim, metric=text,
        paper="2 Hz sine 70–150 kg; PID of Eq 38 (Kp 18 / Ki 0.2 / Kd 0.5 rising, 12 / 0.13 / 0.2 falling); "
              "no measured error",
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
        paper="2 Hz triangle 20–100 kg; no measured chattering or error (the fuzzy scalings are not given)",
        cases=tuple(Case(label, cond, (Lower(f"fig9/fuzzy{sfx}", f"fig9/no-fuzzy{sfx}", metric),),
                         tuple((f"fig9/{r}{sfx}", k) for k in show for r in ("no-fuzzy", "fuzzy")))
                    for label, cond, sfx in FIG9_CASES))


CLAIMS: tuple[Claim, ...] = (
    _blf_limit("fig10", "dry"),
    _blf_limit("fig11", "icy"),
    Claim(id="pid-exceeds-lambda-max-icy",
          claim="The traditional PID cannot restrict the slip on the icy runway: it exceeds λmax (Fig 11c)",
          metric=f"max_slip_active >= 0.07, slip {ABS_RANGE}; max_slip_above_10ms (v > 10 m/s) shown",
          paper="λmax = 0.07; the paper gives no PID gains and no measured slip",
          cases=tuple(Case(label, cond, (AtLeast(run, "max_slip_active", PAPER["icy"]["lambda_max"]),),
                           ((run, "max_slip_above_10ms"), (run, "time_above_lambda_max_active_s")))
                      for label, cond, run in (
                          ("paper calibration", "the paper's calibration (fixed-gain PID)", _abs("fig11", "pid")[0]),
                          ("default calibration", "the default calibration (speed-scheduled PID)",
                           _abs("fig11", "pid")[1])))),
    _fig8("pftsmc-tracks-sine-better-than-pid",
          "The proposed EMA controller (PFTSMC + fuzzy) tracks the 2 Hz sine with a smaller error than the PID (Fig 8)",
          "pressure_rms_error_kg",
          f"pressure_rms_error_kg (after the first second), proposed lower than the PID's by > {MARGIN:.0%}"),
    _fig8("pftsmc-smaller-phase-lag-than-pid",
          "The proposed EMA controller has smaller phase delays than the PID on the 2 Hz sine (Fig 8a,b)",
          "phase_lag_ms", f"|phase_lag_ms|, proposed lower than the PID's by > {MARGIN:.0%}", absolute=True),
    _fig9("fuzzy-reduces-chattering",
          "The fuzzy corrector reduces the chattering of the braking pressure, especially where its direction "
          "changes (Fig 9)",
          "chattering_p_kg",
          f"chattering_p_kg (true pressure, RMS 2nd difference per 1 ms), with the corrector lower by > {MARGIN:.0%}; "
          "the current command's chattering_i_a shown",
          ("chattering_i_a",)),
    _fig9("fuzzy-reduces-tracking-error",
          "The fuzzy corrector reduces the tracking error significantly (Fig 9c,d)",
          "pressure_rms_error_kg",
          f"pressure_rms_error_kg (after the first second), with the corrector lower by > {MARGIN:.0%}",
          ("pressure_max_error_kg",)),
    _stop("fig10", "dry"),
    _stop("fig11", "icy"),
)
REQUIRED_IDS = tuple(c.id for c in CLAIMS)


def runs_needed() -> set[str]:
    return {r for c in CLAIMS for case in c.cases for r in case.runs()}


# ----------------------------------------------------------------------------- evaluation and output
def evaluate(metrics: dict, status: dict | None = None, claims=CLAIMS) -> list[dict]:
    """Every claim against the runs' campaign metrics (scenario id -> metrics); status (id -> pass/fail/error)
    is reported beside each run. Returns the claims.json list."""
    status = status or {}
    out = []
    for c in claims:
        outcomes, ours = [], []
        for case in c.cases:
            results = [chk.evaluate(metrics) for chk in case.checks]
            ok = None if any(r is None for r, _ in results) else all(r for r, _ in results)
            outcomes.append((case, ok))
            values = {}
            for chk in case.checks:
                for run in ([chk.run, chk.other] if isinstance(chk, Lower) else [chk.run]):
                    values.setdefault(run, {})[chk.metric] = (metrics.get(run) or {}).get(chk.metric)
            for run, k in case.show:
                values.setdefault(run, {})[k] = (metrics.get(run) or {}).get(k)
            ours.append({"case": case.label, "runs": case.runs(), "holds": ok,
                         "evidence": "; ".join(text for _, text in results),
                         "values": values, "run_status": {r: status.get(r, "missing") for r in case.runs()}})
        out.append({"id": c.id, "claim": c.claim, "metric": c.metric,
                    "ours": ours, "paper": c.paper, "verdict": verdict(outcomes),
                    "runs": list(dict.fromkeys(r for case in c.cases for r in case.runs()))})
    return out


MARK = {True: "✓", False: "✗", None: "– (no value)"}


def metrics_of(claims: list[dict]) -> dict:
    """The run metrics a claims.json list carries (scenario id -> {metric: value}): evaluate() of them gives
    its verdicts again (tests check the stored docs table that way)."""
    m: dict = {}
    for c in claims:
        for o in c["ours"]:
            for run, values in o["values"].items():
                m.setdefault(run, {}).update(values)
    return m


def claims_md(claims: list[dict], quick: bool = False) -> str:
    rows = ["# The paper's claims, checked on the runs of `abs-hil paper`", "",
            "Each claim is checked in cases (the paper's published calibration: the reproduction; the default "
            "calibration: tuned for this plant and loop rate). Verdict: `holds` when every case holds, `does not "
            "hold` when none does, `holds with <condition>` naming the cases that hold. Runs are the campaign's "
            "scenario ids (OUT/scenarios/<id with / as ->); metrics: docs/campaigns.md. "
            f"\"Lower\" means lower by more than {MARGIN:.0%}.", ""]
    if quick:
        rows += ["**Quick mode: short runs, not the paper's conditions; these verdicts check the tooling only.**", ""]
    rows += ["| id | claim (paper) | metric | ours (case: runs, values) | paper | verdict |", "|---|---|---|---|---|---|"]
    for c in claims:
        ours = "<br>".join(f"{MARK[o['holds']]} {o['case']} ({', '.join(f'`{r}`' for r in o['runs'])}): "
                           f"{o['evidence']}" for o in c["ours"])
        rows.append(f"| `{c['id']}` | {c['claim']} | {c['metric']} | {ours} | {c['paper']} | **{c['verdict']}** |")
    rows += ["", "The same as JSON: claims.json. Discussion: docs/reproduction.md.", ""]
    return "\n".join(rows)


def write(out_dir, metrics: dict, status: dict | None = None, quick: bool = False) -> list[dict]:
    from pathlib import Path

    claims = evaluate(metrics, status)
    out_dir = Path(out_dir)
    (out_dir / "claims.json").write_text(json.dumps(claims, indent=2, ensure_ascii=False) + "\n")
    (out_dir / "claims.md").write_text(claims_md(claims, quick))
    return claims
