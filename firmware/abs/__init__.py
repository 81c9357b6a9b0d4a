"""ABS (anti-skid) controller firmware: BLF backstepping slip control (paper Eq 15-17) or a PID baseline.

    ctl = make_abs(calibration_dict)      # validates, converts to Q integers once
    state = ctl.init()
    state, out = ctl.step(state, inputs)  # raw integers in and out (docs/contracts.md)

Q formats (docs/firmware.md has the full table): speeds, slip, forces, pressures Q16 in int32 with
int64 products; the slip reference and its rate Q28; dimensionless model coefficients Q24.
"""
from __future__ import annotations

from firmware import signal_formats as sf
import math

from firmware.calibration import Cal, CalibrationError, make_time, to_q
from firmware.fixedpoint import exp_q, satu16, sat32, clamp, I32_MAX
from firmware.abs.friction import FrictionEstimator

# ABS_STATUS.Mode value table (DBC VAL_)
TOUCHDOWN_WAIT = 0
ANTISKID = 1
LOW_SPEED_PASSTHROUGH = 2
FAILSAFE_PILOT = 3
OFF = 4

VARIANTS = ("blf", "pid")

# raw -> Q16 shifts, from the DBC's formats
_SH_VX = 16 - sf.AIRCRAFT_SPEED_VX[2]             # Q8 m/s -> Q16
_SH_P = 16 - sf.PILOT_BRAKE_PILOT_DEMAND[2]       # Q4 kg -> Q16
_SH_PCMD = 16 - sf.PRESSURE_CMD_PRESSURE_CMD[2]   # Q16 kg -> Q4 raw
_W_FRAC = sf.WHEEL_SPEED_OMEGA1[2]                # Q6 rad/s
_SLIP_SH = 16 - sf.ABS_STATUS_SLIP[2]             # 0
_V_MIN16 = 1 << 15                                # 0.5 m/s: below, slip is reported 0
_WR_HALF = 1 << (_W_FRAC + 7)
_REF_FRAC = 28                                    # slip reference and its rate: Q28 (int32, +-8)
_RL_V16 = 10 << 16                                # rolling-radius learning: above 10 m/s (1 LSB of Omega = 0.01 %)
_RL_P_RAW = 1 << (16 - _SH_P)                     # and below 1 kg of pressure feedback (no brake torque)


class AbsState:
    """Preallocated controller state (mutated in place by step)."""

    __slots__ = ("mode", "wow_cnt", "td_cnt", "gnd", "w_low", "ema_ok", "power_up", "lam_star", "qb2", "dmin", "bgain",
                 "lam_r", "dlam_r", "integ", "e_f", "pilot", "ovf", "fr", "r1", "r2", "rl", "rl_v", "rl_w1", "rl_w2")

    def __init__(self) -> None:
        self.mode = TOUCHDOWN_WAIT
        self.wow_cnt = 0       # consecutive WOW samples (saturating at the confirm count)
        self.td_cnt = 0        # samples since WOW was confirmed (saturating at the touchdown time-out)
        self.gnd = 0           # 1: on the ground and the wheels spun up: touchdown protection lifted
        self.w_low = I32_MAX   # lowest wheel peripheral speed (Q16) while WOW is unknown and gnd = 0
        # slip targets the law reads (set_slip_targets): lambda* Q28, q_b^2 and its floor Q32
        self.lam_star = 0
        self.qb2 = 0
        self.dmin = 1
        self.bgain = 0         # barrier loop-gain cap: its factor per m/s of Vx, Q24 (0: no cap)
        self.ema_ok = 0        # consecutive samples with EMA_STATUS valid and no EMA fault bit (saturating)
        self.power_up = 0      # samples since start without all inputs valid at once; -1 once they were
        self.lam_r = 0         # slip reference, Q28
        self.dlam_r = 0        # its rate, Q28 per s
        self.integ = 0         # PID integrator, kg Q16
        self.e_f = 0           # PID filtered slip error, Q16 (for the D term)
        self.pilot = 0         # last valid pilot demand, raw
        self.ovf = 0           # count of saturation events (diagnostic)
        self.fr = None         # friction-peak estimator state (firmware.abs.friction)
        # rolling-radius learning (AbsController._learn_radius): each wheel's effective radius in use, Q24 m
        self.r1 = 0
        self.r2 = 0
        self.rl = -1           # free-rolling samples taken (-1: learning closed for this operation cycle)
        self.rl_v = 0          # their sums: aircraft speed and each wheel's nominal peripheral speed, m/s Q16
        self.rl_w1 = 0
        self.rl_w2 = 0


@make_time
def _runway(cal: Cal) -> str:
    name = cal.raw("runway")
    runways = cal.table("runways")
    if name != "auto" and name not in runways:
        raise CalibrationError(f"{cal.source}: key 'runway' must be 'auto' (estimated online) or name a table of "
                               f"[runways], one of {', '.join(map(repr, runways))}, got {name!r}")
    return name


class AbsController:
    """One ABS node: mode logic (touchdown, low speed, failsafe, pilot limit) around a slip law."""

    @make_time
    def __init__(self, calibration) -> None:
        cal = Cal(calibration, "abs calibration")
        self.variant = cal.choice("variant", VARIANTS)
        period_us = cal.integer("period_us", 100, 100_000)
        self.period_us = period_us
        dt24 = (period_us * (1 << 24) + 500_000) // 1_000_000      # dt in Q24 s
        self._dt24 = dt24
        v = "vehicle"
        m = cal.num(f"{v}.mass_kg", 1, 1e5)
        g = cal.num(f"{v}.g_mps2", 1, 20)
        a = cal.num(f"{v}.a_m", 0, 100, lo_open=True)
        b = cal.num(f"{v}.b_m", 0, 100, lo_open=True)
        h = cal.num(f"{v}.h_m", 0, 100)
        n = cal.integer(f"{v}.n_back_wheels", 1, 16)
        r = cal.num(f"{v}.wheel_radius_m", 0.01, 5)
        iw = cal.num(f"{v}.wheel_inertia_kgm2", 0, 1000, lo_open=True)
        bw = cal.num(f"{v}.axle_friction_nms", 0, 1000)
        kb = cal.num(f"{v}.kb_nm_per_kg", 0, 1000, lo_open=True)
        kl = 0.5 * cal.num(f"{v}.lift_coeff", 0, 10) * cal.num(f"{v}.air_density_kgm3", 0, 10) * cal.num(f"{v}.lift_area_m2", 0, 1000)
        kd = 0.5 * cal.num(f"{v}.drag_coeff", 0, 10) * cal.num(f"{v}.air_density_kgm3", 0, 10) * cal.num(f"{v}.drag_area_m2", 0, 1000)
        thrust = cal.num(f"{v}.residual_thrust_n", -1e5, 1e5)
        self.runway = _runway(cal)
        self._r24 = to_q(r, 24, f"{v}.wheel_radius_m")
        # the surface models: one known table, or the bank the friction-peak estimator selects from
        self.estimator = FrictionEstimator(cal, self.runway, {"n": n, "r": r, "kb": kb, "bw": bw, "iw": iw, "a": a,
                                                              "b": b, "h": h, "mg": m * g, "kl": kl}, period_us)
        self._mg16 = to_q(m * g, 16, "vehicle.mass_kg")
        self._kl16 = to_q(kl, 16)
        self._kd16 = to_q(kd, 16)
        self._thrust16 = to_q(thrust, 16)
        self._a16 = to_q(a, 16)
        self._ab16 = to_q(a + b, 16)
        self._h16 = to_q(h, 16)
        self._n = n
        self._A1 = to_q(r / kb, 24, f"{v}.kb_nm_per_kg")             # kg per N (times mu N_b)
        self._A2 = to_q(bw / kb, 24, f"{v}.axle_friction_nms")        # kg per rad/s
        self._A3 = to_q(iw / (kb * r * m), 24, f"{v}.kb_nm_per_kg")   # kg per N
        self._A4 = to_q(iw / (kb * r), 24, f"{v}.kb_nm_per_kg")       # kg s / m
        self._floor30 = max(1, to_q(cal.num("blf.barrier_floor", 0, 1, lo_open=True, hi_open=True), 30, "blf.barrier_floor"))
        sec = self.variant
        self._k1 = to_q(cal.num("blf.k1", 0, 1e4), 16, "blf.k1")
        # barrier term scaled by min(1, Vx / v): its loop gain k_b r/(Vx I_w) grows as 1/Vx (0: the paper's law)
        bvs = cal.num("blf.barrier_v_sched_mps", 0, 256)
        self._inv_bvs24 = to_q(1 / bvs, 24, "blf.barrier_v_sched_mps") if bvs > 0 else 0
        self._bvs16 = to_q(bvs, 16, "blf.barrier_v_sched_mps")
        # and capped so that its loop gain k_b r / (Vx I_w q_b^2) (rad/s) stays <= this, whatever the surface:
        # factor Vx q_b^2 I_w w_max / (k_b r) (0: no cap; docs/firmware.md "Barrier loop gain")
        wmax = cal.num("blf.barrier_rate_max_rad_s", 0, 1e4, default=0.0)
        self._bcap16 = to_q(wmax * iw / (kb * r), 16, "blf.barrier_rate_max_rad_s") if wmax > 0 else 0
        wn = cal.num(f"{sec}.ref_wn_rad_s", 0.1, 100)
        self._wn2_16 = to_q(wn * wn, 16, f"{sec}.ref_wn_rad_s")
        self._2wn16 = to_q(2 * wn, 16, f"{sec}.ref_wn_rad_s")
        if self.variant == "pid":
            self._kp = to_q(cal.num("pid.kp_kg", 0, 1e6), 8, "pid.kp_kg")            # kg per slip, Q8
            self._ki_dt = to_q(cal.num("pid.ki_kg_s", 0, 1e7) * period_us * 1e-6, 8, "pid.ki_kg_s")
            self._kd = to_q(cal.num("pid.kd_kg_s", 0, 1e5) / (period_us * 1e-6), 8, "pid.kd_kg_s")
            fc = cal.num("pid.d_filter_hz", 0.1, 1e4)
            self._dfa = to_q(1 - math.exp(-2 * math.pi * fc * period_us * 1e-6), 16, "pid.d_filter_hz")
            vs = cal.num("pid.v_sched_mps", 0, 256)
            self._inv_vs16 = to_q(1 / vs, 24, "pid.v_sched_mps") if vs > 0 else 0
        # the law in use is speed-scheduled (BLF barrier term, PID gains) or the paper's unscheduled form
        self.speed_scheduled = bool(self._inv_vs16) if self.variant == "pid" else bool(self._inv_bvs24 or self._bcap16)
        lg = "logic"
        self.enabled = cal.flag(f"{lg}.enabled")
        self._wow_n = max(1, (cal.integer(f"{lg}.wow_confirm_ms", 0, 10_000) * 1000 + period_us - 1) // period_us)
        self._spin16 = to_q(cal.num(f"{lg}.spinup_ratio", 0, 1), 16)
        # touchdown protection: pressure this long after confirmed WOW even without a seen spin-up (wheel
        # speed lost); with WOW unknown (AIRCRAFT_SPEED lost) a rise of the wheel speed by this much is spin-up
        self._td_n = max(1, (cal.integer(f"{lg}.touchdown_timeout_ms", 0, 60_000) * 1000 + period_us - 1) // period_us)
        self._rise16 = to_q(cal.num(f"{lg}.spinup_rise_mps", 0, 255, lo_open=True), 16, f"{lg}.spinup_rise_mps")
        # EMA_STATUS valid and fault-free this long before leaving FAILSAFE_PILOT (at least one sample)
        self._ema_rec_n = max(1, (cal.integer(f"{lg}.ema_recovery_ms", 0, 10_000) * 1000 + period_us - 1) // period_us)
        # power-up: no pressure until wheel and aircraft speed have been heard once, for at most this long
        self._power_up_n = max(1, (cal.integer(f"{lg}.power_up_ms", 0, 60_000) * 1000 + period_us - 1) // period_us)
        self._vcut16 = to_q(cal.num(f"{lg}.v_cutout_mps", 0, 255), 16)
        self._vhyst16 = to_q(cal.num(f"{lg}.v_cutout_hyst_mps", 0, 50), 16)
        self._law = self._law_blf if self.variant == "blf" else self._law_pid
        # rolling-radius learning (0: off, the nominal radius on both wheels; docs/firmware.md "Rolling radius")
        self._rl_max = cal.integer(f"{lg}.radius_learn_ms", 0, 10_000, default=0) * 1000 // period_us
        self._rl_min = max(1, cal.integer(f"{lg}.radius_learn_min_ms", 0, 10_000, default=8) * 1000 // period_us)
        self._rl_tol16 = to_q(cal.num(f"{lg}.radius_learn_tolerance", 0, 0.5, lo_open=True, default=0.06), 16)

    # ------------------------------------------------------------------ API
    def init(self) -> AbsState:
        st = AbsState()
        st.mode = TOUCHDOWN_WAIT if self.enabled else OFF
        st.ema_ok = self._ema_rec_n     # the EMA is taken as healthy at power-up (no 50 ms start delay)
        st.fr = self.estimator.init()
        st.r1 = st.r2 = self._r24
        st.rl = 0 if self._rl_max else -1
        s = self.estimator.bank[st.fr.cls]
        self.set_slip_targets(st, s.lam_star28, s.lam_max28)
        return st

    def set_slip_targets(self, st: AbsState, lam_star28: int, lam_max28: int) -> None:
        """The one place the slip law's targets are set: lambda* (end value of the reference) and lambda_max
        (barrier bound q_b = lambda_max - lambda*), Q28 like the reference. Integer only, so it may run in a
        step (e.g. fed by an online friction-peak estimator); init sets the calibration's runway table."""
        one = 1 << _REF_FRAC
        lam_star28 = clamp(lam_star28, 1, one - 2)
        qb = clamp(lam_max28, lam_star28 + 1, one - 1) - lam_star28
        st.lam_star = lam_star28
        if st.lam_r > lam_star28:
            st.lam_r = lam_star28      # a lowered optimum: the reference does not stay above it
            st.dlam_r = 0
        st.qb2 = (qb * qb + (1 << 23)) >> 24                               # Q32
        dmin = (st.qb2 * self._floor30) >> 30
        st.dmin = dmin if dmin > 0 else 1
        st.bgain = (self._bcap16 * st.qb2) >> 24 if self._bcap16 else 0           # Q24 per m/s

    def step(self, st: AbsState, inputs):
        valid = inputs["valid"]
        flt_pilot = 0 if valid["PILOT_BRAKE"] else 1
        if not flt_pilot:
            st.pilot = inputs["PILOT_BRAKE"]["PilotDemand"]
        pilot16 = st.pilot << _SH_P
        flt_ws = 0 if valid["WHEEL_SPEED"] else 1
        flt_ac = 0 if valid["AIRCRAFT_SPEED"] else 1
        flt_es = 0 if valid["EMA_STATUS"] else 1
        es = inputs["EMA_STATUS"]
        flt_rep = 0 if flt_es else (es.get("FltCmdTimeout", 0) | es.get("FltMotorFb", 0)
                                    | es.get("FltOverCurrent", 0) | es.get("FltOverPressure", 0))
        # power-up: until wheel speed, aircraft speed and EMA status have been valid together once (at most
        # power_up_ms), touchdown protection holds and nothing counts as a failure (the first frames of
        # every node are still on their way); past power_up_ms without them: the failsafe rules below
        if st.power_up >= 0:
            if not (flt_ws or flt_ac or flt_es):
                st.power_up = -1
            elif st.power_up <= self._power_up_n:
                st.power_up += 1
        powering_up = 0 < st.power_up <= self._power_up_n
        if flt_es or flt_rep:
            if not powering_up:
                st.ema_ok = 0
        elif st.ema_ok < self._ema_rec_n:
            st.ema_ok += 1
        ws = inputs["WHEEL_SPEED"]
        ac = inputs["AIRCRAFT_SPEED"]
        v16 = ac["Vx"] << _SH_VX
        if st.rl >= 0:
            self._learn_radius(st, flt_ws | flt_ac | flt_es, ac["WeightOnWheels"], ws["Omega1"], ws["Omega2"], v16,
                               es["PressureFb"])
        wr1 = (ws["Omega1"] * st.r1 + _WR_HALF) >> (_W_FRAC + 8)     # m/s Q16
        wr2 = (ws["Omega2"] * st.r2 + _WR_HALF) >> (_W_FRAC + 8)
        wr_min = wr1 if wr1 < wr2 else wr2
        if v16 > _V_MIN16:
            lam = sat32((((v16 - wr_min) << 16) + (v16 >> 1)) // v16)  # select-high slip, Q16
            lam = clamp(lam, -(1 << 16), 1 << 16)
        else:
            lam = 0
        gnd = self._touchdown(st, flt_ws, flt_ac, ac["WeightOnWheels"], wr_min, v16)
        mode = st.mode
        if not self.enabled:
            mode = OFF                                # anti-skid switched off: no protection, pilot braking
        elif powering_up or not gnd:
            # touchdown protection, in every mode (failsafe included): no pressure in the air or before
            # the wheels have spun up (or touchdown_timeout_ms after WOW when spin-up cannot be seen)
            mode = TOUCHDOWN_WAIT
        elif flt_ws or flt_ac:
            mode = FAILSAFE_PILOT                     # anti-skid inoperative: unmodulated pilot braking
        elif st.ema_ok < self._ema_rec_n:
            # EMA_STATUS lost or an EMA fault bit, or not yet fault-free for ema_recovery_ms:
            # anti-skid must not depend on a failed actuator loop -> unmodulated pilot braking
            mode = FAILSAFE_PILOT
        elif mode == ANTISKID or mode == LOW_SPEED_PASSTHROUGH:
            if mode == ANTISKID and v16 < self._vcut16:
                mode = LOW_SPEED_PASSTHROUGH
            elif mode == LOW_SPEED_PASSTHROUGH and v16 > self._vcut16 + self._vhyst16:
                mode = ANTISKID
                self._enter(st, lam)
        elif (wr_min << 16) >= self._spin16 * v16:
            # TOUCHDOWN_WAIT or FAILSAFE_PILOT recovering: slip control once the wheels turn at speed
            # (a wheel locked during a failsafe episode is released until it has spun up again)
            if v16 < self._vcut16:
                mode = LOW_SPEED_PASSTHROUGH
            else:
                mode = ANTISKID
                self._enter(st, lam)
        else:
            mode = TOUCHDOWN_WAIT
        st.mode = mode
        est = self.estimator
        fr = st.fr
        if est.auto and est.step(fr, mode == ANTISKID, v16, wr1, wr2, ws["Omega1"], ws["Omega2"], es["PressureFb"]):
            s = est.bank[fr.cls]
            self.set_slip_targets(st, s.lam_star28, s.lam_max28)
        if mode == ANTISKID:
            p16 = self._law(st, lam, v16, (ws["Omega1"] + ws["Omega2"]) << (15 - _W_FRAC), pilot16)
        elif mode == TOUCHDOWN_WAIT:
            p16 = 0
        else:
            p16 = pilot16
        if p16 > pilot16:
            p16 = pilot16                                                # never above the pilot's demand
        elif p16 < 0:
            p16 = 0
        out = {
            "PRESSURE_CMD": {"PressureCmd": satu16((p16 + (1 << (_SH_PCMD - 1))) >> _SH_PCMD)},
            "ABS_STATUS": {"Mode": mode, "Slip": satu16(lam >> _SLIP_SH),
                           "SlipRef": satu16((st.lam_r + (1 << 11)) >> (12 + _SLIP_SH)),
                           "FltWheelSpeed": flt_ws, "FltAircraftSpeed": flt_ac, "FltEmaStatus": flt_es,
                           "FltPilot": flt_pilot, "FltEmaReported": flt_rep},
            "ABS_FRICTION": est.outputs(fr),
        }
        return st, out

    # ------------------------------------------------------------------ internals
    def _touchdown(self, st: AbsState, flt_ws: int, flt_ac: int, wow: int, wr_min: int, v16: int) -> int:
        """Touchdown protection state (st.gnd, 1 = pressure allowed), from what is still valid:

        * AIRCRAFT_SPEED valid: WOW steady for wow_confirm_ms, then the wheels spun up (min w r >=
          spinup_ratio Vx, seen with a valid WHEEL_SPEED) or touchdown_timeout_ms after the confirmation
          (wheel speed lost: spin-up cannot be seen). WOW false ends it at once (bounce, take-off).
        * AIRCRAFT_SPEED lost (WOW and Vx unknown): the state is held (on the ground stays on the ground);
          not yet on the ground, a rise of the slower wheel by spinup_rise_mps above its lowest speed
          since then is the touchdown (a wheel is spun up by the runway, never in the air).
        """
        if not flt_ac:
            if wow:
                if st.wow_cnt < self._wow_n:
                    st.wow_cnt += 1
            else:
                st.wow_cnt = 0
            if st.wow_cnt >= self._wow_n:
                if st.td_cnt < self._td_n:
                    st.td_cnt += 1
                if st.td_cnt >= self._td_n or (not flt_ws and (wr_min << 16) >= self._spin16 * v16):
                    st.gnd = 1
            else:
                st.td_cnt = 0
                st.gnd = 0
            st.w_low = wr_min if not flt_ws else I32_MAX
        elif not st.gnd and not flt_ws:
            if wr_min < st.w_low:
                st.w_low = wr_min
            elif wr_min - st.w_low >= self._rise16:
                st.gnd = 1
        return st.gnd

    def _learn_radius(self, st: AbsState, invalid: int, wow: int, w1: int, w2: int, v16: int, p_raw: int) -> None:
        """Rolling-radius learning: each wheel's effective radius (tyre radius x tachometer gain) is the one that
        makes its peripheral speed the aircraft's over the samples in which it rolls freely on the ground before
        the first brake application of the operation cycle (weight on wheels, no pressure allowed or fed back,
        above 10 m/s). Learning closes when pressure is allowed, at WOW = 0 (a start in the air: wheels that
        spun down there and spin up at touchdown are not rolling freely) or after radius_learn_ms; a sample
        with a wheel off the aircraft's speed by more than the tolerance (braked, slipping, a wrong sensor)
        discards what was learned. The learned radii apply from radius_learn_min_ms of samples on."""
        if invalid:
            return                                   # power-up (first frames on their way) or a lost input
        if not wow or st.mode != TOUCHDOWN_WAIT or p_raw > _RL_P_RAW:
            st.rl = -1
            return
        if v16 < _RL_V16:
            return
        r24 = self._r24
        wr1 = (w1 * r24 + _WR_HALF) >> (_W_FRAC + 8)
        wr2 = (w2 * r24 + _WR_HALF) >> (_W_FRAC + 8)
        tol = (v16 * self._rl_tol16) >> 16
        if abs(wr1 - v16) > tol or abs(wr2 - v16) > tol:
            st.r1 = st.r2 = r24
            st.rl = -1
            return
        st.rl_v += v16
        st.rl_w1 += wr1
        st.rl_w2 += wr2
        st.rl += 1
        if st.rl >= self._rl_min:
            st.r1 = (r24 * st.rl_v + (st.rl_w1 >> 1)) // st.rl_w1
            st.r2 = (r24 * st.rl_v + (st.rl_w2 >> 1)) // st.rl_w2
        if st.rl >= self._rl_max:
            st.rl = -1

    def _enter(self, st: AbsState, lam16: int) -> None:
        """Start the time-varying reference at the measured slip (so z1(0) = 0 < q_b)."""
        st.lam_r = clamp(lam16 << 12, 0, st.lam_star)
        st.dlam_r = 0
        st.integ = 0
        st.e_f = 0

    def _ref(self, st: AbsState) -> None:
        """Critically damped 2nd-order reference: lam_r'' = wn^2 (lam* - lam_r) - 2 wn lam_r' (Q28)."""
        acc = (self._wn2_16 * (st.lam_star - st.lam_r) - self._2wn16 * st.dlam_r) >> 16   # Q28 /s^2
        st.dlam_r = sat32(st.dlam_r + ((acc * self._dt24 + (1 << 23)) >> 24))
        st.lam_r = sat32(st.lam_r + ((st.dlam_r * self._dt24 + (1 << 23)) >> 24))

    def _law_blf(self, st: AbsState, lam: int, v16: int, w16: int, pilot16: int) -> int:
        """p* of Eq 17 (kg Q16), with f1 of Eq 8 from the on-board model; Vx cancelled analytically."""
        self._ref(st)
        z1 = lam - ((st.lam_r + (1 << 11)) >> 12)                        # Q16
        d = st.qb2 - z1 * z1                                            # q_b^2 - z1^2, Q32
        if d < st.dmin:
            d = st.dmin
        # on-board model: mu(lambda), N_b (Eq 1), drag (Eq 2)
        sf_ = self.estimator.bank[st.fr.cls]                                          # surface model in use
        lm = clamp(lam, 0, 1 << 16)
        e = exp_q(-((sf_.c2 * lm) >> 16), 16)
        mu = ((sf_.c1 * ((1 << 16) - e)) >> 16) - ((sf_.c3 * lm) >> 16)               # Q16
        vv = (v16 * v16) >> 16                                                         # m^2/s^2 Q16
        w_net = self._mg16 - ((self._kl16 * vv) >> 16)                                 # mg - F_L, N Q16
        if w_net < 0:
            w_net = 0
        den = self._n * (self._ab16 + ((mu * self._h16) >> 16))
        nb = ((w_net * self._a16) >> 16) * 65536 // den if den > 0 else 0             # N_b, N Q16
        mu_nb = (mu * nb) >> 16
        fx = (self._kd16 * vv) >> 16
        forces = self._n * mu_nb + fx - self._thrust16                                 # n mu N_b + F_x - T
        p_f1 = ((self._A1 * mu_nb - self._A2 * w16) >> 24) + \
            ((((self._A3 * forces) >> 24) * ((1 << 16) - lam)) >> 16)
        bracket = (st.dlam_r + (1 << 11)) >> 12
        bracket -= (((d * z1) >> 32) * self._k1) >> 16                                  # slip/s Q16
        p_dyn = (((v16 * self._A4) >> 24) * bracket) >> 16
        barrier = ((z1 << 32) + (d >> 1)) // d                                          # z1/(q_b^2 - z1^2), kg Q16
        sched = 1 << 16
        if self._inv_bvs24 and v16 < self._bvs16:
            sched = (v16 * self._inv_bvs24) >> 24                                       # Vx / v_sched (Q16)
        if st.bgain:
            cap = (v16 * st.bgain) >> 24                                                # loop-gain cap (Q16)
            if cap < sched:
                sched = cap
        if sched < 1 << 16:
            barrier = (barrier * sched) >> 16
        p, o = _sat_flag(p_f1 + p_dyn - barrier)
        st.ovf += o
        return p

    def _law_pid(self, st: AbsState, lam: int, v16: int, w16: int, pilot16: int) -> int:
        """Baseline: PID on the slip error against the same reference, gains scaled by Vx/v_sched."""
        self._ref(st)
        e = ((st.lam_r + (1 << 11)) >> 12) - lam                                       # Q16
        e_f_old = st.e_f
        st.e_f = e_f_old + (((e - e_f_old) * self._dfa) >> 16)
        sched = (v16 * self._inv_vs16) >> 24 if self._inv_vs16 else 1 << 16           # Q16
        up = (self._kp * e) >> 8
        ud = (self._kd * (st.e_f - e_f_old)) >> 8
        pd = ((up + ud) * sched) >> 16
        # anti-windup: the integrator is clamped so that P + D + I stays in [0, pilot] (a continuous clamp)
        integ = st.integ + ((((self._ki_dt * e) >> 8) * sched) >> 16)
        st.integ = clamp(integ, -pd, pilot16 - pd)
        p, o = _sat_flag(pd + st.integ)
        st.ovf += o
        return p


def _sat_flag(x: int) -> tuple[int, int]:
    if x > I32_MAX:
        return I32_MAX, 1
    if x < -I32_MAX:
        return -I32_MAX, 1
    return x, 0


@make_time
def make_abs(calibration) -> AbsController:
    """Validate the ABS calibration dict and build the controller (variant from key 'variant')."""
    return AbsController(calibration)
