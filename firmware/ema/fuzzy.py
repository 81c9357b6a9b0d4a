"""Fuzzy corrector of the EMA sliding mode controller (paper section 3.3), integer-only inference.

Inputs z2 and z2' are normalised and quantised to the universe {-1, -0.5, 0, 0.5, 1} (indices 0..4).
Input sets NB, NS, ZE, PS, PB are Gaussians centred on -1, -0.5, 0, 0.5, 1; output sets S, M, B are
Gaussians centred on -1, 0, 1 over the output universe {-1, 0, 1} (the paper's quantised output domain;
the controller maps it onto the increments [rho, Delta_max] of Eq 30, so S is the smallest positive
increment, B the largest). Rules are Table 1 as published (rows z2', columns z2; each cell the pair
(Delta k2, Delta tau1)) unless a calibration gives other labels. Inference is min-max (Mamdani), and the
crisp output the centroid of Eq 29 over the discrete output universe.

Because the inputs are quantised to 5 levels, the whole corrector is a 5 x 5 query table of
(Delta k2, Delta tau1); :func:`query_table` builds it once at make time with the integer inference
below, and the controller step only indexes it.
"""
from __future__ import annotations

from firmware.calibration import CalibrationError, make_time
from firmware.fixedpoint import exp_q

S, M, B = 0, 1, 2
LABELS = {"S": S, "M": M, "B": B}
IN_CENTRES_Q16 = (-65536, -32768, 0, 32768, 65536)   # -1, -0.5, 0, 0.5, 1
OUT_CENTRES_Q16 = (-65536, 0, 65536)                   # S, M, B

# Table 1 as published: RULES[row = z2' index NB..PB][col = z2 index NB..PB] = (Delta k2 label, Delta tau1 label)
_BB, _BM, _BS, _SM, _MB = (B, B), (B, M), (B, S), (S, M), (M, B)
RULES = (
    (_BB, _SM, _MB, _SM, _BS),   # z2' NB
    (_BB, _SM, _MB, _SM, _BS),   # z2' NS
    (_BM, _SM, _MB, _SM, _BM),   # z2' ZE
    (_BS, _SM, _MB, _SM, _BB),   # z2' PS
    (_BS, _SM, _MB, _SM, _BB),   # z2' PB
)


@make_time
def parse_rules(text_rows, where: str = "fuzzy rules") -> tuple:
    """Rule table from 5 strings of 5 cells each (rows z2' NB..PB, columns z2 NB..PB), a cell being the two
    labels (Delta k2, Delta tau1) from S, M, B, e.g. "BB SM MB SM BS"; None gives Table 1."""
    if text_rows is None:
        return RULES
    rows = []
    if isinstance(text_rows, (list, tuple)) and len(text_rows) == 5:
        for r in text_rows:
            cells = r.split() if isinstance(r, str) else []
            if len(cells) != 5 or any(len(c) != 2 or c[0] not in LABELS or c[1] not in LABELS for c in cells):
                break
            rows.append(tuple((LABELS[c[0]], LABELS[c[1]]) for c in cells))
    if len(rows) != 5:
        raise CalibrationError(f"{where} must be 5 strings of 5 cells of two labels from S, M, B "
                               f"(rows z2' NB..PB, columns z2 NB..PB), e.g. \"BB SM MB SM BS\"; got {text_rows!r}")
    return tuple(rows)


def rules_text(rules) -> list[str]:
    """The inverse of parse_rules (for reports)."""
    names = "SMB"
    return [" ".join(names[a] + names[b] for a, b in row) for row in rules]


def gauss_q16(x16: int, c16: int, inv2s2_q16: int) -> int:
    """exp(-(x - c)^2 / (2 sigma^2)) in Q16; inv2s2_q16 = 1/(2 sigma^2) in Q16."""
    d = x16 - c16
    arg = (((d * d) >> 16) * inv2s2_q16) >> 16
    return exp_q(-arg, 16) if arg < (40 << 16) else 0


def memberships(centres: tuple[int, ...], points: tuple[int, ...], inv2s2_q16: int) -> tuple[tuple[int, ...], ...]:
    """MU[point][set] in Q16."""
    return tuple(tuple(gauss_q16(x, c, inv2s2_q16) for c in centres) for x in points)


def infer(i_z: int, i_dz: int, mu_in: tuple[tuple[int, ...], ...], mu_out: tuple[tuple[int, ...], ...],
          rules=RULES) -> tuple[int, int]:
    """Min-max inference and centroid (Eq 29) at quantised inputs (z2 index, z2' index) -> (dk2, dtau1) in Q16 [-1, 1]."""
    agg = [[0, 0, 0], [0, 0, 0]]            # aggregated output membership A(u) per output variable
    for row in range(5):
        m_dz = mu_in[i_dz][row]
        for col in range(5):
            w = mu_in[i_z][col]
            if m_dz < w:
                w = m_dz                     # rule strength: min of the antecedents
            labels = rules[row][col]
            for k in range(2):
                out_set = labels[k]
                a = agg[k]
                for u in range(3):
                    v = mu_out[u][out_set]
                    if w < v:
                        v = w                # implication: min
                    if v > a[u]:
                        a[u] = v             # aggregation: max
    res = []
    for a in agg:
        num = OUT_CENTRES_Q16[0] * a[0] + OUT_CENTRES_Q16[1] * a[1] + OUT_CENTRES_Q16[2] * a[2]
        den = a[0] + a[1] + a[2]
        if den == 0:
            res.append(0)
        elif num >= 0:
            res.append((num + (den >> 1)) // den)
        else:
            res.append(-((-num + (den >> 1)) // den))
    return res[0], res[1]


def query_table(inv2s2_in_q16: int, inv2s2_out_q16: int, rules=RULES) -> tuple[tuple[tuple[int, int], ...], ...]:
    """TABLE[i_dz][i_z] = (dk2, dtau1) in Q16 over [-1, 1], by :func:`infer` at every quantised input."""
    mu_in = memberships(IN_CENTRES_Q16, IN_CENTRES_Q16, inv2s2_in_q16)
    mu_out = memberships(OUT_CENTRES_Q16, OUT_CENTRES_Q16, inv2s2_out_q16)
    return tuple(tuple(infer(i_z, i_dz, mu_in, mu_out, rules) for i_z in range(5)) for i_dz in range(5))
