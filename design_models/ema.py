"""Float design model of the EMA controller (firmware/ema): Eq 22-30, Eq 38 and the discrete PID in float."""
from __future__ import annotations

import functools
import math

from firmware import signal_formats as sf
from firmware.ema import DZ2_CLAMP_KG_S, Z2_CLAMP_KG, tracking_gains
from firmware.ema.fuzzy import RULES, parse_rules


S2_MAX = (2**31 - 1) / 2**12      # s2 of the power term within int32 Q12, kg/s
BR_MAX = (2**31 - 1) / 2**8       # bracket saturation, int32 Q8, kg/s^2


def _dec(raw, fmt):
    return raw / (1 << fmt[2])


def spow(x, a):
    return math.copysign(abs(x) ** a, x) if x != 0 else 0.0


@functools.lru_cache(maxsize=4096)
def fuzzy_infer(z_n, dz_n, sigma_in, sigma_out, rules=RULES):
    """Min-max inference + centroid (Eq 29) at quantised normalised inputs -> (dk2, dtau1) in [-1, 1]."""
    cin = (-1.0, -0.5, 0.0, 0.5, 1.0)
    cout = (-1.0, 0.0, 1.0)
    g = lambda x, c, s: math.exp(-(x - c) ** 2 / (2 * s * s))
    agg = [[0.0] * 3, [0.0] * 3]
    for row in range(5):
        for col in range(5):
            w = min(g(z_n, cin[col], sigma_in), g(dz_n, cin[row], sigma_in))
            for k in range(2):
                for u in range(3):
                    agg[k][u] = max(agg[k][u], min(w, g(cout[u], cout[rules[row][col][k]], sigma_out)))
    return tuple(sum(c * a for c, a in zip(cout, ag)) / sum(ag) for ag in agg)


def quantise(x):
    """Nearest element of {-1, -0.5, 0, 0.5, 1} of a clipped normalised input."""
    return min(max(math.floor(2 * x + 0.5), -2), 2) / 2


class EmaDesignState:
    def __init__(self):
        self.x1 = self.x2 = self.x3 = self.x4 = 0.0   # as the firmware's (tracking: per tick; filter: per s)
        self.p_prev = 0.0
        self.p_ref = 0.0
        self.integ = 0.0
        self.dmeas = 0.0
        self.oc_cnt = 0
        self.oc_latch = 0
        self.oc_hold = 0


class EmaDesign:
    def __init__(self, cal: dict):
        self.variant = cal["variant"]
        self.dt = cal["period_us"] * 1e-6
        e = cal["ema"]
        self.G = e["disc_stiffness_npm"] * e["screw_lead_m"] / (2 * math.pi * e["gear_ratio"] * e["g_mps2"])
        self.JG = e["motor_inertia_kgm2"] / self.G
        self.KL = e["screw_lead_m"] * e["g_mps2"] / (2 * math.pi * e["gear_ratio"])
        self.bv, self.kt = e["viscous_damping_nms"], e["torque_constant_nm_per_a"]
        lim = cal["limits"]
        self.imax, self.pmax = lim["current_max_a"], lim["pressure_max_kg"]
        self.iover = lim["over_current_a"]
        self.oc_n = max(1, math.ceil(lim["over_current_ms"] * 1000 / cal["period_us"]))
        self.oc_retry_n = max(1, math.ceil(lim["over_current_retry_ms"] * 1000 / cal["period_us"]))
        self.ramp = lim["cmd_timeout_ramp_kg_s"] * self.dt
        d = cal["differentiator"]
        self.diff_kind = d["kind"]
        if self.diff_kind == "tracking":
            self.td_g = tracking_gains(d["order"], d["wo_rad_s"], self.dt)
        else:
            self.wn = d["wn_rad_s"]
        if self.variant in ("pid", "pid-discrete"):
            p = cal["pid" if self.variant == "pid" else "pid_discrete"]
            self.pid = [(p[f"kp_{s}"], p[f"ki_{s}"], p[f"kd_{s}"]) for s in ("rise", "fall")]
            if self.variant == "pid-discrete":
                self.ad = 1 - math.exp(-2 * math.pi * p["d_filter_hz"] * self.dt)
                self.cref = p["kd_ref_weight"]
        else:
            s = cal["pftsmc"]
            self.alpha, self.beta = s["alpha"], s["beta"]
            self.a0, self.a1 = s["n0"] / s["m0"], s["n"] / s["m"]
            self.k2, self.tau1, self.tau2, self.eps = s["k2"], s["tau1"], s["tau2"], s["z2_eps_kg"]
            self.fz = cal["fuzzy"] if self.variant == "pftsmc-fuzzy" else None
            if self.fz is not None:
                self.rules = parse_rules(self.fz.get("rules"))

    def init(self):
        return EmaDesignState()

    def gains(self, z2, dz2):
        """k2, tau1 of Eq 30: the centroid u in [-1, 1] mapped onto the increments [rho, Delta_max]."""
        if self.fz is None:
            return self.k2, self.tau1
        f = self.fz
        uk, ut = fuzzy_infer(quantise(z2 / f["z2_range_kg"]), quantise(dz2 / f["dz2_range_kg_s"]),
                             f["sigma_in"], f["sigma_out"], self.rules)
        dk2 = f["dk2_min"] + (uk + 1) / 2 * (f["dk2_max"] - f["dk2_min"])
        dtau = f["dtau1_min"] + (ut + 1) / 2 * (f["dtau1_max"] - f["dtau1_min"])
        return self.k2 + dk2, self.tau1 + dtau

    def differentiate(self, st, p_in):
        """(p*, p*', p*'') from the 2-sample mean p_in; the tracking kind's outputs are one tick ahead."""
        dt = self.dt
        if self.diff_kind == "tracking":
            g1, g2, g3, g4 = self.td_g
            x, v, a, j = st.x1, st.x2, st.x3, st.x4
            x, v, a = x + v + a / 2 + j / 6, v + a + j / 2, a + j
            r = p_in - x
            st.x1, st.x2, st.x3, st.x4 = x + g1 * r, v + g2 * r, a + g3 * r, j + g4 * r
            x, v, a, j = st.x1, st.x2, st.x3, st.x4
            return x + v + a / 2 + j / 6, (v + a + j / 2) / dt, (a + j) / (dt * dt)
        wn = self.wn
        jerk = wn ** 3 * (p_in - st.x1) - 3 * wn * wn * st.x2 - 3 * wn * st.x3
        st.x3 += jerk * dt
        st.x2 += st.x3 * dt
        st.x1 += st.x2 * dt
        return st.x1, st.x2, st.x3

    def law_smc(self, p, pr, w, dpr, ddpr):
        z2 = p - pr
        dz2 = self.G * w - dpr
        zc = min(max(z2, -Z2_CLAMP_KG), Z2_CLAMP_KG)          # the firmware's int64 ranges (firmware/ema)
        s2 = dz2 + self.alpha * zc ** 3 + self.beta * spow(z2, self.a0)
        k2, tau1 = self.gains(z2, dz2)
        az = max(abs(z2), self.eps)
        dzc = min(max(dz2, -DZ2_CLAMP_KG_S), DZ2_CLAMP_KG_S)
        s2p = min(max(s2, -S2_MAX), S2_MAX)
        br = ddpr - 3 * self.alpha * zc * zc * dzc - self.beta * self.a0 * az ** (self.a0 - 1) * dzc \
            - k2 * s2 - (tau1 + self.tau2) * spow(s2p, self.a1)
        br = min(max(br, -BR_MAX), BR_MAX)
        t = self.bv * w + self.KL * p + self.JG * br
        return min(max(t / self.kt, -self.imax), self.imax)

    def law_pid(self, st, p, pr, w, dpr):
        e = pr - p
        de = dpr - self.G * w
        kp, ki, kd = self.pid[0] if dpr >= 0 else self.pid[1]
        st.integ = min(max(st.integ + ki * e * self.dt, -self.imax), self.imax)
        return min(max(kp * e + kd * de + st.integ, -self.imax), self.imax)

    def law_pid_discrete(self, st, p, pr_hat, w, dpr):
        e = pr_hat - p
        st.dmeas += self.ad * (self.G * w - st.dmeas)
        kp, ki, kd = self.pid[0] if dpr >= 0 else self.pid[1]
        pd = kp * e + kd * (self.cref * dpr - st.dmeas)
        lim = self.imax
        old = st.integ
        integ = min(max(old + ki * e * self.dt, min(-lim - pd, old)), max(lim - pd, old))
        st.integ = integ = min(max(integ, -lim), lim)
        return min(max(pd + integ, -lim), lim)

    def step(self, st, inputs):
        valid = inputs["valid"]
        fb = inputs["MOTOR_FB"]
        if valid["PRESSURE_CMD"]:
            st.p_ref = _dec(inputs["PRESSURE_CMD"]["PressureCmd"], sf.PRESSURE_CMD_PRESSURE_CMD)
        else:
            st.p_ref = max(0.0, st.p_ref - self.ramp)
        pr = min(st.p_ref, self.pmax)
        p_in = 0.5 * (pr + st.p_prev)
        st.p_prev = pr
        pr_hat, dpr, ddpr = self.differentiate(st, p_in)
        self.last_dpr = dpr            # (for tests: the PID stage and the fuzzy input depend on it)
        if not valid["MOTOR_FB"]:
            st.oc_cnt = 0
        elif abs(_dec(fb["MotorCurrent"], sf.MOTOR_FB_MOTOR_CURRENT)) > self.iover:
            st.oc_cnt = min(st.oc_cnt + 1, self.oc_n)
        else:
            st.oc_cnt = 0
        if st.oc_cnt >= self.oc_n and not st.oc_latch:
            st.oc_latch, st.oc_hold = 1, 0
        elif st.oc_latch:
            st.oc_hold += 1
            if (st.p_ref == 0.0 and st.oc_cnt < self.oc_n) or st.oc_hold >= self.oc_retry_n:
                st.oc_latch, st.oc_cnt = 0, 0
        if not valid["MOTOR_FB"] or st.oc_latch:
            st.integ = 0.0
            return st, {"i_cmd_a": 0.0, "enable": 0}
        p = _dec(fb["PressureSensor"], sf.MOTOR_FB_PRESSURE_SENSOR)
        w = _dec(fb["MotorSpeed"], sf.MOTOR_FB_MOTOR_SPEED)
        if self.variant == "pid":
            i = self.law_pid(st, p, pr, w, dpr)
        elif self.variant == "pid-discrete":
            i = self.law_pid_discrete(st, p, pr_hat, w, dpr)
        else:
            i = self.law_smc(p, pr, w, dpr, ddpr)
        return st, {"i_cmd_a": i, "enable": 1}
