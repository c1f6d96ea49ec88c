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
