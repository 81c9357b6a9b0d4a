"""Ideal-braking reference: mu held at mu* of the runway under the aircraft whenever the wheels are loaded (with
wheels that differ, as far as the one brake pressure they share allows: `_wheel_sum`).

    ideal_stop(cfg, v0) -> (stop_time_s, stop_distance_m)

Same aircraft equations as the plant (Eq 1, 2 with lift, drag, residual thrust, nose-wheel rolling
resistance), but every back wheel delivers F_b = mu* N_b, with N_b from Eq 1 using sum(mu) = n mu*.
No wheel or EMA dynamics: this is the best any anti-skid law could do with the same tyre curve, i.e. the
reference for `ideal_stop_distance_m`.

Exact, in closed form: with the wheels loaded N_b and N_f are both proportional to the net weight
mg - q_L v^2, so the deceleration is -(alpha + beta v^2) with constants per runway segment (and per regime:
airborne above the lift-off speed, where only drag and thrust act). With u = v^2, du/dx = -2 (alpha + beta u)
is linear: u(x) = (u0 + alpha/beta) exp(-2 beta x) - alpha/beta, and the time is the integral of
dv / (alpha + beta v^2) (atan / atanh / 1/v forms). The roll is marched from one breakpoint to the next
(segment boundary, lift-off speed, v_stop). Returns (inf, inf) if the aircraft never stops or not within
cfg.t_max. `ideal_stop_numeric` integrates the same model step by step (the test reference).
"""
from __future__ import annotations

import math

from plant_sim.config import PlantConfig


def _wheel_sum(cfg: PlantConfig) -> float:
    """The back wheels' adhesion at the ideal, in units of one wheel at the surface's peak (n when they are alike).

    One EMA brakes every back wheel with the same pressure (docs/model.md, deviation 14), so every wheel gets the same
    brake torque T: wheel k's force is T / r_k, at most its peak mu* s_k N_b (s_k its mu_scale). The most they can
    deliver without sliding a wheel is at T* = min_k s_k r_k mu* N_b: sum_k min(T* / r_k, s_k) times mu* N_b. With
    different tyres or a split mu that is less than every wheel at its own peak (sum s_k)."""
    if not cfg.wheels:
        return float(cfg.n)
    wheels = [cfg.wheel(k) for k in range(cfg.n)]
    t_star = min(w.mu_scale * w.r for w in wheels)
    return sum(min(t_star / w.r, w.mu_scale) for w in wheels)


def _coefficients(cfg: PlantConfig, mu_star: float, airborne: bool) -> tuple[float, float]:
    """(alpha, beta) with dv/dt = -(alpha + beta v^2). Each back wheel at its own peak: mu* x its mu_scale."""
    qd = 0.5 * cfg.rho_a * cfg.C_D * cfg.S_D
    if airborne:
        return -cfg.T / cfg.m, qd / cfg.m
    ql = 0.5 * cfg.rho_a * cfg.C_L * cfg.S_L
    af = cfg.a - cfg.f_f * cfg.h
    smu = _wheel_sum(cfg) * mu_star                                         # sum of the wheels' mu
    share = af / (cfg.n * af + cfg.n * cfg.b + cfg.h * smu)                 # N_b per newton of net weight
    k = cfg.f_f * (1.0 - cfg.n * share) + smu * share                      # retarding force per newton
    return (k * cfg.m * cfg.g - cfg.T) / cfg.m, (qd - k * ql) / cfg.m


def _distance(alpha: float, beta: float, u0: float, u1: float) -> float:
    """Distance for v^2 to fall from u0 to u1 (u0 >= u1, deceleration positive on the way)."""
    if abs(beta) < 1e-15:
        return (u0 - u1) / (2.0 * alpha)
    c = alpha / beta
    return math.log((u0 + c) / (u1 + c)) / (2.0 * beta)


def _u_after(alpha: float, beta: float, u0: float, dx: float) -> float:
    if abs(beta) < 1e-15:
        return u0 - 2.0 * alpha * dx
    c = alpha / beta
    return (u0 + c) * math.exp(-2.0 * beta * dx) - c


def _time(alpha: float, beta: float, v0: float, v1: float) -> float:
    """Integral of dv / (alpha + beta v^2) from v1 to v0 (v0 >= v1 > 0, integrand positive)."""
    if abs(beta) < 1e-15:
        return (v0 - v1) / alpha
    if abs(alpha) < 1e-15:
        return (1.0 / v1 - 1.0 / v0) / beta
    if alpha > 0 and beta > 0:
        g = math.sqrt(beta / alpha)
        return (math.atan(v0 * g) - math.atan(v1 * g)) / math.sqrt(alpha * beta)
    if alpha > 0:                                   # beta < 0, alpha + beta v^2 > 0 on [v1, v0]
        g = math.sqrt(-beta / alpha)
        return (math.atanh(v0 * g) - math.atanh(v1 * g)) / math.sqrt(-alpha * beta)
    s = math.sqrt(-alpha / beta)                    # alpha < 0 < beta, v > s on [v1, v0]
    return (math.log((v0 - s) / (v0 + s)) - math.log((v1 - s) / (v1 + s))) / (2.0 * beta * s)


def ideal_stop(cfg: PlantConfig, v0: float) -> tuple[float, float]:
    v0 = float(v0)
    if v0 < cfg.v_stop:
        return 0.0, 0.0
    ql = 0.5 * cfg.rho_a * cfg.C_L * cfg.S_L
    u_lift = cfg.m * cfg.g / ql if ql > 0 else math.inf
    u_stop = cfg.v_stop ** 2
    segments = cfg.runway.segments
    t, x, u = 0.0, 0.0, v0 * v0
    for _ in range(4 * len(segments) + 8):          # each piece ends at a breakpoint: finitely many
        k = max(i for i, s in enumerate(segments) if x >= s.x_start or i == 0)
        x_next = segments[k + 1].x_start if k + 1 < len(segments) else math.inf
        airborne = u > u_lift
        alpha, beta = _coefficients(cfg, segments[k].mu_star, airborne)
        if alpha + beta * u <= 0.0:
            return math.inf, math.inf                   # not decelerating here: never stops
        target = u_lift if airborne else u_stop
        if alpha + beta * target <= 0.0:
            return math.inf, math.inf                   # decelerates now, but stalls before the target
        dx = _distance(alpha, beta, u, target)
        if x + dx > x_next:                             # the segment ends first
            dx = x_next - x
            u_end = _u_after(alpha, beta, u, dx)
            t += _time(alpha, beta, math.sqrt(u), math.sqrt(max(u_end, 0.0)))
            x, u = x_next, u_end
            continue
        t += _time(alpha, beta, math.sqrt(u), math.sqrt(target))
        x, u = x + dx, target
        if not airborne:
            return (t, x) if t <= cfg.t_max else (math.inf, math.inf)
        u = math.nextafter(u_lift, 0.0)                 # lift-off speed reached: the wheels load
    return math.inf, math.inf


def _decel(cfg: PlantConfig, v: float, x: float, qd: float, ql: float) -> float:
    seg = cfg.runway.segment_at(x)
    smu = _wheel_sum(cfg) * seg.mu_star
    w_eff = max(0.0, cfg.m * cfg.g - ql * v * v)
    af = cfg.a - cfg.f_f * cfg.h
    nb = w_eff * af / (cfg.n * af + cfg.n * cfg.b + cfg.h * smu)
    nf = w_eff - cfg.n * nb
    return (cfg.T - qd * v * v - cfg.f_f * nf - smu * nb) / cfg.m


def ideal_stop_numeric(cfg: PlantConfig, v0: float, dt: float | None = None) -> tuple[float, float]:
    """The same model integrated by Heun's method at `dt` (the reference `ideal_stop` is tested against)."""
    h = cfg.dt if dt is None else dt
    qd = 0.5 * cfg.rho_a * cfg.C_D * cfg.S_D
    ql = 0.5 * cfg.rho_a * cfg.C_L * cfg.S_L
    t, v, x = 0.0, float(v0), 0.0
    if v < cfg.v_stop:
        return 0.0, 0.0
    while t < cfg.t_max:
        a1 = _decel(cfg, v, x, qd, ql)
        vp = max(0.0, v + h * a1)
        a2 = _decel(cfg, vp, x + h * v, qd, ql)
        vn = max(0.0, v + 0.5 * h * (a1 + a2))
        xn = x + 0.5 * h * (v + vn)
        if vn < cfg.v_stop:
            frac = (v - cfg.v_stop) / (v - vn)
            return t + frac * h, x + frac * h * 0.5 * (v + cfg.v_stop)
        t, v, x = t + h, vn, xn
    return math.inf, math.inf
