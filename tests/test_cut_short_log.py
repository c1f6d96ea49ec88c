"""Why a trial was cut short, and the driver's state, in the MCAP log.

The controller core passes the reason of every cut (a driver fault, the operator's pause or
stop, a lost or refused measurement, shutdown) with the abandon, the Recorder writes it into
the trial's ``ltdm_iteration`` record and the driver-state changes on ``/ltdm/driver/state``;
``logread``, ``ltdm analyze`` and independent readers (mcap + mcap_ros2, rosbags) read them
back. Older logs, without the reason, still read.
"""

import numpy as np
import pytest
import yaml
from conftest import spin_until
from ltdm_msgs_py.msgtypes import plain_types

from ltdm_msgs_py import arm, convert, topics

pytest.importorskip("mujoco")
from ltdm_control.analysis import analyze, format_stamp  # noqa: E402
from ltdm_control.controller_node import ControllerCore, Measurement  # noqa: E402
from ltdm_control.logread import LogStream, read_log  # noqa: E402
from ltdm_control.recording import Recorder  # noqa: E402
from ltdm_control.session import MAX_CATCH_UP  # noqa: E402
from ltdm_sim.plant import ArmPlant, PlantConfig  # noqa: E402
from test_controller_node import EXPERIMENT, _nodes  # noqa: E402

from ltdm_control import ControlError  # noqa: E402

#: Stamps on a wall clock near 1.8e9 s (the driver's), odd ns: kept exactly.
WALL_NS = 1_800_000_000_123_456_789


class _Arm:
    """The sim plant fed to a core measurement by measurement, stamped ``base_ns`` + sim time."""

    def __init__(self, core, base_ns=0):
        self.core, self.base_ns = core, base_ns
        self.plant = ArmPlant(PlantConfig())
        self.m = self.plant.reset(np.asarray(arm.JOINT_MID))
        self.last_ns = None  # the stamp of the last measurement the core took

    @property
    def next_ns(self):
        return self.base_ns + int(round(self.m.t * 1e9))

    def measurement(self, **replace):
        m, ns = self.m, self.next_ns
        values = dict(
            t=ns * 1e-9, q=m.q, qd=m.qd, muscle_length=m.muscle_length, muscle_velocity=m.muscle_velocity,
            tension=m.tension, ee_pos=m.ee_pos, stamp_ns=ns,
        )  # fmt: skip
        values.update(replace)
        return Measurement(**values)

    def step(self, **replace):
        meas = self.measurement(**replace)
        out = self.core.step(meas)
        self.last_ns = meas.stamp_ns
        self.m = self.plant.step(out.command)
        return out

    def drive(self, until, limit=20000):
        for _ in range(limit):
            if until(self.core):
                return
            self.step()
        raise AssertionError(f"never reached: phase {self.core.session.phase}, k {self.core.session.k}")


def _recording_core(model, traj, tmp_path, **values):
    errors = []
    values = {**EXPERIMENT, "record.enabled": True, "record.dir": str(tmp_path), **values}
    core = ControllerCore(values, model=model, trajectory=traj, log_error=errors.append)
    return core, errors


def _running(k, sample):
    return lambda c: c.session.phase == "running" and c.session.k == k and c.session.sample >= sample


def _mcap_read(path):
    """(driver states [(log time, text)], experiment states [text], ltdm_iteration records,
    the DRIVER_STATE channel's (schema name, metadata)) by mcap's own reader and ROS 2 decoder."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        chans = [c for c in summary.channels.values() if c.topic == topics.DRIVER_STATE.name]
        channel = (summary.schemas[chans[0].schema_id].name, chans[0].metadata) if chans else None
        driver, experiment = [], []
        wanted = [topics.DRIVER_STATE.name, topics.EXPERIMENT_STATE.name]
        for _, ch, message, msg in reader.iter_decoded_messages(topics=wanted):
            if ch.topic == topics.DRIVER_STATE.name:
                driver.append((message.log_time, msg.data))
            else:
                experiment.append(msg.data)
        trials = [r.metadata for r in reader.iter_metadata() if r.name == "ltdm_iteration"]
    return driver, experiment, trials, channel


def test_a_driver_fault_mid_trial_is_logged_with_its_reason_and_the_driver_states(model, traj, tmp_path):
    """Trial 0 complete, a fault 0.3 s into trial 1: the log read back (ours, mcap's, rosbags')
    has trial 1 cut short for "driver state 'fault'" and the states "enabled" (when the log
    opened: before any measurement, so at the first one's stamp) and "fault" (at the stamp of
    the last measurement taken, which is where the abandoned trial ends) on /ltdm/driver/state."""
    from rosbags.highlevel import AnyReader

    core, errors = _recording_core(model, traj, tmp_path)
    core.hardware_expected = True
    core.hardware_state("enabled")
    core.command("start")  # the log opens before any measurement
    a = _Arm(core, base_ns=WALL_NS)
    first = a.next_ns
    a.drive(_running(1, 300))
    cut_at = a.last_ns
    core.hardware_state("fault")
    assert core.session.phase == "paused" and len(errors) == 1
    core.hardware_state("fault")  # the latched state again: no change, nothing more in the log
    for _ in range(20):  # held meanwhile
        a.step()
    core.close()
    (path,) = core.logs
    expected_states = [(first, "enabled"), (cut_at, "fault")]

    log = read_log(path)
    assert log.iterations == [(0, True), (1, False)]
    done, cut = log.trials
    assert done.reason == "" and done.end_ns == int(done.stamp_ns[-1])
    assert cut.k == 1 and not cut.complete and cut.reason == "driver state 'fault'"
    assert cut.end_ns == cut_at == int(cut.stamp_ns[-1]) and len(cut) == 301
    assert cut.start_ns == int(cut.stamp_ns[0])
    assert log.driver_states == expected_states
    stream = LogStream(path)
    assert [tr.reason for tr in stream] == ["", "driver state 'fault'"]
    assert stream.driver_states == expected_states

    driver, experiment, trials, (schema, meta) = _mcap_read(path)
    assert driver == expected_states
    assert experiment == ["running 0", "done 0", "running 1", "abandoned 1"]  # the text readers parse
    assert "reason" not in trials[0] and trials[1]["reason"] == "driver state 'fault'"
    assert trials[1]["complete"] == "False" and int(trials[1]["end_ns"]) == cut_at
    assert schema == "std_msgs/msg/String" and meta["topic_type_hash"].startswith("RIHS01_")
    qos = yaml.safe_load(meta["offered_qos_profiles"])[0]
    assert (qos["reliability"], qos["durability"], qos["depth"]) == ("reliable", "transient_local", 1)

    with AnyReader([path], default_typestore=plain_types().store) as reader:
        (conn,) = [c for c in reader.connections if c.topic == topics.DRIVER_STATE.name]
        assert conn.msgtype == "std_msgs/msg/String"
        assert conn.ext.offered_qos_profiles[0].durability.name == "TRANSIENT_LOCAL"
        got = [(t, reader.deserialize(raw, c.msgtype).data) for c, t, raw in reader.messages([conn])]
    assert got == expected_states

    table = analyze([path]).table()
    assert "cut short: 1 trial (not scored)" in table
    assert f"k=1 at {format_stamp(cut_at)} after 0.300 s (301 samples): driver state 'fault'" in table
    assert format_stamp(cut_at).startswith("2027-01-15 08:00:") and format_stamp(cut_at).endswith(" UTC")
    assert f"driver state: enabled at {format_stamp(first)}, fault at {format_stamp(cut_at)}" in table


def test_an_operator_pause_and_stop_give_their_own_reasons(model, traj, tmp_path):
    """No driver state known (a core without one): no /ltdm/driver/state channel at all."""
    core, errors = _recording_core(model, traj, tmp_path)
    core.command("start")
    a = _Arm(core)
    a.drive(_running(0, 100))
    core.command("pause")
    core.command("resume")
    a.drive(_running(0, 200))
    core.command("stop")
    assert core.session.phase == "stopped" and core.recorder is None and not errors
    (path,) = core.logs
    log = read_log(path, require=())
    assert [(tr.k, tr.complete, tr.reason) for tr in log.trials] == [
        (0, False, "operator command 'pause'"),
        (0, False, "operator command 'stop'"),
    ]
    assert log.driver_states == []
    driver, experiment, trials, channel = _mcap_read(path)
    assert channel is None and driver == []
    assert experiment == ["running 0", "abandoned 0", "running 0", "abandoned 0"]
    assert [t["reason"] for t in trials] == ["operator command 'pause'", "operator command 'stop'"]


def test_a_lost_trial_a_refused_measurement_and_shutdown_give_their_reasons(model, traj, tmp_path):
    core, errors = _recording_core(model, traj, tmp_path)
    core.command("start")
    a = _Arm(core)
    a.drive(_running(0, 100))
    f = a.step().command
    for _ in range(MAX_CATCH_UP + 2):  # the measurements stop (the plant holds the last command)
        a.m = a.plant.step(f)
    a.step()  # the session's own cut: the trial is lost, and repeated
    a.drive(_running(0, 100))
    a.step(q=np.full(arm.N_JOINTS, np.nan))  # refused: the experiment stops
    assert core.session.phase == "stopped"
    core.command("start")  # a new session and a new log
    a.drive(_running(0, 50))
    core.close()  # the node's destroy_node: shutdown
    first, second = (read_log(p, require=()) for p in core.logs)
    lost, refused = first.trials
    assert lost.reason == f"no measurement for {MAX_CATCH_UP + 2} samples ({MAX_CATCH_UP + 2} ms)"
    assert refused.reason.startswith("measurement at t = ") and refused.reason.endswith(": q not finite")
    assert [(tr.k, tr.complete, tr.reason) for tr in second.trials] == [(0, False, "shutdown")]
    assert any("q not finite" in e for e in errors)


def test_an_older_log_without_reasons_still_reads(tmp_path):
    """A log written before the reason was recorded (its abandon had no "reason" key): the
    trial reads as before, with reason "", and `ltdm analyze` says no reason was recorded."""
    path = tmp_path / "old.mcap"
    n = 50
    with Recorder(path, metadata={"controller": "ddilc"}) as rec:
        for k, complete in ((0, True), (1, False)):
            t0 = 10.0 * k
            ts = t0 + np.arange(n) * arm.CONTROL_PERIOD
            rec.begin_iteration(k, t0)
            for t in ts:
                z7, z15 = np.zeros(7), np.full(15, 0.3)
                ee = np.array([0.1, 0.0, 0.5])
                rec.write_step(
                    t, q=z7, dq=z7, length=z15, velocity=z15, tension=z15, length_desired=z15,
                    command=z15, activation=z15 * 0, ee=ee, ee_desired=ee + [0.001, 0, 0],
                )  # fmt: skip
            if complete:
                rec.end_iteration(k, ts[-1])
            else:  # what end_iteration(complete=False) wrote before the reason was recorded
                end = int(round(ts[-1] * 1e9))
                rec.write_message(topics.EXPERIMENT_STATE, ts[-1], convert.string_msg(f"abandoned {k}"))
                rec.write_metadata(
                    "ltdm_iteration",
                    {"k": k, "start_ns": int(round(t0 * 1e9)), "end_ns": end, "complete": "False"},
                )
        with pytest.raises(ControlError, match="is complete, yet a reason"):
            rec.end_iteration(2, 30.0, reason="operator command 'stop'")
    log = read_log(path)
    assert [(tr.k, tr.complete, tr.reason) for tr in log.trials] == [(0, True, ""), (1, False, "")]
    assert log.driver_states == []
    table = analyze([path]).table()
    assert "k=1 at t = 10.049 s after 0.049 s (50 samples): no reason recorded" in table
    assert "driver state:" not in table


def test_a_bag_of_the_driver_state_topic_gives_its_changes_on_the_stamp_axis(tmp_path):
    """`ros2 bag record` of /ltdm/driver/state too: the states come back, their log times (the
    recorder's wall clock) put on the samples' stamp axis (sim time) as the experiment states."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    types = plain_types()
    wall0 = 1_765_000_000 * 10**9

    def log_time(stamp):
        return wall0 + stamp // 4 + 300_000  # the sim runs 4x faster than the wall clock

    path = tmp_path / "bag"
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = {
            tp.name: w.add_connection(tp.name, tp.type, typestore=types.store)
            for tp in (topics.EE_MEASURED, topics.EE_DESIRED, topics.EXPERIMENT_STATE, topics.DRIVER_STATE)
        }

        def put(topic, stamp, msg, late_ns=0):
            w.write(c[topic.name], log_time(stamp) + late_ns, types.serialize(msg))

        put(topics.DRIVER_STATE, 0, convert.string_msg("enabled"))
        for i in range(1, 401):
            t = i * 1_000_000
            put(topics.EE_MEASURED, t, convert.point_stamped_msg(t, np.zeros(3), ns=True))
            put(topics.EE_DESIRED, t, convert.point_stamped_msg(t, np.zeros(3), ns=True))
            if i == 100:
                put(topics.EXPERIMENT_STATE, t, convert.string_msg("running 0"), 20_000)
            if i == 300:  # the e-stop reaches the controller while it answers sample 300
                put(topics.DRIVER_STATE, t, convert.string_msg("estop"), 10_000)
                put(topics.EXPERIMENT_STATE, t, convert.string_msg("paused 0"), 20_000)
    stream = LogStream(path)
    (trial,) = list(stream)
    assert (trial.k, trial.complete, trial.reason) == (0, False, "")  # a bag says no reason
    assert stream.driver_states == [(1_000_000, "enabled"), (300_000_000, "estop")]
    assert trial.end_ns == 300_000_000


def test_an_estopped_sim_over_ros_is_logged_with_its_reason_and_the_driver_states(
    ros_context, model, traj, tmp_path
):
    """The node as it runs: DRIVER_STATE over DDS from the lock-step sim, the e-stop pauses trial
    0, the node's shutdown closes the log; the log says why and holds the states it went through."""
    from std_srvs.srv import Trigger

    params = dict(EXPERIMENT, **{"autostart": True, "record.enabled": True, "record.dir": str(tmp_path)})
    ctl, sim, op, ex = _nodes(ros_context, model, traj, **params)
    try:
        assert spin_until(ex, lambda: op.state() == "running 0", timeout=120.0), f"state {op.state()}"
        estop = op.node.create_client(Trigger, topics.SRV_ESTOP[0])
        assert estop.wait_for_service(timeout_sec=30.0)
        fut = estop.call_async(Trigger.Request())
        assert spin_until(ex, fut.done, timeout=30.0) and fut.result().success
        assert spin_until(ex, lambda: op.state() == "paused 0", timeout=30.0), f"state {op.state()}"
    finally:
        ex.shutdown()
        for n in (ctl, sim, op.node):
            n.destroy_node()
    (path,) = ctl.core.logs
    log = read_log(path)
    (trial,) = log.trials
    assert (trial.k, trial.complete, trial.reason) == (0, False, "driver state 'estop'")
    assert [text for _, text in log.driver_states] == ["enabled", "estop"]
    stamps = [t for t, _ in log.driver_states]
    assert stamps[0] <= trial.start_ns and stamps[1] == trial.end_ns  # on the log's (sim) time axis
    driver, experiment, _, _ = _mcap_read(path)
    assert driver == log.driver_states and experiment == ["running 0", "abandoned 0"]


def test_a_second_experiment_in_the_domain_pauses_the_trial_and_holds_the_start(
    ros_context, model, traj, tmp_path
):
    """A second `ltdm up sim` in the same ROS domain fed this controller its measurements and
    this sim its commands: trial 0 came out at 27 mm instead of 18, was scored complete and
    learned from, and nothing said why. A second publisher on /ltdm/measurement (or on the
    tension command) now pauses the trial, not learned from, with the reason in the log;
    start and resume are refused while it lasts, and resume works once it is gone."""
    from ltdm_msgs_py.msgtypes import ros_types
    from ltdm_msgs_py.ros import qos_profile

    params = dict(EXPERIMENT, **{"autostart": True, "record.enabled": True, "record.dir": str(tmp_path)})
    ctl, sim, op, ex = _nodes(ros_context, model, traj, **params)
    import rclpy

    other = rclpy.create_node("test_other_sim", context=ros_context)
    ex.add_node(other)
    said, log_error = [], ctl.core.log_error
    ctl.core.log_error = lambda text: said.append(text) or log_error(text)
    try:
        assert spin_until(ex, lambda: op.state() == "running 0", timeout=120.0), f"state {op.state()}"
        T = ros_types()
        rogue = other.create_publisher(
            T.get(topics.MEASUREMENT.type), topics.MEASUREMENT.name, qos_profile(topics.MEASUREMENT.qos)
        )
        assert spin_until(ex, lambda: op.state() == "paused 0", timeout=60.0), f"state {op.state()}"
        assert ctl.core.conflict == f"2 publishers on {topics.MEASUREMENT.name}"
        (paused,) = [t for t in said if "2 publishers on" in t]
        assert "publishing nodes ltdm_sim, test_other_sim" in paused and "iteration 0 paused" in paused
        refused = op.call(ex, "resume")
        assert not refused.success and "2 publishers on" in refused.message, refused.message
        other.destroy_publisher(rogue)
        assert spin_until(ex, lambda: ctl.core.conflict == "", timeout=60.0)
        resumed = op.call(ex, "resume")
        assert resumed.success, resumed.message
        assert spin_until(ex, lambda: op.state() == "running 0", timeout=120.0), f"state {op.state()}"
    finally:
        ex.shutdown()
        for n in (ctl, sim, op.node, other):
            n.destroy_node()
    (path,) = ctl.core.logs
    trials = read_log(path).trials
    assert (trials[0].k, trials[0].complete, trials[0].reason) == (
        0,
        False,
        f"2 publishers on {topics.MEASUREMENT.name}",
    )
    report = analyze([path]).table()
    assert f"2 publishers on {topics.MEASUREMENT.name}" in report
