"""The step-driven experiment session: lifecycle, learning across trials, pause/resume, reset."""

import copy

import numpy as np
import pytest
from conftest import sine_trajectory, start_first_trial

from ltdm_msgs_py import arm

pytest.importorskip("mujoco")
from ltdm_control.build import build_session, control_model, validate  # noqa: E402
from ltdm_sim.plant import ArmPlant, PlantConfig  # noqa: E402

from ltdm_control import ControlError  # noqa: E402


@pytest.fixture(scope="module")
def world():
    model = control_model()
    return model, sine_trajectory(model, 1.5)


def drive(session, plant, m, max_steps=100000, on_step=None):
    if session.phase == "idle":
        session.start()
    steps = 0
    while not session.finished and steps < max_steps:
        f = session.on_measurement(m)
        assert f.shape == (15,) and np.all(f >= arm.MIN_TENSION) and np.all(f <= arm.MAX_TENSION)
        if session.wants_reset:
            m = plant.reset(session.q0)
            session.reset_done()
            continue
        m = plant.step(f)
        steps += 1
        if on_step is not None and on_step(steps, session) is False:
            break
    return m, steps


def test_reset_mode_learns_across_trials_and_reports_each(world):
    model, traj = world
    events = []
    s = build_session(
        {"experiment.iterations": 3, "experiment.return_mode": "reset"},
        model=model,
        trajectory=traj,
        on_event=lambda k, p: events.append((k, p)),
    )
    plant = ArmPlant(PlantConfig())
    _, steps = drive(s, plant, plant.reset(traj.q[0] + 0.05))
    errs = [p["mean_mm"] for k, p in events if k == "iteration"]
    assert len(errs) == 3 and errs[2] < errs[0]
    # reset mode: no return steps (the last command of trials 0 and 1 gives way to the reset)
    assert steps == 3 * len(traj.t) - 2
    assert [p for k, p in events if k == "phase"][-1] == "done" and s.finished
    assert [p["k"] for p in s.summaries] == [0, 1, 2]


def test_move_mode_returns_to_start_before_each_trial(world):
    model, traj = world
    starts = []
    s = build_session(
        {
            "experiment.iterations": 2,
            "experiment.return_mode": "move",
            "experiment.return_duration": 1.0,
            "experiment.settle_time": 5.0,
        },
        model=model,
        trajectory=traj,
        on_event=lambda k, p: starts.append(p) if k == "trial_start" else None,
    )
    plant = ArmPlant(PlantConfig())
    m = plant.reset(traj.q[0] + 0.08)

    seen = {}

    def watch(steps, sess):
        if sess.phase == "running" and sess.k not in seen:
            seen[sess.k] = (plant.data.qpos[:7].copy(), plant.data.qvel[:7].copy())

    _, steps = drive(s, plant, m, on_step=watch)
    assert starts == [0, 1] and s.finished
    assert steps > 2 * len(traj.t)  # the returns took steps
    # each trial began at the start posture (within experiment.start_tolerance, 0.5 mrad, when
    # the session checked; this is one step later), still: ILC's Assumption 1. The nonlinear PID
    # that held before chattered at ~84 Hz: 1-3 rad/s at every start.
    for q, qd in seen.values():
        assert np.max(np.abs(q - traj.q[0])) < 1e-3, q - traj.q[0]
        assert np.max(np.abs(qd)) < 0.05, qd


def test_the_hold_keeps_the_arm_still_and_on_its_posture(world):
    """Idle, the session holds the posture it was given: no chatter, within a fraction of a mrad."""
    model, traj = world
    s = build_session({"experiment.return_mode": "move"}, model=model, trajectory=traj)
    plant = ArmPlant(PlantConfig())
    q_hold = np.array(traj.q[0])
    m = plant.reset(q_hold)
    speeds, errors = [], []
    for step in range(3000):  # 3 s idle: the arm holds where it was
        m = plant.step(s.on_measurement(m))
        if step >= 2000:
            speeds.append(np.max(np.abs(m.qd)))
            errors.append(np.max(np.abs(m.q - q_hold)))
    assert s.phase == "idle"
    assert max(speeds) < 0.01 and max(errors) < 1e-3, (max(speeds), max(errors))


def test_pause_abandons_the_trial_without_learning_and_resume_repeats_it(world):
    model, traj = world
    s = build_session(
        {"experiment.iterations": 2, "experiment.return_mode": "reset"}, model=model, trajectory=traj
    )
    plant = ArmPlant(PlantConfig())
    m = plant.reset(traj.q[0])
    s.start()

    u_f = []

    def pause_midway(steps, sess):
        if sess.phase == "running" and sess.progress > 0.5:
            u_f.append(sess.controller.state_dict()["u_f"].copy())  # the trial's feed-forward
            sess.pause()
            return False
        return None

    m, _ = drive(s, plant, m, on_step=pause_midway)
    assert s.phase == "paused" and s.k == 0 and s.summaries == []
    assert s.controller.iteration == 0  # the abandoned trial taught nothing
    np.testing.assert_array_equal(s.controller.state_dict()["u_f"], u_f[0])  # unchanged by the pause
    for _ in range(50):  # paused: the arm is held
        m = plant.step(s.on_measurement(m))
    assert s.phase == "paused"
    s.resume()
    drive(s, plant, m)
    assert [p["k"] for p in s.summaries] == [0, 1]
    with pytest.raises(ControlError):
        s.start()  # all iterations done
    s.set_iterations(3)
    assert s.phase == "idle"
    s.reset_learning()
    assert s.k == 0 and s.summaries == []


@pytest.mark.parametrize("controller", ["ddilc", "cmc", "pid", "pilc"])
def test_a_trial_cut_short_does_not_count_for_any_controller(world, tmp_path, controller):
    """A paused trial is repeated: k and the controller's iteration stay together, so is the
    state file's count (CMC and the PID counted the paused trial: the next session started a
    trial later, and a restart from the file skipped one)."""
    model, traj = world
    state = tmp_path / f"{controller}.npz"
    values = {
        "experiment.controller": controller,
        "experiment.iterations": 3,
        "experiment.return_mode": "reset",
        "experiment.state_file": str(state),
    }
    s = build_session(values, model=model, trajectory=traj)
    plant = ArmPlant(PlantConfig())
    m = plant.reset(traj.q[0])

    def pause_midway(steps, sess):
        if sess.phase == "running" and sess.progress > 0.5:
            sess.pause()
            return False
        return None

    m, _ = drive(s, plant, m, on_step=pause_midway)
    assert s.phase == "paused" and s.k == 0 and s.controller.iteration == 0
    s.resume()
    m, _ = drive(s, plant, m, on_step=lambda steps, sess: False if sess.k == 1 else None)
    assert s.k == 1 and s.controller.iteration == 1 and [p["k"] for p in s.summaries] == [0]
    again = build_session(values, model=model, trajectory=traj)  # a restart from the state file
    assert again.k == 1 and again.controller.iteration == 1


def test_stop_and_bad_values(world):
    model, traj = world
    s = build_session({"experiment.iterations": 2}, model=model, trajectory=traj)
    s.start()
    s.stop()
    assert s.finished and s.phase == "stopped"
    with pytest.raises(ControlError):
        s.start()
    with pytest.raises(ControlError, match="experiment.iterations"):
        validate({"experiment.iterations": 0})
    with pytest.raises(ControlError, match="not one of"):
        validate({"experiment.controller": "magic"})
    with pytest.raises(ControlError, match="unknown parameter"):
        validate({"experiment.nonsense": 1})


def test_stop_mid_trial_holds_the_arm_where_it_is(world):
    """Stopping during a trial holds the posture of that moment, in both return modes (before,
    the hold tracked the end of the older return path: a jump back to the start posture)."""
    model, traj = world
    for mode in ("move", "reset"):
        s = build_session(
            {"experiment.iterations": 2, "experiment.return_mode": mode}, model=model, trajectory=traj
        )
        plant = ArmPlant(PlantConfig())
        m = plant.reset(traj.q[0])

        def stop_midway(steps, sess):
            return False if sess.phase == "running" and sess.progress > 0.6 else None

        m, _ = drive(s, plant, m, on_step=stop_midway)
        s.stop()
        q_stop = np.array(m.q)
        assert np.abs(q_stop - traj.q[0]).max() > 0.05, "the test needs the arm away from the start"
        for _ in range(800):
            m = plant.step(s.on_measurement(m))
        assert s.phase == "stopped" and s.controller.iteration == 0
        assert np.abs(np.array(m.q) - q_stop).max() < 0.02, mode


@pytest.mark.parametrize("state_file", [True, False], ids=["state file", "last trial"])
def test_a_trial_whose_end_does_not_reach_the_log_is_not_learned_from(world, tmp_path, state_file):
    """With the recorder's writer thread, a trial's last chunk is written after end_iteration
    returns; the session waits for it (sync) before it saves a learned state to a file, and after
    the last trial. Here that write fails (the disk full): the session stops, and the controller
    has not learned from the trial (nor saved it)."""
    import os

    from ltdm_control.logread import read_log
    from ltdm_control.recording import Recorder

    model, traj = world
    path = tmp_path / "full.mcap"
    rec = Recorder(path, background=True)
    values = {"experiment.iterations": 2 if state_file else 1, "experiment.return_mode": "reset"}
    saved = tmp_path / "learned.npz"
    if state_file:
        values["experiment.state_file"] = str(saved)
    s = build_session(values, model=model, trajectory=traj, recorder=rec)
    plant = ArmPlant(PlantConfig())
    m = plant.reset(traj.q[0])
    s.start()
    u_f = []

    def fill_the_disk_at_the_last_sample(steps, sess):
        if sess.phase == "running" and sess._i == sess.n - 1:
            rec.sync()  # the trial so far is in the file
            u_f.append(sess.controller.state_dict()["u_f"].copy())
            full = os.open("/dev/full", os.O_WRONLY)  # every later write: ENOSPC
            os.dup2(full, rec._f.fileno())
            os.close(full)
            return False
        return None

    m, _ = drive(s, plant, m, on_step=fill_the_disk_at_the_last_sample)
    assert u_f, "the trial never reached its last sample"
    s.on_measurement(m)  # the last sample: the trial ends, its end cannot be written
    assert s.phase == "stopped" and s.k == 0 and s.summaries == []
    assert s.controller.iteration == 0
    np.testing.assert_array_equal(s.controller.state_dict()["u_f"], u_f[0])  # nothing learned
    with pytest.raises(ControlError):
        rec.close()
    log = read_log(path)
    assert log.iterations == [(0, False)] and not saved.exists()


def test_a_spread_learning_update_holds_the_arm_and_learns_the_same(world):
    """The controller node's session: the update in pieces, one per period, the arm held meanwhile."""
    model, traj = world
    values = {"experiment.iterations": 2, "experiment.return_mode": "move", "experiment.settle_time": 0.5}
    plain = build_session(values, model=model, trajectory=traj)
    spread = build_session(values, model=model, trajectory=traj, spread_learning=True)
    learned, during = [], []
    for s in (plain, spread):
        plant = ArmPlant(PlantConfig())
        m = plant.reset(traj.q[0])
        s.start()
        while not (s.phase == "running" and s._i == s.n - 1):  # to the last sample of trial 0
            m = plant.step(s.on_measurement(m))
        steps = 0
        while s.k == 0:  # the update (at once, or a piece per period)
            f = s.on_measurement(m)
            during.append(f)
            m = plant.step(f)
            steps += 1
        learned.append((steps, s.phase, s.controller.state_dict()))
    (steps_p, phase_p, state_p), (steps_s, phase_s, state_s) = learned
    # the last sample, then: the statistics, 15 muscles, and the piece that finds the update done
    assert steps_p == 1 and steps_s == 1 + 1 + 15 + 1
    assert phase_p == phase_s == "returning"
    for key in state_p:
        assert np.array_equal(state_p[key], state_s[key]), key
    assert all(np.all(np.isfinite(f)) and np.all(f >= arm.MIN_TENSION) for f in during)
    # a pause in the middle of the pieces finishes the update at once: the trial counts, learned
    s = build_session(values, model=model, trajectory=traj, spread_learning=True)
    plant = ArmPlant(PlantConfig())
    m = plant.reset(traj.q[0])
    s.start()
    while not (s.phase == "running" and s._i == s.n - 1):
        m = plant.step(s.on_measurement(m))
    for _ in range(6):  # the last sample and 5 pieces
        m = plant.step(s.on_measurement(m))
    s.pause()
    assert s.k == 1 and len(s.summaries) == 1 and s.phase == "paused"
    assert np.array_equal(s.controller.state_dict()["u_f"], state_p["u_f"])


def _late_run(model, traj, *, gap_every=None, seed=3, iterations=2):
    """Trials where some control periods are late: the plant keeps the last command for 3
    periods (as a hub does when no new command comes), with probability 0.1 per running step."""
    s = build_session(
        {"experiment.iterations": iterations, "experiment.return_mode": "reset"}, model=model, trajectory=traj
    )
    plant = ArmPlant(PlantConfig())
    m = plant.reset(traj.q[0])
    s.start()
    rng = np.random.default_rng(seed)
    answered = []  # (stamp index in the trial, the session's sample) per running answer
    while not s.finished:
        f = s.on_measurement(m)
        if s.wants_reset:
            m = plant.reset(s.q0, keep_time=True)
            s.reset_done()
            continue
        if s.phase == "running" and s.k == 0:
            answered.append((int(round((m.t - s._t0) / s.dt)), s.sample))
        late = gap_every is not None and s.phase == "running" and rng.random() < gap_every
        for _ in range(3 if late else 1):
            m = plant.step(f)
    return s, answered


def test_late_periods_skip_samples_by_the_stamp_and_the_trial_stays_on_time(world):
    """A late measurement takes the sample of its stamp: the trajectory is not slowed down."""
    model, traj = world
    exact, _ = _late_run(model, traj)
    late, answered = _late_run(model, traj, gap_every=0.1)
    # every answer is the sample of the measurement's stamp, and the trial ends on time
    assert answered and all(a == b for a, b in answered[:-1])
    n = len(traj.t)
    for summary in late.summaries:
        assert summary["skipped"] > 100 and summary["samples"] == n - summary["skipped"]
    assert all(s["skipped"] == 0 and s["samples"] == n for s in exact.summaries)
    # bounded, and still learning (a counted session ran the path slow and diverged: docs/ros.md)
    e_exact = [s["mean_mm"] for s in exact.summaries]
    e_late = [s["mean_mm"] for s in late.summaries]
    assert e_late[0] < 1.5 * e_exact[0] and e_late[1] < 0.8 * e_late[0], (e_exact, e_late)


def test_a_step_across_a_gap_fills_the_records_and_keeps_the_estimates():
    from ltdm_control.ddilc import DdilcCore

    m, n = 3, 40
    rng = np.random.default_rng(0)
    yd = np.cumsum(rng.normal(0, 1e-4, (n, m)), axis=0) + 0.2
    cores = []
    for backend in ("numpy", "numba"):
        try:
            core = DdilcCore(m, 1e-3, {}, backend=backend)
        except ControlError:
            continue  # numba absent: the numpy reference alone
        core.begin_trial(yd)
        for i in range(10):
            core.step(i, yd[i] + 1e-4)
        phi, xi = core.phi.copy(), core.xi.copy()
        y = yd[14] - 2e-4
        u = core.step_across(9, 14, y)
        assert u.shape == (m,) and np.all(np.isfinite(u))
        assert np.array_equal(core.phi, phi) and np.array_equal(core.xi, xi)  # no estimation across it
        # the outputs behind the errors across the gap: linear between the two measured samples
        y9, y14 = yd[9] - core.e_log[9], yd[14] - core.e_log[14]
        for s in range(10, 14):
            np.testing.assert_allclose(yd[s] - core.e_log[s], y9 + (s - 9) / 5 * (y14 - y9), atol=1e-15)
        assert np.all(core.u_log[10:15] > 0) and np.array_equal(core.e_log[14], yd[14] - y)
        # no gap: exactly step()
        twin = copy.deepcopy(core)
        assert np.array_equal(core.step_across(14, 15, yd[15]), twin.step(15, yd[15]))
        cores.append(core)
    assert cores


def test_a_trial_whose_measurements_stop_is_lost_and_repeated_not_learned_from(world):
    """A gap of more than MAX_CATCH_UP periods mid-trial: abandoned (no update), said, repeated."""
    from ltdm_control.session import MAX_CATCH_UP

    model, traj = world
    events = []
    s = build_session(
        {"experiment.iterations": 1, "experiment.return_mode": "reset"},
        model=model,
        trajectory=traj,
        on_event=lambda k, p: events.append((k, p)),
    )
    plant = ArmPlant(PlantConfig())
    m = start_first_trial(s, plant, traj.q[0])
    for _ in range(200):
        m = plant.step(s.on_measurement(m))
    assert s.phase == "running" and s.k == 0
    u_f = s.controller.state_dict()["u_f"].copy()
    f = s.on_measurement(m)
    for _ in range(MAX_CATCH_UP + 2):  # the measurements stop; the plant holds the last command
        m = plant.step(f)
    s.on_measurement(m)
    assert s.lost == 1 and s.k == 0 and not s.summaries  # not counted, not learned from
    assert s.phase == "returning" and s.wants_reset  # back to the start, to repeat trial 0
    warnings = [p for k, p in events if k == "warning"]
    assert len(warnings) == 1 and "trial 0 abandoned" in warnings[0] and "repeated" in warnings[0]
    assert np.array_equal(s.controller.state_dict()["u_f"], u_f)
    # a gap of MAX_CATCH_UP samples or fewer is stepped across instead
    m = plant.reset(s.q0, keep_time=True)
    s.reset_done()
    for _ in range(100):
        m = plant.step(s.on_measurement(m))
    f = s.on_measurement(m)
    for _ in range(MAX_CATCH_UP):
        m = plant.step(f)
    s.on_measurement(m)
    assert s.lost == 1 and s.phase == "running" and s.skipped == MAX_CATCH_UP - 1
