"""Physics of plant_sim checked against closed forms of the paper's equations (§2, Table 2)."""
import math

import pytest

from plant_sim import CSV_COLUMNS, Plant, load_config, peak
from plant_sim.ideal import ideal_stop, ideal_stop_numeric
from plant_sim.tyre import BURCKHARDT_TABLE, PRESETS, mu_of

CFG = load_config(runway="dry")


def test_csv_columns_contract():
    assert CSV_COLUMNS[:8] == ("t", "v_x", "omega", "slip", "mu", "n_b", "p_brake", "x")
    p = Plant(CFG, v0=30.0)
    assert len(p.truth_row()) == len(CSV_COLUMNS)


def test_static_loads_closed_form_eq1():
    p = Plant(CFG, v0=0.0)
    w = CFG.m * CFG.g
    nf = w * CFG.b / (CFG.a + CFG.b)
    nb = w * CFG.a / (CFG.n * (CFG.a + CFG.b))
    assert p.n_b == pytest.approx(nb, rel=1e-12)
    assert p.n_f == pytest.approx(nf, rel=1e-12)
    assert nb == pytest.approx(1807.70, abs=0.01)
    assert p.wow and p.sensors().wow


@pytest.mark.parametrize("v,omega_frac", [(20.0, 0.9), (40.0, 0.84), (50.0, 0.0), (10.0, 1.0)])
def test_loads_satisfy_all_three_rows_of_eq1(v, omega_frac):
    """With braking the loads shift forward (weight transfer) but Eq 1 (vertical, moment) holds exactly."""
    p = Plant(CFG, v0=v, omega0=omega_frac * v / CFG.r)
    lift = 0.5 * CFG.C_L * CFG.rho_a * CFG.S_L * v * v
    nfb = sum(m * p.n_b for m in p.mu)          # n F_b
    ff = CFG.f_f * p.n_f
    assert lift + p.n_f + CFG.n * p.n_b - CFG.m * CFG.g == pytest.approx(0.0, abs=1e-9)
    assert p.n_f * CFG.a - CFG.n * p.n_b * CFG.b - (ff + nfb) * CFG.h == pytest.approx(0.0, abs=1e-9)
    assert p.n_b >= 0 and p.n_f >= 0


def test_liftoff_speed_table2():
    v_lo = math.sqrt(2 * 650 * 9.8 / (1.2 * 0.66 * 5.1))
    assert CFG.liftoff_speed == pytest.approx(v_lo)
    assert v_lo == pytest.approx(56.16, abs=0.01)
    below, above = Plant(CFG, v0=v_lo - 0.5), Plant(CFG, v0=v_lo + 0.01)
    assert below.n_b > 0 and below.wow
    assert above.n_b == 0.0 and above.n_f == 0.0 and not above.wow and not above.sensors().wow


def test_unloaded_wheel_carries_no_friction():
    """At 72 m/s lift > weight: a locked, braked wheel does not decelerate the aircraft beyond drag."""
    p = Plant(CFG, v0=72.0)
    p.set_brake_pressure(150.0)
    k = 0.5 * CFG.rho_a * CFG.C_D * CFG.S_D / CFG.m
    for _ in range(2000):
        p.step(1e-3)
    assert p.omega[0] == 0.0            # locked in the air (no tyre torque to hold it)
    assert p.v_x == pytest.approx(72.0 / (1 + k * 72.0 * p.t), rel=2e-5)  # first-order step, error ~ dt


@pytest.mark.parametrize("name", list(PRESETS))
def test_peak_of_every_preset_is_analytic_maximum(name):
    c1, c2, c3 = PRESETS[name]
    ls, ms = peak(c1, c2, c3)
    grid = [i / 200000 for i in range(200001)]
    mu_max, lam_max = max((mu_of(c1, c2, c3, x), x) for x in grid)
    assert ms == pytest.approx(mu_max, abs=1e-9)
    assert ls == pytest.approx(lam_max, abs=2e-5)
    assert 0 < ls <= 1


def test_paper_presets_to_three_significant_figures():
    ls, ms = peak(*PRESETS["dry"])
    assert float(f"{ls:.3g}") == 0.161 and float(f"{ms:.3g}") == 0.746
    ls, ms = peak(*PRESETS["icy"])
    assert float(f"{ls:.3g}") == 0.054 and float(f"{ms:.4g}") == 0.2068
    assert BURCKHARDT_TABLE["dry_asphalt"] == (1.2801, 23.99, 0.52)
    assert peak(*BURCKHARDT_TABLE["ice"])[0] == 1.0   # c3 = 0: monotonic, no interior peak


def test_coasting_airborne_matches_drag_only():
    """Above lift-off: m dV/dt = -0.5 rho C_D S_D V^2 exactly (Eq 1 with F_b = 0) -> V = V0 / (1 + k V0 t)."""
    p = Plant(CFG, v0=72.0)
    k = 0.5 * CFG.rho_a * CFG.C_D * CFG.S_D / CFG.m
    for _ in range(7000):
        p.step(1e-3)
    # linearly-implicit Euler is first order: relative error ~ k V dt / 2 ~ 1e-5 at dt = 1 ms
    assert p.v_x == pytest.approx(72.0 / (1 + k * 72.0 * 7.0), rel=2e-5)
    assert p.x == pytest.approx(math.log(1 + k * 72.0 * 7.0) / k, rel=2e-5)


def test_coasting_on_the_ground_matches_drag_only_with_wheel_inertia():
    """Rolling without brake (B_w = 0): the tyres must also spin the wheels down, so the effective mass is
    m + n I_w / r^2 (18.5 kg here); the drag-only solution with that mass holds to 1e-4."""
    cfg = load_config(overrides={"B_w": 0.0})
    p = Plant(cfg, v0=40.0)
    m_eff = cfg.m + cfg.n * cfg.I_w / cfg.r**2
    k = 0.5 * cfg.rho_a * cfg.C_D * cfg.S_D / m_eff
    for _ in range(20000):
        p.step(1e-3)
    assert p.v_x == pytest.approx(40.0 / (1 + k * 40.0 * 20.0), rel=1e-4)
    assert abs(p.slip[0]) < 1e-3


def _braking_run(dt, v0, p_kg, runway="dry"):
    cfg = load_config(runway=runway, overrides={"dt": dt, "ema_substep": min(5e-5, dt)})
    p = Plant(cfg, v0=v0)
    p.set_brake_pressure(p_kg)
    while not p.stopped:
        p.step(dt)
        assert p.t < 200
    return p.stop_time, p.stop_distance


@pytest.mark.parametrize("v0,p_kg,runway", [(72.0, 60.0, "dry"), (30.0, 40.0, "dry"), (20.0, 15.0, "icy")])
def test_halving_the_step_changes_stop_distance_less_than_0p1_percent(v0, p_kg, runway):
    _, d1 = _braking_run(1e-3, v0, p_kg, runway)
    _, d2 = _braking_run(5e-4, v0, p_kg, runway)
    assert abs(d1 - d2) / d2 < 1e-3


def test_rolling_brake_quasi_static_torque_balance_eq3():
    """Eq 3: F_b r - T_b - B_w w = I_w dw/dt, with dw/dt from the trajectory (stable slip branch)."""
    p = Plant(CFG, v0=30.0)
    p.set_brake_pressure(40.0)
    for _ in range(3000):
        p.step(1e-3)
    w0 = p.omega[0]
    fb = p.mu[0] * p.n_b
    p.step(1e-3)
    wdot = (p.omega[0] - w0) / 1e-3
    lhs = 0.5 * (fb + p.mu[0] * p.n_b) * CFG.r - p.t_b - CFG.B_w * 0.5 * (w0 + p.omega[0])
    assert lhs == pytest.approx(CFG.I_w * wdot, abs=0.5)
    assert 0 < p.slip[0] < peak(*PRESETS["dry"])[0]


def test_standstill_never_reverses():
    p = Plant(CFG, v0=10.0)
    p.set_brake_pressure(150.0)
    for _ in range(10000):
        p.step(1e-3)
        assert p.v_x >= 0.0 and min(p.omega) >= 0.0
    assert p.v_x == 0.0 and p.omega == [0.0, 0.0] and p.stopped
    assert p.stop_time is not None and 0 < p.stop_time < 10


def test_light_brake_to_standstill_is_stable():
    """Slip time constant shrinks to ~0.1 ms near standstill; the implicit step keeps slip bounded."""
    p = Plant(CFG, v0=15.0)
    p.set_brake_pressure(30.0)
    lam_max = 0.0
    while not p.stopped:
        p.step(1e-3)
        if p.v_x > 1.0:
            lam_max = max(lam_max, p.slip[0])
    assert lam_max < 0.05


def test_split_runway_switches_mu_by_position():
    cfg = load_config(runway="dry,50:icy")
    p = Plant(cfg, v0=20.0)
    p.set_brake_pressure(200.0)  # locked: mu = mu(1) of the surface under the aircraft
    while p.x < 49.0:
        p.step(1e-3)
    assert p.mu[0] == pytest.approx(mu_of(*PRESETS["dry"], 1.0), rel=1e-9)
    while p.x < 51.0:
        p.step(1e-3)
    assert p.mu[0] == pytest.approx(mu_of(*PRESETS["icy"], 1.0), rel=1e-9)


def test_ideal_stop_closed_form_without_aero():
    """No lift/drag: constant deceleration n mu* N_b / m with N_b from Eq 1 -> d = v0^2 / (2 a)."""
    cfg = load_config(runway="dry", overrides={"C_L": 0.0, "C_D": 0.0})
    mus = peak(*PRESETS["dry"])[1]
    nb = cfg.m * cfg.g * cfg.a / (cfg.n * (cfg.a + cfg.b + mus * cfg.h))
    dec = cfg.n * mus * nb / cfg.m
    t, d = ideal_stop(cfg, 30.0)
    assert d == pytest.approx((30.0**2 - cfg.v_stop**2) / (2 * dec), rel=1e-6)
    assert t == pytest.approx((30.0 - cfg.v_stop) / dec, rel=1e-6)


@pytest.mark.parametrize("runway, v0, overrides", [
    ("dry", 72.0, None), ("icy", 72.0, None), ("dry", 30.0, None), ("dry,300:icy", 60.0, None),
    ("icy,300:dry", 60.0, None), ("dry,400:icy,900:dry", 72.0, None), ("dry", 72.0, {"T": 200.0, "f_f": 0.02}),
])
def test_ideal_stop_closed_form_equals_fine_step_integration(runway, v0, overrides):
    """The exact piecewise solution (airborne, loaded, per runway segment) against Heun at 0.1 ms."""
    cfg = load_config(runway=runway, overrides=overrides)
    t, d = ideal_stop(cfg, v0)
    t_num, d_num = ideal_stop_numeric(cfg, v0, dt=1e-4)
    assert d == pytest.approx(d_num, rel=2e-6) and t == pytest.approx(t_num, rel=2e-6)


def test_ideal_stop_never_stopping_is_infinite():
    cfg = load_config(runway="dry", overrides={"T": 6000.0})      # thrust above the best braking force
    assert ideal_stop(cfg, 40.0) == (math.inf, math.inf)


def test_ideal_stop_beats_constant_pressure():
    t_i, d_i = ideal_stop(CFG, 72.0)
    _, d_locked = _braking_run(1e-3, 72.0, 60.0)
    assert d_i < d_locked
    assert 1000 < d_i < 1300


def test_plant_sim_imports_no_can_firmware_or_tools():
    import subprocess
    import sys

    code = ("import sys, plant_sim, plant_sim.pilot, plant_sim.ideal; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('can', 'firmware', 'tools')]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_ema_in_the_loop_braking_to_standstill():
    """Closed loop through the EMA (a P pressure loop in place of the firmware) stops the aircraft."""
    cfg = load_config(runway="dry")
    p = Plant(cfg, v0=30.0)
    p_ref = 40.0
    i_hold = p_ref * cfg.g * cfg.kappa / cfg.k_T
    while not p.stopped:
        s = p.sensors()
        p.set_motor_current_cmd(i_hold + 0.05 * (p_ref - s.p_sensor_kg), enable=True)
        p.step(1e-3)
        assert p.t < 60
    assert abs(p.p_brake_kg - p_ref) < 2.0
    _, d_direct = _braking_run(1e-3, 30.0, p_ref)
    assert p.stop_distance == pytest.approx(d_direct, rel=0.05)
