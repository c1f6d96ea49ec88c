"""DDILC's learned state (twelfth session's review): what a trial cut short, a change of control
period and a gap of late periods do to u_f, Phi, Xi and the counts.

* A trial cut short changes no learned state: u_f, the iteration count, and Phi and Xi (they
  go back to their values at the trial's start; they kept the partial run's adaptation).
* A state or a trajectory at another control period is refused naming both periods (a new
  period dropped the learned state silently).
* Across a gap (``step_across``) the next Phi update pairs the measured output increment with
  the input increment the plant saw, u(i) - u(i0) (it took the last virtual step's, ~1/g of
  it), and the virtual steps' saturations are not counted as applied commands'.
"""

import copy
import logging

import numpy as np
import pytest
from ltdm_control.ddilc import DdilcController, DdilcCore
from test_ddilc import DT, N, ToyPlant, _desired

from ltdm_control import ControlError, kernels

#: Xi moves at this eta (at the default it is inert): the restore of Xi is then visible.
MOVING = {"kp": 40.0, "kd": 0.0, "u_floor": 0.0, "absorb_feedback": False, "eta": 1e9}


def _core(backend, params=None):
    if backend == "numba":
        pytest.importorskip("numba")
    return DdilcCore(3, DT, {**MOVING, **(params or {})}, backend=backend)


def _trial(core, plant, yd, n=N):
    """Steps 0..n-1 of a trial on ``plant`` (reset first)."""
    y = plant.reset()
    core.begin_trial(yd)
    for i in range(n):
        y = plant.step(core.step(i, y))


def _learned(core):
    return {k: np.array(v) for k, v in core.state_dict().items()}


def _assert_same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


# --- item 1: a trial cut short changes no learned state --------------------------------------------


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_a_trial_cut_short_gives_back_phi_and_xi(backend):
    core, plant, yd = _core(backend), ToyPlant(DT), _desired()
    _trial(core, plant, yd)
    core.end_trial()
    before = _learned(core)
    _trial(core, plant, yd, 700)
    assert not np.array_equal(core.phi, before["phi"])  # the partial run did adapt them ...
    assert not np.array_equal(core.xi, before["xi"])
    stats = core.end_trial(n_steps=700)
    assert stats["learned"] is False
    _assert_same(_learned(core), before)  # ... and gives it back (they kept it before)


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_the_repeated_trial_is_the_trial_as_if_never_cut(backend):
    """Trial, cut-short attempt, trial == trial, trial: bit for bit, u_f, Phi, Xi and all."""
    yd = _desired()
    a, b = _core(backend), _core(backend)
    for core, cut in ((a, False), (b, True)):
        plant = ToyPlant(DT)
        _trial(core, plant, yd)
        core.end_trial()
        if cut:
            _trial(core, plant, yd, 400)
            core.end_trial(n_steps=400)
        _trial(core, plant, yd)
        core.end_trial()
    _assert_same(_learned(b), _learned(a))


def test_a_trial_begun_over_an_unended_one_abandons_it():
    core, plant, yd = _core("numpy"), ToyPlant(DT), _desired()
    _trial(core, plant, yd)
    core.end_trial()
    before = _learned(core)
    _trial(core, plant, yd, 300)  # never ended
    core.begin_trial(yd)
    np.testing.assert_array_equal(core.phi, before["phi"])
    np.testing.assert_array_equal(core.xi, before["xi"])


def test_memory_restart_leaves_the_start_after_a_cut_short_trial():
    core, plant, yd = _core("numpy", {"memory": "restart"}), ToyPlant(DT), _desired()
    _trial(core, plant, yd, 500)
    core.end_trial(n_steps=500)
    np.testing.assert_array_equal(core.phi, core.phi_init)
    np.testing.assert_array_equal(core.xi, core.xi_init)


def test_a_load_during_a_trial_is_what_a_cut_short_end_gives_back():
    core, plant, yd = _core("numpy"), ToyPlant(DT), _desired()
    _trial(core, plant, yd)
    core.end_trial()
    saved = core.state_dict()
    other = _core("numpy")
    _trial(other, ToyPlant(DT), yd, 200)
    other.load_state_dict(saved)
    for i in range(200, 400):
        other.step(i, yd[i])
    other.end_trial(n_steps=400)
    np.testing.assert_array_equal(other.phi, saved["phi"])
    np.testing.assert_array_equal(other.xi, saved["xi"])


def test_a_session_stopped_mid_trial_keeps_the_last_complete_trials_state():
    """On the arm sim: stop() during trial 1 leaves Phi, Xi, u_f as trial 0 ended them."""
    pytest.importorskip("mujoco")
    from conftest import sine_trajectory
    from ltdm_control.build import build_session, control_model
    from ltdm_sim.plant import ArmPlant, PlantConfig
    from test_session import drive

    model = control_model()
    traj = sine_trajectory(model, 0.6)
    learned = []

    def on_event(kind, payload):
        if kind == "iteration":
            learned.append(copy.deepcopy(s.controller.state_dict()))

    s = build_session(
        {"experiment.iterations": 2, "experiment.return_mode": "reset"},
        model=model,
        trajectory=traj,
        on_event=on_event,
    )
    plant = ArmPlant(PlantConfig())

    def stop_midway(steps, sess):
        if sess.k == 1 and sess.phase == "running" and sess.progress > 0.5:
            phi = sess.controller.core.phi
            assert not np.array_equal(phi, learned[0]["phi"])  # trial 1 did move Phi
            sess.stop()
            return False
        return None

    drive(s, plant, plant.reset(traj.q[0]), on_step=stop_midway)
    assert s.phase == "stopped" and len(learned) == 1
    _assert_same(s.controller.state_dict(), learned[0])


# --- item 2: another control period is refused, naming both ---------------------------------------


class _Traj:
    def __init__(self, dt, n=200):
        self.dt = dt
        self.t = np.arange(n) * dt
        self.y = 0.15 + 0.001 * np.sin(np.arange(n)[:, None] * 6e-3 + np.arange(15))


class _Meas:
    def __init__(self, y):
        self.muscle_length = y


def _run(c, k, traj):
    c.begin_trial(k, traj)
    for i in range(len(traj.t)):
        c.step(i, _Meas(traj.y[i] + 0.002))
    return c.end_trial()


def test_a_new_period_between_trials_is_refused_not_dropped():
    c = DdilcController({"kp": 10.0})
    _run(c, 0, _Traj(1e-3))
    _run(c, 1, _Traj(1e-3))
    before = c.state_dict()
    with pytest.raises(ControlError, match=r"control period changed from 1 ms to 2 ms.*iteration 2"):
        c.begin_trial(2, _Traj(2e-3))  # it made a new core: iteration 0, u_f at the floor
    assert c.iteration == 2 and c.core.dt == 1e-3
    _assert_same(c.state_dict(), before)
    _run(c, 2, _Traj(1e-3))  # the old period goes on
    c.reset_learning()
    _run(c, 0, _Traj(2e-3))  # after a reset, the new period is fine
    assert c.core.dt == 2e-3 and c.iteration == 1


def test_a_new_period_with_nothing_learned_just_starts():
    c = DdilcController({"kp": 10.0})
    t1 = _Traj(1e-3)
    c.begin_trial(0, t1)
    for i in range(50):
        c.step(i, _Meas(t1.y[i]))
    c.end_trial(n_steps=50)  # cut short: nothing learned
    _run(c, 0, _Traj(2e-3))
    assert c.core.dt == 2e-3 and c.iteration == 1


def test_a_saved_state_records_its_period_and_is_refused_at_another(tmp_path):
    c = DdilcController({"kp": 10.0})
    _run(c, 0, _Traj(1e-3))
    path = tmp_path / "s.npz"
    c.save(path)
    with np.load(path) as f:
        assert float(f["dt"]) == 1e-3
    d = DdilcController({"kp": 10.0})
    d.load(path)
    with pytest.raises(ControlError, match=r"control period changed from 1 ms to 2 ms"):
        d.begin_trial(1, _Traj(2e-3))
    # the core alone, also without a trajectory fingerprint
    core = DdilcCore(15, 2e-3)
    fresh = core.state_dict()
    with pytest.raises(ControlError, match=r"control period of 1 ms.*runs at 2 ms"):
        core.load_state_dict(c.core.state_dict())
    _assert_same(core.state_dict(), fresh)  # nothing taken
    legacy = c.core.state_dict()
    del legacy["dt"]
    legacy["trajectory_dt"] = np.array(1e-3)  # an older file: the fingerprint's period
    with pytest.raises(ControlError, match=r"control period of 1 ms"):
        core.load_state_dict(legacy)


def test_a_state_of_the_next_period_loaded_after_another_period_waits_for_it(tmp_path):
    """Loaded into a controller whose last trials ran at 1 ms, a 2 ms state lands in the 2 ms
    core of the next trial (it went into the 1 ms core, which the 2 ms trial then replaced)."""
    c2 = DdilcController({"kp": 10.0})
    _run(c2, 0, _Traj(2e-3))
    _run(c2, 1, _Traj(2e-3))
    path = tmp_path / "s2.npz"
    c2.save(path)
    c = DdilcController({"kp": 10.0})
    _run(c, 0, _Traj(1e-3))
    c.load(path)
    assert c.iteration == 2
    c.begin_trial(2, _Traj(2e-3))
    assert c.core.dt == 2e-3 and c.core.iteration == 2
    np.testing.assert_array_equal(c.core.u_f, c2.core.u_f)


def test_a_state_without_a_period_is_taken_with_a_warning(caplog):
    core = DdilcCore(15, 1e-3)
    state = core.state_dict()
    del state["dt"]
    with caplog.at_level(logging.WARNING, logger="ltdm_control.ddilc"):
        core.load_state_dict(state)
    assert "no record of the control period" in caplog.text and "1 ms" in caplog.text


# --- items 3 and 4: a gap of late periods -----------------------------------------------------------


def _gap_trial(backend, g=40, gap_at=6):
    """A trial with a gap of ``g`` periods at ``gap_at`` (the plant holds u(i0) meanwhile);
    returns (core, i0, i, saturated steps before the gap) and leaves the trial open after i."""
    core = _core(backend, {"kp": 400.0, "kd": 2.0, "u_floor": 0.25, "eta": 1e-3})
    plant, yd = ToyPlant(DT), _desired()
    y = plant.reset()
    core.begin_trial(yd)
    u = None
    for i in range(gap_at):
        u = core.step(i, y)
        y = plant.step(u)
    sat = core.saturated
    i0, i = gap_at - 1, gap_at - 1 + g
    for _ in range(g - 1):
        y = plant.step(u)
    core.step_across(i0, i, y)
    return core, i0, i, sat


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_after_a_gap_phi_sees_the_increment_the_plant_saw(backend):
    core, i0, i, _ = _gap_trial(backend)
    du, dub = core.u_log[i] - core.u_log[i0], core.ub_log[i] - core.ub_log[i0]
    if backend == "numba":
        kept, kept_b = core._k_st[kernels.DS_DU], core._k_st[kernels.DS_DUB]
    else:
        kept, kept_b = core._du, core._dub
    assert np.linalg.norm(du) > 0.1  # a real jump: the last virtual step's was ~1/40 of it
    np.testing.assert_array_equal(kept, du)
    np.testing.assert_array_equal(kept_b, dub)


def test_after_a_gap_both_backends_make_the_same_phi_update():
    pytest.importorskip("numba")
    a, i0, i, _ = _gap_trial("numpy")
    b, _, _, _ = _gap_trial("numba")
    y = a.yd[i + 1] - 1e-4
    a.step(i + 1, y)
    b.step(i + 1, y)
    np.testing.assert_allclose(a.phi, b.phi, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_saturations_across_a_gap_are_not_counted_as_applied_commands(backend):
    core, i0, i, sat = _gap_trial(backend)
    assert core.virtual_steps == i - i0 - 1
    assert core.virtual_saturated > 30  # the virtual steps saturate here (counted before)
    assert core.saturated - sat in (0, 1)  # the one applied command of the gap: u(i)
    stats = core.end_trial(n_steps=i + 1)
    assert stats["virtual_steps"] == i - i0 - 1
    assert stats["saturated_fraction"] == core.saturated / (i + 1 - core.virtual_steps)


# --- gains changed since a state was learned --------------------------------------------------------


def test_a_state_learned_with_other_gains_restarts_phi_and_xi_from_the_new_ones(caplog):
    """Xi *is* the PD gain (inert at the default eta): a state carried across a kp change used
    to bring the old Xi along, so the new kp never acted. Now Phi and Xi restart from the new
    gains' seeds, u_f and the iteration carry over, and a warning says so; under the same
    gains everything carries."""
    plant, yd = ToyPlant(DT), _desired()
    a = DdilcCore(3, DT, {"kp": 40.0, "u_floor": 0.0}, backend="numpy")
    _trial(a, plant, yd)
    a.end_trial()
    learned = _learned(a)
    same = DdilcCore(3, DT, {"kp": 40.0, "u_floor": 0.0}, backend="numpy")
    same.load_state_dict(learned)
    _assert_same(_learned(same), learned)
    for gains in ({"kp": 80.0}, {"kd": 0.5}, {"xi_ratio": 3.0}, {"phi0": -2e-3}):
        b = DdilcCore(3, DT, {"kp": 40.0, "u_floor": 0.0, **gains}, backend="numpy")
        with caplog.at_level(logging.WARNING, logger="ltdm_control.ddilc"):
            caplog.clear()
            b.load_state_dict(learned)
        assert "restart from the new gains' seeds" in caplog.text, gains
        np.testing.assert_array_equal(b.xi, b.xi_init, err_msg=str(gains))
        np.testing.assert_array_equal(b.phi, b.phi_init, err_msg=str(gains))
        np.testing.assert_array_equal(b.u_f, learned["u_f"])
        assert b.iteration == 1
    # a state saved before seeds were recorded keeps its Phi and Xi (as before)
    old = {k: v for k, v in learned.items() if not k.endswith("_seed") and "_seed_" not in k}
    c = DdilcCore(3, DT, {"kp": 80.0, "u_floor": 0.0}, backend="numpy")
    c.load_state_dict(old)
    np.testing.assert_array_equal(c.xi, learned["xi"])
    # another window is another law's shape: refused, not reseeded
    with pytest.raises(ControlError, match="do not match"):
        DdilcCore(3, DT, {"kp": 40.0, "u_floor": 0.0, "window": 3}, backend="numpy").load_state_dict(learned)


# --- causality="fixed_point": the prediction with the whole increment ------------------------------


def _fixed_point_run(backend, total, k=2):
    """Two trials of fixed_point with Xi_1 learned (a large eta, Xi_1 free within +-100)."""
    params = {"kp": 40.0, "kd": 0.0, "u_floor": 0.0, "causality": "fixed_point", "xi_off_bound": 100.0}
    params |= {"eta": 1e8, "phi_increment": "total" if total else "feedback"}
    core = DdilcCore(3, DT, params, backend=backend)
    plant, yd = ToyPlant(DT), _desired()
    for _ in range(k):
        _trial(core, plant, yd)
        core.end_trial()
    return core, plant, yd


@pytest.mark.parametrize("total", [True, False])
def test_the_fixed_point_predicts_the_feedforward_increment_in_both_backends(total):
    """With phi_increment="total" Phi answers du = du_b + du_f, so the fixed point solves
    (I + Xi_1 Phi) du_b = Xi_1 (dy_d(t+1) - Phi du_f(t)) + Xi_rest dE (du_f was left out);
    "feedback" keeps eq. 23 as printed. The two backends agree."""
    pytest.importorskip("numba")
    a, plant, yd = _fixed_point_run("numpy", total)
    b, _, _ = _fixed_point_run("numba", total)
    assert np.abs(a.xi[:, :3]).max() > 1.0  # the predicted block acts
    la, lb = _learned(a), _learned(b)
    for key in la:
        np.testing.assert_allclose(la[key], lb[key], rtol=0, atol=1e-9, err_msg=key)
    # the steps of the next trial by hand: each increment is the solve above (unsaturated ones)
    m, checked = 3, 0
    y = plant.reset()
    a.begin_trial(yd)
    y = plant.step(a.step(0, y))
    for i in range(1, len(yd) - 1):
        ub_before, u_f = a._ub_law.copy(), a.u_f[i] - a.u_f[i - 1]  # the law's own state
        u = a.step(i, y)
        xi1, xir = a.xi[:, :m], a.xi[:, m:]
        pred = yd[i + 1] - yd[i] - (a.phi @ u_f if total else 0.0)
        dub = np.linalg.solve(np.eye(m) + xi1 @ a.phi, xi1 @ pred + xir @ a._hist[: m * (a.blocks - 1)])
        if 0.0 < u.min() and u.max() < 1.0:  # not saturated: u = u_b,law + u_f exactly
            np.testing.assert_allclose(u, ub_before + dub + a.u_f[i], rtol=0, atol=1e-12)
            checked += 1
        y = plant.step(u)
    assert checked > 100
