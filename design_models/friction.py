"""Float design model of the ABS's friction-peak estimator (firmware/abs/friction.py): the same bank, measurement
and selector in floating point, the back-to-back reference (tests/test_firmware_b2b.py)."""
from __future__ import annotations

import math


class FrictionDesign:
    def __init__(self, cal: dict, runway: str, vehicle: dict, dt: float) -> None:
        names = sorted(cal["runways"])
        self.names = names
        self.bank = [(cal["runways"][n]["c1"], cal["runways"][n]["c2"], cal["runways"][n]["c3"],
                      cal["runways"][n]["lambda_ref"], cal["runways"][n]["lambda_max"]) for n in names]
        self.auto = runway == "auto"
        self.prior = (min(range(len(names)), key=lambda i: (self.bank[i][3], self.mu_star(i))) if self.auto
                      else names.index(runway))
        e = cal.get("estimator", {})
        self.a_mu = min(1.0, dt / (e.get("mu_filter_ms", 10.0) * 1e-3))
        self.a_sel = min(1.0, dt / (e.get("select_filter_ms", 20.0) * 1e-3))
        self.ratio = e.get("switch_ratio", 0.25)
        self.floor = e.get("error_floor", 0.03) ** 2
        self.gate = e.get("slip_gate", 0.02)
        self.n_min = max(1, round(e.get("confirm_ms", 20.0) * 1e-3 / dt))
        self.v = vehicle
        self.dt = dt
        self.cls, self.known, self.n = self.prior, 0 if self.auto else 1, 0
        self.mu = self.mu_f = 0.0
        self.mu_star_est = self.mu_star(self.prior)
        self.conf = 0 if self.auto else 15
        self.err = [0.0] * len(names)
        self.w_prev = None

    def mu_model(self, i: int, lam: float) -> float:
        c1, c2, c3 = self.bank[i][:3]
        lam = min(max(lam, 0.0), 1.0)
        return c1 * (1 - math.exp(-c2 * lam)) - c3 * lam

    def mu_star(self, i: int) -> float:
        return self.mu_model(i, self.bank[i][3])

    def measure(self, vx: float, w1: float, w2: float, p: float) -> tuple[float, float]:
        v = self.v
        dw = (w1 + w2 - sum(self.w_prev)) if self.w_prev is not None else 0.0
        self.w_prev = (w1, w2)
        n, r = v["n"], v["r"]
        f = n * v["kb"] * p / r + 0.5 * n * v["bw"] * (w1 + w2) / r + 0.5 * n * v["iw"] * dw / (self.dt * r)
        w_net = v["mg"] - v["kl"] * vx * vx
        den = w_net * v["a"] - f * v["h"]
        mu = min(max(f * (v["a"] + v["b"]) / den, -1.0), 2.0) if den > 0 else 2.0
        lam = 1.0 - 0.5 * (w1 + w2) * r / vx if vx > 0 else 0.0
        return mu, min(max(lam, -1.0), 1.0), min(max(w_net / v["mg"], 0.0), 1.0)

    def step(self, gate: bool, vx: float, w1: float, w2: float, p: float) -> bool:
        if not self.auto:
            return False
        mu, lam, load = self.measure(vx, w1, w2, p)
        self.mu = mu
        if not gate or lam < self.gate:
            return False
        if load >= 0.25:
            self.mu_f += (mu - self.mu_f) * self.a_mu
        if self.n < self.n_min:
            self.n += 1
            if self.n == 1 and load >= 0.25:
                self.mu_f = mu
        for j in range(len(self.bank)):
            self.err[j] += (((mu - self.mu_model(j, lam)) * load) ** 2 - self.err[j]) * self.a_sel
        best = min(range(len(self.err)), key=lambda j: self.err[j])
        others = [j for j in range(len(self.err)) if j != best]
        second = min(others, key=lambda j: self.err[j]) if others else None
        changed = False
        c = self.cls
        if self.n >= self.n_min:
            if best != c and self.err[best] < self.ratio * self.err[c] and self.err[c] > self.floor:
                self.cls = c = best
                changed = True
            if c == best:
                self.known = 1
        mc = self.mu_model(c, lam)
        if mc > 2 ** -6:
            self.mu_star_est = min(max(self.mu_f * self.mu_star(c) / mc, 0.0), 2.0)
        if self.known and second is not None:
            e2 = self.err[second] if c == best else self.err[best]
            self.conf = 15 - int(15 * self.err[c] / e2) if e2 > self.err[c] else 0
        return changed

    @property
    def targets(self) -> tuple[float, float]:
        return self.bank[self.cls][3], self.bank[self.cls][4]

    @property
    def curve(self) -> tuple[float, float, float]:
        return self.bank[self.cls][:3]
