"""Baselines: nonlinear PID, CMC and P-type ILC, and the shared torque distribution."""

from types import SimpleNamespace

import numpy as np
import pytest

from ltdm_msgs_py import arm

pytest.importorskip("mujoco")
from ltdm_control.baselines import Cmc, NonlinearPid, PTypeIlc, fal  # noqa: E402
from ltdm_control.controller import StaticBaseline, TorqueDistributor, gravity_torques  # noqa: E402
from ltdm_control.loop import run_experiment  # noqa: E402
from ltdm_control.muscle import HillMuscles, params_from_config  # noqa: E402
from ltdm_sim.plant import ArmPlant, PlantConfig  # noqa: E402

from ltdm_control import ControlError  # noqa: E402

DT = arm.CONTROL_PERIOD


@pytest.fixture(scope="module")
def sim():
    plant = ArmPlant(PlantConfig(dt=DT))
    return plant, params_from_config(plant.muscle_lengths_at)


def test_fal_matches_hand_values():
    np.testing.assert_allclose(fal(np.array([0.25, -0.04, 0.01]), 0.5, 0.04), [0.5, -0.2, 0.01 / 0.2])
    # continuous at the knee
    np.testing.assert_allclose(fal(0.04 + 1e-12, 0.5, 0.04), fal(0.04, 0.5, 0.04), atol=1e-9)


def test_torque_distribution_is_one_sided_and_exact(sim):
    plant, _ = sim
    q = arm.JOINT_MID
    R = plant.moment_arms_at(q)
    dist = TorqueDistributor(5.0)
    tau = np.array([3.0, -4.0, 1.0, -2.0, 0.5, -0.3, 0.2])
    f = dist.tensions(tau, R)
    np.testing.assert_allclose(-R.T @ f, tau, atol=1e-9)
    assert np.all(f >= 5.0 - 1e-12)
    # only muscles pulling the torque's way carry more than the pretension
    for i, mus in enumerate(arm.MUSCLES):
        pull = -R[i, mus.joint]
        if f[i] > 5.0 + 1e-9:
            assert np.sign(pull) == np.sign(tau[mus.joint] - (-R.T @ np.full(15, 5.0))[mus.joint])


def test_gravity_torques_match_the_plants_holding_torque(sim):
    plant, _ = sim
    q = arm.JOINT_MID + 0.1
    np.testing.assert_allclose(gravity_torques(plant.model, q), plant.holding_torque_at(q), atol=1e-6)


def _hold_traj(plant, q0, seconds):
    n = int(seconds / DT)
    q = np.repeat(q0[None], n, axis=0)
    y = np.repeat(plant.muscle_lengths_at(q0)[None], n, axis=0)
    p = np.repeat(plant.ee_pos_at(q0)[None], n, axis=0)
    return SimpleNamespace(t=np.arange(n) * DT, q=q, y=y, p=p, yd=np.zeros_like(y), dt=DT)


def test_cmc_on_its_defaults_holds_a_posture_still_on_the_ideal_sim(sim):
    """3 s at JOINT_MID: the error settles and stays (the former 1600/80 defaults held for about
    a second, then wobbled at +-50 mrad: 25 mm mean over the third second)."""
    plant, mp = sim
    traj = _hold_traj(plant, np.array(arm.JOINT_MID), 3.0)
    muscles = HillMuscles(mp, DT)
    r = run_experiment(
        plant, Cmc(muscles=muscles, model=plant.model, moment_arms=plant.moment_arms_at), muscles, traj, 1
    )[0]
    last = r.ee_error[-1000:]
    assert last.mean() < 2e-3 and last.max() < 4e-3, (last.mean(), last.max())
    assert np.ptp(r.q[-1000:], axis=0).max() < 2e-3  # still: no wobble in any joint (rad)


def test_pid_and_cmc_hold_a_posture_against_gravity(sim):
    plant, mp = sim
    q0 = np.array(arm.JOINT_MID)
    traj = _hold_traj(plant, q0, 1.0)
    muscles = HillMuscles(mp, DT)
    # PID has integral action; CMC has none (a steady offset remains from the tension being taken
    # linear in activation at the measured lengths), hence its looser bound.
    for ctl, bound in (
        (NonlinearPid(muscles=muscles, moment_arms=plant.moment_arms_at), 0.01),
        (Cmc(muscles=muscles, model=plant.model, moment_arms=plant.moment_arms_at), 0.025),
    ):
        r = run_experiment(plant, ctl, muscles, traj, 1)[0]
        assert r.ee_error[-200:].mean() < bound, (ctl.name, r.mean_error_mm)
    # an open-loop floor activation cannot hold the arm: the posture is lost
    floor = PTypeIlc({"k_fb": 0.0, "baseline": "constant"})
    r = run_experiment(plant, floor, muscles, traj, 1)[0]
    assert r.ee_error[-200:].mean() > 0.02


def test_cmc_static_optimisation_makes_the_requested_torque(sim):
    plant, mp = sim
    muscles = HillMuscles(mp, DT)
    cmc = Cmc(muscles=muscles, model=plant.model, moment_arms=plant.moment_arms_at, params={"weight": 0.0})
    q = arm.JOINT_MID
    tau = plant.holding_torque_at(q)
    a = cmc.static_optimisation(tau, q, plant.muscle_lengths_at(q))
    assert a.min() >= 0.02 - 1e-12 and a.max() <= 1.0
    assert cmc.residual < 1e-3 * max(1.0, np.abs(tau).max())


def test_p_type_ilc_learns_and_round_trips(sim, tmp_path):
    plant, mp = sim
    n = 1500
    t = np.arange(n) * DT
    s = 0.5 * (1 - np.cos(np.pi * np.clip(t / 0.5, 0, 1)))[:, None]
    q = arm.JOINT_MID + 0.15 * s * (arm.JOINT_UPPER - arm.JOINT_LOWER) * np.sin(2 * np.pi * t[:, None] / 1.5)
    traj = SimpleNamespace(
        t=t,
        q=q,
        y=np.array([plant.muscle_lengths_at(x) for x in q]),
        p=np.array([plant.ee_pos_at(x) for x in q]),
        dt=DT,
    )
    muscles = HillMuscles(mp, DT)
    ilc = PTypeIlc(baseline=StaticBaseline(muscles, plant.holding_torque_at, plant.moment_arms_at))
    errs = [r.mean_error_mm for r in run_experiment(plant, ilc, muscles, traj, 3)]
    assert errs[-1] < 0.8 * errs[0], errs
    ilc.save(tmp_path / "pilc.npz")
    other = PTypeIlc()
    other.load(tmp_path / "pilc.npz")
    np.testing.assert_array_equal(other.state_dict()["u_f"], ilc.state_dict()["u_f"])
    assert other.iteration == 3
    other.prepare(traj)  # the trajectory it was learned on
    # another path of the same length is refused, naming both; so is another length
    bent = SimpleNamespace(t=traj.t, q=traj.q, y=traj.y + 1e-3, p=traj.p, dt=DT)
    again = PTypeIlc()
    again.load(tmp_path / "pilc.npz")
    with pytest.raises(ControlError, match="learned on another trajectory .1500 samples"):
        again.prepare(bent)
    short = SimpleNamespace(t=traj.t[:900], q=traj.q[:900], y=traj.y[:900], p=traj.p[:900], dt=DT)
    with pytest.raises(ControlError, match="than this one .900 samples"):
        again.begin_trial(0, short)
    # a state saved before the fingerprint: refused only when its length differs
    old = {k: v for k, v in ilc.state_dict().items() if not k.startswith("trajectory_")}
    legacy = PTypeIlc()
    legacy.load_state_dict(old)
    with pytest.raises(ControlError, match="no record of its trajectory"):
        legacy.prepare(short)
    legacy.prepare(traj)


def test_bad_baseline_parameters_raise():
    with pytest.raises(ControlError, match="pid.alpha"):
        NonlinearPid({"alpha": 2.0}, muscles=None)
    with pytest.raises(ControlError, match="pilc.gamma"):
        PTypeIlc({"pilc.gamma": 1.0})
    with pytest.raises(ControlError):
        PTypeIlc().begin_trial(0, SimpleNamespace(t=np.arange(5), dt=DT, y=np.zeros((5, 3))))


def test_pid_and_cmc_step_across_late_periods(sim):
    """After samples without a measurement: the PID integrates the time that passed; CMC
    recomputes at once if the skipped samples held one of its recompute samples."""
    plant, mp = sim
    q0 = np.array(arm.JOINT_MID)
    traj = _hold_traj(plant, q0, 0.2)
    m = plant.reset(q0 + 0.01)
    twins = []
    for _ in range(2):
        muscles = HillMuscles(mp, DT)
        muscles.reset(m.muscle_length, 0.1)
        pid = NonlinearPid(muscles=muscles, moment_arms=plant.moment_arms_at)
        pid.begin_trial(0, traj)
        pid.step(0, m)
        twins.append(pid)
    before = twins[0].integ.copy()
    twins[0].step(1, m)
    one = twins[0].integ - before
    twins[1].step_across(0, 5, m)  # 4 samples went without a measurement
    np.testing.assert_allclose(twins[1].integ - before, 5 * one, rtol=1e-9)
    cmc = Cmc(muscles=HillMuscles(mp, DT), model=plant.model, moment_arms=plant.moment_arms_at)
    cmc.muscles.reset(m.muscle_length, 0.1)
    cmc.begin_trial(0, traj)
    every = cmc.every
    u0 = cmc.step(1, m).copy()
    calls = []
    orig = cmc.static_optimisation
    cmc.static_optimisation = lambda *a: calls.append(1) or orig(*a)
    assert np.array_equal(cmc.step_across(1, every - 1, m), u0) and not calls  # no boundary skipped
    cmc.step_across(every - 1, every + 1, m)  # sample `every` (a recompute) was skipped
    assert calls == [1]


def test_the_baselines_take_moment_arms_within_the_stops(sim):
    """A wrist overshooting its stop by 0.08 rad passes the model's wrap flip (~0.07 rad past
    it), where the moment arms turn sign: PID and CMC took them there at the measured angle."""
    from ltdm_control.baselines import _moment_arms

    plant, _ = sim

    j = arm.JOINT_NAMES.index("wrist_flexion")
    q_over = np.asarray(arm.JOINT_MID, dtype=float).copy()
    q_over[j] = arm.JOINT_UPPER[j] + 0.08
    q_stop = q_over.copy()
    q_stop[j] = arm.JOINT_UPPER[j]
    R_over, R_stop = plant.moment_arms_at(q_over)[:, j], plant.moment_arms_at(q_stop)[:, j]
    flipped = np.flatnonzero(np.sign(R_over) != np.sign(R_stop))
    assert flipped.size  # the model's geometry past the stop (why the baselines must not use it)
    np.testing.assert_array_equal(_moment_arms(plant.moment_arms_at, q_over), plant.moment_arms_at(q_stop))
    np.testing.assert_array_equal(_moment_arms(plant.moment_arms_at, q_stop), plant.moment_arms_at(q_stop))
