"""Float design model of the ABS controller (firmware/abs): same mode logic, Eq 15-17 in float."""
from __future__ import annotations

import math

from firmware import signal_formats as sf
from firmware.abs import ANTISKID, FAILSAFE_PILOT, LOW_SPEED_PASSTHROUGH, OFF, TOUCHDOWN_WAIT
from design_models.friction import FrictionDesign


def _dec(raw, fmt):
    return raw / (1 << fmt[2])


class AbsDesignState:
    def __init__(self):
        self.mode = TOUCHDOWN_WAIT
        self.wow_cnt = 0
        self.td_cnt = 0
        self.gnd = 0
        self.w_low = math.inf
        self.ema_ok = 0
        self.power_up = 0
        self.lam_star = 0.0
        self.qb2 = 0.0
        self.dmin = 0.0
        self.lam_r = 0.0
        self.dlam_r = 0.0
        self.integ = 0.0
        self.e_f = 0.0
        self.pilot = 0.0


class AbsDesign:
    def __init__(self, cal: dict):
        self.variant = cal["variant"]
        self.dt = cal["period_us"] * 1e-6
        v = cal["vehicle"]
        self.m, self.g, self.a, self.b, self.h = v["mass_kg"], v["g_mps2"], v["a_m"], v["b_m"], v["h_m"]
        self.n, self.r, self.iw, self.bw, self.kb = v["n_back_wheels"], v["wheel_radius_m"], v["wheel_inertia_kgm2"], v["axle_friction_nms"], v["kb_nm_per_kg"]
        self.kl = 0.5 * v["lift_coeff"] * v["air_density_kgm3"] * v["lift_area_m2"]
        self.kd = 0.5 * v["drag_coeff"] * v["air_density_kgm3"] * v["drag_area_m2"]
        self.thrust = v["residual_thrust_n"]
        self.cal, self.runway = cal, cal["runway"]
        self.floor = cal["blf"]["barrier_floor"]
        self.k1 = cal["blf"]["k1"]
        self.bvs = cal["blf"]["barrier_v_sched_mps"]
        self.bcap = cal["blf"].get("barrier_rate_max_rad_s", 0.0) * self.iw / (self.kb * self.r)
        self.wn = cal[self.variant]["ref_wn_rad_s"]
        if self.variant == "pid":
            p = cal["pid"]
            self.kp, self.ki, self.kdd = p["kp_kg"], p["ki_kg_s"], p["kd_kg_s"]
            self.dfa = 1 - math.exp(-2 * math.pi * p["d_filter_hz"] * self.dt)
            self.vs = p["v_sched_mps"]
        lg = cal["logic"]
        self.enabled = lg["enabled"]
        self.wow_n = max(1, math.ceil(lg["wow_confirm_ms"] * 1000 / cal["period_us"]))
        self.td_n = max(1, math.ceil(lg["touchdown_timeout_ms"] * 1000 / cal["period_us"]))
        self.rise = lg["spinup_rise_mps"]
        self.ema_rec_n = max(1, math.ceil(lg["ema_recovery_ms"] * 1000 / cal["period_us"]))
        self.power_up_n = max(1, math.ceil(lg["power_up_ms"] * 1000 / cal["period_us"]))
        self.spin, self.vcut, self.vhyst = lg["spinup_ratio"], lg["v_cutout_mps"], lg["v_cutout_hyst_mps"]

    def init(self):
        st = AbsDesignState()
        st.mode = TOUCHDOWN_WAIT if self.enabled else OFF
        st.ema_ok = self.ema_rec_n
        st.fr = FrictionDesign(self.cal, self.runway, {"n": self.n, "r": self.r, "kb": self.kb, "bw": self.bw,
                                                         "iw": self.iw, "a": self.a, "b": self.b, "h": self.h,
                                                         "mg": self.m * self.g, "kl": self.kl}, self.dt)
        self.set_slip_targets(st, *st.fr.targets)
        return st

    def set_slip_targets(self, st, lam_star, lam_max):
        st.lam_star = lam_star
        if st.lam_r > lam_star:
            st.lam_r, st.dlam_r = lam_star, 0.0
        st.qb2 = (lam_max - lam_star) ** 2
        st.dmin = st.qb2 * self.floor

    def f1_pressure(self, st, lam, v, w):
        """(Vx I_w / (k_b r)) * (-f1(lambda)) of Eq 8, i.e. the pressure that balances the model of the surface in
        use (the calibration's runway, or the friction estimator's choice)."""
        mu = st.fr.mu_model(st.fr.cls, lam)
        w_net = max(0.0, self.m * self.g - self.kl * v * v)
        nb = w_net * self.a / (self.n * (self.a + self.b + mu * self.h))
        forces = self.n * mu * nb + self.kd * v * v - self.thrust
        return (self.r / self.kb) * mu * nb - (self.bw / self.kb) * w + self.iw / (self.kb * self.r * self.m) * (1 - lam) * forces

    def barrier_sched(self, v, qb2):
        """min(1, Vx / barrier_v_sched_mps, Vx q_b^2 I_w w_max / (k_b r)); 1 for the paper's unscheduled law."""
        s = min(1.0, v / self.bvs) if self.bvs > 0 else 1.0
        return min(s, v * qb2 * self.bcap) if self.bcap > 0 else s

    def law_blf(self, st, lam, v, w):
        self._ref(st)
        z1 = lam - st.lam_r
        d = max(st.qb2 - z1 * z1, st.dmin)
        bracket = -d * self.k1 * z1 + st.dlam_r
        return self.f1_pressure(st, lam, v, w) + v * self.iw / (self.kb * self.r) * bracket - z1 / d * self.barrier_sched(v, st.qb2)

    def law_pid(self, st, lam, v, w, pilot):
        self._ref(st)
        e = st.lam_r - lam
        e_old = st.e_f
        st.e_f = e_old + (e - e_old) * self.dfa
        sched = v / self.vs if self.vs > 0 else 1.0
        pd = (self.kp * e + self.kdd / self.dt * (st.e_f - e_old)) * sched
        integ = st.integ + self.ki * self.dt * e * sched
        st.integ = min(max(integ, -pd), pilot - pd)
        return pd + st.integ

    def _ref(self, st):
        acc = self.wn ** 2 * (st.lam_star - st.lam_r) - 2 * self.wn * st.dlam_r
        st.dlam_r += acc * self.dt
        st.lam_r += st.dlam_r * self.dt

    def _touchdown(self, st, ws_ok, ac_ok, wow, wr_min, v):
        if ac_ok:
            st.wow_cnt = min(st.wow_cnt + 1, self.wow_n) if wow else 0
            if st.wow_cnt >= self.wow_n:
                st.td_cnt = min(st.td_cnt + 1, self.td_n)
                if st.td_cnt >= self.td_n or (ws_ok and wr_min >= self.spin * v):
                    st.gnd = 1
            else:
                st.td_cnt = 0
                st.gnd = 0
            st.w_low = wr_min if ws_ok else math.inf
        elif not st.gnd and ws_ok:
            if wr_min < st.w_low:
                st.w_low = wr_min
            elif wr_min - st.w_low >= self.rise:
                st.gnd = 1
        return st.gnd

    def step(self, st, inputs):
        valid = inputs["valid"]
        if valid["PILOT_BRAKE"]:
            st.pilot = _dec(inputs["PILOT_BRAKE"]["PilotDemand"], sf.PILOT_BRAKE_PILOT_DEMAND)
        pilot = st.pilot
        es = inputs["EMA_STATUS"]
        ema_bad = not valid["EMA_STATUS"] or any(es.get(k, 0) for k in ("FltCmdTimeout", "FltMotorFb", "FltOverCurrent", "FltOverPressure"))
        ws_ok, ac_ok = valid["WHEEL_SPEED"], valid["AIRCRAFT_SPEED"]
        inputs_ok = ws_ok and ac_ok and valid["EMA_STATUS"]
        if st.power_up >= 0:
            st.power_up = -1 if inputs_ok else min(st.power_up + 1, self.power_up_n + 1)
        powering_up = 0 < st.power_up <= self.power_up_n
        if ema_bad:
            if not powering_up:
                st.ema_ok = 0
        else:
            st.ema_ok = min(st.ema_ok + 1, self.ema_rec_n)
        ws, ac = inputs["WHEEL_SPEED"], inputs["AIRCRAFT_SPEED"]
        v = _dec(ac["Vx"], sf.AIRCRAFT_SPEED_VX)
        w1, w2 = _dec(ws["Omega1"], sf.WHEEL_SPEED_OMEGA1), _dec(ws["Omega2"], sf.WHEEL_SPEED_OMEGA2)
        wr_min = min(w1, w2) * self.r
        lam = min(max((v - wr_min) / v, -1.0), 1.0) if v > 0.5 else 0.0
        gnd = self._touchdown(st, ws_ok, ac_ok, ac["WeightOnWheels"], wr_min, v)
        mode = st.mode
        if not self.enabled:
            mode = OFF
        elif powering_up or not gnd:
            mode = TOUCHDOWN_WAIT
        elif not (ws_ok and ac_ok) or st.ema_ok < self.ema_rec_n:
            mode = FAILSAFE_PILOT
        elif mode in (ANTISKID, LOW_SPEED_PASSTHROUGH):
            if mode == ANTISKID and v < self.vcut:
                mode = LOW_SPEED_PASSTHROUGH
            elif mode == LOW_SPEED_PASSTHROUGH and v > self.vcut + self.vhyst:
                mode = ANTISKID
                self._enter(st, lam)
        elif wr_min >= self.spin * v:
            if v < self.vcut:
                mode = LOW_SPEED_PASSTHROUGH
            else:
                mode = ANTISKID
                self._enter(st, lam)
        else:
            mode = TOUCHDOWN_WAIT
        st.mode = mode
        wr1, wr2 = w1 * self.r, w2 * self.r
        if st.fr.step(mode == ANTISKID, v, w1, w2, _dec(es["PressureFb"], sf.EMA_STATUS_PRESSURE_FB)):
            self.set_slip_targets(st, *st.fr.targets)
        if mode == ANTISKID:
            w = 0.5 * (w1 + w2)
            p = self.law_blf(st, lam, v, w) if self.variant == "blf" else self.law_pid(st, lam, v, w, pilot)
        elif mode == TOUCHDOWN_WAIT:
            p = 0.0
        else:
            p = pilot
        p = min(max(p, 0.0), pilot)
        return st, {"p_cmd_kg": p, "mode": mode, "slip": lam, "slip_ref": st.lam_r, "surface": st.fr.cls,
                    "mu": st.fr.mu, "mu_star": st.fr.mu_star_est}

    def _enter(self, st, lam):
        st.lam_r = min(max(lam, 0.0), st.lam_star)
        st.dlam_r = 0.0
        st.integ = 0.0
        st.e_f = 0.0
