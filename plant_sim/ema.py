"""Electromechanical actuator (paper Eq 9-13) with its motor drive (inner PI current loop).

State s = (y, w, i, z):
  y = c_b * x_ema   ball-screw position expressed as disc-stiffness force, N (x_ema = y / c_b)
  w = omega_m       motor speed, rad/s
  i                 stator current, A
  z                 PI-integrator state of the drive, V

  dy/dt = c_b * kappa * w                                   (Eq 12, 13: dx/dt = L_0 w / (2 pi eta))
  J dw/dt = -B_v w + k_T i - kappa * F                      (Eq 9, 10, 12: T_L = F L_0 / (2 pi eta))
  L di/dt = -R i - k_emf w + U_a                            (Eq 9, 10)
  F = max(0, y - c_b x_clearance)                           (Eq 11 with a running clearance)
  drive:  U_a = Kp (i_cmd - i) + z,  dz/dt = Ki (i_cmd - i),  |U_a| <= U_supply,  |i_cmd| <= I_max
          Kp = 2 pi f_i L, Ki = 2 pi f_i R (pole-zero cancellation: closed current loop ~ first order, f_i)
  disabled drive: inverter off (coast), i = 0, z = 0.

Between nonlinear events the model is linear, so a step is taken with the exact zero-order-hold
discretisation s+ = Phi s + Gamma (u0, 1) (matrix exponential of the augmented system, computed once per
step length). A whole plant step `dt` is taken in one such update when the regime (contact/clearance,
voltage saturation) is the same at both ends; otherwise it is redone in substeps of `ema_substep`
(default 50 us), choosing the regime at the start of each substep.
"""
from __future__ import annotations

import math

import numpy as np

from plant_sim.config import PlantConfig

# regime keys: (drive mode, contact)  drive mode: 0 = PI linear, 1 = voltage-saturated, 2 = off
PI, SAT, OFF = 0, 1, 2


def expm(m: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring of a Taylor series (small dense matrices)."""
    norm = float(np.max(np.sum(np.abs(m), axis=0))) if m.size else 0.0
    s = max(0, int(math.ceil(math.log2(norm / 0.25))) if norm > 0.25 else 0)
    a = m / (2.0**s)
    e = np.eye(m.shape[0])
    term = np.eye(m.shape[0])
    for k in range(1, 20):
        term = term @ a / k
        e = e + term
    for _ in range(s):
        e = e @ e
    return e


def zoh(a: np.ndarray, b: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation of ds/dt = A s + B u with u held constant over h."""
    nx, nu = a.shape[0], b.shape[1]
    aug = np.zeros((nx + nu, nx + nu))
    aug[:nx, :nx] = a
    aug[:nx, nx:] = b
    e = expm(aug * h)
    return e[:nx, :nx], e[:nx, nx:]


class EMA:
    """One actuator whose clamp force acts on every back brake (paired-wheel control)."""

    def __init__(self, cfg: PlantConfig):
        self.cfg = cfg
        self.kappa = cfg.kappa
        self.y_c = cfg.c_b * cfg.x_clearance
        wc = 2.0 * math.pi * cfg.f_i
        self.kp = cfg.L * wc
        self.ki = cfg.R * wc
        self.u_s = cfg.U_supply
        self.i_max = cfg.I_max
        self.y = cfg.c_b * cfg.x_ema0
        self.w = 0.0
        self.i = 0.0
        self.z = 0.0
        self.u_a = 0.0
        self._cache: dict[float, dict[tuple[int, bool], tuple[tuple[float, ...], tuple[float, ...]]]] = {}
        # the two step lengths of the nominal step (a whole step, a substep): their matrices are computed now,
        # so that no step of a real-time run pays for a matrix exponential
        self._mats(cfg.dt)
        self._mats(cfg.dt / max(1, int(math.ceil(cfg.dt / cfg.ema_substep - 1e-9))))

    # ---------------------------------------------------------------- matrices
    def system(self, mode: int, contact: bool) -> tuple[np.ndarray, np.ndarray]:
        c = self.cfg
        k = self.kappa
        a = np.zeros((4, 4))
        b = np.zeros((4, 2))  # inputs (u0, 1)
        a[0, 1] = c.c_b * k
        a[1, 1] = -c.B_v / c.J
        a[1, 2] = c.k_T / c.J
        if contact:
            a[1, 0] = -k / c.J
            b[1, 1] = k * self.y_c / c.J
        if mode == PI:
            a[2, 1] = -c.k_emf / c.L
            a[2, 2] = -(c.R + self.kp) / c.L
            a[2, 3] = 1.0 / c.L
            a[3, 2] = -self.ki
            b[2, 0] = self.kp / c.L
            b[3, 0] = self.ki
        elif mode == SAT:
            a[2, 1] = -c.k_emf / c.L
            a[2, 2] = -c.R / c.L
            b[2, 0] = 1.0 / c.L
        # OFF: i and z rows stay zero (i = z = 0)
        return a, b

    def _mats(self, h: float):
        m = self._cache.get(h)
        if m is None:
            if len(self._cache) >= 16:  # step lengths vary: keep the cache bounded
                self._cache.clear()
            m = {}
            for mode in (PI, SAT, OFF):
                for contact in (False, True):
                    phi, gam = zoh(*self.system(mode, contact), h)
                    m[(mode, contact)] = (tuple(phi.ravel().tolist()), tuple(gam.ravel().tolist()))
            self._cache[h] = m
        return m

    @staticmethod
    def _apply(mats, s0, s1, s2, s3, u0):
        p, g = mats
        return (p[0] * s0 + p[1] * s1 + p[2] * s2 + p[3] * s3 + g[0] * u0 + g[1],
                p[4] * s0 + p[5] * s1 + p[6] * s2 + p[7] * s3 + g[2] * u0 + g[3],
                p[8] * s0 + p[9] * s1 + p[10] * s2 + p[11] * s3 + g[4] * u0 + g[5],
                p[12] * s0 + p[13] * s1 + p[14] * s2 + p[15] * s3 + g[6] * u0 + g[7])

    # ---------------------------------------------------------------- outputs
    @property
    def force_n(self) -> float:
        """Clamp force on the brake disc, N (>= 0: no force inside the running clearance)."""
        f = self.y - self.y_c
        return f if f > 0.0 else 0.0

    @property
    def x_ema(self) -> float:
        return self.y / self.cfg.c_b

    # ---------------------------------------------------------------- step
    def step(self, h: float, i_cmd: float, enable: bool) -> None:
        y, w, i, z = self.y, self.w, self.i, self.z
        y_c = self.y_c
        u_s = self.u_s
        if not enable:
            if w == 0.0 and y <= y_c and i == 0.0:
                self.z = 0.0
                self.u_a = 0.0
                return  # at rest inside the clearance: nothing moves
            i = z = 0.0
            contact = y > y_c
            ny, nw, _, _ = self._apply(self._mats(h)[(OFF, contact)], y, w, 0.0, 0.0, 0.0)
            if (ny > y_c) == contact and ny >= 0.0:
                self.y, self.w, self.i, self.z, self.u_a = ny, nw, 0.0, 0.0, 0.0
                return
        else:
            if i_cmd > self.i_max:
                i_cmd = self.i_max
            elif i_cmd < -self.i_max:
                i_cmd = -self.i_max
            kp = self.kp
            u0 = kp * (i_cmd - i) + z
            if -u_s < u0 < u_s:
                contact = y > y_c
                ny, nw, ni, nz = self._apply(self._mats(h)[(PI, contact)], y, w, i, z, i_cmd)
                u1 = kp * (i_cmd - ni) + nz
                if (ny > y_c) == contact and -u_s < u1 < u_s and ny >= 0.0:
                    self.y, self.w, self.i, self.z, self.u_a = ny, nw, ni, nz, u1
                    return
        # a nonlinearity is active during this step: substeps with the regime chosen at each start
        ns = max(1, int(math.ceil(h / self.cfg.ema_substep - 1e-9)))
        mats = self._mats(h / ns)
        kp = self.kp
        u_a = 0.0
        for _ in range(ns):
            contact = y > y_c
            if not enable:
                y, w, i, z = self._apply(mats[(OFF, contact)], y, w, 0.0, 0.0, 0.0)
                i = z = 0.0
                u_a = 0.0
            else:
                u0 = kp * (i_cmd - i) + z
                if -u_s <= u0 <= u_s:
                    y, w, i, z = self._apply(mats[(PI, contact)], y, w, i, z, i_cmd)
                    u_a = kp * (i_cmd - i) + z
                    if u_a > u_s:        # saturation reached inside the substep: clamp the integrator
                        z -= u_a - u_s
                        u_a = u_s
                    elif u_a < -u_s:
                        z -= u_a + u_s
                        u_a = -u_s
                else:
                    u_a = u_s if u0 > 0.0 else -u_s
                    y, w, i, _ = self._apply(mats[(SAT, contact)], y, w, i, z, u_a)
            if y < 0.0:  # retract end stop
                y = 0.0
                if w < 0.0:
                    w = 0.0
        self.y, self.w, self.i, self.z, self.u_a = y, w, i, z, u_a
