"""The plant: aircraft longitudinal motion (Eq 1, 2), back wheels (Eq 3, 4, 6), slip (Eq 5),
Burckhardt adhesion (Eq 37), EMA (Eq 9-13, `plant_sim.ema`) and sensors.

Integration (see docs/model.md): per step of length h (<= cfg.dt) the normal loads are solved from Eq 1
with the adhesion of the current state, then the aircraft speed and the wheel speeds are advanced together
by one linearly-implicit (Rosenbrock-Euler) step whose Jacobian holds the stabilising part of the tyre
force (d mu/d lambda clipped at >= 0), so the slip dynamics stay stable however stiff they get near
standstill; the brake torque is Coulomb friction (it stops a wheel, it never reverses it).
"""
from __future__ import annotations

import math
import random
from collections import deque
from typing import NamedTuple

from plant_sim.config import ConfigError, PlantConfig, SENSOR_NAMES
from plant_sim.ema import EMA

CSV_COLUMNS: tuple[str, ...] = (
    "t", "v_x", "omega", "slip", "mu", "n_b", "p_brake", "x",
    "omega2", "slip2", "mu2", "n_f", "t_b", "i_motor", "omega_m", "x_ema", "u_a", "wow",
)
CSV_UNITS: tuple[str, ...] = (
    "s", "m/s", "rad/s", "-", "-", "N", "kg", "m",
    "rad/s", "-", "-", "N", "N m", "A", "rad/s", "m", "V", "bool",
)


class Sensors(NamedTuple):
    """Measured values (quantised, optionally noisy and delayed)."""

    omega: tuple[float, ...]     # rad/s per back wheel (tachometers)
    v_x: float                   # m/s (INS, Assumption 3)
    wow: bool                    # weight on wheels: any back wheel load > cfg.wow_threshold
    p_sensor_kg: float           # brake clamp force (pressure) sensor, kg
    motor_current_a: float       # A
    motor_speed_rad_s: float     # rad/s


def _quant(v: float, res: float, lo: float, hi: float) -> float:
    if res > 0.0:
        v = math.floor(v / res + 0.5) * res
    if v < lo:
        return lo
    if v > hi:
        return hi
    return v


V0_MAX_MPS = 200.0      # the highest initial speed the plant accepts (Table 2's aircraft lands at 72 m/s)


class Plant:
    """Aircraft + n back wheels + one EMA. Brake demand either through the EMA (motor current command,
    `set_motor_current_cmd`) or directly at the brake (`set_brake_pressure`, EMA bypassed); the last call
    selects the mode."""

    def __init__(self, cfg: PlantConfig, v0: float = 72.0, seed: int = 0, omega0: float | None = None):
        if isinstance(v0, bool) or not isinstance(v0, (int, float)) or not math.isfinite(v0) or v0 < 0 or v0 > V0_MAX_MPS:
            raise ConfigError(f"v0 = {v0!r} m/s is not a valid initial speed; use 0 <= v0 <= {V0_MAX_MPS:g}")
        self.cfg = cfg
        c = cfg
        self.n = c.n
        self.t = 0.0
        self.v_x = float(v0)
        self.x = 0.0
        # per wheel (docs/model.md, "Per-wheel differences"): rolling radius, inertia, adhesion scale, tachometer
        wheels = [c.wheel(k) for k in range(self.n)]
        self._r = [w.r for w in wheels]
        self._iw = [w.I_w for w in wheels]
        self._mu_scale = [w.mu_scale for w in wheels]
        self._scaled_mu = any(x != 1.0 for x in self._mu_scale)
        self._tacho = [(w.omega_bias, w.omega_noise) for w in wheels]
        self.omega = [self.v_x / r if omega0 is None else float(omega0) for r in self._r]
        self.ema = EMA(cfg)
        self._mode_direct = True
        self._p_direct = 0.0     # kg
        self._i_cmd = 0.0
        self._enable = False
        # constants of the per-step path
        self._q_lift = 0.5 * c.rho_a * c.C_L * c.S_L
        self._q_drag = 0.5 * c.rho_a * c.C_D * c.S_D
        self._kb_si = c.k_b           # N m per kg (p is kept in kg)
        self._seg_x = [s.x_start for s in c.runway.segments]
        self._seg_c = [(s.c1, s.c2, s.c3) for s in c.runway.segments]
        self.stop_time: float | None = None
        self.stop_distance: float | None = None
        self._eval()
        # sensors
        sc = c.sensors
        self._quants = tuple((ch.res, ch.lo, ch.hi) for ch in (sc.omega, sc.v_x, sc.pressure, sc.motor_current,
                                                               sc.motor_speed))
        self._rng = random.Random(seed)
        chans = [getattr(c.sensors, nm) for nm in SENSOR_NAMES]
        self._sampled = any(ch.noise_std > 0 or ch.delay > 0 for ch in chans) or any(b or e for b, e in self._tacho)
        self._buf: dict[str, deque] = {}
        if self._sampled:
            raw = self._raw_measurement()
            for nm, ch in zip(SENSOR_NAMES, chans):
                self._buf[nm] = deque([raw[nm]] * (ch.delay + 1), maxlen=ch.delay + 1)
        if self.stopped:
            self.stop_time, self.stop_distance = 0.0, 0.0

    # ---------------------------------------------------------------- inputs
    def set_motor_current_cmd(self, amps: float, enable: bool = True) -> None:
        """EMA in the loop: current command to the motor drive (limited to +-I_max), drive enable."""
        self._mode_direct = False
        self._i_cmd = float(amps)
        self._enable = bool(enable)

    def set_brake_pressure(self, p_kg: float) -> None:
        """EMA bypassed: clamp force (kg) applied directly at both back brakes (negative -> 0)."""
        self._mode_direct = True
        self._p_direct = p_kg if p_kg > 0.0 else 0.0

    # ---------------------------------------------------------------- state
    @property
    def p_brake_kg(self) -> float:
        if self._mode_direct:
            return self._p_direct
        return self.ema.force_n / self.cfg.g

    @property
    def t_b(self) -> float:
        """Brake torque per back wheel, N m (Eq 4, T_b = k_b p with p in kg)."""
        return self._kb_si * self.p_brake_kg

    @property
    def stopped(self) -> bool:
        return self.v_x < self.cfg.v_stop

    @property
    def wow(self) -> bool:
        return self.n_b > self.cfg.wow_threshold

    def _coeffs(self, x: float) -> tuple[float, float, float]:
        sx = self._seg_x
        k = 0
        for j in range(1, len(sx)):
            if x >= sx[j]:
                k = j
            else:
                break
        return self._seg_c[k]

    def _eval(self) -> None:
        """Slip, adhesion, their slopes and the normal loads (Eq 1, 2, 5, 37) at the current state."""
        c = self.cfg
        v = self.v_x
        c1, c2, c3 = self._coeffs(self.x)
        d = v if v > c.v_eps else c.v_eps
        lam, mu, dmu = [], [], []
        for w, r in zip(self.omega, self._r):
            la = (v - w * r) / d
            if la > 1.0:
                la, s = 1.0, 0.0
            elif la < -1.0:
                la, s = -1.0, 0.0
            else:
                s = 1.0
            if la >= 0.0:
                e = math.exp(-c2 * la)
                m_ = c1 * (1.0 - e) - c3 * la
            else:
                e = math.exp(c2 * la)
                m_ = -(c1 * (1.0 - e) + c3 * la)
            sl = c1 * c2 * e - c3
            lam.append(la)
            mu.append(m_)
            dmu.append(sl * s if sl > 0.0 else 0.0)   # stabilising slope only, 0 where lambda is clipped
        if self._scaled_mu:                           # split mu: each wheel's curve scaled
            mu = [m_ * f for m_, f in zip(mu, self._mu_scale)]
            dmu = [g * f for g, f in zip(dmu, self._mu_scale)]
        self.slip = lam
        self.mu = mu
        self._dmu = dmu
        # Eq 1 (vertical and moment balance), F_f = f_f N_f, nF_b = N_b * sum(mu):
        w_eff = c.m * c.g - self._q_lift * v * v
        if w_eff < 0.0:
            w_eff = 0.0
        af = c.a - c.f_f * c.h
        smu = sum(mu)
        den = c.n * af + c.n * c.b + c.h * smu
        nb = w_eff * af / den if den > 0.0 else w_eff / c.n
        if nb < 0.0:
            nb = 0.0
        nf = w_eff - c.n * nb
        if nf < 0.0:
            nf, nb = 0.0, w_eff / c.n
        self.n_b = nb
        self.n_f = nf
        self._smu = smu

    # ---------------------------------------------------------------- step
    def step(self, dt: float) -> None:
        """Advance dt seconds (mechanical substeps of at most cfg.dt; EMA inside, see plant_sim.ema)."""
        if not dt > 0.0:
            return
        if not self._mode_direct:
            self.ema.step(dt, self._i_cmd, self._enable)
        tb = self._kb_si * self.p_brake_kg
        nsub = 1 if dt <= self.cfg.dt * (1.0 + 1e-9) else int(math.ceil(dt / self.cfg.dt - 1e-9))
        h = dt / nsub
        t0 = self.t
        for k in range(nsub):
            self._mech_step(h, tb, t0 + k * h)
        self.t += dt
        if self._sampled:
            self._sample()

    def _mech_step(self, h: float, tb: float, t0: float) -> None:
        c = self.cfg
        v = self.v_x
        radii = self._r
        inertias = self._iw
        bw = c.B_w
        m = c.m
        nb = self.n_b
        omega = self.omega
        mu = self.mu
        dmu = self._dmu
        d = v if v > c.v_eps else c.v_eps
        fv = (c.T - self._q_drag * v * v - c.f_f * self.n_f - nb * self._smu) / m
        dv_self = -2.0 * self._q_drag * v / m
        n = self.n
        # per-wheel rates and Jacobian entries
        fw = [0.0] * n
        aa = [0.0] * n
        bb = [0.0] * n
        cc = [0.0] * n
        for k in range(n):
            w = omega[k]
            r = radii[k]
            iw = inertias[k]
            fw[k] = (mu[k] * nb * r - tb - bw * w) / iw
            g = nb * dmu[k]
            dl_dw = -r / d
            dl_dv = w * r / (v * v) if v > c.v_eps else 1.0 / c.v_eps
            aa[k] = 1.0 - h * (g * r * dl_dw - bw) / iw      # 1 - h * d f_w / d w   (>= 1)
            bb[k] = g * r * dl_dv / iw                         # d f_w / d V
            cc[k] = -g * dl_dw / m                             # d f_V / d w
            dv_self -= g * dl_dv / m
        # solve (I - hJ) delta = h f with the arrow structure; wheels that would reverse are held at 0
        fixed = [False] * n
        for _ in range(n + 1):
            num = h * fv
            den = 1.0 - h * dv_self
            for k in range(n):
                if fixed[k]:
                    num -= h * cc[k] * omega[k]
                else:
                    num += h * h * cc[k] * fw[k] / aa[k]
                    den -= h * h * cc[k] * bb[k] / aa[k]
            dv = num / den
            again = False
            new_w = [0.0] * n
            for k in range(n):
                if fixed[k]:
                    continue
                wn = omega[k] + h * (fw[k] + bb[k] * dv) / aa[k]
                if wn < 0.0:
                    fixed[k] = True
                    again = True
                else:
                    new_w[k] = wn
            if not again:
                break
        vn = v + dv
        if vn < 0.0:
            vn = 0.0
        self.x += 0.5 * h * (v + vn)
        self.v_x = vn
        self.omega = new_w
        self._eval()
        if self.stop_time is None and vn < c.v_stop:
            # linear interpolation of the crossing within the step
            frac = (v - c.v_stop) / (v - vn) if v > vn else 1.0
            self.stop_time = t0 + frac * h
            self.stop_distance = self.x - (1.0 - frac) * h * 0.5 * (c.v_stop + vn)

    # ---------------------------------------------------------------- sensors
    def _raw_measurement(self) -> dict:
        e = self.ema
        return {
            "omega": tuple(w * (1.0 + b) for w, (b, _) in zip(self.omega, self._tacho)),   # tachometer gain errors
            "v_x": self.v_x,
            "pressure": self.p_brake_kg,
            "motor_current": e.i,
            "motor_speed": e.w,
        }

    def _sample(self) -> None:
        raw = self._raw_measurement()
        s = self.cfg.sensors
        rng = self._rng
        for nm in SENSOR_NAMES:
            ch = getattr(s, nm)
            val = raw[nm]
            if nm == "omega":
                if ch.noise_std > 0.0:
                    val = tuple(v + rng.gauss(0.0, ch.noise_std) for v in val)
                if any(e for _, e in self._tacho):            # each tachometer's noise, relative to its reading
                    val = tuple(v + rng.gauss(0.0, e * abs(v)) if e else v for v, (_, e) in zip(val, self._tacho))
            elif ch.noise_std > 0.0:
                val = val + rng.gauss(0.0, ch.noise_std)
            self._buf[nm].append(val)

    def sensors(self) -> Sensors:
        return Sensors(*self.read_sensors())

    def read_sensors(self) -> tuple:
        """`sensors()` as a plain tuple, for the per-tick path: (omega per wheel, v_x, wow, p_sensor_kg,
        motor_current_a, motor_speed_rad_s), each quantised to its resolution and clamped to its range."""
        if self._sampled:
            b = self._buf
            om, vx, p, ia, wm = (b["omega"][0], b["v_x"][0], b["pressure"][0], b["motor_current"][0],
                                 b["motor_speed"][0])
        else:
            e = self.ema
            om, vx, p, ia, wm = self.omega, self.v_x, self.p_brake_kg, e.i, e.w
        (ro, lo_o, hi_o), (rv, lo_v, hi_v), (rp, lo_p, hi_p), (ri, lo_i, hi_i), (rw, lo_w, hi_w) = self._quants
        floor = math.floor
        omega = []
        for w in om:               # _quant, inline (the same operations, so the same values)
            if ro > 0.0:
                w = floor(w / ro + 0.5) * ro
            omega.append(lo_o if w < lo_o else hi_o if w > hi_o else w)
        if rv > 0.0:
            vx = floor(vx / rv + 0.5) * rv
        if rp > 0.0:
            p = floor(p / rp + 0.5) * rp
        if ri > 0.0:
            ia = floor(ia / ri + 0.5) * ri
        if rw > 0.0:
            wm = floor(wm / rw + 0.5) * rw
        return (tuple(omega), lo_v if vx < lo_v else hi_v if vx > hi_v else vx, self.n_b > self.cfg.wow_threshold,
                lo_p if p < lo_p else hi_p if p > hi_p else p, lo_i if ia < lo_i else hi_i if ia > hi_i else ia,
                lo_w if wm < lo_w else hi_w if wm > hi_w else wm)

    # ---------------------------------------------------------------- truth
    def truth_row(self) -> tuple:
        """Truth values in the order of CSV_COLUMNS (wheel 2 columns repeat wheel 1 when n = 1)."""
        k2 = 1 if self.n > 1 else 0
        e = self.ema
        cfg = self.cfg
        if self._mode_direct:
            p, u_a = self._p_direct, 0.0
        else:
            f = e.y - e.y_c                       # p_brake_kg, inline: EMA clamp force over g
            p, u_a = (f if f > 0.0 else 0.0) / cfg.g, e.u_a
        omega, slip, mu, nb = self.omega, self.slip, self.mu, self.n_b
        return (self.t, self.v_x, omega[0], slip[0], mu[0], nb, p, self.x,
                omega[k2], slip[k2], mu[k2], self.n_f, self._kb_si * p, e.i, e.w, e.y / cfg.c_b,
                u_a, int(nb > cfg.wow_threshold))
