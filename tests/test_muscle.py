"""Thelen Hill-type muscle model (ltdm_control.muscle): curves, statics, dynamics, edge cases."""

import math

import numpy as np
import pytest
from ltdm_msgs_py.errors import LtdmError
from scipy.integrate import solve_ivp

from ltdm_control import ControlError
from ltdm_control import muscle as M
from ltdm_msgs_py import arm

N = arm.N_MUSCLES


@pytest.fixture(scope="module")
def sim_range():
    """Muscle-length range (m) of the real MuJoCo model over the joint box."""
    from ltdm_sim.plant import ArmPlant

    plant = ArmPlant()
    return M.length_range(plant.muscle_lengths_at, n_samples=150)


@pytest.fixture(scope="module")
def params(sim_range):
    return M.params_for_lengths(*sim_range)


def _fd(f, x, h=1e-6):
    return (f(x + h) - f(x - h)) / (2 * h)


# --- curves at known points ---------------------------------------------------------------------


def test_active_force_length():
    assert M.f_l(1.0) == 1.0
    g = 0.45
    assert M.f_l(1.0 + math.sqrt(g)) == pytest.approx(math.exp(-1.0), rel=1e-12)
    assert M.f_l(1.0 - math.sqrt(g)) == pytest.approx(math.exp(-1.0), rel=1e-12)
    assert M.f_l(1.5) < M.f_l(1.2) < 1.0
    x = np.linspace(0.3, 1.8, 31)
    np.testing.assert_allclose(M.df_l(x), _fd(M.f_l, x), atol=1e-7)


def test_passive_force_length():
    assert M.f_pe(1.0) == 0.0
    assert M.f_pe(0.7) == 0.0  # slack below optimal length
    assert M.f_pe(1.6, k_pe=4.0, eps0_m=0.6) == pytest.approx(1.0, rel=1e-12)
    assert M.f_pe(1.5, k_pe=5.0, eps0_m=0.5) == pytest.approx(1.0, rel=1e-12)
    # Thelen's exponential at a known interior point: (e^(4*0.3/0.6) - 1) / (e^4 - 1)
    assert M.f_pe(1.3) == pytest.approx((math.e**2 - 1) / (math.e**4 - 1), rel=1e-12)
    x = np.linspace(1.01, 1.9, 25)
    np.testing.assert_allclose(M.df_pe(x), _fd(M.f_pe, x), rtol=1e-6)


def test_tendon_force_strain():
    eps0 = 0.04
    eps_toe, k_lin = M.tendon_constants(eps0)
    assert eps_toe / eps0 == pytest.approx(0.609, abs=5e-4)  # Thelen's rounded 0.609
    assert k_lin * eps0 == pytest.approx(1.712, abs=5e-4)  # and 1.712 / eps0
    assert M.f_t(0.0) == 0.0
    assert M.f_t(-0.01) == 0.0  # slack
    assert M.f_t(eps_toe) == pytest.approx(0.33, rel=1e-12)
    assert M.f_t(eps0) == pytest.approx(1.0, rel=1e-12)
    # slope continuous at the toe-to-linear transition
    left = (M.f_t(eps_toe) - M.f_t(eps_toe - 1e-7)) / 1e-7
    right = (M.f_t(eps_toe + 1e-7) - M.f_t(eps_toe)) / 1e-7
    assert left == pytest.approx(right, rel=1e-4)
    e = np.concatenate([np.linspace(0.001, eps_toe - 1e-4, 10), np.linspace(eps_toe + 1e-4, 0.08, 10)])
    np.testing.assert_allclose(M.df_t(e), _fd(M.f_t, e, 1e-8), rtol=1e-5)
    np.testing.assert_allclose(M.f_t_inv(M.f_t(e)), e, rtol=1e-10)


def test_force_velocity_known_points_and_inverse():
    assert M.f_v(0.0) == pytest.approx(1.0)
    assert M.f_v(-1.0) == pytest.approx(0.0, abs=1e-15)
    # Thelen 2003 eq. 6-7 by hand: fv = 0.5 -> v = (0.5 - 1) / (1 + 0.5 / 0.25) = -1/6;
    # fv = 1.2 -> v = 0.2 / (c (1.4 - 1.2)), c = (2 + 8) / 0.4 = 25 -> 0.04.
    assert M.f_v_inv(0.5) == pytest.approx(-1.0 / 6.0, rel=1e-12)
    assert M.f_v_inv(1.2) == pytest.approx(0.04, rel=1e-12)
    assert M.f_v(-1.0 / 6.0) == pytest.approx(0.5, rel=1e-12)
    assert M.f_v(0.04) == pytest.approx(1.2, rel=1e-12)
    v = np.linspace(-3.0, 3.0, 601)
    fv = M.f_v(v)
    assert np.all(np.diff(fv) > 0)  # strictly increasing, linear continuation beyond the curve
    np.testing.assert_allclose(M.f_v_inv(fv), v, atol=1e-10)
    f = np.linspace(-0.5, 2.0, 251)
    np.testing.assert_allclose(M.f_v(M.f_v_inv(f)), f, atol=1e-10)
    vv = v[np.abs(v) > 1e-3]
    np.testing.assert_allclose(M.df_v(vv), _fd(M.f_v, vv, 1e-7), rtol=1e-5)
    assert np.all(np.isfinite(M.f_v_inv(np.array([-1e6, 1.33, 1.4, 1e6]))))


def test_eccentric_force_velocity_is_linear_and_unbounded_past_the_threshold():
    """Past threshold * flen the curve goes on along its tangent (as OpenSim's Thelen2003Muscle
    extrapolates): it does not level off at flen, and the docstring and docs/science.md say so."""
    v_hi = (0.95 * 1.4 - 1.0) / (25.0 * (1.4 - 0.95 * 1.4))  # f_v(v_hi) = 0.95 flen, c = 25
    assert M.f_v(v_hi) == pytest.approx(1.33, rel=1e-12)
    slope = M.df_v(v_hi + 1e-9)
    v = np.linspace(v_hi, 100.0, 50)
    np.testing.assert_allclose(M.f_v(v), 1.33 + slope * (v - v_hi), rtol=1e-12)
    assert slope == pytest.approx(0.30625, rel=1e-9)
    assert M.f_v(1.0) == pytest.approx(1.5785, rel=1e-9) and M.f_v(10.0) == pytest.approx(4.33475, rel=1e-9)
    assert M.f_v(100.0) > 30.0  # unbounded, far above flen = 1.4
    doc = " ".join(M.f_v.__doc__.split())
    assert "-> flen" not in doc and "unbounded" in doc
    assert "f_v(1) = 1.58, f_v(10) = 4.33" in doc and "slope 0.306" in doc
    row = _science_row("eq. 9, force-velocity")
    assert "unbounded" in row and "1.58" in row and "4.33" in row


def _science_row(start: str) -> str:
    """The row of docs/science.md's table of readings that starts with ``| start``."""
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "science.md").read_text()
    (row,) = [line for line in text.splitlines() if line.startswith("| " + start)]
    return row


def test_activation_constants_validated():
    with pytest.raises(M.MuscleError):
        M.CurveConstants(t_act=0.0)
    with pytest.raises(M.MuscleError):
        M.CurveConstants(flen=0.9)
    with pytest.raises(M.MuscleError):
        M.CurveConstants(a_min=0.0)
    assert issubclass(M.MuscleError, ControlError) and issubclass(M.MuscleError, LtdmError)


# --- activation dynamics --------------------------------------------------------------------------


def _reference_activation(u, a0, t_end, t_act=0.010, t_deact=0.040):
    def rhs(_t, y):
        a = y[0]
        tau = t_act * (0.5 + 1.5 * a) if u >= a else t_deact / (0.5 + 1.5 * a)
        return [(u - a) / tau]

    sol = solve_ivp(rhs, (0.0, t_end), [a0], rtol=1e-10, atol=1e-12, dense_output=True)
    return sol.sol


@pytest.mark.parametrize("u, a0, t_end", [(1.0, 0.01, 0.02), (0.01, 1.0, 0.08), (0.5, 0.01, 0.02)])
def test_activation_step_is_second_order_not_exact(u, a0, t_end):
    """The exponential step with tau at the predicted midpoint: its error falls 4x per halving
    of dt (second order), and it is not exact at any dt; docs/science.md says so."""
    exact = _reference_activation(u, a0, t_end)(t_end)[0]
    errs = []
    for dt in (2e-3, 1e-3, 5e-4):
        a = np.array(a0)
        for _ in range(round(t_end / dt)):
            a = M.activation_step(np.array(u), a, dt)
        errs.append(abs(float(a) - exact))
    assert errs[-1] > 1e-7  # not exact
    for coarse, fine in zip(errs, errs[1:], strict=False):
        assert 3.5 < coarse / fine < 4.5
    row = _science_row("§2.1 eq. 1-2, activation dynamics")
    assert "exact exponential" not in row and "second order" in row and "midpoint" in row


@pytest.mark.parametrize("u, a0", [(1.0, 0.01), (0.01, 1.0)], ids=["rise", "fall"])
def test_activation_step_response(params, u, a0, sim_range):
    lmt = 0.5 * (sim_range[0] + sim_range[1])
    errs = []
    for dt in (1e-3, 2.5e-4):
        h = M.HillMuscles(params, dt)
        h.reset(lmt, a0)
        n = int(round(0.1 / dt))
        traj = np.empty(n)
        for k in range(n):
            h.step(np.full(N, u), lmt, np.zeros(N))
            traj[k] = h.activation[0]
        ref = _reference_activation(u, a0, 0.1)(dt * np.arange(1, n + 1))[0]
        errs.append(np.abs(traj - ref).max())
    assert errs[0] < 0.02 and errs[1] < errs[0] / 2  # close to eq. 1-2 and converging with dt
    # Time constants: rising from rest, the initial rate is 1 / (0.5 t_act); falling from 1, 2 / t_deact.
    h = M.HillMuscles(params, 1e-6)
    h.reset(lmt, a0)
    h.step(np.full(N, u), lmt, np.zeros(N))
    rate = (h.activation[0] - a0) / 1e-6
    expected = (u - a0) / (0.010 * (0.5 + 1.5 * a0)) if u > a0 else (u - a0) * (0.5 + 1.5 * a0) / 0.040
    assert rate == pytest.approx(expected, rel=2e-3)


def test_activation_rise_faster_than_fall(params, sim_range):
    lmt = 0.5 * (sim_range[0] + sim_range[1])
    up, down = M.HillMuscles(params), M.HillMuscles(params)
    up.reset(lmt, 0.01)
    down.reset(lmt, 1.0)
    for _ in range(20):
        up.step(np.ones(N), lmt, np.zeros(N))
        down.step(np.zeros(N), lmt, np.zeros(N))
    rise = (up.activation[0] - 0.01) / 0.99
    fall = (1.0 - down.activation[0]) / 0.99
    assert rise == pytest.approx((_reference_activation(1.0, 0.01, 0.02)(0.02)[0] - 0.01) / 0.99, abs=0.01)
    assert fall == pytest.approx((1.0 - _reference_activation(0.01, 1.0, 0.02)(0.02)[0]) / 0.99, abs=0.01)
    assert rise > 1.4 * fall  # t_act = 10 ms against t_deact = 40 ms


# --- statics ----------------------------------------------------------------------------------------


def test_isometric_force_at_optimal_length_is_f0(params):
    l_mt = params.l_opt + params.l_slack * (1.0 + params.eps0)  # fiber at l_opt, tendon at F0
    F = M.HillMuscles(params).equilibrium_tension(1.0, l_mt)
    np.testing.assert_allclose(F, arm.MAX_TENSION, rtol=1e-8)
    h = M.HillMuscles(params)
    h.reset(l_mt, 1.0)
    np.testing.assert_allclose(h.normalized_fiber_length, 1.0, atol=1e-9)
    for _ in range(300):  # the dynamic model holds it
        T = h.step(np.ones(N), l_mt, np.zeros(N))
    np.testing.assert_allclose(T, arm.MAX_TENSION, rtol=1e-6)


def test_pennation_scales_isometric_force(sim_range):
    alpha = 0.3
    p = M.params_for_lengths(*sim_range, pennation=alpha)
    h = M.HillMuscles(p)
    # fiber at l_opt: along the tendon it is l_opt cos(alpha); the tendon carries F0 cos(alpha)
    strain = M.f_t_inv(math.cos(alpha), p.eps0)
    l_mt = p.l_opt * math.cos(alpha) + p.l_slack * (1.0 + strain)
    F = h.equilibrium_tension(1.0, l_mt)
    np.testing.assert_allclose(F, p.f0 * math.cos(alpha), rtol=1e-8)


@pytest.mark.parametrize("pennation", [0.0, 0.35])
def test_static_solve_stops_early_with_the_numbers_of_all_80_halvings(sim_range, pennation):
    # The bisection stops once (lo, hi) no longer change; it must give, bit for bit, what the
    # full 80 halvings give (slack tendons, a ~ 0 and a = 1 included).
    h = M.HillMuscles(M.params_for_lengths(*sim_range, pennation=np.linspace(0.0, pennation, N)))
    rng = np.random.default_rng(11)
    for k in range(40):
        l_mt = rng.uniform(0.9 * sim_range[0], 1.05 * sim_range[1])
        if k % 5 == 0:
            l_mt[:4] *= 0.7  # slack
        a = rng.uniform(0.0, 1.0, N) if k % 3 else np.full(N, float(k % 2))
        lo = h._lm_min.copy()
        hi = np.sqrt((l_mt / h._lopt) ** 2 + h._h2) + 1e-9
        slack = h._static_residual(lo, a, l_mt) <= 0.0
        for _ in range(80):
            mid = 0.5 * (lo + hi)
            pos = h._static_residual(mid, a, l_mt) > 0.0
            lo, hi = np.where(pos, mid, lo), np.where(pos, hi, mid)
        full = np.where(slack, h._lm_min, 0.5 * (lo + hi))
        assert h._solve_static(a, l_mt).tobytes() == full.tobytes()


def test_activation_for_tension_inverts_equilibrium(params, sim_range):
    h = M.HillMuscles(params)
    rng = np.random.default_rng(3)
    for _ in range(5):
        a = rng.uniform(0.05, 1.0, N)
        l_mt = rng.uniform(sim_range[0], sim_range[1])
        F = h.equilibrium_tension(a, l_mt)
        assert np.all(F > 0)
        np.testing.assert_allclose(h.activation_for_tension(F, l_mt), a, atol=1e-6)
    assert np.all(h.activation_for_tension(np.zeros(N), sim_range[0]) == 0.0)
    with pytest.raises(M.MuscleError):
        h.activation_for_tension(np.full(N, -1.0), sim_range[0])


def test_dynamics_settle_to_statics(params, sim_range):
    h = M.HillMuscles(params)
    l_mt = 0.3 * sim_range[0] + 0.7 * sim_range[1]
    a = np.linspace(0.1, 0.9, N)
    h.reset(l_mt, 0.01)
    for _ in range(1500):
        T = h.step(a, l_mt, np.zeros(N))
    np.testing.assert_allclose(T, h.equilibrium_tension(a, l_mt), rtol=1e-4)


def test_fibers_stay_on_useful_range_over_sim_joint_box(params):
    from ltdm_sim.plant import ArmPlant

    plant = ArmPlant()
    h = M.HillMuscles(params)
    rng = np.random.default_rng(7)
    lo, hi = np.inf, -np.inf
    for q in rng.uniform(arm.JOINT_LOWER, arm.JOINT_UPPER, size=(60, arm.N_JOINTS)):
        l_mt = plant.muscle_lengths_at(q)
        for a in (0.05, 0.5, 1.0):
            h.reset(l_mt, a)
            lm = h.normalized_fiber_length
            lo, hi = min(lo, lm.min()), max(hi, lm.max())
    assert 0.6 < lo and hi < 1.4, (lo, hi)


def test_params_for_lengths_rejects_bad_ranges(sim_range):
    lo, hi = sim_range
    with pytest.raises(M.MuscleError, match="excursion"):
        M.params_for_lengths(hi, lo)
    with pytest.raises(M.MuscleError, match="too short"):
        M.params_for_lengths(lo * 0.01, lo * 0.01 + (hi - lo))
    with pytest.raises(M.MuscleError, match="finite"):
        M.params_for_lengths(np.full(N, np.nan), hi)
    with pytest.raises(M.MuscleError, match="l_opt"):
        M.MuscleParams(f0=arm.MAX_TENSION, l_opt=np.zeros(N), l_slack=np.ones(N))


def test_params_from_config(sim_range):
    from ltdm_sim.plant import ArmPlant

    p = M.params_from_config(ArmPlant().muscle_lengths_at)  # the shipped config file
    assert p.curves == M.CurveConstants()
    np.testing.assert_array_equal(p.f0, arm.MAX_TENSION)
    assert not p.l_opt.flags.writeable
    cfg = {
        "f0": {"default": 100.0, "elbow_flexor": 250.0},
        "l_opt": 0.1,
        "l_slack": 0.2,
        "curves": {"gamma": 0.225},
    }
    q = M.params_from_config(None, cfg)
    assert q.f0[arm.MUSCLE_NAMES.index("elbow_flexor")] == 250.0 and q.f0[0] == 100.0
    assert q.curves.gamma == 0.225
    with pytest.raises(M.MuscleError, match="unknown muscles"):
        M.params_from_config(None, {**cfg, "f0": {"default": 1.0, "bicep": 2.0}})
    with pytest.raises(M.MuscleError, match="curves"):
        M.params_from_config(None, {**cfg, "curves": {"gama": 0.4}})
    with pytest.raises(M.MuscleError, match="length model"):
        M.params_from_config(None, {})


def test_params_from_config_rejects_what_it_would_silently_ignore(sim_range):
    """Researchers edit muscles.yaml by hand: a typo, half of an explicit geometry or a value
    out of range is an error that names it, not a default that quietly stays."""
    from ltdm_sim.plant import ArmPlant

    shipped = M.load_config()
    assert set(shipped) <= set(M.CONFIG_KEYS)
    lengths_at = ArmPlant().muscle_lengths_at
    with pytest.raises(ControlError, match=r"unknown keys \['eps_0', 'penation'\].*'eps0'.*'pennation'"):
        M.params_from_config(lengths_at, {**shipped, "eps_0": 0.08, "penation": 0.3})
    with pytest.raises(ControlError, match=r"curves: unknown keys \['gama'\].*'gamma'"):
        M.params_from_config(lengths_at, {"curves": {"gama": 0.4}})
    with pytest.raises(ControlError, match="curves: expected a mapping"):
        M.params_from_config(lengths_at, {"curves": [0.4]})
    with pytest.raises(ControlError, match="l_opt is given but l_slack is not"):
        M.params_from_config(lengths_at, {"l_opt": 0.05})
    with pytest.raises(ControlError, match="l_slack is given but l_opt is not"):
        M.params_from_config(lengths_at, {**shipped, "l_slack": 0.2})
    for bad in (-3.0, 1.5, float("nan")):
        with pytest.raises(ControlError, match="reference_force"):
            M.params_from_config(lengths_at, {"reference_force": bad})
    with pytest.raises(ControlError, match="reference_force"):
        M.params_from_config(lengths_at, {"reference_force": "half"})
    with pytest.raises(ControlError, match="fiber_range"):
        M.params_from_config(lengths_at, {"fiber_range": [0.7]})
    for bad in (-1, 2.5):
        with pytest.raises(ControlError, match="range_samples"):
            M.params_from_config(lengths_at, {"range_samples": bad})
    with pytest.raises(ControlError, match="reference_force"):
        M.params_for_lengths(*sim_range, reference_force=-3.0)
    # the edges of the ranges and an omitted key still load
    assert (
        M.params_from_config(lengths_at, {"reference_force": 0.0, "range_samples": 0}).curves
        == M.CurveConstants()
    )


def test_curve_constants_range_checked():
    for bad, match in (
        ({"solve_tol": -1.0}, "solve_tol"),
        ({"solve_tol": 0.0}, "solve_tol"),
        ({"min_fiber": 5.0}, "min_fiber"),
        ({"min_fiber": 0.0}, "min_fiber"),
        ({"newton_iters": 2.9}, "newton_iters"),
        ({"newton_iters": 0}, "newton_iters"),
        ({"newton_iters": True}, "newton_iters"),
        ({"gamma": "0.45"}, "gamma"),
        ({"t_act": math.inf}, "t_act"),
        ({"damping": 0.0}, "damping"),
    ):
        with pytest.raises(ControlError, match=match):
            M.CurveConstants(**bad)
    # a whole number written as a float (YAML "4.0") is the integer
    c = M.CurveConstants(newton_iters=4.0)
    assert type(c.newton_iters) is int and c == M.CurveConstants()
    assert M.CurveConstants(newton_iters=np.int64(3)).newton_iters == 3


# --- implicit fiber step: accuracy and robustness ------------------------------------------------


def _drive(params, iters, sim_range, n=800, dt=1e-3):
    h = M.HillMuscles(params.with_curves(newton_iters=iters), dt)
    lo, hi = sim_range
    t = np.arange(n) * dt
    phase = np.linspace(0, 2, N)
    l_mt = lo + (hi - lo) * (0.5 + 0.4 * np.sin(2 * np.pi * 1.5 * t[:, None] + phase))
    v_mt = (hi - lo) * 0.4 * 2 * np.pi * 1.5 * np.cos(2 * np.pi * 1.5 * t[:, None] + phase)
    u = 0.5 + 0.45 * np.sign(np.sin(2 * np.pi * 3 * t[:, None] + phase))
    h.reset(l_mt[0], 0.5)
    out = np.array([h.step(u[k], l_mt[k], v_mt[k]) for k in range(n)])
    return out, h


def test_default_solve_matches_converged_solve(params, sim_range):
    fast, h = _drive(params, params.curves.newton_iters, sim_range)
    exact, _ = _drive(params.with_curves(solve_tol=1e-12), 30, sim_range)
    assert np.max(np.abs(fast - exact) / params.f0) < 1e-4
    assert h.iterations < 3.5 * len(fast)  # a few iterations per step on average
    assert np.abs(exact).max() > 0.3 * params.f0.min()  # the drive did load the muscles
    # and the 1 ms solution is close to a 0.25 ms one (backward Euler converges with dt)
    fine, _ = _drive(params, 4, sim_range, n=3200, dt=2.5e-4)
    assert np.sqrt(np.mean(((fast - fine[3::4]) / params.f0) ** 2)) < 0.02


def test_step_solves_force_balance(params, sim_range):
    h = M.HillMuscles(params.with_curves(newton_iters=30, solve_tol=1e-13))
    l_mt = 0.5 * (sim_range[0] + sim_range[1])
    h.reset(l_mt, 0.2)
    before = h.fiber_length
    v = np.full(N, 0.05)
    h.step(np.full(N, 0.9), l_mt + 1e-3 * v, v)
    assert np.abs(h.force_balance_residual(l_mt + 1e-3 * v, before)).max() < 1e-6


def test_v_mt_is_checked_but_not_used(params, sim_range):
    """As the docstrings say: the fiber velocity comes from the implicit length step, so the
    measured v_mt changes nothing (either backend), but a non-finite one is still refused."""
    from ltdm_control import kernels

    backends = ["numpy"] + (["numba"] if kernels.AVAILABLE else [])
    l_mt = 0.5 * (sim_range[0] + sim_range[1])
    for backend in backends:
        runs = []
        for v in (0.0, 5.0, -5.0):
            h = M.HillMuscles(params, backend=backend)
            h.reset(l_mt, 0.3)
            runs.append([h.step(np.full(N, 0.6), l_mt + 1e-4 * k, np.full(N, v)) for k in range(30)])
        np.testing.assert_array_equal(runs[0], runs[1])
        np.testing.assert_array_equal(runs[0], runs[2])
        with pytest.raises(M.MuscleError, match="v_mt finite"):
            h.step(np.full(N, 0.6), l_mt, np.full(N, np.nan))
    step_doc = " ".join(M.HillMuscles.step.__doc__.split())
    assert "``v_mt`` (m/s) is checked to be finite" in step_doc and "otherwise unused" in step_doc
    assert "muscle-tendon lengths and velocities" not in " ".join(M.__doc__.split())


def test_force_balance_residual_without_lm_prev_is_the_static_residual(params, sim_range):
    h = M.HillMuscles(params, backend="numpy")
    l_mt = 0.5 * (sim_range[0] + sim_range[1])
    h.reset(l_mt, 0.2)
    h.step(np.full(N, 0.9), l_mt + 1e-3, np.zeros(N))  # a moving fiber: the step's residual is not static
    lm = h.normalized_fiber_length
    np.testing.assert_allclose(
        h.force_balance_residual(l_mt + 1e-3), h._static_residual(lm, h.activation, l_mt + 1e-3), atol=1e-15
    )
    assert "static" in M.HillMuscles.force_balance_residual.__doc__


def test_no_nan_over_edge_sweep(params, sim_range):
    lo, hi = sim_range
    h = M.HillMuscles(params)
    slack = params.l_slack * 0.8  # shorter than the tendon alone
    lengths = [slack, lo, 0.5 * (lo + hi), hi, 1.5 * hi]
    for a in (0.0, 0.01, 0.3, 1.0):
        for l_mt in lengths:
            for v in (-0.5, 0.0, 0.5):
                h.reset(l_mt, a)
                for k in range(30):
                    u = a if k % 2 else 1.0 - a  # excitation jumps every step
                    T = h.step(np.full(N, u), l_mt, np.full(N, v))
                    assert np.all(np.isfinite(T)) and np.all(T >= 0.0)
                    assert np.all(np.isfinite(h.fiber_length)) and np.all(h.fiber_length > 0)
    h.reset(slack, 1.0)
    assert np.all(h.step(np.ones(N), slack, np.zeros(N)) == 0.0)  # slack tendon: no tension
    # abrupt jumps between slack and 1.5x at full and no activation
    for k in range(200):
        l_mt = slack if (k // 7) % 2 else 1.5 * hi
        T = h.step(np.full(N, float(k % 3 == 0)), l_mt, np.full(N, 3.0 * (-1) ** k))
        assert np.all(np.isfinite(T)) and np.all(T >= 0.0)


def test_bad_inputs_raise(params, sim_range):
    h = M.HillMuscles(params)
    l_mt = sim_range[0]
    h.reset(l_mt)
    z = np.zeros(N)
    with pytest.raises(M.MuscleError, match="excitation"):
        h.step(np.full(N, 1.5), l_mt, z)
    with pytest.raises(M.MuscleError, match="excitation"):
        h.step(np.full(N, np.nan), l_mt, z)
    with pytest.raises(M.MuscleError, match="shape"):
        h.step(np.zeros(14), l_mt, z)
    with pytest.raises(M.MuscleError, match="l_mt"):
        h.step(z, np.full(N, np.nan), z)
    with pytest.raises(M.MuscleError, match="l_mt"):
        h.step(z, -l_mt, z)
    with pytest.raises(M.MuscleError, match="v_mt"):
        h.step(z, l_mt, np.full(N, np.inf))
    with pytest.raises(M.MuscleError, match="dt"):
        M.HillMuscles(params, 0.0)
    with pytest.raises(M.MuscleError, match="a0"):
        h.reset(l_mt, 2.0)
    assert not h.activation.flags.writeable and not h.fiber_length.flags.writeable


def test_the_closed_form_force_velocity_root_is_the_root_on_every_branch():
    """A f_v(v) + Kv v = F solved in closed form, both backends, against bisection, over a grid
    that covers the eccentric branch with a negative linear coefficient (found in review: the
    negative root was taken there and clamped to 0)."""
    from ltdm_control import kernels as K
    from ltdm_control import muscle as M

    p = M.MuscleParams(f0=100.0, l_opt=0.1, l_slack=0.2)
    h = M.HillMuscles(p, dt=1e-3, backend="numpy")
    c = p.curves
    cc, fhi, vhi, dvhi, dvlo = M._fv_consts(c.af, c.flen, c.fv_threshold)

    def lhs(A, Kv, v):
        return A * M.f_v(np.array([v]), c.af, c.flen, c.fv_threshold)[0] + Kv * v

    worst = 0.0
    for A in (1e-3, 0.01, 0.3, 1.0):
        for Kv in (0.05, 0.5, 2.0):
            Fs = np.linspace(-1.5 * Kv, A * fhi + Kv * vhi + 0.5, 15)
            v_np = h._solve_fv(np.full(15, A), np.full(15, Kv), Fs)
            for F, vn in zip(Fs, v_np, strict=True):
                lo, hi = -50.0, 50.0
                for _ in range(200):  # the left side increases in v: bisection
                    mid = 0.5 * (lo + hi)
                    lo, hi = (lo, mid) if lhs(A, Kv, mid) > F else (mid, hi)
                vk = K._solve_fv(A, Kv, F, c.af, cc, c.flen, vhi, fhi, dvhi, dvlo)
                worst = max(worst, abs(vn - lo), abs(vk - lo))
    assert worst < 1e-9, worst


@pytest.mark.parametrize("value", [None, "0.04", float("nan"), [0.04] * 14 + [None], {"default": None}])
def test_a_null_or_non_number_eps0_or_pennation_is_named(value):
    """A YAML null for eps0 failed far from its cause ("l_slack has non-finite values")."""
    from ltdm_sim.plant import ArmPlant

    plant = ArmPlant()
    for key in ("eps0", "pennation"):
        cfg = {**M.load_config(), key: value}
        with pytest.raises(M.MuscleError, match=f"muscle config {key}: expected finite numbers"):
            M.params_from_config(plant.muscle_lengths_at, cfg)
