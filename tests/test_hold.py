"""The hold between trials (ltdm_control.hold.PostureHold) on the real MuJoCo plant."""

from types import SimpleNamespace

import numpy as np
import pytest

from ltdm_msgs_py import arm

pytest.importorskip("mujoco")
from ltdm_control.build import build_muscles, control_model  # noqa: E402
from ltdm_control.hold import PostureHold  # noqa: E402
from ltdm_control.loop import min_jerk  # noqa: E402
from ltdm_sim.plant import ArmPlant, PlantConfig  # noqa: E402

from ltdm_control import ControlError  # noqa: E402

LIMITS = (np.array(arm.MIN_TENSION, dtype=float), np.array(arm.MAX_TENSION, dtype=float))
Q0 = np.array([0.2, 0.55, 0.55, 0.785, 0.785, 0.0, 0.0])


def test_a_move_and_hold_ends_on_the_posture_and_still():
    """From 0.08 rad off on every joint: a 1 s move, then the hold; the module docs' figure."""
    model = control_model()
    muscles = build_muscles(model)
    hold = PostureHold(muscles=muscles, model=model)
    plant = ArmPlant(PlantConfig())
    m = plant.reset(Q0 + 0.08)
    path = min_jerk(np.asarray(m.q), Q0, 1.0, plant.dt)
    hold.begin_trial(-1, SimpleNamespace(t=np.arange(len(path)) * plant.dt, q=path, dt=plant.dt))
    muscles.reset(m.muscle_length, np.full(arm.N_MUSCLES, 0.05))
    worst_late = 0.0
    for i in range(5000):
        u = hold.step(i, m)
        assert u.shape == (15,) and np.all((u >= 0.02) & (u <= 1.0))
        m = plant.step(muscles.step(u, m.muscle_length, m.muscle_velocity, limits=LIMITS))
        if i >= 4500:
            worst_late = max(worst_late, float(np.max(np.abs(m.qd))))
    assert np.max(np.abs(m.q - Q0)) < 1e-4, m.q - Q0
    assert worst_late < 1e-3


def test_hold_parameters_are_checked():
    model = control_model()
    muscles = build_muscles(model)
    with pytest.raises(ControlError, match="hold.ki"):
        PostureHold({"ki": -1.0}, muscles=muscles, model=model)
    with pytest.raises(ControlError, match="hold.i_limit"):
        PostureHold({"hold.i_limit": 2.0}, muscles=muscles, model=model)


def _constant_error_hold(n: int = 200):
    """A hold on a still path at JOINT_MID and a measurement 0.1 mm longer on every muscle."""
    model = control_model()
    hold = PostureHold(muscles=build_muscles(model), model=model)
    q0 = np.array(arm.JOINT_MID)
    traj = SimpleNamespace(t=np.arange(n) * 1e-3, dt=1e-3, q=np.tile(q0, (n, 1)))
    m = SimpleNamespace(muscle_length=model.muscle_lengths_at(q0) + 1e-4, muscle_velocity=np.zeros(15))
    return hold, traj, m


def test_the_integrator_integrates_the_periods_late_measurements_stand_for():
    """One measurement every 3 periods (the session indexes the path by stamp) integrates as
    much as one every period; past the path's end (index held) the stamps count; a long gap
    counts as MAX_CATCH_UP periods."""
    from ltdm_control.session import MAX_CATCH_UP

    hold, traj, m = _constant_error_hold()
    per_period = hold.p["ki"] * 1e-3 * 1e-4
    integ = {}
    for stride in (1, 3):
        hold.begin_trial(0, traj)
        for i in range(0, 28, stride):
            hold.step(i, m)
        integ[stride] = hold.integ.copy()
    np.testing.assert_allclose(integ[1], 28 * per_period, rtol=1e-12)
    np.testing.assert_allclose(integ[3], integ[1], rtol=1e-12)
    # the session's still hold: a 2-sample path, the index held at its last sample, late stamps
    hold.begin_trial(-1, SimpleNamespace(t=np.arange(2) * 1e-3, dt=1e-3, q=traj.q[:2]))
    for k in range(10):
        hold.step(min(k, 1), SimpleNamespace(**vars(m), t=5.0 + 3e-3 * k))
    np.testing.assert_allclose(hold.integ, (1 + 9 * 3) * per_period, rtol=1e-9)
    # a gap of 1000 periods counts as MAX_CATCH_UP; a step that does not advance counts as one
    hold.begin_trial(0, traj)
    hold.step(0, m)
    hold.step(1000, m)
    np.testing.assert_allclose(hold.integ, (1 + MAX_CATCH_UP) * per_period, rtol=1e-12)
    hold.step(1000, m)
    np.testing.assert_allclose(hold.integ, (2 + MAX_CATCH_UP) * per_period, rtol=1e-12)


def test_on_time_measurements_integrate_as_before():
    """One measurement per period, stamped or not: exactly ki e dt per step, bit for bit."""
    hold, traj, m = _constant_error_hold()
    for stamped in (False, True):
        hold.begin_trial(0, traj)
        ref = np.zeros(15)
        for i in range(20):
            mi = SimpleNamespace(**vars(m), t=1e-3 * i) if stamped else m
            hold.step(i, mi)
            e = m.muscle_length - hold.map.lengths(traj.q[i])
            ref = np.clip(ref + hold.p["ki"] * hold.dt * e, -hold.p["i_limit"], hold.p["i_limit"])
            np.testing.assert_array_equal(hold.integ, ref)
