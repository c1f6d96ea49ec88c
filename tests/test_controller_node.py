"""The controller node: measurement assembly, experiment control and a lock-step experiment over rclpy."""

import os
import time

import numpy as np
import pytest
from conftest import spin_until, wait_for

from ltdm_msgs_py import arm, convert, topics

pytest.importorskip("mujoco")
from ltdm_control.controller_node import ControllerCore, Measurement, MeasurementAssembler  # noqa: E402
from ltdm_sim.plant import ArmPlant, PlantConfig  # noqa: E402

from ltdm_control import ControlError  # noqa: E402

DT = arm.CONTROL_PERIOD
#: A short experiment: 3 trials of 1 s, 0.5 s return, 0.3 s longest settle.
EXPERIMENT = {
    "experiment.iterations": 3,
    "experiment.return_duration": 0.5,
    "experiment.settle_time": 0.3,
}


def _meas(m):
    return Measurement(
        m.t, m.q, m.qd, m.muscle_length, m.muscle_velocity, m.tension, m.ee_pos, int(round(m.t * 1e9))
    )


# ----------------------------------------------------------------------------- ROS-free parts


def _parts(k):
    q, qd = np.full(7, 0.1 * k), np.zeros(7)
    return q, qd, (np.full(15, 0.3), np.zeros(15), np.full(15, 5.0 + k)), np.array([k, 0.0, 0.0])


def test_assembler_matches_stamps_once_and_in_order():
    a = MeasurementAssembler(repeat_after=0.5)
    q, qd, mus, ee = _parts(1)
    assert a.add("joints", 1000, (q, qd), now=0.0) is None
    assert a.add("muscles", 1000, mus, now=0.0) is None
    m = a.add("ee", 1000, ee, now=0.0)
    assert m.stamp_ns == 1000 and m.t == pytest.approx(1e-6) and np.array_equal(m.ee_pos, ee)
    # a duplicate of an answered stamp is ignored; so is anything older
    assert a.add("joints", 1000, (q, qd), now=0.1) is None and a.add("ee", 500, ee, now=0.1) is None
    assert a.late == 2
    # parts of two stamps interleaved: the newer one completing drops the older (no answer for it)
    q2, qd2, mus2, ee2 = _parts(2)
    q3, qd3, mus3, ee3 = _parts(3)
    a.add("joints", 2000, (q2, qd2), now=0.2)
    a.add("joints", 3000, (q3, qd3), now=0.2)
    a.add("muscles", 3000, mus3, now=0.2)
    m3 = a.add("ee", 3000, ee3, now=0.2)
    assert m3.stamp_ns == 3000 and np.array_equal(m3.q, q3) and a.dropped == 1
    assert a.add("muscles", 2000, mus2, now=0.2) is None  # older than the last answer: never answered
    # a stalled partial measurement is completed from the last parts after the timeout, once
    a.add("joints", 4000, (q2, qd2), now=1.0)
    assert a.poll(1.1, timeout=0.5) is None
    m4 = a.poll(1.6, timeout=0.5)
    assert m4.stamp_ns == 4000 and np.array_equal(m4.q, q2) and np.array_equal(m4.tension, mus3[2])
    assert a.filled == 1 and a.poll(5.0, timeout=0.5) is None
    # the same stamp re-sent long after its answer (a lock-step sim still waiting) is answered again
    for part, data in (("joints", (q2, qd2)), ("muscles", mus3), ("ee", ee3)):
        out = a.add(part, 4000, data, now=3.0)
    assert out is not None and out.stamp_ns == 4000 and a.repeats == 1
    with pytest.raises(ControlError, match="unknown measurement part"):
        a.add("elbow", 5000, None, now=3.0)


def test_assembler_with_model_kinematics_needs_no_ee_topic(model):
    a = MeasurementAssembler(("joints", "muscles"), ee_of=model.ee_pos_at)
    q, qd, mus, _ = _parts(1)
    a.add("joints", 7, (q, qd), now=0.0)
    m = a.add("muscles", 7, mus, now=0.0)
    np.testing.assert_allclose(m.ee_pos, model.ee_pos_at(q))
    with pytest.raises(ControlError, match="ee_of"):
        MeasurementAssembler(("joints", "muscles"))


def test_core_commands_and_parameter_changes_are_checked(model, traj):
    states = []
    core = ControllerCore(EXPERIMENT, model=model, trajectory=traj, on_state=states.append)
    assert states == ["idle"]
    with pytest.raises(ControlError, match="not one of"):
        ControllerCore({"experiment.controller": "mpc"}, model=model, trajectory=traj)
    with pytest.raises(ControlError, match="below the minimum"):
        core.set_params({"experiment.iterations": 0})
    with pytest.raises(ControlError, match="unknown experiment command"):
        core.command("jump")
    with pytest.raises(ControlError, match="unknown experiment command 'jump'"):
        core.command("jump high")  # the verb first (it said "'jump' takes 0 argument(s), got 1")
    with pytest.raises(ControlError, match="'start' takes 0 argument"):
        core.command("start now")
    with pytest.raises(ControlError, match="takes 1 argument"):
        core.command("controller")
    with pytest.raises(ControlError, match="not an integer"):
        core.command("iterations many")
    with pytest.raises(ControlError, match="nothing to resume"):
        core.command("resume")
    plant = ArmPlant(PlantConfig())
    m = plant.reset(np.asarray(arm.JOINT_MID))
    core.command("start")
    assert core.session.phase == "returning" and states[-1] == "returning 0"
    m = plant.step(core.step(_meas(m)).command)
    # unsafe while moving: gains, trajectory, controller; the iteration count is free
    gain = next(k for k in core.values if k.startswith("ddilc."))
    with pytest.raises(ControlError, match="while the experiment is returning"):
        core.set_params({gain: core.values[gain]} | {"experiment.controller": "pid"})
    with pytest.raises(ControlError, match="pause or stop first"):
        core.command("controller cmc")
    core.command("iterations 5")
    assert core.session.iterations == 5 and core.values["experiment.iterations"] == 5
    # between trials (paused) the controller may change; reset works; stop then start makes a new session
    core.command("pause")
    assert states[-1] == "paused 0"
    # a new path would drop the paused trial and its learning (it did, silently: 'idle')
    with pytest.raises(ControlError, match=r"trajectory.duration while paused at iteration 0.*stop first"):
        core.set_params({"trajectory.duration": core.values["trajectory.duration"] + 1.0})
    assert core.session.phase == "paused" and states[-1] == "paused 0"
    core.command("controller pid")
    assert core.session.controller.name == "pid" and core.values["experiment.controller"] == "pid"
    core.command("reset")
    core.command("stop")
    assert states[-1] == "stopped 0"
    old = core.session
    core.command("start")
    assert core.session is not old and core.session.phase == "returning"
    assert core.session.controller.name == "pid"


# ----------------------------------------------------------------------------- faults found in review


def _drive(core, plant, m, until, limit=20000):
    """Step ``core`` on ``plant`` until ``until(core)``; the last measurement."""
    for _ in range(limit):
        if until(core):
            return m
        m = plant.step(core.step(_meas(m)).command)
    raise AssertionError(f"never reached: phase {core.session.phase}, k {core.session.k}")


def _running_core(model, traj, **values):
    errors, states = [], []
    values = {**EXPERIMENT, **values}
    core = ControllerCore(
        values, model=model, trajectory=traj, on_state=states.append, log_error=errors.append
    )
    plant = ArmPlant(PlantConfig())
    m = plant.reset(np.asarray(arm.JOINT_MID))
    core.command("start")
    m = _drive(core, plant, m, lambda c: c.session.phase == "running" and c.session._i > 100)
    return core, plant, m, errors, states


def _add(core, m, ns=None, now=None):
    """``m`` as the node takes it, stamped ``ns`` (default: its own time), at wall time ``now``
    (s, monotonic; default: now): one MEASUREMENT (``state_input = measurement``) or the three
    messages; the output, if it completed."""
    ns = int(round(m.t * 1e9)) if ns is None else ns
    hand = m.ee_pos if core.values["ee_source"] == "topic" else None
    if core.assembler.parts == ("state",):
        return core.add("state", ns, (m.q, m.qd, m.muscle_length, m.muscle_velocity, m.tension, hand), now)
    core.add("joints", ns, (m.q, m.qd), now)
    out = core.add("muscles", ns, (m.muscle_length, m.muscle_velocity, m.tension), now)
    return core.add("ee", ns, hand, now) if hand is not None else out


def test_a_trial_without_measurements_for_stall_pause_is_paused_with_the_reason(model, traj, tmp_path):
    """The sim or the driver stops (a driver process that died publishes no fault): the trial
    stood 'running' for ever. It is paused after ``stall_pause`` s of polls without a
    measurement, and the log says why; a gap in the polls (an executor that did not spin)
    counts 0.25 s at most, and a measurement starts the count afresh."""
    from ltdm_control.logread import read_log

    core, plant, m, errors, states = _running_core(
        model, traj, **{"stall_pause": 1.0, "record.enabled": True, "record.dir": str(tmp_path)}
    )
    dt = 0.0625  # s between polls (binary-exact: 16 of them are 1.0 s to the bit)
    t = 1000.0
    core.poll(t)
    t += 60.0
    core.poll(t)  # one gap of a minute between two polls: 0.25 s of it counts
    for _ in range(8):  # 0.5 s more
        t += dt
        core.poll(t)
    assert core.session.phase == "running"  # 0.75 s
    m = plant.step(core.step(_meas(m)).command)  # a measurement: the count starts again
    t += dt
    core.poll(t)  # (the first poll after it starts the count)
    for _ in range(15):
        t += dt
        core.poll(t)
    assert core.session.phase == "running"  # 0.9375 s
    t += dt
    core.poll(t)
    assert core.session.phase == "paused", core.session.phase
    assert any("no measurement for 1.0 s (the sim or the driver stopped" in e for e in errors), errors
    assert any(
        "iteration 0 paused, not learned from: when measurements come again, 'resume'" in e for e in errors
    )
    core.close()
    (trial,) = read_log(core.logs[-1]).trials
    assert trial.complete is False and trial.reason == "no measurement for 1.0 s", trial.reason


@pytest.mark.parametrize("field", ["muscle_length", "muscle_velocity", "tension", "q", "qd"])
def test_a_non_finite_measurement_stops_the_trial_answers_pretension_and_poisons_nothing(model, traj, field):
    core, plant, m, errors, states = _running_core(model, traj)
    bad = _meas(m)
    value = getattr(bad, field).copy()
    value[0] = np.nan
    out = core.step(Measurement(**{**bad.__dict__, field: value}))
    np.testing.assert_array_equal(out.command, arm.MIN_TENSION)
    assert core.session.phase == "stopped" and states[-1] == "stopped 0"
    assert len(errors) == 1 and f"{field} not finite" in errors[0] and "experiment stopped" in errors[0]
    for _ in range(200):  # valid measurements again: the arm is held, with finite commands
        out = core.step(_meas(m))
        assert np.isfinite(out.command).all()
        m = plant.step(out.command)
    assert core.refused == 1
    assert all(
        np.isfinite(v).all() for v in core.session.controller.state_dict().values() if v.dtype.kind == "f"
    )


def test_a_lost_hand_position_is_recorded_not_refused_and_left_out_of_the_scores(model, traj):
    """The hand position is no control input: a sensor that lost the marker (NaN) is data."""
    core, plant, m, errors, _ = _running_core(model, traj)
    n_lost = 0
    while core.session.phase == "running":
        meas = _meas(m)
        if core.session._i % 10 == 0 and core.session._i < core.session.n:  # (after: the update's pieces)
            meas = Measurement(**{**meas.__dict__, "ee_pos": np.full(3, np.nan)})
            n_lost += 1
        out = core.step(meas)
        assert np.isfinite(out.command).all()
        m = plant.step(out.command)
    assert not errors and core.refused == 0
    (summary,) = core.session.summaries
    assert np.isfinite(summary["mean_mm"]) and summary["samples"] == core.session.n - n_lost


@pytest.mark.parametrize(
    ("state_input", "parts"), [("measurement", ("state",)), ("topics", ("joints", "muscles"))]
)
def test_a_separate_hand_sensor_gives_each_measurement_its_latest_fresh_position(
    model, traj, state_input, parts
):
    core = ControllerCore(
        {**EXPERIMENT, "ee_source": "sensor", "state_input": state_input}, model=model, trajectory=traj
    )
    assert core.assembler.parts == parts
    m = ArmPlant(PlantConfig()).reset(np.asarray(arm.JOINT_MID))
    out = _add(core, m)
    assert np.isfinite(out.command).all() and core.refused == 0  # no hand position yet: no matter
    p = np.array([0.1, 0.2, 0.3])
    core.sensor_ee(p)  # just now
    assert np.array_equal(core.assembler.ee_of(m.q), p)
    ns = int(round(m.t * 1e9)) + 1_000_000
    if state_input == "measurement":  # the message's own hand entries (the sim's): not taken
        state = (m.q, m.qd, m.muscle_length, m.muscle_velocity, m.tension, np.array([9.0, 9.0, 9.0]))
        assert core.add("state", ns, state) is not None
    else:
        assert _add(core, m, ns) is not None
    np.testing.assert_array_equal(core._last_m.ee_pos, p)
    core.sensor_ee(p, now=0.0)  # received long ago: the sensor lost the hand
    assert np.isnan(core.assembler.ee_of(m.q)).all()


def test_measurements_without_velocities_are_refused_with_one_error_per_second(model, traj):
    errors = []
    core = ControllerCore(EXPERIMENT, model=model, trajectory=traj, log_error=errors.append)
    m = _meas(ArmPlant(PlantConfig()).reset(np.asarray(arm.JOINT_MID)))
    no_velocity = Measurement(**{**m.__dict__, "muscle_velocity": np.full(15, np.nan)})
    for _ in range(50):  # a driver that sends no velocity field (decoded as NaN), while idle
        np.testing.assert_array_equal(core.step(no_velocity).command, arm.MIN_TENSION)
    assert core.refused == 50 and len(errors) == 1 and "muscle_velocity not finite" in errors[0]


@pytest.mark.parametrize("state_input", ["measurement", "topics"])
def test_a_restarted_sim_is_answered_and_the_trial_stopped(model, traj, state_input):
    core, plant, m, errors, states = _running_core(model, traj, state_input=state_input)
    for _ in range(100):  # through the assembler, as the node feeds it
        m = plant.step(_add(core, m).command)
    assert core.session.phase == "running"
    m0 = plant.reset(np.asarray(arm.JOINT_MID))  # the sim restarted: stamps from 0 again
    assert m0.t < m.t - 0.05
    out = _add(core, m0)
    if state_input == "measurement":
        # one whole message from the past could be a stray: held until the series answered
        # last has been quiet a while and the next continues it (the restarted lock-step sim
        # re-sends its first state every startup_republish, 0.2 s, until it is answered)
        assert out is None and core.assembler.restarts == 0 and core.session.phase == "running"
        out = _add(core, m0, now=time.monotonic() + core.assembler.repeat_after)
    assert out is not None and np.isfinite(out.command).all()  # answered: the loop goes on
    assert core.assembler.restarts == 1 and core.session.phase == "stopped"
    assert any("restarted" in e and "experiment stopped" in e for e in errors)
    assert _add(core, plant.step(out.command)) is not None  # and the next period too


def _whole(ns, k=1.0):
    """A whole measurement (MEASUREMENT's parts) stamped ``ns``, its values marked by ``k``."""
    q, qd, (length, velocity, tension), ee = _parts(k)
    return ns, (q, qd, length, velocity, tension, ee)


def test_a_stray_whole_measurement_is_never_answered_and_a_new_series_is_taken_when_the_old_is_quiet():
    """In MEASUREMENT every message is a whole measurement, so one stamped apart from its
    series (ros2 topic pub with a stamp of 0, another clock's, one a little ahead) had no other
    parts to wait for: answered at once, it stopped a running trial as a restart, or made every
    real stamp after it late (the lock-step loop stood still), or, a little ahead, moved the
    trial's samples by its offset. It is held now, however often it comes while the series
    goes on; a new series is taken once the old one is quiet and it continues itself."""
    ms = 1_000_000
    a = MeasurementAssembler(("state",), restart_after_ns=50 * ms, repeat_after=0.2)
    now = [0.0]

    def add(ns, k=1.0, wait=0.001):
        now[0] += wait
        return a.add("state", *_whole(ns, k), now[0])

    for k in range(100, 111):
        assert add(k * ms).stamp_ns == k * ms  # the series, answered period by period
    series = 111
    for stray in (0, 0, 1_800_000_000 * 10**9, 105 * ms, 113 * ms, 130 * ms, 170 * ms):
        assert add(stray, 9.0) is None  # behind, again, another clock, a little and far ahead
        m = add(series * ms)  # the series goes on: the stray is forgotten, no restart
        assert m is not None and m.stamp_ns == series * ms and np.array_equal(m.q, np.full(7, 0.1))
        series += 1
    assert a.restarts == 0 and a.held_in_row == 0
    # lost messages (a realtime source): two of the series' steps ahead is the series; more is
    # held once, and the next message, continuing it, is answered
    assert add((series + 1) * ms).stamp_ns == (series + 1) * ms
    assert add((series + 6) * ms) is None
    assert add((series + 7) * ms).stamp_ns == (series + 7) * ms
    series += 8
    assert add(series * ms).stamp_ns == series * ms
    # a restart: held while the old series might go on; taken once it has been quiet
    assert add(0) is None and a.restarts == 0
    assert add(0, wait=0.05) is None  # not quiet yet
    m = add(0, wait=0.2)  # the restarted lock-step sim's re-send, 0.2 s later
    assert m.stamp_ns == 0 and a.restarts == 1
    assert add(1 * ms).stamp_ns == 1 * ms
    # a gap in the stamps (a driver after the hub was silent 2 s): one message held
    assert add(2001 * ms, wait=2.0) is None
    assert add(2002 * ms).stamp_ns == 2002 * ms and a.restarts == 1
    # repeats: a duplicate at once is ignored, a re-send after repeat_after answered again
    late = a.late
    assert add(2002 * ms) is None and a.late == late + 1
    assert add(2002 * ms, wait=a.repeat_after).stamp_ns == 2002 * ms and a.repeats == 1
    assert a.poll(now[0] + 10.0, 0.2) is None and a.filled == 0  # nothing is ever pending
    # a series sparser than restart_after_ns (the driver's publish_every above 50) is held
    sparse = MeasurementAssembler(("state",), restart_after_ns=50 * ms)
    answered = [sparse.add("state", *_whole(k * 60 * ms), k * 0.06) for k in range(20)]
    assert answered[0] is not None and not any(answered[1:]) and sparse.held_in_row == 19


def test_a_stray_measurement_neither_stops_nor_stalls_a_running_trial(model, traj):
    """Through the core as the node feeds it: a message stamped 0 (it stopped the trial as a
    restart) and two a little ahead (they made every real stamp late, or shifted the trial's
    samples) come between the real ones: none is answered, every real one is, in step."""
    core, plant, m, errors, _ = _running_core(model, traj)
    assert core.assembler.parts == ("state",)
    i0 = core.session._i
    for i in range(60):
        if i == 10:
            assert _add(core, m, ns=0) is None  # ros2 topic pub --once, the header left at 0
        if i in (30, 40):
            assert _add(core, m, ns=int(round(m.t * 1e9)) + 20_000_000) is None
        m = plant.step(_add(core, m).command)
    assert core.session.phase == "running" and core.assembler.restarts == 0
    assert core.session._i == i0 + 60 and not errors  # one sample per real period, none skipped


def test_measurements_held_in_a_row_are_said_with_the_likely_causes(model, traj):
    """A driver publishing every 60th feedback (publish_every 60): each message more than 50
    periods after the last, none continues the series, none is answered; the controller says
    it (the session's stall_pause said 'no measurement' while they kept coming)."""
    errors = []
    core = ControllerCore(
        {**EXPERIMENT, "ee_source": "model"}, model=model, trajectory=traj, log_error=errors.append
    )
    m = ArmPlant(PlantConfig()).reset(np.asarray(arm.JOINT_MID))
    outs = [_add(core, m, ns=k * 60_000_000, now=k * 0.06) for k in range(60)]
    assert outs[0] is not None and not any(outs[1:])
    (text,) = errors
    assert "50 measurements in a row not answered" in text and "publish_every" in text
    assert topics.MEASUREMENT.name in text


def test_the_core_refuses_a_read_only_parameter_as_rclpy_does(model, traj):
    """ControllerCore.set_params took state_input or ee_source and changed nothing they
    govern (the assembler and the subscriptions are built at start-up): refused, named."""
    core = ControllerCore(EXPERIMENT, model=model, trajectory=traj)
    for name, value in (("state_input", "topics"), ("ee_source", "model"), ("record.enabled", True)):
        with pytest.raises(ControlError, match=f"{name}: read-only, set when the node starts"):
            core.set_params({name: value})
    assert core.values["state_input"] == "measurement" and core.assembler.parts == ("state",)
    core.set_params({"experiment.iterations": 5})  # the others as before
    assert core.values["experiment.iterations"] == 5


def test_a_single_late_message_is_no_restart():
    a = MeasurementAssembler(restart_after_ns=50)
    q, qd, mus, ee = _parts(1)
    for part, data in (("joints", (q, qd)), ("muscles", mus), ("ee", ee)):
        a.add(part, 1000, data, now=0.0)
    assert a.add("joints", 100, (q, qd), now=0.1) is None  # one part from long ago: late
    assert a.restarts == 0 and a.late == 1 and a.done_ns == 1000


def test_a_stray_part_stamped_far_ahead_is_not_completed_from_old_parts():
    """One JointState stamped 10 s ahead (another clock): the poll completed it from the old
    muscles and hand, answered it, and every real measurement after it was a restart that
    stopped the experiment. A lost message (a part of the period before) is still completed."""
    a = MeasurementAssembler(restart_after_ns=50_000_000)
    q, qd, mus, ee = _parts(1)
    for k in range(1, 4):
        ns = k * 1_000_000
        for part, data in (("joints", (q, qd)), ("muscles", mus), ("ee", ee)):
            out = a.add(part, ns, data, now=0.001 * k)
    assert out is not None and a.done_ns == 3_000_000
    a.add("joints", 10_000_000_000, (q, qd), now=0.004)  # the stray
    assert a.poll(now=1.0, timeout=0.2) is None and a.filled == 0
    for part, data in (("joints", (q, qd)), ("muscles", mus), ("ee", ee)):
        out = a.add(part, 4_000_000, data, now=1.0)
    assert out is not None and out.stamp_ns == 4_000_000 and a.restarts == 0
    a.add("joints", 5_000_000, (q, qd), now=1.001)  # its muscles and hand are lost
    a.add("muscles", 5_000_000, mus, now=1.001)
    out = a.poll(now=1.5, timeout=0.2)
    assert out is not None and out.stamp_ns == 5_000_000 and a.filled == 1
    assert np.array_equal(out.q, q)  # the real joints, not the stray's


def test_a_stray_part_just_ahead_does_not_stall_a_lock_step_loop():
    """A stray JointState 200 ms ahead, and a lock-step source that steps only when answered:
    once its stamps came within reach of the stray, the stray was completed from old parts,
    answered, and every real stamp after it dropped as late (the loop stood still)."""
    a = MeasurementAssembler(restart_after_ns=50_000_000)
    q, qd, mus, ee = _parts(1)
    stray_q = np.full(7, 9.9)
    a.add("joints", 200_000_000, (stray_q, qd), now=0.0)
    now, answered = 0.0, []
    for k in range(1, 400):  # 1 ms a period; the source sends period k once k-1 is answered
        ns = k * 1_000_000
        for part, data in (("joints", (q, qd)), ("muscles", mus), ("ee", ee)):
            out = a.add(part, ns, data, now)
        assert out is not None, f"period {k} not answered"
        answered.append(out.stamp_ns)
        now += 0.3  # a slow machine: every poll finds everything pending for long
        assert a.poll(now, timeout=0.2) is None
    assert answered == [k * 1_000_000 for k in range(1, 400)] and a.restarts == 0 and a.late == 0


def test_a_second_hand_source_on_another_clock_does_not_stall_a_lock_step_loop():
    """A hand sensor stamping on the wall clock beside the lock-step sim's hand (sim time), on
    the same topic: its lone parts filled the pending slots, each new real stamp was evicted
    as the oldest, and the sim waited for ever. Strays go first now."""
    a = MeasurementAssembler(restart_after_ns=50_000_000, max_pending=8)
    q, qd, mus, ee = _parts(1)
    wall = 1_798_000_000_000_000_000
    now = 0.0
    for k in range(1, 300):
        if k % 3 == 0:  # the sensor, at a third of the sim's rate
            assert a.add("ee", wall + k * 33_000_000, np.zeros(3), now) is None
        ns = k * 1_000_000
        for part, data in (("joints", (q, qd)), ("muscles", mus), ("ee", ee)):
            out = a.add(part, ns, data, now)
        assert out is not None and out.stamp_ns == ns, f"period {k} not answered"
        now += 0.001
        a.poll(now, timeout=0.2)
    assert a.restarts == 0 and a.late == 0
    a.add("ee", wall + 10**9, np.zeros(3), now)  # the sensor, then the sim's hand of 300 is lost
    a.add("joints", 300_000_000, (q, qd), now)
    a.add("muscles", 300_000_000, mus, now)
    out = a.poll(now + 0.5, timeout=0.2)  # completed from the sim's last hand, not the sensor's
    assert out is not None and out.stamp_ns == 300_000_000 and np.array_equal(out.ee_pos, ee)


def test_a_non_finite_joint_angle_with_the_models_hand_is_refused_not_raised(model, traj):
    """ee_source=model: the hand comes from forward kinematics of the measured angles, which
    raised on a NaN before the step's check could refuse the measurement (the node died)."""
    for state_input in ("measurement", "topics"):
        errors = []
        core = ControllerCore(
            {**EXPERIMENT, "ee_source": "model", "state_input": state_input},
            model=model,
            trajectory=traj,
            log_error=errors.append,
        )
        m = _meas(ArmPlant(PlantConfig()).reset(np.asarray(arm.JOINT_MID)))
        q = np.array(m.q)
        q[3] = np.nan
        out = _add(core, Measurement(**{**m.__dict__, "q": q}))
        assert out is not None
        np.testing.assert_array_equal(out.command, arm.MIN_TENSION)
        assert core.refused == 1 and "q not finite" in errors[0]


def test_a_huge_experiment_command_is_refused_without_echoing_it(model, traj):
    """A 1 MB String on /ltdm/experiment/command gave a 2 MB warning line per message (its text
    echoed twice); the refusal now says how long it was and shows its start only."""
    core = ControllerCore(EXPERIMENT, model=model, trajectory=traj)
    with pytest.raises(ControlError, match="of 1000000 characters: at most 1000") as exc:
        core.command("x" * 1_000_000)
    assert len(str(exc.value)) < 200
    with pytest.raises(ControlError, match="unknown experiment command") as exc:
        core.command("y" * 900)
    assert len(str(exc.value)) < 200 and "(900 characters)" in str(exc.value)
    assert core.session.phase == "idle"


def test_a_log_folder_gone_since_the_node_started_refuses_the_start_and_stops(model, traj, tmp_path):
    """The start's log cannot be opened: the start is refused with the reason and nothing runs
    unrecorded (it raised FileExistsError out of the service callback, taking the node down)."""
    folder = tmp_path / "logs"
    errors = []
    core = ControllerCore(
        {**EXPERIMENT, "record.enabled": True, "record.dir": str(folder)},
        model=model, trajectory=traj, log_error=errors.append,
    )  # fmt: skip
    folder.write_text("a file now")
    with pytest.raises(ControlError, match=f"cannot record to record.dir {folder}: .*experiment stopped at"):
        core.command("start")
    assert core.session.phase == "stopped" and core.recorder is None and not core.logs
    folder.unlink()
    assert core.command("start").startswith("started")  # the folder can be made again
    assert core.recorder is not None and core.logs[0].parent == folder


def test_a_start_refused_after_a_stop_leaves_the_stopped_state(model, traj):
    """A start after a stop builds a fresh session: one that then refused to start had already
    replaced the stopped one ("stopped 1" became "idle", with nothing started)."""
    core, plant, m, errors, states = _running_core(model, traj, **{"experiment.iterations": 2})
    _drive(core, plant, m, lambda c: c.session.k == 1)
    core.command("stop")
    assert core.session.phase == "stopped" and states[-1] == "stopped 1"
    core.command("iterations 1")  # trial 0 is learned: nothing left to run
    with pytest.raises(ControlError, match="iteration"):
        core.command("start")
    assert core.session.phase == "stopped" and core.state_text == "stopped 1" and states[-1] == "stopped 1"


def test_a_controller_swap_while_paused_keeps_recording_after_resume(model, traj, tmp_path):
    from ltdm_control.logread import read_log

    core, plant, m, errors, _ = _running_core(
        model, traj, **{"record.enabled": True, "record.dir": str(tmp_path)}
    )
    core.command("pause")
    core.command("controller pid")  # one controller per log: the ddilc log is closed
    assert core.recorder is None
    core.command("resume")
    assert core.recorder is not None
    _drive(core, plant, m, lambda c: c.session.summaries and c.session.phase == "returning")
    core.close()
    assert len(core.logs) == 2 and not errors
    log = read_log(core.logs[-1])
    assert log.experiment["controller"] == "pid" and [k for k, ok in log.iterations if ok] == [0]
    import json

    params = json.loads(log.experiment["control_params"])  # the key `ltdm replay` reads
    assert params["experiment.controller"] == "pid"


def test_a_state_file_that_cannot_be_written_stops_with_the_reason_and_the_log_closes(model, traj, tmp_path):
    from ltdm_control.logread import read_log

    folder = tmp_path / "gone"
    folder.mkdir()
    state = folder / "state.npz"
    core, plant, m, errors, states = _running_core(
        model,
        traj,
        **{"record.enabled": True, "record.dir": str(tmp_path), "experiment.state_file": str(state)},
    )
    folder.rmdir()  # after the start's check (a missing folder is refused there): the save fails
    _drive(core, plant, m, lambda c: c.session.phase == "stopped")
    assert core.session.k == 1 and [x["k"] for x in core.session.summaries] == [0]  # learned, counted once
    assert any("cannot save the learned state" in e for e in errors), errors
    core.close()
    log = read_log(core.logs[-1])
    assert not log.truncated and log.iterations == [(0, True)]


def test_a_state_file_is_written_and_read_at_exactly_its_path(model, traj, tmp_path):
    state = tmp_path / "learned"  # no .npz: numpy would have written learned.npz
    core, plant, m, _, _ = _running_core(model, traj, **{"experiment.state_file": str(state)})
    _drive(core, plant, m, lambda c: c.session.k == 1)
    assert state.exists() and not (tmp_path / "learned.npz").exists()
    again = ControllerCore({**EXPERIMENT, "experiment.state_file": str(state)}, model=model, trajectory=traj)
    assert again.session.k == 1  # a restarted node goes on from the saved state
    again.command("reset")
    assert not state.exists()


def test_what_the_node_cannot_do_is_refused(model, traj):
    with pytest.raises(ControlError, match="return_mode=reset"):
        ControllerCore({"experiment.return_mode": "reset"}, model=model, trajectory=traj)
    core = ControllerCore(EXPERIMENT, model=model, trajectory=traj)
    with pytest.raises(ControlError, match="return_mode=reset"):
        core.set_params({"experiment.return_mode": "reset"})
    for verb in ("pause", "stop"):
        if verb == "stop":
            core.command("start")
            core.command("stop")
        with pytest.raises(ControlError, match=f"nothing to {verb}"):
            core.command(verb)
    core2, *_ = _running_core(model, traj)
    with pytest.raises(ControlError, match="already running"):
        core2.command("start")


def test_hold_gains_and_compensation_apply_between_experiments_and_are_refused_while_paused(model, traj):
    core = ControllerCore(EXPERIMENT, model=model, trajectory=traj)
    assert core.session.compensator is None
    core.set_params({"compensation.predict_time": 0.004})
    assert core.session.compensator is not None  # applied: a session built with it
    kp = "hold.kp"
    core.set_params({kp: core.values[kp] * 0.5})
    assert core.session.hold.p["kp"] == core.values[kp] == 75.0  # a session with the new hold
    core2, *_ = _running_core(model, traj)
    core2.command("pause")
    with pytest.raises(ControlError, match="while paused"):
        core2.set_params({kp: core2.values[kp] * 0.5})


def test_a_new_measurement_timeout_applies_to_the_assembler_at_once(model, traj):
    core = ControllerCore(EXPERIMENT, model=model, trajectory=traj)
    core.set_params({"measurement_timeout": 0.05})
    assert core.assembler.repeat_after == 0.05


def test_resume_after_lowering_the_iterations_ends_the_experiment(model, traj):
    core, plant, m, _, states = _running_core(model, traj)
    m = _drive(core, plant, m, lambda c: c.session.k == 1 and c.session.phase == "running")
    core.command("pause")
    core.command("iterations 1")
    reply = core.command("resume")
    assert "done" in reply and core.session.phase == "done" and states[-1] == "done 1"


def test_a_log_opens_without_a_git_subprocess_once_the_core_is_built(model, traj, tmp_path):
    """A concurrency review: on the arm the log opens in the driver's 1 kHz cycle (an autostart
    there), and the Recorder asked `git describe` each time (~25 ms; with zstandard's first
    import the cycle stalled 37-57 ms and the driver faulted). The core asks it as it is built."""
    from ltdm_control import recording

    recording.code_version.cache_clear()
    core, plant, m, _, states = _running_core(
        model, traj, **{"record.enabled": True, "record.dir": str(tmp_path)}
    )
    try:
        assert core.recorder is not None
        assert recording.code_version.cache_info().misses == 1  # asked when built, not again
    finally:
        core.close()


def test_reset_starts_a_new_log_and_close_says_the_final_state(model, traj, tmp_path):
    core, plant, m, _, states = _running_core(
        model, traj, **{"record.enabled": True, "record.dir": str(tmp_path)}
    )
    core.command("pause")
    core.command("reset")
    assert core.recorder is None
    core.command("resume")
    assert core.recorder is not None and len(core.logs) == 2
    _drive(core, plant, m, lambda c: c.session.phase == "running")
    core.close()
    assert states[-1] == "stopped 0" and core.recorder is None


def run_core(model, traj, values, steps_limit=20000):
    """The ROS-free reference: ControllerCore on an ArmPlant, the sim node's default configuration."""
    plant = ArmPlant(PlantConfig())
    rows = []
    core = ControllerCore(values, model=model, trajectory=traj, on_iteration=rows.append)
    m = plant.reset(np.asarray(arm.JOINT_MID))
    for _ in range(steps_limit):
        if core.session.phase == "done":
            break
        m = plant.step(core.step(_meas(m)).command)
    return np.array(rows)


def test_a_learning_update_that_fails_is_not_counted_as_learned(model, traj, tmp_path, monkeypatch):
    """The spread learning update after trial 0 fails in one of its pieces: the session stops
    with the reason, trial 0 is not counted (k stays 0, no /ltdm/iteration summary) and the
    state file is not written. (A stop finished the dead update: it counted the trial as
    learned, sent its summary and saved the unchanged state as iteration 1.)"""
    import ltdm_control.ddilc as ddilc_module

    from ltdm_control import ControlError

    def failing(*args, **kwargs):  # the feed-forward update: a piece, then an error
        yield
        raise ControlError("the update failed (the test)")

    monkeypatch.setattr(ddilc_module, "feedforward_update_steps", failing)
    rows, states, errors = [], [], []
    state_file = tmp_path / "state.npz"
    values = {**EXPERIMENT, "autostart": True, "experiment.state_file": str(state_file)}
    core = ControllerCore(
        values, model=model, trajectory=traj, on_state=states.append, on_iteration=rows.append,
        log_error=errors.append,
    )  # fmt: skip
    assert core.session.spread_learning
    plant = ArmPlant(PlantConfig())
    _drive(core, plant, plant.reset(np.asarray(arm.JOINT_MID)), lambda c: c.session.phase == "stopped")
    assert core.session.phase == "stopped" and states[-1] == "stopped 0", states[-3:]
    assert core.session.k == 0 and rows == [] and not state_file.exists()
    assert any("the update failed" in e for e in errors), errors
    # nothing learned from the trial: Phi and Xi are back at the trial's start, as a cut-short
    # trial's (the first trial starts them at their seeds)
    ddilc = core.session.controller.core
    np.testing.assert_array_equal(ddilc.phi, ddilc.phi_init)
    np.testing.assert_array_equal(ddilc.xi, ddilc.xi_init)


def test_a_new_path_and_its_state_file_set_together_load_the_file_and_keep_it(model, tmp_path):
    """One change of the trajectory and of the state file (rclpy sets them atomically): the
    file, learned on that path, is loaded as it is when they are set one at a time, and the
    next trial goes on from it; it was reset (k = 0) and then overwritten by a fresh start."""
    state_file = tmp_path / "A.npz"
    base = {**EXPERIMENT, "experiment.iterations": 1, "autostart": True}
    learner = ControllerCore(
        {**base, "trajectory.duration": 1.0, "experiment.state_file": str(state_file)}, model=model
    )
    plant = ArmPlant(PlantConfig())
    _drive(learner, plant, plant.reset(np.asarray(arm.JOINT_MID)), lambda c: c.session.phase == "done")
    learner.close()
    assert int(np.load(state_file)["iteration"]) == 1
    core = ControllerCore({**base, "trajectory.duration": 0.5, "autostart": False}, model=model)
    core.set_params({"trajectory.duration": 1.0, "experiment.state_file": str(state_file)})
    assert core.session.k == 1 and int(core.session.controller.iteration) == 1
    assert int(np.load(state_file)["iteration"]) == 1


@pytest.mark.parametrize("state_input", ["measurement", "topics"])
def test_measurements_at_another_period_than_control_period_are_said(model, state_input):
    """The controller at 1 ms, measurements every 2 ms (a sim at another period, not told): it
    says so, with both periods and what to set, once (at most every 30 s), on either state
    input; at its own period with one message lost (one double step), nothing."""
    errors = []
    core = ControllerCore(
        {**EXPERIMENT, "state_input": state_input}, model=model, log_error=errors.append
    )  # fmt: skip
    plant = ArmPlant(PlantConfig())
    m = plant.reset(np.asarray(arm.JOINT_MID))

    def feed(ks):
        for k in ks:
            _add(core, m, 1_000_000_000 + k * 1_000_000, now=1.0 + k * 1e-3)

    feed([*range(10), *range(11, 30)])  # 1 ms, with stamp 10 lost
    assert not [e for e in errors if "control_period" in e], errors
    feed(range(30, 80, 2))
    said = [e for e in errors if "control_period" in e]
    assert len(said) == 1 and "every 2.000 ms, but control_period is 1.000 ms" in said[0], said
    with pytest.raises(Exception, match="control_period=0.002 s, but the model given steps 0.001 s"):
        ControllerCore({**EXPERIMENT, "control_period": 0.002}, model=model)


@pytest.mark.parametrize("controller", ["ddilc", "pilc"])
def test_a_q_filter_at_or_past_nyquist_is_refused_before_the_first_trial(model, traj, controller):
    """A Q-filter cut-off within the spec's range (up to 500 Hz) but not below the control
    period's Nyquist frequency: refused when the controller is prepared (the node's start),
    not in the learning update after a whole trial."""
    from ltdm_control import ControlError

    values = {**EXPERIMENT, "experiment.controller": controller, f"{controller}.q_cutoff": 500.0}
    with pytest.raises(ControlError, match="Q-filter cut-off 500 Hz is not below the Nyquist frequency"):
        ControllerCore(values, model=model, trajectory=traj)


def test_core_stops_with_the_reason_when_its_log_cannot_be_written(model, traj, tmp_path):
    """The log's file descriptor made read-only under the recorder during trial 1 (a real EBADF
    from the OS on the next write). Trial 1's chunk is written by the writer thread after its end,
    so the failure surfaces in trial 2's first steps: the core publishes 'error: ...' then
    'stopped 2', holds the arm, and trial 0 stays in the log."""
    from ltdm_control.logread import read_log

    states = []
    values = {**EXPERIMENT, "record.enabled": True, "record.dir": str(tmp_path), "autostart": True}
    core = ControllerCore(values, model=model, trajectory=traj, on_state=states.append)
    plant = ArmPlant(PlantConfig())
    m = plant.reset(np.asarray(arm.JOINT_MID))
    broken = False
    for _ in range(20000):
        if core.session.phase == "stopped":
            break
        if not broken and core.session.k == 1 and core.session.phase == "running":
            core.recorder.sync()  # trial 0 is in the file
            # The disk goes away: the log's descriptor now refers to a read-only file, so the
            # next write fails with EBADF. (Not os.close: the number would be reused by the next
            # open, here read_log's, which the recorder's file object would then close.)
            ro = os.open(os.devnull, os.O_RDONLY)
            os.dup2(ro, core.recorder._f.fileno())
            os.close(ro)
            broken = True
        m = plant.step(core.step(_meas(m)).command)
    assert broken and core.session.phase == "stopped"
    errors = [s for s in states if s.startswith("error: ")]
    assert len(errors) == 1 and "recording failed" in errors[0] and "Bad file descriptor" in errors[0]
    assert states[-1] == "stopped 2" and core.session.summaries[-1]["k"] == 1  # trial 2 cut short
    assert core.recorder is None  # closed (with the error logged), not left open
    q_stop = np.array(m.q)
    for _ in range(300):  # stopped: the arm is held where it was
        m = plant.step(core.step(_meas(m)).command)
    assert np.abs(np.array(m.q) - q_stop).max() < 0.02
    log = read_log(core.logs[-1])
    assert [tr.k for tr in log.complete_trials()] == [0]


# ----------------------------------------------------------------------------- over rclpy


class Operator:
    """A test node: experiment commands and services; records state, iterations and commands."""

    def __init__(self, ctx):
        import rclpy
        from ltdm_msgs_py.msgtypes import ros_types
        from ltdm_msgs_py.ros import qos_profile
        from std_srvs.srv import Trigger

        T = ros_types()
        self.node = rclpy.create_node("test_operator", context=ctx)
        self.states, self.iterations, self.commands, self.desired = [], [], [], []
        for topic, sink in (
            (topics.EXPERIMENT_STATE, self.states),
            (topics.ITERATION, self.iterations),
            (topics.TENSION_COMMAND, self.commands),
            (topics.EE_DESIRED, self.desired),
        ):
            self.node.create_subscription(T.get(topic.type), topic.name, sink.append, qos_profile(topic.qos))
        self.pub = self.node.create_publisher(
            T.get(topics.EXPERIMENT_COMMAND.type),
            topics.EXPERIMENT_COMMAND.name,
            qos_profile(topics.EXPERIMENT_COMMAND.qos),
        )
        self.clients = {
            name: self.node.create_client(Trigger, srv[0])
            for name, srv in (
                ("start", topics.SRV_EXPERIMENT_START),
                ("stop", topics.SRV_EXPERIMENT_STOP),
                ("reset", topics.SRV_EXPERIMENT_RESET),
                ("resume", topics.SRV_EXPERIMENT_RESUME),
            )
        }
        self.types = T

    def say(self, text):
        self.pub.publish(convert.string_msg(text, self.types))

    def call(self, executor, name):
        from std_srvs.srv import Trigger

        client = self.clients[name]
        assert client.wait_for_service(timeout_sec=30.0), f"no service {name}"
        fut = client.call_async(Trigger.Request())
        assert spin_until(executor, fut.done, timeout=30.0), f"service {name} did not answer"
        return fut.result()

    def state(self):
        return self.states[-1].data if self.states else None


def _nodes(ctx, model, traj, **params):
    from ltdm_control.controller_node import make_node
    from ltdm_sim.sim_node import make_node as make_sim
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    overrides = [Parameter(k, value=v) for k, v in params.items()]
    ctl = make_node(context=ctx, parameter_overrides=overrides, model=model, trajectory=traj)
    sim = make_sim(context=ctx, parameter_overrides=[Parameter("startup_republish", value=0.05)])
    op = Operator(ctx)
    ex = SingleThreadedExecutor(context=ctx)
    for n in (ctl, sim, op.node):
        ex.add_node(n)
    return ctl, sim, op, ex


def test_lockstep_experiment_learns_records_and_matches_the_ros_free_run(ros_context, model, traj, tmp_path):
    from ltdm_control.analysis import analyze

    state_file = str(tmp_path / "ddilc_state.npz")
    params = dict(EXPERIMENT, **{"autostart": True, "record.enabled": True, "record.dir": str(tmp_path)})
    params["experiment.state_file"] = state_file
    params["record.payload"] = 0.25
    ctl, sim, op, ex = _nodes(ros_context, model, traj, **params)
    try:
        assert spin_until(ex, lambda: op.state() == "done 3", timeout=240.0), f"state {op.state()}"
        assert spin_until(ex, lambda: len(op.iterations) == 3, timeout=30.0)
        rows = np.array([np.asarray(m.data) for m in op.iterations])
        assert list(rows[:, 0]) == [0, 1, 2] and np.all(rows[:, 5] == len(traj.t))
        mean = rows[:, 1]
        print("mean end-effector error per iteration over ROS (mm):", np.round(mean, 2))
        assert mean[-1] < mean[0] and mean[1] < mean[0], mean
        asm = ctl.core.assembler
        assert asm.parts == ("state",) and asm.repeats == asm.restarts == asm.held_in_row == 0
        # one command per measurement: the sim advanced exactly once per assembled measurement
        assert spin_until(ex, lambda: sim.core.commands == ctl.core.assembler.assembled, timeout=30.0)
        assert len(op.desired) > 0
        # every command carries its local term (command_stiffness): the tendons' stiffness (0 only
        # on a cable limit) and lengths; the lock-step sim applied it at the same lengths, so the
        # numbers below equal the ROS-free run's to rounding
        tension, local = convert.msg_to_command(op.commands[-1])
        assert local is not None and np.all(local.stiffness >= 0) and local.stiffness.max() > 1e3
        assert np.all((tension > arm.MIN_TENSION + 1e-9) <= (local.stiffness > 0))
        # the node is thin: the same run without ROS gives the same numbers (lock-step is deterministic)
        ref = run_core(
            model,
            traj,
            {k: v for k, v in params.items() if not k.startswith("record.")} | {"experiment.state_file": ""},
        )
        np.testing.assert_allclose(rows, ref, rtol=1e-9, atol=1e-9)
        # the log (closed when the experiment was done) reads back with the analysis tools
        assert len(ctl.core.logs) == 1 and ctl.core.recorder is None
        report = analyze(ctl.core.logs[0])
        run = report.runs[0]
        assert run.name == "ddilc" and len(run.metrics) == 3
        np.testing.assert_allclose(run.column("mean_mm"), mean, rtol=1e-6)
        # stop, reset and start by service; "iterations" by topic
        assert op.call(ex, "resume").success is False
        op.say("iterations 4")
        assert spin_until(ex, lambda: op.state() == "idle", timeout=30.0), op.state()
        saved = dict(np.load(state_file))
        assert int(saved["iteration"]) == 3
        learned_before = ctl.core.session.controller.state_dict()
    finally:
        ex.remove_node(ctl)
        ctl.destroy_node()
    # the learned state survives a restart of the node
    from ltdm_control.controller_node import make_node
    from rclpy.parameter import Parameter

    params2 = dict(EXPERIMENT, **{"experiment.state_file": state_file, "experiment.iterations": 4})
    ctl2 = make_node(
        context=ros_context,
        parameter_overrides=[Parameter(k, value=v) for k, v in params2.items()],
        model=model,
        trajectory=traj,
    )
    ex.add_node(ctl2)
    try:
        assert ctl2.core.session.k == 3
        # the sim's latched state reaches the new node (it starts nothing before)
        assert spin_until(ex, lambda: ctl2.core.hardware == "enabled", timeout=30.0)
        learned_after = ctl2.core.session.controller.state_dict()
        assert learned_before.keys() == learned_after.keys()
        for key in learned_before:
            np.testing.assert_array_equal(learned_before[key], learned_after[key], err_msg=key)
        res = op.call(ex, "reset")
        assert res.success and ctl2.core.session.k == 0
        assert int(ctl2.core.session.controller.iteration) == 0
        assert not os.path.exists(state_file)  # the reset reaches the saved state too
        res = op.call(ex, "start")
        assert res.success, res.message
        assert spin_until(ex, lambda: op.state() == "running 0", timeout=240.0), op.state()
        res = op.call(ex, "stop")
        assert res.success and spin_until(ex, lambda: op.state() == "stopped 0", timeout=30.0)
        # commands by topic: a refused one changes nothing, start after stop begins a new session
        op.say("controller nosuch")
        op.say("start")
        assert spin_until(ex, lambda: op.state() == "returning 0", timeout=30.0), op.state()
        assert ctl2.core.session.controller.name == "ddilc"
    finally:
        ex.shutdown()
        for n in (ctl2, sim, op.node):
            n.destroy_node()


def _as_the_ros_free_run(ex, op, ctl, sim, model, traj, params):
    """Once the experiment is done: the summaries the node sent are the ROS-free run's, no
    stamp was answered twice, and the sim advanced exactly once per measurement answered."""
    n = params["experiment.iterations"]
    assert spin_until(ex, lambda: op.state() == f"done {n}", timeout=240.0), f"state {op.state()}"
    assert spin_until(ex, lambda: len(op.iterations) == n, timeout=30.0)
    rows = np.array([np.asarray(m.data) for m in op.iterations])
    np.testing.assert_allclose(rows, run_core(model, traj, params), rtol=1e-9, atol=1e-9)
    assert ctl.core.assembler.repeats == 0
    assert spin_until(ex, lambda: sim.core.commands == ctl.core.assembler.assembled, timeout=30.0)


def test_the_separate_state_topics_run_the_same_experiment_as_the_measurement(ros_context, model, traj):
    """``state_input: topics`` (JOINT_STATES, MUSCLE_STATES and EE_MEASURED, matched by their
    stamps, for a source that publishes only those) against the sim: the ROS-free run's numbers,
    as the default MEASUREMENT gives them (the test above)."""
    params = dict(EXPERIMENT, **{"autostart": True, "experiment.iterations": 2, "state_input": "topics"})
    ctl, sim, op, ex = _nodes(ros_context, model, traj, **params)
    try:
        assert ctl.core.assembler.parts == ("joints", "muscles", "ee")
        _as_the_ros_free_run(ex, op, ctl, sim, model, traj, params)
        assert ctl.core.assembler.filled == 0
    finally:
        ex.shutdown()
        for n in (ctl, sim, op.node):
            n.destroy_node()


def test_a_slow_step_in_lock_step_is_answered_once_whatever_the_sims_re_send(ros_context, model, traj):
    """One control step takes longer than the sim's stall re-send (0.45 s against 0.2 s; a disk
    sync, a loaded core), the sim spinning on its own thread as in its own process: the re-sent
    state, queued meanwhile, is a duplicate of the one just answered (a lost answer only
    ``measurement_timeout`` after the answer went out, not after the state came). One command
    per state: the ROS-free run's numbers (it was answered twice: the sim stepped twice)."""
    import threading

    from ltdm_sim.sim_node import make_node as make_sim
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    params = dict(EXPERIMENT, **{"autostart": True, "experiment.iterations": 2})
    ctl, sim, op, ex = _nodes(ros_context, model, traj, **params)
    ex.remove_node(sim)
    sim.destroy_node()
    overrides = [Parameter("startup_republish", value=0.05), Parameter("stall_republish", value=0.2)]
    sim = make_sim(context=ros_context, parameter_overrides=overrides)
    real, calls = ctl.core.step, [0]

    def slow(m):
        calls[0] += 1
        if calls[0] == 700:
            time.sleep(0.45)  # the slow step under test, not a wait
        return real(m)

    ctl.core.step = slow
    sim_ex = SingleThreadedExecutor(context=ros_context)
    sim_ex.add_node(sim)
    spinner = threading.Thread(target=sim_ex.spin, daemon=True)
    spinner.start()
    try:
        _as_the_ros_free_run(ex, op, ctl, sim, model, traj, params)
        assert calls[0] > 700
    finally:
        ex.shutdown()
        sim_ex.shutdown()
        spinner.join(timeout=10.0)
        for n in (ctl, sim, op.node):
            n.destroy_node()


def test_a_measurement_completed_by_the_poll_counts_its_repeat_from_its_answer(model, traj, monkeypatch):
    """``state_input: topics``, a part lost, the measurement completed by the poll (after
    ``measurement_timeout``, 0.2 s) and its step slow (0.35 s): the re-send of that state
    right after the answer is a duplicate of it, not a lost answer (counted from the poll's
    emit, 0.55 s earlier, it was answered again: in lock-step the sim stepped twice)."""
    values = {**EXPERIMENT, "state_input": "topics", "autostart": False}
    core = ControllerCore(values, model=model, trajectory=traj)
    plant = ArmPlant(PlantConfig())
    m = plant.reset(np.asarray(arm.JOINT_MID))
    assert _add(core, m, 1_000_000_000) is not None  # a first whole one
    ns = 1_001_000_000
    core.add("muscles", ns, (m.muscle_length, m.muscle_velocity, m.tension))
    core.add("ee", ns, m.ee_pos)  # the joints lost
    real = core.step

    def slow(mm):
        time.sleep(0.35)  # the slow step under test, not a wait
        return real(mm)

    monkeypatch.setattr(core, "step", slow)
    assert wait_for(lambda: core.poll() is not None, timeout=10.0)  # completed and answered
    monkeypatch.setattr(core, "step", real)
    before = core.assembler.repeats
    assert _add(core, m, ns) is None and core.assembler.repeats == before  # the re-send


class _LosingDecoder:
    """The controller's measurement decoder, losing every ``every``-th message (up to ``most``)
    as a best-effort topic can: the node takes it as a message that does not decode."""

    def __init__(self, inner, every, most):
        self.inner, self.every, self.most = inner, every, most
        self.n, self.lost, self.seen = 0, [], []

    def decode(self, data):
        from ltdm_msgs_py.errors import ConversionError

        self.n += 1
        got = self.inner.decode(data)
        if self.n % self.every == 0 and len(self.lost) < self.most:
            self.lost.append(got[0])
            raise ConversionError("lost on the way (the test)")
        self.seen.append(got[0])
        return got

    def __getattr__(self, name):
        return getattr(self.inner, name)


def test_lost_measurements_in_lock_step_cost_a_re_send_not_the_numbers(ros_context, model, traj):
    """A lost /ltdm/measurement stalls the lock-step loop (the sim waits for a command) until the
    sim re-sends its state (``stall_republish``, default 0.5 s); the controller answers the
    re-sent one, and the run's numbers are the ROS-free run's: nothing was answered twice or
    from stale values."""
    params = dict(EXPERIMENT, **{"autostart": True, "experiment.iterations": 2})
    ctl, sim, op, ex = _nodes(ros_context, model, traj, **params)
    losing = ctl._in_state = _LosingDecoder(ctl._in_state, every=701, most=4)
    try:
        _as_the_ros_free_run(ex, op, ctl, sim, model, traj, params)
        assert len(losing.lost) == 4, losing.lost
        assert all(stamp in losing.seen for stamp in losing.lost)  # each came again: the re-send
    finally:
        ex.shutdown()
        for n in (ctl, sim, op.node):
            n.destroy_node()


def test_bad_parameters_are_rejected_with_reasons(ros_context, model, traj):
    from ltdm_control.controller_node import make_node
    from ltdm_msgs_py.errors import ParameterError
    from rclpy.parameter import Parameter

    with pytest.raises(ParameterError, match="experiment.controller"):
        make_node(
            context=ros_context,
            parameter_overrides=[Parameter("experiment.controller", value="mpc")],
            model=model,
            trajectory=traj,
        )
    node = make_node(context=ros_context, model=model, trajectory=traj, node_name="ltdm_controller_p")
    try:
        res = node.set_parameters([Parameter("experiment.iterations", value=0)])[0]
        assert not res.successful and "out of range" in res.reason
        res = node.set_parameters([Parameter("experiment.controller", value="mpc")])[0]
        assert not res.successful and "'mpc' is not one of" in res.reason, res.reason
        res = node.set_parameters([Parameter("ee_source", value="model")])[0]
        assert not res.successful and "read-only" in res.reason.lower()
        res = node.set_parameters([Parameter("experiment.iterations", value=7)])[0]
        assert res.successful and node.core.session.iterations == 7
        with pytest.raises(ControlError, match="no driver state yet"):  # no driver or sim here
            node.core.command("start")
        node.core.hardware_state("enabled")  # as a driver's latched state would say
        node.core.command("start")  # returning: gains are now locked
        gain = next(
            k for k in node.core.values if k.startswith("ddilc.") and isinstance(node.core.values[k], float)
        )
        res = node.set_parameters([Parameter(gain, value=node.core.values[gain] * 0.5)])[0]
        assert not res.successful and "pause or stop first" in res.reason, res.reason
        node.core.command("pause")
        res = node.set_parameters([Parameter(gain, value=node.core.values[gain] * 0.5)])[0]
        assert res.successful, res.reason
        # experiment commands that change parameters change the ROS parameters too
        node.core.command("iterations 4")
        node.core.command("controller pid")
        assert node.get_parameter("experiment.iterations").value == 4
        assert node.get_parameter("experiment.controller").value == "pid"
        assert node.core.session.controller.name == "pid" and node.core.session.iterations == 4
        with pytest.raises(ControlError, match="below the minimum|out of range"):
            node.core.command("iterations 0")  # refused with rclpy's checks, nothing changed
        assert node.get_parameter("experiment.iterations").value == 4
    finally:
        node.destroy_node()


def test_a_run_time_measurement_timeout_re_times_the_poll_as_at_start(ros_context, model, traj):
    """The poll (which completes a measurement after a lost part, and counts stall_pause) ran at
    the start's period after a run-time change: a 0.01 s time-out was kept up to 50 ms late."""
    from ltdm_control.controller_node import make_node, poll_period
    from rclpy.parameter import Parameter

    node = make_node(context=ros_context, model=model, trajectory=traj, node_name="ltdm_controller_poll")
    try:
        assert node._poll_timer.timer_period_ns == round(
            poll_period(node.core.values["measurement_timeout"]) * 1e9
        )
        (r,) = node.set_parameters([Parameter("measurement_timeout", value=0.01)])
        assert r.successful, r.reason
        assert node._poll_timer.timer_period_ns == 5_000_000 and poll_period(0.01) == 0.005
        (r,) = node.set_parameters([Parameter("measurement_timeout", value=-1.0)])  # refused: unchanged
        assert not r.successful and node._poll_timer.timer_period_ns == 5_000_000
    finally:
        node.destroy_node()


def test_a_hand_position_in_another_frame_is_not_taken_over_dds(ros_context, model, traj):
    """A hand sensor publishing in its own frame (a mocap 'world') is refused, not taken as if
    it were in the arm's base frame; the base frame's position is taken."""
    import rclpy
    from geometry_msgs.msg import PointStamped
    from ltdm_control.controller_node import make_node
    from ltdm_msgs_py.errors import ConversionError
    from ltdm_msgs_py.msgtypes import ros_types
    from ltdm_msgs_py.ros import qos_profile
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    node = make_node(
        context=ros_context,
        parameter_overrides=[Parameter("ee_source", value="sensor")],
        model=model,
        trajectory=traj,
        node_name="ltdm_controller_frame",
    )
    src = rclpy.create_node("hand_sensor", context=ros_context)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)
    ex.add_node(src)
    T = ros_types()
    pub = src.create_publisher(PointStamped, topics.EE_MEASURED.name, qos_profile(topics.EE_MEASURED.qos))
    try:
        world = convert.point_stamped_msg(1.0, [1.0, 2.0, 3.0], frame_id="world", types=T)
        base = convert.point_stamped_msg(1.0, [0.4, 0.5, 0.6], types=T)

        def sent(msg, until):
            def once():
                pub.publish(msg)
                return until()

            return spin_until(ex, once)

        assert sent(world, lambda: node._in_ee.slow_hits >= 5), "the foreign-frame hand never arrived"
        assert np.isnan(node.core._sensor_ee[0]).all()  # refused, every time
        assert sent(base, lambda: not np.isnan(node.core._sensor_ee[0]).any())
        np.testing.assert_array_equal(node.core._sensor_ee[0], [0.4, 0.5, 0.6])
        with pytest.raises(ConversionError, match="frame 'world', expected 'ltdm_base'"):
            node._in_ee.decode(convert.serialize(world))
    finally:
        ex.shutdown()
        src.destroy_node()
        node.destroy_node()


def test_the_drivers_measurement_without_a_hand_is_not_answered_under_ee_source_topic(
    ros_context, model, traj
):
    """The driver's MEASUREMENT (22 names, no hand entries) to a controller left at ee_source
    'topic': each is refused with the fix (a warning; the callback must not raise), nothing is
    commanded; the sim's (with the hand) is answered by the same node."""
    import rclpy
    from ltdm_control.controller_node import make_node
    from ltdm_msgs_py.msgtypes import ros_types
    from ltdm_msgs_py.ros import qos_profile
    from rclpy.executors import SingleThreadedExecutor

    node = make_node(context=ros_context, model=model, trajectory=traj, node_name="ltdm_controller_nohand")
    driver = rclpy.create_node("fake_driver", context=ros_context)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)
    ex.add_node(driver)
    T = ros_types()
    commands = []
    state = driver.create_publisher(
        T.get("std_msgs/msg/String"), topics.DRIVER_STATE.name, qos_profile(topics.DRIVER_STATE.qos)
    )
    meas = driver.create_publisher(
        T.get(topics.MEASUREMENT.type), topics.MEASUREMENT.name, qos_profile(topics.MEASUREMENT.qos)
    )
    driver.create_subscription(
        T.get(topics.TENSION_COMMAND.type), topics.TENSION_COMMAND.name, commands.append,
        qos_profile(topics.TENSION_COMMAND.qos),
    )  # fmt: skip
    try:
        state.publish(convert.string_msg("enabled", T))
        assert spin_until(ex, lambda: node.core.hardware == "enabled" and node._listened(), timeout=30.0)
        m = ArmPlant(PlantConfig()).reset(np.asarray(arm.JOINT_MID))
        parts = (m.q, m.qd, m.muscle_length, m.muscle_velocity, m.tension)
        k = [0]

        def sent(hand, until):
            def once():
                k[0] += 1
                meas.publish(convert.measurement_msg(k[0] * 1_000_000, *parts, hand, types=T, ns=True))
                return until()

            return spin_until(ex, once, timeout=30.0)

        assert sent(None, lambda: node._in_state.fast_hits >= 5), "the driver's measurement never arrived"
        assert node.core.steps == 0 and node.core.assembler.done_ns == -1
        assert sent(m.ee_pos, lambda: node.core.steps >= 1 and commands)  # with the hand: answered
    finally:
        ex.shutdown()
        driver.destroy_node()
        node.destroy_node()


def test_a_learning_reset_between_trials_keeps_recording(model, traj, tmp_path):
    """`reset` while the arm returns closes the log (one learning run per log) and opens the next:
    the next trial 0 comes without a `start`, and used to run unrecorded."""
    from ltdm_control.logread import read_log

    core, plant, m, errors, _ = _running_core(
        model, traj, **{"record.enabled": True, "record.dir": str(tmp_path)}
    )
    m = _drive(core, plant, m, lambda c: c.session.phase == "returning")
    assert core.command("reset") == "learning reset: the next trial is iteration 0"
    assert core.recorder is not None and len(core.logs) == 2
    _drive(core, plant, m, lambda c: c.session.phase == "returning" and c.session.summaries)
    core.close()
    assert [k for k, ok in read_log(core.logs[-1]).iterations if ok] == [0] and not errors


def test_an_autostart_the_state_file_refuses_is_said_once_and_the_arm_is_held(model, traj, tmp_path):
    state = tmp_path / "state.npz"
    core, plant, m, _, _ = _running_core(
        model, traj, **{"experiment.state_file": str(state), "experiment.iterations": 1}
    )
    m = _drive(core, plant, m, lambda c: c.session.phase == "done")
    core.close()
    errors = []
    again = ControllerCore(
        {**EXPERIMENT, "experiment.state_file": str(state), "experiment.iterations": 1, "autostart": True},
        model=model,
        trajectory=traj,
        log_error=errors.append,
    )
    m = plant.reset(np.asarray(arm.JOINT_MID))
    pretension = 0
    for _ in range(300):
        out = again.step(_meas(m))
        pretension += bool(np.array_equal(out.command, arm.MIN_TENSION))
        m = plant.step(out.command)
    assert len(errors) == 1 and "autostart refused: all 1 iterations done" in errors[0], errors
    assert pretension == 0 and again.refused == 0  # held by the hold controller, not refused
    assert np.max(np.abs(m.q - np.asarray(arm.JOINT_MID))) < 0.2


def test_a_pause_during_the_last_trials_learning_update_says_it_ended(model, traj):
    """The node spreads the learning update over the periods after a trial (phase still
    "running"); a pause then finishes it, and the last trial ends the experiment: the reply
    says so instead of "paused"."""
    core, plant, m, _, _ = _running_core(model, traj, **{"experiment.iterations": 1})
    m = _drive(core, plant, m, lambda c: c.session._learning is not None)
    assert core.session.phase == "running"
    assert core.command("pause") == "done: all 1 iterations (the last one ended before the pause)"
    assert core.session.phase == "done"


def test_a_state_file_named_anew_is_loaded_in_every_phase_never_overwritten(model, traj, tmp_path):
    """Naming an existing state file loads it, whether the session is idle, done or stopped (it
    used to be loaded only when stopped, and overwritten with the state in memory otherwise)."""
    other = tmp_path / "other.npz"
    core, plant, m, _, _ = _running_core(model, traj, **{"experiment.state_file": str(other)})
    m = _drive(core, plant, m, lambda c: c.session.k == 2)  # other.npz holds iteration 2
    core.close()
    for phase in ("idle", "done", "stopped"):
        mine = tmp_path / f"mine-{phase}.npz"
        core, plant, m, _, _ = _running_core(
            model, traj, **{"experiment.state_file": str(mine), "experiment.iterations": 1}
        )
        if phase == "stopped":
            core.command("stop")
        else:
            m = _drive(core, plant, m, lambda c: c.session.phase == "done")
            if phase == "idle":
                core.command("reset")
        assert core.session.phase == phase and core.session.k in (0, 1)
        before = other.read_bytes()
        core.set_params({"experiment.state_file": str(other), "experiment.iterations": 5})
        assert core.session.k == 2, phase  # loaded
        assert other.read_bytes() == before  # and not overwritten
        core.close()


def test_a_gain_change_between_trials_is_noted_in_the_log_that_goes_on(model, traj, tmp_path):
    import json

    from ltdm_control.logread import read_log

    core, plant, m, errors, _ = _running_core(
        model, traj, **{"record.enabled": True, "record.dir": str(tmp_path)}
    )
    m = _drive(core, plant, m, lambda c: c.session.phase == "returning")
    core.command("pause")
    core.set_params({"ddilc.kp": 90.0})
    core.command("resume")
    m = _drive(core, plant, m, lambda c: c.session.k == 1 and c.session.phase == "running")
    # the new kp acts: Xi (the PD gain) restarts from it, the learned u_f carries over
    ddilc = core.session.controller.core
    kd = core.values["ddilc.kd"]
    assert ddilc.xi_init[0, 0] == -(90.0 + kd / DT)
    np.testing.assert_allclose(ddilc.xi, ddilc.xi_init, rtol=1e-9)
    assert ddilc.iteration == 1 and ddilc.u_f is not None
    _drive(core, plant, m, lambda c: c.session.k == 2)
    core.close()
    assert len(core.logs) == 1 and not errors  # the same controller: the same log
    (note,) = read_log(core.logs[0]).metadata["ltdm_parameters_changed"]
    assert note["before_iteration"] == "1" and json.loads(note["changed"]) == {"ddilc.kp": 90.0}
    assert json.loads(note["control_params"])["ddilc.kp"] == 90.0


def test_a_wall_clock_run_is_logged_with_the_topics_exact_stamps(model, traj, tmp_path):
    """Stamps near 1.8e9 s (the driver's, the realtime sim's): a float second resolves only ~240
    ns there, and the log used to carry the stamp rounded through it, so a join with a bag of the
    driver's topics by exact stamp failed. Read back by mcap's own reader."""
    from ltdm_control.logread import read_log
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    base = 1_800_000_000_123_456_789  # odd ns: not representable as float seconds
    values = {**EXPERIMENT, "experiment.iterations": 1, "record.enabled": True, "record.dir": str(tmp_path)}
    core = ControllerCore(values, model=model, trajectory=traj)
    plant = ArmPlant(PlantConfig())
    m = plant.reset(np.asarray(arm.JOINT_MID))
    core.command("start")
    sent = []
    for _ in range(5000):
        if core.session.phase == "done":
            break
        ns = base + int(round(m.t * 1e9))
        sent.append(ns)
        m = plant.step(_add(core, m, ns).command)
    core.close()
    (path,) = core.logs
    assert any(round((ns * 1e-9) * 1e9) != ns for ns in sent)  # the float path would lose them
    logged, stamps, states = [], [], {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, message, msg in reader.iter_decoded_messages():
            if channel.topic == topics.JOINT_STATES.name:
                logged.append(message.log_time)
                stamps.append(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)
            elif channel.topic == topics.EXPERIMENT_STATE.name:
                states[msg.data] = message.log_time
        (trial,) = [r.metadata for r in reader.iter_metadata() if r.name == "ltdm_iteration"]
    assert logged == stamps and set(logged) <= set(sent)
    assert len(logged) == len(traj.t)  # every sample of the trial, each at the stamp it was measured at
    assert states["running 0"] == logged[0] == int(trial["start_ns"])
    assert states["done 0"] == int(trial["end_ns"]) == logged[-1]  # ended at its last sample
    (trial,) = read_log(path).trials
    assert trial.complete and len(trial) == len(traj.t)
    assert trial.stamp_ns.tolist() == logged  # our reader gives them exactly too


# ------------------------------------------------------------------ the lower level's state (DRIVER_STATE)


def test_a_driver_that_leaves_enabled_pauses_the_trial_unlearned_until_enabled_again(model, traj):
    """A fault mid-trial (the driver then holds the pretension, the arm is not driven) pauses
    the trial with the reason; it is not learned from; start/resume are refused until the arm
    is enabled again; then the trial is repeated and learned from as iteration 0."""
    core, plant, m, errors, states = _running_core(model, traj)
    core.hardware_state("enabled")
    before = core.session.controller.state_dict() if core.session.controller.iteration else None
    core.hardware_state("fault")
    assert core.session.phase == "paused" and states[-1] == "paused 0"
    assert len(errors) == 1 and "driver state 'fault'" in errors[0] and "not learned from" in errors[0], (
        errors
    )
    for verb in ("resume", "start"):
        with pytest.raises(ControlError, match=r"not enabled \(driver state 'fault'\)"):
            core.command(verb)
    for _ in range(100):  # held meanwhile, with finite commands; still paused
        out = core.step(_meas(m))
        assert np.isfinite(out.command).all()
        m = plant.step(out.command)
    assert core.session.phase == "paused" and core.session.controller.iteration == 0 and before is None
    core.hardware_state("connected")  # the fault reset, not enabled yet
    with pytest.raises(ControlError, match="'connected'"):
        core.command("resume")
    core.hardware_state("enabled")
    assert core.command("resume") == "resumed: iteration 0"
    m = _drive(core, plant, m, lambda c: len(c.session.summaries) == 1)
    assert core.session.summaries[0]["k"] == 0 and core.session.controller.iteration == 1
    assert len(errors) == 1, errors


@pytest.mark.parametrize("state", ["estop", "disconnected"])
def test_a_driver_state_change_while_returning_pauses_too_and_repeats_are_said_once(model, traj, state):
    errors = []
    core = ControllerCore(EXPERIMENT, model=model, trajectory=traj, log_error=errors.append)
    plant = ArmPlant(PlantConfig())
    m = plant.reset(np.asarray(arm.JOINT_MID))
    core.command("start")
    m = plant.step(core.step(_meas(m)).command)
    assert core.session.phase == "returning"
    core.hardware_state(state)
    core.hardware_state(state)  # the latched state again: nothing new
    assert core.session.phase == "paused" and len(errors) == 1 and repr(state) in errors[0]


def test_autostart_waits_until_the_arm_is_enabled(model, traj):
    errors = []
    core = ControllerCore(
        {**EXPERIMENT, "autostart": True}, model=model, trajectory=traj, log_error=errors.append
    )
    plant = ArmPlant(PlantConfig())
    m = plant.reset(np.asarray(arm.JOINT_MID))
    core.hardware_state("connected")  # as `ltdm up arm --enable` starts: connected, then enabled
    for _ in range(50):
        m = plant.step(core.step(_meas(m)).command)
    assert core.session.phase == "idle" and not errors
    core.hardware_state("enabled")
    m = plant.step(core.step(_meas(m)).command)
    assert core.session.phase == "returning" and not errors


def test_an_estopped_sim_pauses_the_trial_over_ros_and_resume_waits_for_enable(ros_context, model, traj):
    """Over DDS: the lock-step sim's e-stop reaches the controller as DRIVER_STATE; the trial
    is paused; after reset_estop (connected) resume is refused; after enable it runs again."""
    from std_srvs.srv import SetBool, Trigger

    params = dict(EXPERIMENT, **{"autostart": True, "experiment.iterations": 2})
    ctl, sim, op, ex = _nodes(ros_context, model, traj, **params)
    try:
        assert spin_until(ex, lambda: op.state() == "running 0", timeout=120.0), f"state {op.state()}"
        assert spin_until(ex, lambda: ctl.core.hardware == "enabled", timeout=30.0)
        estop = op.node.create_client(Trigger, topics.SRV_ESTOP[0])
        reset = op.node.create_client(Trigger, topics.SRV_RESET_ESTOP[0])
        enable = op.node.create_client(SetBool, topics.SRV_ENABLE[0])
        for client, request in ((estop, Trigger.Request()), (reset, Trigger.Request())):
            assert client.wait_for_service(timeout_sec=30.0)
            fut = client.call_async(request)
            assert spin_until(ex, fut.done, timeout=30.0) and fut.result().success
            if client is estop:
                assert spin_until(ex, lambda: op.state() == "paused 0", timeout=30.0), f"state {op.state()}"
        assert spin_until(ex, lambda: ctl.core.hardware == "connected", timeout=30.0)
        answer = op.call(ex, "resume")
        assert not answer.success and "not enabled (driver state 'connected')" in answer.message
        assert op.state() == "paused 0"
        assert enable.wait_for_service(timeout_sec=30.0)
        fut = enable.call_async(SetBool.Request(data=True))
        assert spin_until(ex, fut.done, timeout=30.0) and fut.result().success
        assert spin_until(ex, lambda: ctl.core.hardware == "enabled", timeout=30.0)
        assert op.call(ex, "resume").success
        assert spin_until(ex, lambda: op.state() == "running 0", timeout=120.0), f"state {op.state()}"
    finally:
        ex.shutdown()
        for n in (ctl, sim, op.node):
            n.destroy_node()


def test_with_a_driver_state_expected_nothing_starts_before_it_says_enabled(model, traj):
    """The node's case: a driver in the same process calls before DDS delivers its latched
    state. Autostart started on the unknown state, the latched 'connected' then paused the
    trial, and 'enabled' a few ms later resumed nothing (found on the emulator)."""
    core = ControllerCore({**EXPERIMENT, "autostart": True}, model=model, trajectory=traj)
    core.hardware_expected = True
    plant = ArmPlant(PlantConfig())
    m = plant.reset(np.asarray(arm.JOINT_MID))
    for _ in range(20):
        m = plant.step(core.step(_meas(m)).command)
    assert core.session.phase == "idle"
    with pytest.raises(ControlError, match="no driver state yet"):
        core.command("start")
    core.hardware_state("connected")
    m = plant.step(core.step(_meas(m)).command)
    assert core.session.phase == "idle"
    core.hardware_state("enabled")
    m = plant.step(core.step(_meas(m)).command)
    assert core.session.phase == "returning"


def test_a_fault_during_a_learning_update_says_the_trial_was_learned_and_the_return_is_paused(model, traj):
    """The update of a complete trial k runs in the periods after it (phase still "running"):
    a fault then finishes it, and what is paused is the return to k+1; the log said "iteration
    k paused, not learned from". A resume that would only end the experiment needs no arm."""
    core, plant, m, errors, states = _running_core(model, traj)
    core.hardware_state("enabled")
    m = _drive(core, plant, m, lambda c: c.session._learning is not None)
    assert core.session.phase == "running" and core.session.k == 0
    core.hardware_state("fault")
    assert core.session.phase == "paused" and core.session.k == 1 and states[-1] == "paused 1"
    assert len(core.session.summaries) == 1 and core.session.controller.iteration == 1
    assert len(errors) == 1 and "iteration 0 was complete and is learned from" in errors[0], errors
    assert "the return to iteration 1 is paused" in errors[0]
    with pytest.raises(ControlError, match="not enabled"):
        core.command("resume")
    core.command("iterations 1")  # lowered to what is done: resume only marks it done
    assert core.command("resume").startswith("done") and core.session.phase == "done"


def test_a_hand_position_that_never_comes_is_said_with_the_fix(model, traj):
    """ee_source 'topic' against the driver (which publishes no hand position): measurements
    keep coming, none complete, none answered; the controller says why and what to set,
    at once and then every 10 s, not at every poll."""
    errors = []
    values = {**EXPERIMENT, "state_input": "topics"}
    core = ControllerCore(values, model=model, trajectory=traj, log_error=errors.append)
    assert core.values["ee_source"] == "topic"
    m = ArmPlant(PlantConfig()).reset(np.asarray(arm.JOINT_MID))
    for k in range(40):  # fewer than the start of a lock-step loop may lose: nothing said
        ns = int(round((m.t + k * DT) * 1e9))
        core.add("joints", ns, (m.q, m.qd))
        assert core.add("muscles", ns, (m.muscle_length, m.muscle_velocity, m.tension)) is None
    assert core.poll(now=100.0) is None and not errors
    for k in range(40, 100):
        ns = int(round((m.t + k * DT) * 1e9))
        core.add("joints", ns, (m.q, m.qd))
        core.add("muscles", ns, (m.muscle_length, m.muscle_velocity, m.tension))
    assert core.poll(now=101.0) is None and core.steps == 0
    (text,) = errors
    assert topics.EE_MEASURED.name in text and "set ee_source to 'model'" in text and "none answered" in text
    assert core.poll(now=105.0) is None and len(errors) == 1  # not again within 10 s
    core.poll(now=112.0)
    assert len(errors) == 2
    hand = ControllerCore(
        {**values, "ee_source": "model"}, model=model, trajectory=traj, log_error=errors.append
    )
    ns = int(round(m.t * 1e9))
    hand.add("joints", ns, (m.q, m.qd))
    assert hand.add("muscles", ns, (m.muscle_length, m.muscle_velocity, m.tension)) is not None


def test_a_measurement_without_the_hand_is_refused_with_the_fix_under_ee_source_topic(model, traj):
    """The driver's MEASUREMENT has no hand entries: with ee_source 'topic' (the sim's
    setting) the controller cannot score it, and says what to set; it changes nothing (the
    next measurement is answered as if the refused one never came). With ee_source 'model'
    the same message is answered, its hand the forward kinematics of its joints."""
    m = ArmPlant(PlantConfig()).reset(np.asarray(arm.JOINT_MID))
    ns = int(round(m.t * 1e9))
    state = (m.q, m.qd, m.muscle_length, m.muscle_velocity, m.tension, None)
    core = ControllerCore(EXPERIMENT, model=model, trajectory=traj)
    assert core.assembler.parts == ("state",) and core.values["ee_source"] == "topic"
    with pytest.raises(
        ControlError, match=r"no hand entries \(hand_x, hand_y, hand_z.*set ee_source to 'model'"
    ):
        core.add("state", ns, state)
    assert core.assembler.done_ns == -1 and core.steps == 0
    assert core.add("state", ns, (*state[:5], m.ee_pos)) is not None and core.steps == 1
    fk = ControllerCore({**EXPERIMENT, "ee_source": "model"}, model=model, trajectory=traj)
    assert fk.add("state", ns, state) is not None
    np.testing.assert_allclose(fk._last_m.ee_pos, model.ee_pos_at(m.q), rtol=0, atol=0)
    with pytest.raises(ControlError, match="alone"):
        MeasurementAssembler(("state", "ee"))
