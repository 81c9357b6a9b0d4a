"""Online friction-peak estimator of the ABS (issue 11): a bank of surface models with a selector.

The ABS does not know the runway. Every 2 ms, while it controls the slip, it measures the adhesion the tyres
actually develop from the wheel's own balance (paper Eq 3-4 and Eq 1, the on-board model):

    n mu N_b r = n k_b p + B_w sum(w) n/2 + I_w sum(dw/dt) n/2          (Eq 3 for the n braked wheels)
    n N_b = (mg - F_L) a / (a + b + mu h)                              (Eq 1)
    => mu = F (a + b) / ((mg - F_L) a - F h),   F = the total tyre force of the first line / r

(p: the EMA's pressure feedback, EMA_STATUS.PressureFb; w: WHEEL_SPEED; dw/dt over one ABS period), and
compares it, at the measured mean slip, with each surface model of the calibration's [runways.*] tables
(Burckhardt curves, Eq 37). The model with the smallest filtered squared error wins, with hysteresis; its
lambda* and lambda_max feed the slip law (AbsController.set_slip_targets) and its curve the law's f1. mu* is
that model's peak scaled by the measured level (mu / mu_model at the operating slip). The peak itself is never
observed: the bank's curves are told apart below it (docs/firmware.md "Friction-peak estimator" has the method,
the numbers and what it cannot do).

Integer only in the step (Q16 physical values, int64 products); the bank and the constants are made once.
"""
from __future__ import annotations

from firmware import signal_formats as sf
from firmware.calibration import Cal, CalibrationError, make_time, to_q
from firmware.fixedpoint import exp_q, clamp

_REF_FRAC = 28
_W_FRAC = sf.WHEEL_SPEED_OMEGA1[2]                # Q6 rad/s
_SH_PFB = 16 - sf.EMA_STATUS_PRESSURE_FB[2]       # Q4 kg -> Q16
_MU_FRAC = sf.ABS_FRICTION_MU_STAR_EST[2]          # MuStarEst format
_CONF_MAX = sf.ABS_FRICTION_CONFIDENCE[4]          # Confidence full scale


class Surface:
    """One bank entry (make-time constants): Burckhardt c1, c2, c3 Q16, lambda*, lambda_max Q28, mu* Q16."""

    __slots__ = ("name", "c1", "c2", "c3", "lam_star28", "lam_max28", "mu_star16")

    @make_time
    def __init__(self, name: str, c1: float, c2: float, c3: float, lam_ref: float, lam_max: float) -> None:
        self.name = name
        self.c1, self.c2, self.c3 = to_q(c1, 16), to_q(c2, 16), to_q(c3, 16)
        self.lam_star28 = to_q(lam_ref, _REF_FRAC, f"runways.{name}.lambda_ref")
        self.lam_max28 = to_q(lam_max, _REF_FRAC, f"runways.{name}.lambda_max")
        self.mu_star16 = to_q(mu_of(c1, c2, c3, lam_ref), 16, f"runways.{name}")


@make_time
def mu_of(c1: float, c2: float, c3: float, lam: float) -> float:
    import math
    return c1 * (1 - math.exp(-c2 * lam)) - c3 * lam


def mu_q16(s: Surface, lam16: int) -> int:
    """The surface's mu(lambda), Q16 (lambda clamped to [0, 1]); the same arithmetic as the BLF's f1."""
    lm = clamp(lam16, 0, 1 << 16)
    e = exp_q(-((s.c2 * lm) >> 16), 16)
    return ((s.c1 * ((1 << 16) - e)) >> 16) - ((s.c3 * lm) >> 16)


class FrictionState:
    """Preallocated estimator state (mutated in place)."""

    __slots__ = ("cls", "known", "n", "mu", "mu_f", "mu_star", "conf", "err", "w1", "w2", "have_w")

    def __init__(self, n_bank: int, prior: int) -> None:
        self.cls = prior          # bank index in use
        self.known = 0            # 1 once the evidence confirmed a surface (the prior until then)
        self.n = 0                # gated samples seen (saturating)
        self.mu = 0               # last measured mu, Q16
        self.mu_f = 0             # low-passed measured mu, Q16
        self.mu_star = 0          # mu* estimate, Q16
        self.conf = 0             # confidence 0..Confidence full scale
        self.err = [0] * n_bank   # filtered squared error of each model, Q16 (mu^2)
        self.w1 = 0               # previous wheel speeds, raw
        self.w2 = 0
        self.have_w = 0


class FrictionEstimator:
    """Bank of surface models with a selector. `auto` = False: one known surface, nothing estimated."""

    @make_time
    def __init__(self, cal: Cal, runway: str, vehicle: dict, period_us: int) -> None:
        runways = cal.table("runways")
        names = sorted(runways)
        self.names = tuple(names)
        bank = []
        for name in names:
            k = f"runways.{name}"
            lam_ref = cal.num(f"{k}.lambda_ref", 0, 1, lo_open=True, hi_open=True)
            lam_max = cal.num(f"{k}.lambda_max", lam_ref, 1, lo_open=True, hi_open=True)
            bank.append(Surface(name, cal.num(f"{k}.c1", 0, 10, lo_open=True), cal.num(f"{k}.c2", 0, 1000, lo_open=True),
                                cal.num(f"{k}.c3", 0, 10), lam_ref, lam_max))
        self.bank = tuple(bank)
        self.auto = runway == "auto"
        if self.auto:
            # the safe conservative prior: the surface with the smallest lambda* (least slip, least pressure)
            self.prior = min(range(len(bank)), key=lambda i: (bank[i].lam_star28, bank[i].mu_star16))
        elif runway in runways:
            self.prior = names.index(runway)
        else:
            raise CalibrationError(f"{cal.source}: key 'runway' must be 'auto' or name a table of [runways], one of "
                                   f"{', '.join(map(repr, names))}, got {runway!r}")
        e = "estimator"
        dt = period_us * 1e-6
        tau_mu = cal.num(f"{e}.mu_filter_ms", 0.1, 1000, default=10.0) * 1e-3
        tau_sel = cal.num(f"{e}.select_filter_ms", 0.1, 10_000, default=20.0) * 1e-3
        self._a_mu16 = to_q(min(1.0, dt / tau_mu), 16, f"{e}.mu_filter_ms")
        self._a_sel16 = to_q(min(1.0, dt / tau_sel), 16, f"{e}.select_filter_ms")
        self._ratio16 = to_q(cal.num(f"{e}.switch_ratio", 0.01, 1, default=0.25), 16, f"{e}.switch_ratio")
        floor = cal.num(f"{e}.error_floor", 0, 1, default=0.03)
        self._floor16 = to_q(floor * floor, 16, f"{e}.error_floor")
        self._gate16 = to_q(cal.num(f"{e}.slip_gate", 0, 0.5, default=0.02), 16, f"{e}.slip_gate")
        self._n_min = max(1, round(cal.num(f"{e}.confirm_ms", 0, 10_000, default=20.0) * 1e-3 / dt))
        v = vehicle
        n, r, kb = v["n"], v["r"], v["kb"]
        self._kp16 = to_q(n * kb / r, 16, "vehicle.kb_nm_per_kg")                     # N per kg
        self._kw24 = to_q(0.5 * n * v["bw"] / r, 24, "vehicle.axle_friction_nms")    # N per rad/s (sum of 2 wheels)
        self._ka16 = to_q(0.5 * n * v["iw"] / (r * dt), 16, "vehicle.wheel_inertia_kgm2")  # N per rad/s change
        self._ab16 = to_q(v["a"] + v["b"], 16)
        self._a16 = to_q(v["a"], 16)
        self._h16 = to_q(v["h"], 16)
        self._mg16 = to_q(v["mg"], 16, "vehicle.mass_kg")
        self._inv_mg24 = to_q(1 / v["mg"], 24 + 16, "vehicle.mass_kg") >> 16                       # per N, Q24
        self._kl16 = to_q(v["kl"], 16)

    def init(self) -> FrictionState:
        st = FrictionState(len(self.bank), self.prior)
        s = self.bank[self.prior]
        st.mu_star = s.mu_star16
        if not self.auto:
            st.known = 1
            st.conf = _CONF_MAX
        return st

    def measure(self, st: FrictionState, v16: int, wr1: int, wr2: int, w1: int, w2: int,
                p_raw: int) -> tuple[int, int, int]:
        """(measured mu, mean slip, load fraction (mg - F_L)/mg), Q16, of this sample from Eq 3 and Eq 1; keeps
        the wheel speeds."""
        dw = (w1 - st.w1) + (w2 - st.w2) if st.have_w else 0
        st.w1, st.w2, st.have_w = w1, w2, 1
        f = (self._kp16 * (p_raw << _SH_PFB)) >> 16
        f += (self._kw24 * ((w1 + w2) << (16 - _W_FRAC))) >> 24
        f += (self._ka16 * (dw << (16 - _W_FRAC))) >> 16                      # total tyre force, N Q16
        vv = (v16 * v16) >> 16
        w_net = self._mg16 - ((self._kl16 * vv) >> 16)
        den = ((w_net * self._a16) >> 16) - ((f * self._h16) >> 16)
        num = (f * self._ab16) >> 16
        if den > 0:
            mu = clamp((num << 16) // den, -(1 << 16), 2 << 16)
        else:
            mu = 2 << 16
        lam = (((v16 - ((wr1 + wr2) >> 1)) << 16) + (v16 >> 1)) // v16 if v16 > 0 else 0
        load = clamp((w_net * self._inv_mg24) >> 24, 0, 1 << 16)
        return mu, clamp(lam, -(1 << 16), 1 << 16), load

    def step(self, st: FrictionState, gate: int, v16: int, wr1: int, wr2: int, w1: int, w2: int, p_raw: int) -> int:
        """One ABS period. gate: the ABS controls the slip (ANTISKID) with valid inputs. Returns 1 when the
        surface in use changed (the caller then sets the slip targets of self.bank[st.cls])."""
        if not self.auto:
            return 0
        mu, lam, load = self.measure(st, v16, wr1, wr2, w1, w2, p_raw)
        st.mu = mu
        if not gate or lam < self._gate16:
            return 0
        # the wheel's balance measures the tyre force: mu is as noisy as 1/load (lift unloads the wheels at
        # speed), so the errors are those of the force, (mu - mu_model) x load fraction, and mu* is learned
        # only above a quarter of the weight
        if load >= 1 << 14:
            st.mu_f += ((mu - st.mu_f) * self._a_mu16) >> 16
        if st.n < self._n_min:
            st.n += 1
            if st.n == 1 and load >= 1 << 14:
                st.mu_f = mu
        a = self._a_sel16
        err = st.err
        best = 0
        for j, s in enumerate(self.bank):
            e = ((mu - mu_q16(s, lam)) * load) >> 16
            err[j] += ((((e * e) >> 16) - err[j]) * a) >> 16
            if err[j] < err[best]:
                best = j
        second = -1
        for j in range(len(err)):
            if j != best and (second < 0 or err[j] < err[second]):
                second = j
        c = st.cls
        changed = 0
        if st.n >= self._n_min:
            if best != c and (err[best] << 16) < self._ratio16 * err[c] and err[c] > self._floor16:
                st.cls = c = best
                changed = 1
            if c == best:
                st.known = 1
        s = self.bank[c]
        mc = mu_q16(s, lam)
        if mc > (1 << 10):
            st.mu_star = clamp((st.mu_f * s.mu_star16) // mc, 0, 2 << 16)
        if st.known and second >= 0:
            # 1 - (error of the model in use) / (error of the best other one), in steps of 1/full scale
            e2 = err[second] if c == best else err[best]
            st.conf = _CONF_MAX - (_CONF_MAX * err[c]) // e2 if e2 > err[c] else 0
        return changed

    def outputs(self, st: FrictionState) -> dict:
        s = self.bank[st.cls]
        return {"Surface": st.cls + 1 if st.known else 0, "LambdaStarEst": s.lam_star28 >> 12,
                "LambdaMaxEst": s.lam_max28 >> 12, "MuStarEst": clamp(st.mu_star >> (16 - _MU_FRAC), 0, 4095),
                "Confidence": st.conf}
