"""EMA (brake actuator) controller firmware: power fast terminal sliding mode (paper Eq 22-28) with the
fuzzy corrector (section 3.3, Eq 29-30), the same without the corrector, the two-stage PID of Eq 38 as
published (`pid`), or the same PID discretised the way a practitioner would (`pid-discrete`).

    ctl = make_ema(calibration_dict)
    state = ctl.init()
    state, out = ctl.step(state, inputs)   # raw integers in and out (docs/contracts.md)

Controller math is in the paper's pressure unit kg. Q formats (docs/firmware.md): pressure and z2 Q16 [kg];
rates p*', z2', s2 Q12 [kg/s]; accelerations p*'' and the bracket of Eq 27 Q8 [kg/s^2]; torque Q16 [N m];
current Q10 [A] (the bus format). The tracking differentiator keeps its states per tick (kg/tick^k).
Values int32; products and the accumulators (s2, the bracket, the differentiator's Q40 work) int64.
"""
from __future__ import annotations

import math

from firmware import signal_formats as sf
from firmware.calibration import Cal, CalibrationError, make_time, to_q
from firmware.fixedpoint import I32_MAX, I32_MIN, sat32, sat16, spow, clamp
from firmware.ema import fuzzy

VARIANTS = ("pftsmc-fuzzy", "pftsmc", "pid", "pid-discrete")
DIFFERENTIATORS = ("tracking", "filter")

_SH_PCMD = 16 - sf.PRESSURE_CMD_PRESSURE_CMD[2]      # raw Q4 kg -> Q16
_SH_PS = 16 - sf.MOTOR_FB_PRESSURE_SENSOR[2]
_W_FRAC = sf.MOTOR_FB_MOTOR_SPEED[2]                  # Q5 rad/s
_I_FRAC = sf.MOTOR_CMD_CURRENT_CMD[2]                 # Q10 A
_SIXTH30 = 178956971                                  # 1/6 in Q30
Z2_CLAMP_KG = 128                                     # |z2| in the cubic/square terms of the PFTSMC law
DZ2_CLAMP_KG_S = 32768                                # |z2'| in the bracket's products
_Z2C16 = Z2_CLAMP_KG << 16
_DZ2C12 = DZ2_CLAMP_KG_S << 12
_S2BIG = 1 << 31                                      # beyond: k2 s2 at 12 bits less (int64 range)


_S32 = 2147483647                                  # _sat_flag's symmetric int32 bound


class EmaState:
    """Preallocated controller state (mutated in place by step)."""

    __slots__ = ("x1", "x2", "x3", "x4", "p_prev", "p_ref", "integ", "dmeas", "oc_cnt", "oc_latch", "oc_hold",
                 "power_up", "k2", "tau1", "ovf", "pr_hat")

    def __init__(self) -> None:
        # differentiator of p*. kind "tracking": x1 = p* kg Q16, x2 = p*' dt kg/tick Q20, x3 = p*'' dt^2
        # kg/tick^2 Q24, x4 = p*''' dt^3 kg/tick^3 Q26. kind "filter": x1 kg Q16, x2 kg/s Q12, x3 kg/s^2 Q8.
        self.x1 = 0
        self.x2 = 0
        self.x3 = 0
        self.x4 = 0
        self.p_prev = 0    # previous p* (differentiator input is the 2-sample mean), kg Q16
        self.p_ref = 0     # p* in use (received, or ramping to 0 on command timeout), kg Q16
        self.pr_hat = 0    # the differentiator's estimate of p* at this tick, kg Q16 (pid-discrete's reference)
        self.integ = 0     # PID integrator, A Q24
        self.dmeas = 0     # pid-discrete: low-passed measured pressure rate G w_m, kg/s Q12
        self.oc_cnt = 0    # consecutive samples with |MotorCurrent| above the over-current limit (saturating)
        self.oc_latch = 0  # 1: persistent over-current, drive disabled until p* = 0 or the retry time
        self.oc_hold = 0   # steps spent latched
        self.power_up = 0  # steps since start without a valid command; -1 once one has arrived
        self.k2 = 0        # k2 in use (after the fuzzy corrector), Q16 (diagnostic)
        self.tau1 = 0      # tau1 in use, Q16 (diagnostic)
        self.ovf = 0       # count of saturation events (diagnostic)


@make_time
def tracking_gains(order: int, wo: float, dt: float) -> tuple[float, float, float, float]:
    """Correction gains (per-tick units) of the predict-correct observer of an `order`-integrator chain
    with every pole of its error dynamics at z = exp(-wo dt) (closed form of the pole placement)."""
    z = math.exp(-wo * dt)
    c = 1.0 - z
    if order == 3:
        return 1.0 - z ** 3, 1.5 * c * c * (1.0 + z), c ** 3, 0.0
    return 1.0 - z ** 4, c * c * (11.0 * z * z + 14.0 * z + 11.0) / 6.0, 2.0 * c ** 3 * (1.0 + z), c ** 4


class EmaController:
    """One EMA node: command timeout / feedback fault handling around a pressure law."""

    @make_time
    def __init__(self, calibration) -> None:
        cal = Cal(calibration, "ema calibration")
        self.variant = cal.choice("variant", VARIANTS)
        period_us = cal.integer("period_us", 100, 100_000)
        self.period_us = period_us
        dt = period_us * 1e-6
        self._dt30 = to_q(dt, 30, "period_us")
        e = "ema"
        g = cal.num(f"{e}.g_mps2", 1, 20)
        cb = cal.num(f"{e}.disc_stiffness_npm", 0, 1e12, lo_open=True)
        l0 = cal.num(f"{e}.screw_lead_m", 0, 1, lo_open=True)
        eta = cal.num(f"{e}.gear_ratio", 0, 1e4, lo_open=True)
        jm = cal.num(f"{e}.motor_inertia_kgm2", 0, 10, lo_open=True)
        bv = cal.num(f"{e}.viscous_damping_nms", 0, 10)
        kt = cal.num(f"{e}.torque_constant_nm_per_a", 0, 100, lo_open=True)
        gk = cb * l0 / (2 * math.pi * eta * g)              # kg of pressure per rad of motor (Eq 13 in kg)
        self._G16 = to_q(gk, 16, f"{e}.disc_stiffness_npm")
        self._JG32 = to_q(jm / gk, 32, f"{e}.motor_inertia_kgm2")      # N m per kg/s^2
        self._KL32 = to_q(l0 * g / (2 * math.pi * eta), 32, f"{e}.screw_lead_m")  # load torque per kg
        self._BV24 = to_q(bv, 24, f"{e}.viscous_damping_nms")
        self._INVKT16 = to_q(1 / kt, 16, f"{e}.torque_constant_nm_per_a")
        lim = "limits"
        self._imax10 = to_q(cal.num(f"{lim}.current_max_a", 0, 31.99, lo_open=True), _I_FRAC)
        self._iover10 = to_q(cal.num(f"{lim}.over_current_a", 0, 32, lo_open=True), _I_FRAC)
        self._oc_n = max(1, (cal.integer(f"{lim}.over_current_ms", 0, 10_000) * 1000 + period_us - 1) // period_us)
        self._oc_retry_n = max(1, (cal.integer(f"{lim}.over_current_retry_ms", 1, 60_000) * 1000 + period_us - 1)
                               // period_us)
        self._pmax16 = to_q(cal.num(f"{lim}.pressure_max_kg", 0, 4095, lo_open=True), 16)
        self._power_up_n = max(1, (cal.integer(f"{lim}.power_up_ms", 0, 60_000) * 1000 + period_us - 1) // period_us)
        self._ramp16 = to_q(cal.num(f"{lim}.cmd_timeout_ramp_kg_s", 0, 1e5, lo_open=True) * dt, 16,
                            f"{lim}.cmd_timeout_ramp_kg_s")
        d = "differentiator"
        self.differentiator = cal.choice(f"{d}.kind", DIFFERENTIATORS)
        if self.differentiator == "tracking":
            order = cal.integer(f"{d}.order", 3, 4)
            wo = cal.num(f"{d}.wo_rad_s", 1, 0.5 / dt)
            self._td_g30 = tuple(to_q(gi, 30, f"{d}.wo_rad_s") for gi in tracking_gains(order, wo, dt))
            self._inv_dt16 = to_q(1 / dt, 16, "period_us")        # 1/s, Q16
            self._inv_dt2 = to_q(1 / (dt * dt), 0, "period_us")   # 1/s^2, Q0
            self._diff = self._diff_tracking
        else:
            wn = cal.num(f"{d}.wn_rad_s", 1, 0.5 / dt)
            self._wn3 = to_q(wn ** 3, 0, f"{d}.wn_rad_s")         # 1/s^3, Q0
            self._3wn2 = to_q(3 * wn * wn, 0, f"{d}.wn_rad_s")    # 1/s^2, Q0
            self._3wn = to_q(3 * wn, 0, f"{d}.wn_rad_s")          # 1/s, Q0
            self._diff = self._diff_filter
        if self.variant == "pid":
            self._pid = self._pid_gains(cal, "pid")
            self._law = self._law_pid
        elif self.variant == "pid-discrete":
            s = "pid_discrete"
            self._pid = self._pid_gains(cal, s)
            fd = cal.num(f"{s}.d_filter_hz", 0, 0.5 / dt, lo_open=True)
            self._ad30 = to_q(1 - math.exp(-2 * math.pi * fd * dt), 30, f"{s}.d_filter_hz")
            self._cref16 = to_q(cal.num(f"{s}.kd_ref_weight", 0, 1), 16, f"{s}.kd_ref_weight")
            self._law = self._law_pid_discrete
        else:
            self._make_smc(cal)
            self._law = self._law_smc

    @make_time
    def _pid_gains(self, cal: Cal, table: str):
        return tuple(tuple(to_q(cal.num(f"{table}.{k}_{st}", 0, 1e4), 16, f"{table}.{k}_{st}")
                           for k in ("kp", "ki", "kd"))
                     for st in ("rise", "fall"))

    @make_time
    def _make_smc(self, cal: Cal) -> None:
        s = "pftsmc"
        self._alpha = to_q(cal.num(f"{s}.alpha", 0, 100), 16, f"{s}.alpha")
        self._beta = to_q(cal.num(f"{s}.beta", 0, 1e4), 16, f"{s}.beta")
        self._l = cal.integer(f"{s}.l", 3, 3)     # the cube is coded explicitly (z2 |z2|^(l-1) needs odd l; paper l = 3)
        n0 = cal.integer(f"{s}.n0", 1, 99)
        m0 = cal.integer(f"{s}.m0", 1, 99)
        n = cal.integer(f"{s}.n", 1, 99)
        m = cal.integer(f"{s}.m", 1, 99)
        for key, a, b in (("n0/m0", n0, m0), ("n/m", n, m)):
            if not (a % 2 == 1 and b % 2 == 1 and a < b):
                raise CalibrationError(f"ema calibration: keys 'pftsmc.{key}' must be odd integers with numerator < denominator, got {a}/{b}")
        self._n0, self._m0, self._n, self._m = n0, m0, n, m
        k2 = cal.num(f"{s}.k2", 0, 1e4)
        tau1 = cal.num(f"{s}.tau1", 0, 1e4)
        self._k2 = to_q(k2, 16, f"{s}.k2")
        self._tau1 = to_q(tau1, 16, f"{s}.tau1")
        self._tau2 = to_q(cal.num(f"{s}.tau2", 0, 1e4), 16, f"{s}.tau2")
        eps = cal.num(f"{s}.z2_eps_kg", 1e-4, 100)
        self._eps16 = to_q(eps, 16, f"{s}.z2_eps_kg")
        # beta * (n0/m0) as Q16 and the capped |z2|^(n0/m0 - 1) at |z2| = eps
        self._beta_a = to_q(cal.num(f"{s}.beta") * n0 / m0, 16, f"{s}.beta")
        self._geps16 = spow(self._eps16, n0 - m0, m0, 16, 16)
        self._fuzzy = None
        if self.variant != "pftsmc-fuzzy":
            return
        f = "fuzzy"
        self._kz = to_q(2 / cal.num(f"{f}.z2_range_kg", 0, 1e4, lo_open=True), 16, f"{f}.z2_range_kg")
        self._kdz = to_q(2 / cal.num(f"{f}.dz2_range_kg_s", 0, 1e6, lo_open=True), 24, f"{f}.dz2_range_kg_s")
        si = cal.num(f"{f}.sigma_in", 0.01, 10)
        so = cal.num(f"{f}.sigma_out", 0.01, 10)
        rules = fuzzy.parse_rules(cal.raw(f"{f}.rules", None), "ema calibration: key 'fuzzy.rules'")
        table = fuzzy.query_table(to_q(1 / (2 * si * si), 16, f"{f}.sigma_in"),
                                  to_q(1 / (2 * so * so), 16, f"{f}.sigma_out"), rules)
        incs = []
        for name in ("dk2", "dtau1"):
            lo = cal.num(f"{f}.{name}_min", 0, 1e4, lo_open=True)      # rho_2, rho_3 of Eq 30: > 0
            hi = cal.num(f"{f}.{name}_max", lo, 1e4)
            incs.append((lo, hi))
        # Eq 30: k2 = k2* + Delta k2, tau1 = tau1* + Delta tau1, with the centroid u in [-1, 1] of the
        # output universe {-1 (S), 0 (M), 1 (B)} mapped onto [rho, Delta_max]: Delta >= rho > 0
        (r2, m2), (r3, m3) = incs
        self._fuzzy = tuple(tuple((to_q(k2 + r2 + (c[0] / 65536 + 1) / 2 * (m2 - r2), 16, f"{f}.dk2_max"),
                                   to_q(tau1 + r3 + (c[1] / 65536 + 1) / 2 * (m3 - r3), 16, f"{f}.dtau1_max"))
                                  for c in row) for row in table)
        self.fuzzy_table_q16 = table
        self.fuzzy_rules = rules

    # ------------------------------------------------------------------ API
    def init(self) -> EmaState:
        st = EmaState()
        if self.variant in ("pftsmc", "pftsmc-fuzzy"):
            st.k2, st.tau1 = self._k2, self._tau1
        return st

    def step(self, st: EmaState, inputs):
        valid = inputs["valid"]
        fb = inputs["MOTOR_FB"]
        ps_raw = fb["PressureSensor"]
        cur_raw = fb["MotorCurrent"]
        flt_to = 0 if valid["PRESSURE_CMD"] else 1
        flt_fb = 0 if valid["MOTOR_FB"] else 1
        if st.power_up >= 0:
            # no command yet since start is not a timeout (the ABS's first frame is on its way), until
            # power_up_ms have passed without one
            if not flt_to:
                st.power_up = -1
            elif st.power_up < self._power_up_n:
                st.power_up += 1
        flt_to_rep = flt_to if st.power_up < 0 or st.power_up >= self._power_up_n else 0
        if flt_to:
            # hold and ramp the last command to 0
            pr = st.p_ref - self._ramp16
            st.p_ref = pr if pr > 0 else 0
        else:
            st.p_ref = inputs["PRESSURE_CMD"]["PressureCmd"] << _SH_PCMD
        p_ref = st.p_ref
        if p_ref > self._pmax16:
            p_ref = self._pmax16
        # The differentiator's input is the mean of the last two samples: p* arrives every 2 ms and is held
        # for two 1 ms ticks; the 2-sample mean of that staircase is the sampled ramp one tick late, without
        # the 500 Hz ripple of the staircase.
        p_in = (p_ref + st.p_prev) >> 1
        st.p_prev = p_ref
        st.pr_hat, vel12, acc8 = self._diff(st, p_in)
        # persistent over-current: latched after over_current_ms above the limit; released only once the
        # command in use is 0 (pilot released the pedal, or the timeout ramp reached 0) and the current is
        # no longer persistently above the limit
        if flt_fb:
            st.oc_cnt = 0                      # no current measurement
        elif cur_raw > self._iover10 or -cur_raw > self._iover10:
            if st.oc_cnt < self._oc_n:
                st.oc_cnt += 1
        else:
            st.oc_cnt = 0
        if st.oc_cnt >= self._oc_n and not st.oc_latch:
            st.oc_latch = 1
            st.oc_hold = 0
        elif st.oc_latch:
            # Released by a zero command once the current is back, or, so that a protection trip never
            # loses braking for good while the pedal is held, retried after over_current_retry_ms (a real
            # short trips again over_current_ms later).
            st.oc_hold += 1
            if (st.p_ref == 0 and st.oc_cnt < self._oc_n) or st.oc_hold >= self._oc_retry_n:
                st.oc_latch = 0
                st.oc_cnt = 0
        if flt_fb or st.oc_latch:
            i10 = 0
            enable = 0
            st.integ = 0
        else:
            p16 = ps_raw << _SH_PS
            w_raw = fb["MotorSpeed"]
            i10 = self._law(st, p16, p_ref, w_raw, vel12, acc8)
            enable = 1
        out = {
            "MOTOR_CMD": {"CurrentCmd": sat16(i10), "DriveEnable": enable},
            "EMA_STATUS": {"PressureFb": ps_raw, "MotorCurrent": cur_raw,
                           "FltCmdTimeout": flt_to_rep, "FltMotorFb": flt_fb,
                           "FltOverCurrent": st.oc_latch,
                           "FltOverPressure": 1 if (ps_raw << _SH_PS) > self._pmax16 else 0},
        }
        return st, out

    # ------------------------------------------------------------------ differentiators
    def _diff_tracking(self, st: EmaState, p_in: int) -> tuple[int, int, int]:
        """Tracking differentiator: predict-correct observer of p* as an `order`-integrator chain (jerk
        held constant over a tick), states per tick, worked in Q40 kg/tick^k with int64. Returns p*
        (kg Q16), p*' (kg/s Q12) and p*'' (kg/s^2 Q8) one tick ahead of the estimate, which undoes the
        tick of delay of the 2-sample mean."""
        g1, g2, g3, g4 = self._td_g30
        x4 = st.x4
        j = x4 << 14
        a = st.x3 << 16
        v = (st.x2 << 20) + a + (j >> 1)                              # predict: v + a + j/2
        x = (st.x1 << 24) + (st.x2 << 20) + (a >> 1) + ((x4 * _SIXTH30) >> 16)   # x + v + a/2 + j/6
        a += j
        r = ((p_in << 24) - x + (1 << 19)) >> 20                      # residual, kg Q20
        x += (g1 * r) >> 10
        v += (g2 * r) >> 10
        a += (g3 * r) >> 10
        j += (g4 * r) >> 10
        x1 = (x + (1 << 23)) >> 24
        x2 = (v + (1 << 19)) >> 20
        x3 = (a + (1 << 15)) >> 16
        x4 = (j + (1 << 13)) >> 14
        if -_S32 <= x1 <= _S32 and -_S32 <= x2 <= _S32 and -_S32 <= x3 <= _S32 and -_S32 <= x4 <= _S32:
            st.x1, st.x2, st.x3, st.x4 = x1, x2, x3, x4
        else:                                      # stored as int32: saturated, counted
            (st.x1, o1), (st.x2, o2), (st.x3, o3), (st.x4, o4) = (_sat_flag(x1), _sat_flag(x2), _sat_flag(x3),
                                                                  _sat_flag(x4))
            st.ovf += o1 + o2 + o3 + o4
        # one tick ahead: p*' dt = v + a + j/2, p*'' dt^2 = a + j (Q40), scaled by 1/dt, 1/dt^2
        vel12 = ((((v + a + (j >> 1)) >> 20) * self._inv_dt16) + (1 << 23)) >> 24
        acc8 = ((((a + j) >> 16) * self._inv_dt2) + (1 << 15)) >> 16
        pos16 = (x + v + (a >> 1) + ((j >> 14) * _SIXTH30 >> 16) + (1 << 23)) >> 24
        if not (I32_MIN <= vel12 <= I32_MAX and I32_MIN <= acc8 <= I32_MAX and I32_MIN <= pos16 <= I32_MAX):
            vel12, acc8, pos16 = sat32(vel12), sat32(acc8), sat32(pos16)
        return pos16, vel12, acc8

    def _diff_filter(self, st: EmaState, p_in: int) -> tuple[int, int, int]:
        """Filtered differentiator (s + wn)^3: x1 ~ p*, x2 ~ p*', x3 ~ p*'' (3/wn of lag; kept to
        reproduce the earlier results, docs/firmware.md)."""
        jerk = ((self._wn3 * (p_in - st.x1)) >> 12) - ((self._3wn2 * st.x2) >> 8) - ((self._3wn * st.x3) >> 4)  # Q4
        st.x3 = sat32(st.x3 + ((jerk * self._dt30 + (1 << 25)) >> 26))                  # kg/s^2 Q8
        st.x2 = sat32(st.x2 + ((st.x3 * self._dt30 + (1 << 25)) >> 26))                # kg/s Q12
        st.x1 = sat32(st.x1 + ((st.x2 * self._dt30 + (1 << 25)) >> 26))                # kg Q16
        return st.x1, st.x2, st.x3

    # ------------------------------------------------------------------ laws
    def _law_smc(self, st: EmaState, p16: int, pr16: int, w_raw: int, dpr12: int, ddpr8: int) -> int:
        """T_e* of Eq 27 (as current T_e*/k_T, Q10 A). s2 and the bracket are int64 accumulators; the
        cubic and square terms take z2 clamped to +-Z2_CLAMP_KG and the bracket's products z2' clamped to
        +-DZ2_CLAMP_KG_S (far beyond the current limit, they keep every int64 product in range), the power
        term s2 within int32, and only the bracket is saturated (flagged): a saturation never reverses the
        command's sign."""
        z2 = p16 - pr16                                                        # kg Q16
        dz2 = sat32(((self._G16 * w_raw) >> (_W_FRAC + 4)) - dpr12)            # Eq 22, kg/s Q12
        az = z2 if z2 >= 0 else -z2
        zc = -_Z2C16 if z2 < -_Z2C16 else (_Z2C16 if z2 > _Z2C16 else z2)      # clamp, inline (every step)
        zsq = (zc * zc) >> 16                                                   # z2^2, kg^2 Q16
        pw = spow(az, self._n0, self._m0, 16, 16)                               # |z2|^(n0/m0) Q16
        sz = pw if z2 >= 0 else -pw
        # s2 = z2' + alpha z2^3 + beta sig(z2)^(n0/m0)   (Eq 24), kg/s Q12 (int64)
        s2 = dz2 + ((((zsq * zc) >> 24) * self._alpha) >> 12) + ((sz * self._beta) >> 20)
        if self._fuzzy is not None:
            iz = (z2 * self._kz + (1 << 31)) >> 32
            iz = 0 if iz < -2 else (4 if iz > 2 else iz + 2)
            idz = (dz2 * self._kdz + (1 << 35)) >> 36
            idz = 0 if idz < -2 else (4 if idz > 2 else idz + 2)
            k2, tau1 = self._fuzzy[idz][iz]
            st.k2, st.tau1 = k2, tau1
        else:
            k2, tau1 = self._k2, self._tau1
        dzc = -_DZ2C12 if dz2 < -_DZ2C12 else (_DZ2C12 if dz2 > _DZ2C12 else dz2)
        # d/dt sig(z2)^(n0/m0) = (n0/m0) |z2|^(n0/m0 - 1) z2', |z2| floored at eps (singular at 0)
        g16 = ((pw << 16) + (az >> 1)) // az if az > self._eps16 else self._geps16
        # bracket of Eq 27 in kg/s^2 Q8: p*'' - alpha l z2^2 z2' - beta a |z2|^(a-1) z2' - k2 s2 - tau s2^(n/m)
        br = ddpr8
        br -= ((((3 * self._alpha * zsq) >> 16) >> 8) * dzc) >> 12
        br -= (((self._beta_a * g16) >> 24) * dzc) >> 12
        br -= (k2 * s2) >> 20 if -_S2BIG < s2 < _S2BIG else (k2 * (s2 >> 12)) >> 8
        br -= ((tau1 + self._tau2) * spow(sat32(s2), self._n, self._m, 12, 8)) >> 16
        br, o = _sat_flag(br)
        st.ovf += o
        # T_e* = B_v w + L0/(2 pi eta) p + (J/G) bracket, N m Q16
        t16 = ((self._BV24 * w_raw) >> (_W_FRAC + 8)) + ((self._KL32 * p16) >> 32) + ((br * self._JG32) >> 24)
        i10 = (t16 * self._INVKT16) >> 22
        return clamp(i10, -self._imax10, self._imax10)

    def _law_pid(self, st: EmaState, p16: int, pr16: int, w_raw: int, dpr12: int, ddpr8: int) -> int:
        """Two-stage PID of Eq 38 as published (rising / falling p*), current in A from the error in kg:
        D on the error rate e' = p*' - G w_m, no filter, integrator clamped to the current limit."""
        e16 = pr16 - p16
        de12 = dpr12 - ((self._G16 * w_raw) >> (_W_FRAC + 4))                    # e' = p*' - p', Q12
        kp, ki, kd = self._pid[0] if dpr12 >= 0 else self._pid[1]
        integ = st.integ + ((((ki * e16) >> 16) * self._dt30) >> 22)            # A Q24
        lim24 = self._imax10 << 14
        integ = clamp(integ, -lim24, lim24)
        st.integ = integ
        i10 = ((kp * e16) >> 22) + ((kd * de12) >> 18) + (integ >> 14)
        return clamp(i10, -self._imax10, self._imax10)

    def _law_pid_discrete(self, st: EmaState, p16: int, pr16: int, w_raw: int, dpr12: int, ddpr8: int) -> int:
        """The practitioner's discrete PID on the error to the reference reconstructed from its samples
        (the differentiator's p* at this tick: no 500 Hz staircase in the P term), D on the low-passed
        measured pressure rate G w_m with the reference rate weighted by c (c = 0: pure D on measurement,
        no derivative kick), integrator that
        may not integrate the output beyond the current limit (conditional-integration anti-windup, a
        continuous clamp), stages of Eq 38 chosen on the sign of p*'."""
        e16 = st.pr_hat - p16
        meas12 = (self._G16 * w_raw) >> (_W_FRAC + 4)                           # p' = G w_m, kg/s Q12
        st.dmeas = dm = st.dmeas + ((self._ad30 * (meas12 - st.dmeas) + (1 << 29)) >> 30)
        de12 = ((self._cref16 * dpr12) >> 16) - dm
        kp, ki, kd = self._pid[0] if dpr12 >= 0 else self._pid[1]
        pd10 = ((kp * e16) >> 22) + ((kd * de12) >> 18)
        lim = self._imax10
        hi = (lim - pd10) << 14                                                  # I that puts P+D+I at +limit
        lo = (-lim - pd10) << 14
        old = st.integ
        integ = old + ((((ki * e16) >> 16) * self._dt30) >> 22)                 # A Q24
        # integrate only inside the window that keeps P+D+I within the limit (never pushed out of it either)
        integ = clamp(integ, lo if lo < old else old, hi if hi > old else old)
        st.integ = integ = clamp(integ, -lim << 14, lim << 14)
        return clamp(pd10 + (integ >> 14), -lim, lim)


def _sat_flag(x: int) -> tuple[int, int]:
    if x > 2147483647:
        return 2147483647, 1
    if x < -2147483647:
        return -2147483647, 1
    return x, 0


@make_time
def make_ema(calibration) -> EmaController:
    """Validate the EMA calibration dict and build the controller (variant from key 'variant')."""
    return EmaController(calibration)
