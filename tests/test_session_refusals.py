"""What a running trial refuses: resetting the learning and changing the controller, in the
session and through the controller node's experiment command.

A trial is learned from whole (ILC's update at its end): a reset or a controller swap in its
middle would leave the trial's records, the learned state and the iteration count of different
controllers or learnings. Both are refused with the reason ("pause first") and change nothing."""

import numpy as np
import pytest
from conftest import sine_trajectory, start_first_trial

from ltdm_msgs_py import arm

pytest.importorskip("mujoco")
from ltdm_control.build import build_controller, build_session, control_model  # noqa: E402
from ltdm_control.controller_node import ControllerCore, Measurement  # noqa: E402
from ltdm_sim.plant import ArmPlant, PlantConfig  # noqa: E402

from ltdm_control import ControlError  # noqa: E402


@pytest.fixture(scope="module")
def world():
    model = control_model()
    return model, sine_trajectory(model, 0.5)


def _step(session, plant, m):
    """One control period of ``session`` on ``plant`` (a reset where it asks); the next measurement."""
    f = session.on_measurement(m)
    if session.wants_reset:
        m = plant.reset(session.q0, keep_time=True)
        session.reset_done()
        return m
    return plant.step(f)


def _same_state(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def test_the_session_refuses_a_learning_reset_and_a_controller_change_during_a_trial(world):
    """In trial 1 (trial 0 learned from): ``reset_learning`` and ``set_controller`` raise
    ControlError with their reason and leave the iteration count, the summaries, the
    controller and its learned state as they were; the trial goes on and is learned from."""
    model, traj = world
    s = build_session(
        {"experiment.iterations": 3, "experiment.return_mode": "reset"}, model=model, trajectory=traj
    )
    plant = ArmPlant(PlantConfig())
    m = start_first_trial(s, plant, traj.q[0])
    for _ in range(10 * len(traj.t)):
        if s.k == 1 and s.phase == "running" and s.progress > 0.3:
            break
        m = _step(s, plant, m)
    assert s.k == 1 and s.phase == "running", (s.k, s.phase)
    ctrl, learned = s.controller, s.controller.state_dict()
    assert ctrl.iteration == 1 and [p["k"] for p in s.summaries] == [0]

    with pytest.raises(ControlError, match="cannot reset learning during a trial: pause first"):
        s.reset_learning()
    other = build_controller("pid", {}, model, s.muscles)
    with pytest.raises(ControlError, match="cannot change the controller during a trial: pause first"):
        s.set_controller(other)

    assert s.phase == "running" and s.k == 1 and [p["k"] for p in s.summaries] == [0]
    assert s.controller is ctrl and ctrl.iteration == 1
    assert _same_state(ctrl.state_dict(), learned)
    for _ in range(10 * len(traj.t)):  # the trial goes on, with its controller, and counts
        if s.finished:
            break
        m = _step(s, plant, m)
    assert s.phase == "done" and [p["k"] for p in s.summaries] == [0, 1, 2]
    assert s.controller is ctrl and ctrl.iteration == 3


def _meas(m):
    return Measurement(
        m.t, m.q, m.qd, m.muscle_length, m.muscle_velocity, m.tension, m.ee_pos, int(round(m.t * 1e9))
    )


def test_the_controller_nodes_reset_command_is_refused_during_a_trial_and_keeps_its_log(world, tmp_path):
    """The node's "reset" closes the log and opens a new one (one learning run per log): during
    a trial it is refused with the session's reason, and the trial's log stays the one open,
    the only one."""
    model, traj = world
    values = {
        "experiment.iterations": 3,
        "experiment.return_duration": 0.5,
        "experiment.settle_time": 0.3,
        "record.enabled": True,
        "record.dir": str(tmp_path),
    }
    core = ControllerCore(values, model=model, trajectory=traj)
    plant = ArmPlant(PlantConfig())
    m = plant.reset(np.asarray(arm.JOINT_MID))
    core.command("start")
    for _ in range(20000):
        if core.session.phase == "running" and core.session._i > 100:
            break
        m = plant.step(core.step(_meas(m)).command)
    assert core.session.phase == "running", core.session.phase
    rec, logs = core.recorder, list(core.logs)
    assert rec is not None and len(logs) == 1

    with pytest.raises(ControlError, match="cannot reset learning during a trial: pause first"):
        core.command("reset")

    assert core.recorder is rec and core.session.recorder is rec and core.logs == logs
    assert sorted(p.name for p in tmp_path.iterdir()) == [logs[0].name]
    assert core.session.phase == "running" and core.state_text == "running 0"
    core.close()
