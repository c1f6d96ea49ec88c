"""DDILC (paper section 3): each step against a hand computation, the reset rules
on crafted data, learning on a small known nonlinear MIMO plant, state round trip."""

import numpy as np
import pytest
from ltdm_control.controller import zero_phase_lowpass
from ltdm_control.ddilc import (
    DdilcController,
    DdilcCore,
    feedforward_update,
    feedforward_update_steps,
    fixed_point_increment,
    predicted_error,
    projection_update,
    reset_phi,
    xi_update,
)

from ltdm_control import ControlError


class ToyPlant:
    """3 outputs: first-order activation (20 ms), a damped spring per output, a
    nonlinear input gain and cross-coupling; more input shortens y (dy/du < 0)."""

    C = np.array([[1.0, 0.2, 0.0], [0.1, 1.0, 0.15], [0.0, 0.2, 1.0]])

    def __init__(self, dt=1e-3):
        self.dt = dt

    def reset(self):
        self.a = np.full(3, 0.2)
        self.y = np.zeros(3)
        self.v = np.zeros(3)
        return self.y.copy()

    def step(self, u):
        dt = self.dt
        self.a += dt / 0.02 * (u - self.a)
        force = -self.C @ (0.5 * self.a + 0.5 * self.a**2)
        self.v += dt * (force - 60.0 * self.y - 8.0 * self.v + 0.6)
        self.y += dt * self.v
        return self.y.copy()


DT = 1e-3
N = 1500


def _desired():
    t = np.arange(N) * DT
    return 0.004 * np.sin(2 * np.pi * t / 1.0)[:, None] * np.array([1.0, -0.7, 0.5])


def _run(core, plant, yd, trials):
    errs = []
    for _ in range(trials):
        y = plant.reset()
        core.begin_trial(yd)
        for i in range(N):
            y = plant.step(core.step(i, y))
        errs.append(core.end_trial()["y_error_mean_mm"])
    return errs


def test_projection_update_matches_hand_computation():
    phi = np.array([[-1.0, 0.1], [0.0, -2.0]])
    dy = np.array([0.3, -0.2])
    du = np.array([0.5, 1.0])
    # resid = dy - phi du = [0.3 - (-0.5 + 0.1), -0.2 - (-2.0)] = [0.7, 1.8]
    # |du|^2 = 1.25; factor rho/(mu + 1.25) = 0.5/1.5
    expect = phi + (0.5 / 1.5) * np.array([[0.35, 0.7], [0.9, 1.8]])
    np.testing.assert_allclose(projection_update(phi, dy, du, 0.5, 0.25), expect)
    # the estimator's fixed point: a consistent (phi, dy, du) leaves phi unchanged
    np.testing.assert_allclose(projection_update(phi, phi @ du, du, 1.0, 0.1), phi)


def test_projection_estimator_identifies_a_constant_gain():
    rng = np.random.default_rng(3)
    truth = np.array([[-0.5, 0.02, 0.0], [0.01, -0.8, 0.03], [0.0, -0.02, -0.3]])
    phi = -0.1 * np.eye(3)
    for _ in range(400):
        du = rng.normal(size=3)
        phi = projection_update(phi, truth @ du, du, 0.5, 1e-3)
    np.testing.assert_allclose(phi, truth, atol=1e-6)


def test_reset_rules_fire_on_crafted_entries_only():
    init = -1e-3 * np.eye(3)
    c1, c2, a = 1e-4, 1e-4, 100.0  # diagonal magnitude in [1e-4, 1e-2]
    phi = np.array(
        [
            [-5e-3, 5e-5, -2e-4],  # ok diag, ok off, off too big -> reset
            [0.0, 2e-3, 0.0],  # diag changed sign -> reset
            [0.0, 9e-5, -5e-5],  # diag too small -> reset
        ]
    )
    out, mask = reset_phi(phi, init, c1, c2, a)
    expect_mask = np.array([[False, False, True], [False, True, False], [False, False, True]])
    np.testing.assert_array_equal(mask, expect_mask)
    assert out[0, 2] == 0.0 and out[1, 1] == -1e-3 and out[2, 2] == -1e-3
    assert out[0, 0] == -5e-3 and out[0, 1] == 5e-5 and out[2, 1] == 9e-5
    # too large a diagonal entry
    big = init.copy()
    big[1, 1] = -2e-2
    out, mask = reset_phi(big, init, c1, c2, a)
    assert mask.sum() == 1 and out[1, 1] == -1e-3
    # nothing fires inside the bounds
    _, mask = reset_phi(init * 3, init, c1, c2, a)
    assert not mask.any()
    # an off-diagonal entry that starts nonzero is reset when its sign changes
    init2 = init.copy()
    init2[0, 1] = 2e-5
    flipped = init2.copy()
    flipped[0, 1] = -2e-5
    out, mask = reset_phi(flipped, init2, c1, c2, a)
    assert mask[0, 1] and out[0, 1] == 2e-5


def test_predicted_error_and_fixed_point_match_hand_computation():
    phi = np.diag([-0.5, -2.0])
    ydn = np.array([1.0, 2.0])
    y = np.array([0.5, 1.0])
    dub = np.array([0.2, -0.1])
    np.testing.assert_allclose(predicted_error(ydn, y, phi, dub), [0.5 + 0.1, 1.0 - 0.2])
    # fixed point, l_e = 2: du = X1 (dyd - phi du) + X2 r  -> scalar per channel for diagonal matrices
    x1, x2 = np.diag([-3.0, -1.0]), np.diag([0.5, 0.25])
    xi = np.hstack([x1, x2])
    dyd = np.array([0.1, -0.2])
    r = np.array([0.4, 0.8])
    du = fixed_point_increment(xi, phi, dyd, r)
    # channel 0: du = -3 (0.1 + 0.5 du) + 0.2  -> du (1 + 1.5) = -0.1 -> du = -0.04
    # channel 1: du = -1 (-0.2 + 2 du) + 0.2  -> du (1 + 2) = 0.4   -> du = 0.4/3
    np.testing.assert_allclose(du, [-0.04, 0.4 / 3])
    np.testing.assert_allclose(du, x1 @ (dyd - phi @ du) + x2 @ r)


def test_xi_update_matches_hand_computation_and_descends():
    xi = np.array([[-2.0, 0.5], [0.0, -1.0]])  # m = 2, l_e = 1
    phi = np.array([[-1.0, 0.0], [0.5, -2.0]])
    e = np.array([0.1, -0.2])
    r = np.array([0.3, 0.4])
    eta, lam = 0.5, 0.2
    # Phi^T e = [-0.1 - 0.1, 0.4] = [-0.2, 0.4];  Xi r = [-0.4, -0.4]
    # row factor: eta Phi^T e - eta lam Xi r = [-0.1 + 0.04, 0.2 + 0.04] = [-0.06, 0.24]
    expect = xi + np.outer([-0.06, 0.24], r)
    np.testing.assert_allclose(xi_update(xi, phi, e, r, eta, lam), expect)
    # it is a gradient step: Q(Xi) = 1/2|e0 - Phi Xi r|^2 + lam/2 |Xi r|^2 falls for a small eta
    e0 = e + phi @ (xi @ r)

    def q(x):
        return 0.5 * np.sum((e0 - phi @ (x @ r)) ** 2) + 0.5 * lam * np.sum((x @ r) ** 2)

    assert q(xi_update(xi, phi, e, r, 0.05, lam)) < q(xi)


def test_feedforward_update_lead_filter_and_bounds():
    n = 10
    u_f = np.full((n, 2), 0.5)
    e = np.arange(n * 2, dtype=float).reshape(n, 2) * 0.01
    out = feedforward_update(u_f, e, -1.0, 3)
    expect = 0.5 - e[np.minimum(np.arange(n) + 3, n - 1)]
    np.testing.assert_allclose(out, np.clip(expect, 0, 1))
    # the paper's form: lead 1, no filter
    np.testing.assert_allclose(feedforward_update(u_f, e, -2.0, 1)[0], 0.5 - 2 * e[1])
    # absorbing the feedback, bounds
    ub = np.full((n, 2), 0.7)
    assert feedforward_update(u_f, 0 * e, -1.0, 0, u_b=ub).max() == 1.0
    assert feedforward_update(u_f, e, 100.0, 0, lower=0.05).min() >= 0.05
    with pytest.raises(ControlError):
        feedforward_update(u_f, e[:5], -1.0, 1)


def test_q_filter_is_zero_phase_low_pass():
    dt = 1e-3
    t = np.arange(3000) * dt
    slow = np.sin(2 * np.pi * 1.0 * t)
    fast = 0.5 * np.sin(2 * np.pi * 80.0 * t)
    out = zero_phase_lowpass(slow + fast, 5.0, dt, 2)
    mid = slice(500, 2500)
    assert np.max(np.abs(out[mid] - slow[mid])) < 0.02  # no phase lag, fast part removed
    with pytest.raises(ControlError):
        zero_phase_lowpass(slow, 600.0, dt)


def test_ddilc_learns_a_nonlinear_mimo_plant():
    core = DdilcCore(3, DT, {"kp": 40.0, "kd": 0.0, "absorb_feedback": False, "u_floor": 0.0})
    errs = _run(core, ToyPlant(DT), _desired(), 8)
    assert errs[-1] < 0.4 * errs[0], errs
    assert all(b < a for a, b in zip(errs[2:], errs[3:], strict=False)), errs
    # and without the feed-forward (beta = 0) there is no improvement over trials
    flat = _run(
        DdilcCore(3, DT, {"kp": 40.0, "kd": 0.0, "beta": 0.0, "absorb_feedback": False, "u_floor": 0.0}),
        ToyPlant(DT),
        _desired(),
        3,
    )
    assert flat[-1] > 0.9 * flat[0]
    assert errs[-1] < 0.5 * flat[-1]


def test_fixed_point_causality_and_paper_form_run_and_learn():
    params = {
        "kp": 40.0,
        "kd": 0.0,
        "causality": "fixed_point",
        "phi_increment": "feedback",
        "memory": "restart",
        "absorb_feedback": False,
        "u_floor": 0.0,
    }
    errs = _run(DdilcCore(3, DT, params), ToyPlant(DT), _desired(), 5)
    assert errs[-1] < 0.6 * errs[0], errs


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_first_phi_update_of_a_trial_sees_no_input_increment(backend):
    """u(-1) is unknown at a trial's start: the update at t = 1 must not take u(0) - 0 as du.

    With ``phi_increment="total"`` the old code took the whole excitation level u(0) (here the
    0.3 feed-forward) as the increment, and Phi moved at the first step of every trial.
    """
    if backend == "numba":
        pytest.importorskip("numba")
    params = {"kp": 40.0, "kd": 0.0, "u_floor": 0.3, "absorb_feedback": False}
    core = DdilcCore(3, DT, params, backend=backend)
    assert core.p["phi_increment"] == "total"
    plant = ToyPlant(DT)
    y = plant.reset()
    core.begin_trial(_desired())
    y = plant.step(core.step(0, y))
    y = plant.step(core.step(1, y))  # the update with du(0): none
    np.testing.assert_array_equal(core.phi, core.phi_init)
    assert core.phi_resets == 0
    for i in range(2, 40):  # later increments are the law's own: Phi learns from them
        y = plant.step(core.step(i, y))
    assert not np.array_equal(core.phi, core.phi_init)


def test_reset_rule_counter_and_saturation_in_a_trial():
    core = DdilcCore(3, DT, {"phi_c2": 1e-3, "phi_a": 1.5})  # a narrow band: the rules must fire
    plant = ToyPlant(DT)
    y = plant.reset()
    core.begin_trial(_desired())
    for i in range(N):
        u = core.step(i, y)
        assert u.min() >= core.p["u_floor"] and u.max() <= 1.0
        y = plant.step(u)
    stats = core.end_trial()
    assert stats["phi_resets"] > 0
    d = np.abs(np.diag(core.phi))
    assert np.all((d >= 1e-3) & (d <= 1.5e-3))


def test_bad_parameters_and_inputs_raise_specific_errors():
    with pytest.raises(ControlError, match="ddilc.beta"):
        DdilcCore(3, DT, {"beta": 5.0})  # must be <= 0: more excitation shortens
    with pytest.raises(ControlError, match="ddilc.nonsense"):
        DdilcCore(3, DT, {"nonsense": 1})
    core = DdilcCore(3, DT)
    with pytest.raises(ControlError):
        core.begin_trial(np.zeros((10, 2)))
    with pytest.raises(ControlError):
        core.end_trial()


def test_state_round_trip_through_npz(tmp_path):
    class Traj:
        dt = DT
        t = np.arange(200) * DT
        y = 0.15 + 0.001 * np.sin(np.arange(200)[:, None] * DT * 6.0 + np.arange(15))

    class Meas:
        def __init__(self, y):
            self.muscle_length = y

    c = DdilcController({"kp": 10.0})
    c.begin_trial(0, Traj)
    for i in range(200):
        c.step(i, Meas(Traj.y[i] + 0.002))
    c.end_trial()
    path = tmp_path / "ddilc.npz"
    c.save(path)
    d = DdilcController({"kp": 10.0})
    d.load(path)
    d.begin_trial(1, Traj)  # the pending state lands in the core here
    for key, val in c.state_dict().items():
        np.testing.assert_array_equal(d.state_dict()[key], val)
    assert d.iteration == 1
    assert not np.allclose(c.state_dict()["u_f"], 0.02)  # something was learned
    with pytest.raises(ControlError, match="ddilc"):
        from ltdm_control.baselines import PTypeIlc

        PTypeIlc().load(path)
    d.reset_learning()
    assert d.iteration == 0 and d.core.u_f is None


def test_absorb_gain_absorbs_that_fraction_of_the_feedback():
    """u_f after a trial = feedforward_update(..., u_b = gain * u_b); gain 1 is the plain absorption."""
    params = {"kp": 40.0, "kd": 0.0, "u_floor": 0.0, "q_cutoff": 0.0}
    after = {}
    for gain in (1.0, 0.3):
        core = DdilcCore(3, DT, {**params, "absorb_gain": gain})
        plant, yd = ToyPlant(DT), _desired()
        y = plant.reset()
        core.begin_trial(yd)
        u_f0 = core.u_f.copy()
        for i in range(N):
            y = plant.step(core.step(i, y))
        e, u_b = core.e_log.copy(), core.ub_log.copy()
        core.end_trial()
        p = core.p
        expected = feedforward_update(u_f0, e, p["beta"], p["lead"], u_b=gain * u_b, lower=0.0, upper=1.0)
        assert np.array_equal(core.u_f, expected), gain
        after[gain] = core.u_f
    assert not np.allclose(after[0.3], after[1.0])  # the first trials are alike; the updates differ
    with pytest.raises(ControlError, match="absorb_gain"):
        DdilcCore(3, DT, {**params, "absorb_gain": 1.5})


def _drain(pieces):
    n = 0
    while True:
        try:
            next(pieces)
            n += 1
        except StopIteration as done:
            return done.value, n


def test_the_update_in_pieces_is_the_update_bit_for_bit():
    """The controller node runs the learning update one muscle per control period."""
    rng = np.random.default_rng(3)
    u = rng.uniform(0, 1, (3000, 15))
    e = rng.normal(0, 1e-3, (3000, 15))
    ub = rng.normal(0, 0.01, (3000, 15))
    beta = rng.uniform(-6, -4, 15)
    kw = dict(u_b=ub, q_cutoff=3.0, dt=1e-3, lower=0.02)
    whole = feedforward_update(u, e, beta, 60, **kw)
    pieces, n = _drain(feedforward_update_steps(u, e, beta, 60, **kw))
    assert n == 15 and np.array_equal(pieces, whole)
    # a whole DDILC trial: end_trial and its pieces leave the same learned state
    a, b = (DdilcCore(3, DT, {"kp": 40.0, "kd": 0.0, "u_floor": 0.0}) for _ in range(2))
    yd = _desired()
    for core in (a, b):
        plant = ToyPlant(DT)
        y = plant.reset()
        core.begin_trial(yd)
        for i in range(N):
            y = plant.step(core.step(i, y))
    stats_a = a.end_trial()
    stats_b, n = _drain(b.end_trial_steps())
    assert n == 1 + 3 and stats_a == stats_b  # the statistics, then one piece per output
    assert np.array_equal(a.u_f, b.u_f) and a.iteration == b.iteration == 1
