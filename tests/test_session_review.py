"""Defects of the experiment machinery found in review, one section each, pinned by tests
that fail on the code before their fix."""

import logging
import os

import numpy as np
import pytest
from conftest import start_first_trial

from ltdm_msgs_py import arm

pytest.importorskip("mujoco")
from ltdm_control.build import (  # noqa: E402
    build_controller,
    build_muscles,
    build_session,
    build_trajectory,
    control_model,
)
from ltdm_control.ddilc import DdilcController, DdilcCore  # noqa: E402
from ltdm_control.session import drive  # noqa: E402
from ltdm_sim.plant import ArmPlant, PlantConfig  # noqa: E402

from ltdm_control import ControlError  # noqa: E402

#: The state file's record of the trajectory (ltdm_control.ddilc.FINGERPRINT_KEYS).
FINGERPRINT_KEYS = ("trajectory_samples", "trajectory_dt", "trajectory_y_sha256")
FAST = {"experiment.return_duration": 0.1, "experiment.settle_time": 0.2, "experiment.start_tolerance": 0.5}


@pytest.fixture(scope="module")
def model():
    return control_model()


@pytest.fixture(scope="module")
def traj(model):
    return build_trajectory({"trajectory.duration": 1.0}, model)


def _one_trial(values, model, traj):
    """A session of ``values`` after one whole trial in reset mode (its state file saved)."""
    s = build_session({**FAST, "experiment.return_mode": "reset", **values}, model=model, trajectory=traj)
    plant = ArmPlant(PlantConfig())
    s.start()
    drive(s, plant, plant.reset(s.q0), until=lambda s: len(s.summaries) == 1)
    assert len(s.summaries) == 1
    return s


# ----- the numpy step's y(t-1) --------------------------------------------------------------------
def _phi_after_one_trial(backend, inplace):
    rng = np.random.default_rng(0)
    m, n = 3, 50
    yd = 0.2 + np.cumsum(rng.normal(0, 1e-4, (n, m)), axis=0)
    ys = yd + rng.normal(0, 2e-5, (n, m))
    c = DdilcCore(m, 1e-3, {}, backend=backend)
    c.begin_trial(yd)
    buf = np.empty(m)  # one array updated in place, as Compensator.filter_lengths returns
    for i in range(n):
        if inplace:
            buf[:] = ys[i]
            c.step(i, buf)
        else:
            c.step(i, ys[i].copy())
    return c.phi.copy()


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_ddilc_step_keeps_its_own_copy_of_the_last_outputs(backend):
    if backend == "numba":
        pytest.importorskip("numba")
    fresh = _phi_after_one_trial(backend, inplace=False)
    assert not np.allclose(fresh, np.eye(3) * fresh[0, 0])  # Phi was estimated from the data
    np.testing.assert_array_equal(_phi_after_one_trial(backend, inplace=True), fresh)


def test_numpy_and_numba_agree_with_the_length_filter_on(model, traj):
    pytest.importorskip("numba")
    values = {**FAST, "experiment.iterations": 2, "compensation.length_filter": 0.005}
    out = {}
    for backend in ("numpy", "numba"):
        ctrl = build_controller("ddilc", values, model, build_muscles(model))
        ctrl.backend = backend
        s = build_session(
            {**values, "experiment.return_mode": "reset"}, model=model, trajectory=traj, controller=ctrl
        )
        assert s.compensator is not None and s.compensator.length_filter > 0
        plant = ArmPlant(PlantConfig())
        s.start()
        drive(s, plant, plant.reset(s.q0))
        assert ctrl.core.backend == backend and len(s.summaries) == 2
        out[backend] = (ctrl.core.phi.copy(), ctrl.core.u_f.copy(), [x["mean_mm"] for x in s.summaries])
    (phi_a, uf_a, err_a), (phi_b, uf_b, err_b) = out["numpy"], out["numba"]
    assert not np.allclose(phi_b, ctrl.core.phi_init)  # Phi moved off its start
    np.testing.assert_allclose(phi_a, phi_b, rtol=1e-7, atol=1e-9 * np.abs(phi_b).max())
    np.testing.assert_allclose(uf_a, uf_b, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(err_a, err_b, rtol=1e-7)


# ----- the muscles' period ------------------------------------------------------------------------
def test_the_muscles_integrate_at_the_models_period(model):
    slow = control_model(dt=0.002)
    s = build_session({"trajectory.duration": 1.0}, model=slow)
    assert s.dt == 0.002 and s.muscles.dt == 0.002
    assert build_session({"trajectory.duration": 1.0}, model=model).muscles.dt == arm.CONTROL_PERIOD


# ----- fewer iterations while returning -----------------------------------------------------------
@pytest.mark.parametrize("mode", ["move", "reset"])
def test_lowering_the_iterations_while_returning_ends_as_done(model, traj, mode):
    s = build_session(
        {**FAST, "experiment.iterations": 3, "experiment.return_mode": mode}, model=model, trajectory=traj
    )
    events = []
    s.on_event = lambda kind, payload: events.append((kind, payload))
    plant = ArmPlant(PlantConfig())
    s.start()
    m, _ = drive(s, plant, plant.reset(s.q0), until=lambda s: s.k == 1)
    assert s.phase == "returning"
    s.set_iterations(1)
    assert s.phase == "done" and s.finished and not s.wants_reset
    assert ("phase", "done") in events
    for _ in range(50):  # the arm holds where it is
        f = s.on_measurement(m)
        m = plant.step(f)
    assert s.phase == "done" and [x["k"] for x in s.summaries] == [0]
    s.set_iterations(2)  # raised again: idle, startable, trial 1 next
    assert s.phase == "idle"
    s.start()
    assert s.phase == "returning" and s.k == 1


# ----- ltdm run refuses before the log ------------------------------------------------------------
def test_a_run_that_cannot_start_creates_no_log_and_replaces_none(tmp_path):
    from ltdm_bringup.runner import make_config, run

    state = tmp_path / "pid.npz"
    with open(state, "wb") as fh:  # a state file at experiment.iterations
        np.savez(fh, iteration=np.array(1, dtype=np.int64), controller=np.array("pid"))
    logs = tmp_path / "logs"
    values = {
        "trajectory.duration": 1.0,
        "experiment.controller": "pid",
        "experiment.iterations": 1,
        "experiment.state_file": str(state),
        "record.dir": str(logs),
    }
    with pytest.raises(ControlError, match="all 1 iterations done"):
        run(make_config(values))
    assert not list(logs.glob("*"))
    logs.mkdir(exist_ok=True)
    keep = logs / "keep.mcap"
    keep.write_bytes(b"precious")
    with pytest.raises(ControlError, match="all 1 iterations done"):
        run(make_config({**values, "record.name": "keep", "record.overwrite": True}))
    assert keep.read_bytes() == b"precious" and os.listdir(logs) == ["keep.mcap"]


# ----- set_controller prepares --------------------------------------------------------------------
def test_set_controller_does_the_static_start_then_not_in_the_trial(model, traj):
    s = build_session({**FAST, "experiment.iterations": 1}, model=model, trajectory=traj)
    ctrl = build_controller("ddilc", {"ddilc.kp": 140.0}, model, s.muscles)
    calls = []
    base = ctrl.baseline

    def counted(trajectory):
        calls.append(trajectory)
        return base(trajectory)

    ctrl.baseline = counted
    s.set_controller(ctrl)
    assert len(calls) == 1 and calls[0] is traj  # here, between trials
    plant = ArmPlant(PlantConfig())
    s.start()
    drive(s, plant, plant.reset(s.q0), until=lambda s: s.phase == "running" and s.sample > 2)
    assert s.phase == "running" and s.controller is ctrl
    assert len(calls) == 1  # not again in the trial's first control period


# ----- the state file's trajectory ----------------------------------------------------------------
def test_a_state_file_is_refused_on_another_trajectory_naming_both(model, traj, tmp_path):
    state = tmp_path / "state.npz"
    values = {"experiment.iterations": 3, "experiment.state_file": str(state)}
    s = _one_trial(values, model, traj)
    saved = dict(np.load(state))
    assert set(FINGERPRINT_KEYS) <= saved.keys() and int(saved["trajectory_samples"]) == len(traj.t)
    # another length: was the static baseline in place of the learned u_f, Phi/Xi/k kept
    longer = build_trajectory({"trajectory.duration": 1.5}, model)
    with pytest.raises(ControlError) as err:
        build_session({**values}, model=model, trajectory=longer)
    msg = str(err.value)
    assert str(state) in msg and "1001 samples" in msg and "1501 samples" in msg, msg
    assert "delete the file" in msg and "experiment.state_file" in msg, msg
    # the same length, another path: was the old u_f applied to the new path
    other = build_trajectory({"trajectory.duration": 1.0, "trajectory.amplitude": 0.1}, model)
    assert len(other.t) == len(traj.t)
    with pytest.raises(ControlError, match="learned on another trajectory"):
        build_session({**values}, model=model, trajectory=other)
    # the same trajectory (rebuilt, not the same object) resumes where it was
    again = build_session(
        values, model=model, trajectory=build_trajectory({"trajectory.duration": 1.0}, model)
    )
    assert again.k == 1
    for key, val in s.controller.state_dict().items():
        np.testing.assert_array_equal(again.controller.state_dict()[key], val, err_msg=key)


def test_a_state_file_without_a_fingerprint_is_taken_with_a_warning_if_its_length_fits(
    model, traj, tmp_path, caplog
):
    state = tmp_path / "state.npz"
    values = {"experiment.iterations": 3, "experiment.state_file": str(state)}
    _one_trial(values, model, traj)
    old = {k: v for k, v in np.load(state).items() if k not in FINGERPRINT_KEYS}  # as saved before
    with open(state, "wb") as fh:
        np.savez(fh, **old)
    longer = build_trajectory({"trajectory.duration": 1.5}, model)
    with pytest.raises(ControlError, match="u_f of 1001 samples and no record of its trajectory"):
        build_session(values, model=model, trajectory=longer)
    with caplog.at_level(logging.WARNING, logger="ltdm_control.ddilc"):
        s = build_session(values, model=model, trajectory=traj)
    assert s.k == 1 and "no record of the trajectory" in caplog.text
    # from the next save on the file has the fingerprint
    assert int(s.controller.state_dict()["trajectory_samples"]) == len(traj.t)


def test_a_learned_state_handed_over_keeps_its_trajectory():
    """In memory (a gain change of the node: state_dict -> load_state_dict) the check holds too."""

    class Traj:
        dt = 1e-3
        t = np.arange(50) * 1e-3
        y = 0.15 + 0.001 * np.sin(np.arange(50)[:, None] * 0.01 + np.arange(15))

    class Other(Traj):
        y = Traj.y + 1e-4

    class Meas:
        def __init__(self, y):
            self.muscle_length = y

    c = DdilcController({"kp": 10.0})
    c.begin_trial(0, Traj)
    for i in range(50):
        c.step(i, Meas(Traj.y[i] + 0.001))
    c.end_trial()
    d = DdilcController({"kp": 20.0})
    d.load_state_dict(c.state_dict())
    with pytest.raises(ControlError, match="the loaded learned state was learned on another trajectory"):
        d.prepare(Other)
    d.prepare(Traj)
    d.begin_trial(1, Traj)
    np.testing.assert_array_equal(d.core.u_f, c.core.u_f)
    d.reset_learning()
    d.begin_trial(0, Other)  # nothing learned: any trajectory


def test_set_controller_refuses_a_state_of_another_trajectory_and_keeps_the_old(model, traj, tmp_path):
    state = tmp_path / "state.npz"
    _one_trial({"experiment.iterations": 3, "experiment.state_file": str(state)}, model, traj)
    longer = build_trajectory({"trajectory.duration": 1.5}, model)
    s = build_session({**FAST, "experiment.iterations": 1}, model=model, trajectory=longer)
    old = s.controller
    ctrl = build_controller("ddilc", {}, model, s.muscles)
    ctrl.load(state)
    with pytest.raises(ControlError, match="learned on another trajectory"):
        s.set_controller(ctrl)
    assert s.controller is old and s.k == 0


# ----------------------------------------------------------------- late periods and the muscles
@pytest.mark.parametrize("where", ["middle", "second_last", "last"])
def test_a_late_measurement_catches_the_muscles_up_over_the_whole_gap_along_the_path(model, where):
    """A measurement 3 periods late: the Hill model steps 3 times, at lengths between the last
    and this measurement's. At the trial's last samples it stepped 1 or 2 times (the sample is
    capped at the end and the gap was taken from the capped sample), and the extra steps all saw
    the new length at once (2-4 % of F0 off at 0.1 m/s)."""
    traj = build_trajectory({"trajectory.duration": 0.5}, model)
    n, gap = len(traj.t), 3
    late_at = {"middle": 200, "second_last": n - 2, "last": n - 1}[where]
    s = build_session(
        {"experiment.iterations": 2, "experiment.return_mode": "reset"}, model=model, trajectory=traj
    )
    plant = ArmPlant(PlantConfig())
    m = start_first_trial(s, plant, traj.q[0])
    stepped = []
    step = s.muscles.step

    def recording_step(u, l_mt, v, **kw):
        stepped.append(np.array(l_mt))
        return step(u, l_mt, v, **kw)

    s.muscles.step = recording_step
    checked, l_prev = False, None
    while s.k == 0:
        i, running = s._i, s.phase == "running"
        l_before = np.array(m.muscle_length)
        del stepped[:]
        f = s.on_measurement(m)
        if i == late_at and running:
            assert len(stepped) == gap and s.sample == min(late_at + gap - 1, n - 1)
            l_now = np.array(m.muscle_length)
            for k, l_k in enumerate(stepped, start=1):
                np.testing.assert_allclose(l_k, l_prev + k / gap * (l_now - l_prev), atol=1e-15)
            assert np.abs(stepped[0] - stepped[-1]).max() > 1e-6  # the arm did move in the gap
            checked = True
        l_prev = l_before
        for _ in range(gap if s._i == late_at and s.phase == "running" else 1):
            m = plant.step(f)
    assert checked


# ----- a trial cut short: end_trial(n_steps) asked of the signature -------------------------------


def test_a_cut_short_trial_ends_by_the_controllers_signature_not_by_catching_typeerror(model, traj):
    """A TypeError inside a controller's end_trial(n_steps=...) used to be taken for "takes no
    n_steps" and answered with a full end_trial(): a learning update of a cut-short trial."""
    from ltdm_control.session import _takes_n_steps

    calls = []

    def plain():
        calls.append("plain")

    def counted(n_steps=None):
        calls.append(n_steps)

    def keywords(**kw):
        calls.append(kw)

    assert not _takes_n_steps(plain) and _takes_n_steps(counted) and _takes_n_steps(keywords)
    assert not _takes_n_steps(len)  # a builtin without n_steps

    s = build_session({**FAST, "experiment.return_mode": "reset"}, model=model, trajectory=traj)
    plant = ArmPlant(PlantConfig())
    m = start_first_trial(s, plant, s.q0)
    for _ in range(5):
        m = plant.step(s.on_measurement(m))
    assert s.phase == "running"
    ctrl = s.controller

    def broken(n_steps=None):
        calls.append(("broken", n_steps))
        raise TypeError("a bug inside the controller")

    ctrl.end_trial = broken
    with pytest.raises(TypeError, match="a bug inside"):
        s.stop()
    assert calls == [("broken", 5)]  # one call, with n_steps; no full end after it
