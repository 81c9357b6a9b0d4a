"""Tyre/runway adhesion: the Burckhardt model (paper Eq 37) and runway presets.

    mu(lambda) = c1 * (1 - exp(-c2 * lambda)) - c3 * lambda            (Eq 37, lambda >= 0)

For lambda < 0 (wheel faster than the aircraft) the curve is extended as an odd function,
mu(-lambda) = -mu(lambda), so a spinning-up wheel is pulled back towards free rolling.

The peak follows analytically from d mu / d lambda = c1 c2 exp(-c2 lambda) - c3 = 0:

    lambda* = ln(c1 c2 / c3) / c2,      mu* = c1 - c3 / c2 - c3 lambda*

(clipped to [0, 1]; with c3 = 0 the curve has no interior peak and lambda* = 1).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

# The standard Burckhardt table: Burckhardt, M., "Fahrwerktechnik: Radschlupf-Regelsysteme",
# Vogel-Verlag, Würzburg 1993, as reproduced in Kiencke & Nielsen, "Automotive Control Systems",
# Springer 2000/2005 (table of c1, c2, c3 per surface). Values are (c1, c2, c3).
BURCKHARDT_TABLE: dict[str, tuple[float, float, float]] = {
    "dry_asphalt": (1.2801, 23.99, 0.52),
    "wet_asphalt": (0.857, 33.822, 0.347),
    "dry_concrete": (1.1973, 25.168, 0.5373),
    "dry_cobblestone": (1.3713, 6.4565, 0.6691),
    "wet_cobblestone": (0.4004, 33.708, 0.1204),
    "snow": (0.1946, 94.129, 0.0646),
    "ice": (0.05, 306.39, 0.0),
}

# Paper §4.2/§4.3 optimum points, and the Burckhardt curve whose shape (c3/c1) each fit keeps. "wet" (the paper has
# none): the paper's dry peak moved by Burckhardt's wet/dry asphalt ratios (lambda* 0.131/0.170, mu* 0.801/1.170),
# with the shape of wet asphalt.
PAPER_TARGETS: dict[str, tuple[float, float, str]] = {
    "dry": (0.161, 0.746, "dry_asphalt"),
    "wet": (0.124, 0.511, "wet_asphalt"),
    "icy": (0.054, 0.2068, "snow"),
}


def mu_of(c1: float, c2: float, c3: float, lam: float) -> float:
    """Adhesion coefficient for slip lam (odd extension for lam < 0)."""
    if lam >= 0.0:
        return c1 * (1.0 - math.exp(-c2 * lam)) - c3 * lam
    lam = -lam
    return -(c1 * (1.0 - math.exp(-c2 * lam)) - c3 * lam)


def dmu_of(c1: float, c2: float, c3: float, lam: float) -> float:
    """d mu / d lambda (even in lambda)."""
    return c1 * c2 * math.exp(-c2 * abs(lam)) - c3


def peak(c1: float, c2: float, c3: float) -> tuple[float, float]:
    """(lambda*, mu*) computed analytically from the coefficients, lambda* clipped to [0, 1]."""
    if c3 <= 0.0 or c1 * c2 <= c3:
        lam = 1.0 if c3 <= 0.0 else 0.0
    else:
        lam = math.log(c1 * c2 / c3) / c2
        lam = min(1.0, max(0.0, lam))
    return lam, mu_of(c1, c2, c3, lam)


def fit_burckhardt(lam_star: float, mu_star: float, shape: tuple[float, float, float]) -> tuple[float, float, float]:
    """Coefficients with the given peak (lam_star, mu_star) and the shape ratio c3/c1 of `shape`.

    Keeping rho = c3/c1 leaves lambda* = ln(c2/rho)/c2, a function of c2 alone, which is solved by
    bisection on the falling branch (c2 > e*rho); then c1 = mu*/(1 - rho/c2 - rho*lambda*), c3 = rho*c1.
    Both peak conditions hold exactly (to floating point).
    """
    c1r, _c2r, c3r = shape
    rho = c3r / c1r
    lo, hi = math.e * rho * 1.000001, 1.0e5
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if math.log(mid / rho) / mid > lam_star:
            lo = mid
        else:
            hi = mid
    c2 = 0.5 * (lo + hi)
    c1 = mu_star / (1.0 - rho / c2 - rho * lam_star)
    return c1, c2, rho * c1


def _rounded(c: tuple[float, float, float], sig: int = 6) -> tuple[float, float, float]:
    return tuple(float(f"{v:.{sig}g}") for v in c)  # type: ignore[return-value]


PRESETS: dict[str, tuple[float, float, float]] = {
    name: _rounded(fit_burckhardt(ls, ms, BURCKHARDT_TABLE[ref])) for name, (ls, ms, ref) in PAPER_TARGETS.items()
}
PRESETS.update(BURCKHARDT_TABLE)

PRESET_NOTES: dict[str, str] = {
    "dry": "paper dry runway: lambda*=0.161, mu*=0.746; shape c3/c1 of Burckhardt dry asphalt",
    "wet": "the paper's dry runway wet: lambda*=0.124, mu*=0.511 (Burckhardt's wet/dry asphalt ratios); shape of wet "
           "asphalt",
    "icy": "paper icy runway: lambda*=0.054, mu*=0.2068; shape c3/c1 of Burckhardt snow",
}
PRESET_NOTES.update({k: "Burckhardt (1993) table" for k in BURCKHARDT_TABLE})

# The slip bound lambda_max of each surface: a design bound for lateral stability (the paper's 0.2 dry, 0.07 icy,
# sections 4.2/4.3), plant-side truth for the metrics and criteria (never read by the ABS). Other presets and
# custom coefficients: 1.25 lambda* (the paper's ratios are 0.2/0.161 = 1.24 and 0.07/0.054 = 1.30).
LAMBDA_MAX: dict[str, float] = {"dry": 0.2, "icy": 0.07}
LAMBDA_MAX_RATIO = 1.25


@dataclass(frozen=True)
class RunwaySegment:
    """From aircraft position x_start (m) onwards the runway has coefficients c1, c2, c3. `lam_max`: the slip
    bound of a preset whose curve was scaled (`scaled`), else None (the rule of `lambda_max`)."""

    x_start: float
    preset: str
    c1: float
    c2: float
    c3: float
    lam_max: float | None = None

    @property
    def lambda_star(self) -> float:
        return peak(self.c1, self.c2, self.c3)[0]

    @property
    def mu_star(self) -> float:
        return peak(self.c1, self.c2, self.c3)[1]

    @property
    def lambda_max(self) -> float:
        """The surface's slip bound (LAMBDA_MAX; 1.25 lambda* for a preset without one or changed coefficients; a
        scaled preset's bound scaled with its lambda*)."""
        if self.lam_max is not None:
            return self.lam_max
        if self.preset in LAMBDA_MAX and (self.c1, self.c2, self.c3) == tuple(PRESETS[self.preset]):
            return LAMBDA_MAX[self.preset]
        return round(LAMBDA_MAX_RATIO * self.lambda_star, 4)


def scaled(seg: RunwaySegment, mu_star_scale: float, lambda_star_scale: float) -> RunwaySegment:
    """The segment's surface with its peak moved to (lambda* x lambda_star_scale, mu* x mu_star_scale), the shape
    c3/c1 kept (`fit_burckhardt`: a wetter or drier, more or less grippy instance of the same kind of surface).
    Its slip bound lambda_max scales with lambda* (the surface's own lambda_max/lambda* ratio kept: 0.2/0.161 for
    dry, 0.07/0.054 for icy). A curve without a peak (c3 = 0) only has its level scaled."""
    if mu_star_scale == 1.0 and lambda_star_scale == 1.0:
        return seg
    if seg.c3 <= 0.0:
        return RunwaySegment(seg.x_start, seg.preset, seg.c1 * mu_star_scale, seg.c2, seg.c3, seg.lambda_max)
    lam, mu = peak(seg.c1, seg.c2, seg.c3)
    c1, c2, c3 = fit_burckhardt(lam * lambda_star_scale, mu * mu_star_scale, (seg.c1, seg.c2, seg.c3))
    return RunwaySegment(seg.x_start, seg.preset, c1, c2, c3, seg.lambda_max * lambda_star_scale)


@dataclass(frozen=True)
class Runway:
    """One or more segments sorted by x_start, the first starting at 0 m (mu-jump scenarios); `scales` (mu*, lambda*)
    the factors every segment's surface was scaled by (`scaled`), `base` the segments before it (None if unscaled)."""

    segments: tuple[RunwaySegment, ...]
    scales: tuple[float, float] = (1.0, 1.0)
    base: tuple[RunwaySegment, ...] | None = None

    def segment_at(self, x: float) -> RunwaySegment:
        seg = self.segments[0]
        for s in self.segments[1:]:
            if x >= s.x_start:
                seg = s
            else:
                break
        return seg

    @property
    def name(self) -> str:
        if len(self.segments) == 1:
            return self.segments[0].preset
        return ",".join(f"{s.x_start:g}:{s.preset}" for s in self.segments)
