"""A bag of the live nodes' topics ends each trial where the controller's own log does.

The controller node spreads DDILC's learning update over the control periods after a trial
while it holds the arm (``spread_learning``), and only then sends the trial's /ltdm/iteration
summary and its next state ("returning k+1", "done k+1"). A bag of its topics (``ros2 bag
record``: topics only, no ltdm metadata) put the trial's end at that state: the hold's ~15
samples were scored with the trial. The reader ends a trial that has its summary at the
summary's ``samples``-th measurement.

The bags here are written from a real :class:`ControllerCore` on the sim plant, message by
message as the lock-step sim and the node publish them (the same CDR bytes, in the same order),
with the receive times a recorder logs; the node's own MCAP log of the same run is the reference.
"""

import numpy as np
import pytest
from ltdm_msgs_py.msgtypes import plain_types

from ltdm_msgs_py import arm, convert, topics

pytest.importorskip("mujoco")
from ltdm_control.analysis import analyze  # noqa: E402
from ltdm_control.controller_node import ControllerCore, Measurement  # noqa: E402
from ltdm_control.logread import LogStream, read_log  # noqa: E402
from ltdm_sim.plant import ArmPlant, PlantConfig  # noqa: E402

#: 3 trials of the 1 s test path, 0.5 s return, 0.3 s longest settle (test_controller_node's).
EXPERIMENT = {
    "experiment.iterations": 3,
    "experiment.return_duration": 0.5,
    "experiment.settle_time": 0.3,
}
BASE_NS = 1_000_000_000  # the sim's stamps: 1 s + sim time
SIM_LATENCY_NS = 300_000  # the sim's messages reach the recorder 0.3 ms after their stamp
CTL_LATENCY_NS = 400_000  # the controller's answer, 0.4 ms (+ 10 us per message) after it
WALL0 = 1_765_000_000 * 10**9
#: The fields a bag has as the node's log: length_desired is not on the node's topics.
FIELDS = ("ee", "ee_desired", "q", "dq", "length", "velocity", "tension", "command", "activation")


class _LiveRun:
    """A ControllerCore on the sim plant, recording its own log, and what the lock-step sim and
    the controller node publish in this run: ``pubs`` [(receive time ns on the sim clock, topic,
    CDR bytes, answer no. or None)] in the order a recorder gets them."""

    def __init__(self, model, traj, log_dir):
        self.types = plain_types()
        self.pubs = []
        self.now, self.j, self.answers = BASE_NS - 1_000_000, 0, 0
        self.hold_steps = []  # control periods of each learning update (the arm held meanwhile)
        self.core = ControllerCore(
            {**EXPERIMENT, "record.enabled": True, "record.dir": str(log_dir)},
            model=model,
            trajectory=traj,
            on_state=self._state,
            on_iteration=self._iteration,
        )
        self.plant = ArmPlant(PlantConfig())
        self.m = self.plant.reset(np.asarray(arm.JOINT_MID))
        self.w = {
            "joints": convert.CdrWriter.joint_state(arm.JOINT_NAMES, 2),
            "muscles": convert.CdrWriter.joint_state(arm.MUSCLE_NAMES, 3),
            "point": convert.CdrWriter.point_stamped(),
            "cmd": convert.CdrWriter.impedance_command(),
            "act": convert.CdrWriter.tension_command(),
            "measurement": convert.MeasurementWriter(hand=True),
        }

    def _ctl(self, topic, data, answer=None):
        """A message of the controller node, sent while it answers the measurement ``now``."""
        self.pubs.append((self.now + CTL_LATENCY_NS + 10_000 * self.j, topic.name, data, answer))
        self.j += 1

    def _state(self, text):
        self._ctl(topics.EXPERIMENT_STATE, self.types.serialize(convert.string_msg(text, self.types)))

    def _iteration(self, row):
        msg = convert.float_array_msg(row, "iteration", len(row), finite=False, types=self.types)
        self._ctl(topics.ITERATION, self.types.serialize(msg))

    def step(self):
        """One lock-step period: the sim's measurement out, the controller's answer."""
        m, w = self.m, self.w
        ns = BASE_NS + int(round(m.t * 1e9))
        self.now, self.j = ns, 0
        # the sim's one state message first (a bag of the separate topics leaves it out: _bag)
        meas = w["measurement"].fill(ns, m.q, m.qd, m.muscle_length, m.muscle_velocity, m.tension, m.ee_pos)
        self.pubs.append((ns + SIM_LATENCY_NS - 500, topics.MEASUREMENT.name, meas, None))
        for i, (topic, data) in enumerate(
            (
                (topics.JOINT_STATES, w["joints"].fill(ns, m.q, m.qd)),
                (topics.MUSCLE_STATES, w["muscles"].fill(ns, m.muscle_length, m.muscle_velocity, m.tension)),
                (topics.EE_MEASURED, w["point"].fill(ns, m.ee_pos)),
            )
        ):
            self.pubs.append((ns + SIM_LATENCY_NS + 1000 * i, topic.name, data, None))
        meas = Measurement(ns * 1e-9, m.q, m.qd, m.muscle_length, m.muscle_velocity, m.tension, m.ee_pos, ns)
        learning = self.core.session._learning is not None
        out = self.core.step(meas)  # the summary and the state (if any) go out in here
        if learning:
            self.hold_steps[-1] += 1
        elif self.core.session._learning is not None:
            self.hold_steps.append(0)
        self._ctl(topics.TENSION_COMMAND, self.w["cmd"].fill(out.command, *out.local))
        self.answers += 1  # as the node's _monitor: activation and desired point every n-th answer
        self._ctl(topics.ACTIVATION, self.w["act"].fill(out.activation), self.answers)
        if out.ee_desired is not None:
            self._ctl(topics.EE_DESIRED, self.w["point"].fill(ns, out.ee_desired), self.answers)
        self.m = self.plant.step(out.command)

    def drive(self, until, limit=30000):
        for _ in range(limit):
            if until(self.core.session):
                return
            self.step()
        raise AssertionError(f"never reached: {self.core.session.phase} {self.core.session.k}")

    def steps(self, n):
        for _ in range(n):
            self.step()


#: The sim's state topics: the separate ones and the one measurement.
_SEPARATE = (topics.JOINT_STATES.name, topics.MUSCLE_STATES.name, topics.EE_MEASURED.name)
#: What a bag has of them (``_bag``'s ``states``): topic -> kept; "driver": the measurement
#: without the hand (the driver's layout) and the hand on its own topic.
_STATES = {
    "topics": set(_SEPARATE),
    "measurement": {topics.MEASUREMENT.name},
    "both": {*_SEPARATE, topics.MEASUREMENT.name},
    "driver": {topics.MEASUREMENT.name, topics.EE_MEASURED.name},
}


def _bag(run, path, *, rate=0.25, wall0=WALL0, storage="mcap", monitor_every=1, drop=None, states="topics"):
    """A rosbags bag of ``run.pubs``: log time = ``wall0`` + receive time x ``rate`` (0.25: a
    wall clock, the sim 4x faster than real time; 1.0 and wall0 0: ``--use-sim-time``).

    ``drop(topic, stamp ns of the answered measurement)``: True to lose that message.
    ``states``: which of the sim's state topics it recorded (a key of :data:`_STATES`, or the
    topic names).
    """
    from rosbags.rosbag2 import StoragePlugin, Writer

    store = run.types.store
    plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[storage]
    kept = _STATES[states] if isinstance(states, str) else set(states)
    handless = convert.MeasurementWriter(hand=False)
    decode = convert.RawDecoder.measurement()
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conns = {}
        for recv, topic, data, answer in run.pubs:
            if answer is not None and answer % monitor_every:
                continue
            if topic in (*_SEPARATE, topics.MEASUREMENT.name) and topic not in kept:
                continue
            if topic == topics.MEASUREMENT.name and states == "driver":
                data = handless.fill(*decode.decode(data)[:-1])
            stamp = recv - (recv - BASE_NS) % 1_000_000  # the period it belongs to
            if drop is not None and drop(topic, stamp):
                continue
            if topic not in conns:
                known = (*topics.RECORDED, topics.EXPERIMENT_STATE, topics.MEASUREMENT)
                tp = next(t for t in known if t.name == topic)
                conns[topic] = w.add_connection(topic, tp.type, typestore=store)
            w.write(conns[topic], wall0 + int(recv * rate), data)
    return path


@pytest.fixture(scope="module")
def live(model, traj, tmp_path_factory):
    """The run: trial 0; trial 1 paused at its sample 300 and repeated; the repeat paused during
    its learning update (so its next state is "paused 2"), resumed; trial 2; done."""
    run = _LiveRun(model, traj, tmp_path_factory.mktemp("node"))
    core = run.core
    core.command("start")
    run.drive(lambda s: s.phase == "running" and s.k == 1 and s.sample >= 300)
    core.command("pause")
    run.steps(20)
    core.command("resume")
    run.drive(lambda s: s._learning is not None and s.k == 1)
    run.steps(3)
    core.command("pause")  # during the update: it is finished at once, the trial counted
    assert core.session.phase == "paused" and core.session.k == 2
    run.steps(20)
    core.command("resume")
    run.drive(lambda s: s.phase == "done")
    run.steps(30)
    core.close()
    (log,) = core.logs
    node = read_log(log)
    assert node.iterations == [(0, True), (1, False), (1, True), (2, True)]
    n = len(traj.t)
    assert [len(tr) for tr in node.trials] == [n, 301, n, n]
    assert len(run.hold_steps) == 3 and min(run.hold_steps[0], run.hold_steps[2]) >= 10, run.hold_steps
    return run, log, node


def _states(bag):
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as r:
        conns = [c for c in r.connections if c.topic == topics.EXPERIMENT_STATE.name]
        return [r.deserialize(raw, c.msgtype).data for c, _, raw in r.messages(connections=conns)]


def _metrics(path):
    return [(m.k, m.samples, m.mean_mm, m.rms_mm, m.max_mm) for m in analyze([path]).runs[0].metrics]


def _same_trials(got, node):
    """The trials of ``got`` (a Log) are the node log's: samples, stamps, values, start and end, summary."""
    assert [(tr.k, len(tr)) for tr in got.trials] == [(tr.k, len(tr)) for tr in node.trials]
    assert got.iterations == node.iterations
    for a, b in zip(node.trials, got.trials, strict=True):
        assert b.complete == a.complete
        np.testing.assert_array_equal(b.stamp_ns, a.stamp_ns)
        assert (b.start_ns, b.end_ns) == (a.start_ns, a.end_ns)
        assert b.summary == a.summary
        for f in FIELDS:
            np.testing.assert_array_equal(getattr(b, f), getattr(a, f), err_msg=f"k={a.k} {f}")


@pytest.mark.parametrize(
    ("rate", "wall0", "storage"),
    [(0.25, WALL0, "mcap"), (1.0, 0, "mcap"), (0.25, WALL0, "sqlite3")],
    ids=["wall-clock log times", "sim-time log times", "sqlite3"],
)
def test_a_bag_of_the_live_topics_has_the_trials_of_the_nodes_own_log(live, tmp_path, rate, wall0, storage):
    """Every trial of the bag is the node log's: the same samples (the learning update's hold
    after a complete trial is not in it), stamps, values, start and end, summary; `ltdm analyze`
    prints the same numbers. The repeat of trial 1, followed by "paused 2" (paused during its
    learning update), is complete as the node's log has it."""
    run, log, node = live
    bag = _bag(run, tmp_path / "bag", rate=rate, wall0=wall0, storage=storage)
    states = _states(bag)
    assert states[:2] == ["idle", "returning 0"] and "paused 2" in states and states[-1] == "done 3"
    _same_trials(read_log(bag), node)
    assert _metrics(bag) == _metrics(log)
    # one trial at a time, as `ltdm analyze` reads: the same
    stream = LogStream(bag)
    assert [(tr.k, tr.complete, len(tr)) for tr in stream] == [(t.k, t.complete, len(t)) for t in node.trials]


@pytest.mark.parametrize("states", ["measurement", "both", "driver"])
@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_a_bag_of_the_one_measurement_topic_has_the_same_trials(live, tmp_path, states, storage):
    """A bag with /ltdm/measurement instead of the separate joint, muscle and hand topics (what
    the controller takes; the sim's layout with the hand), with both (the separate topics are
    read, nothing twice), or the driver's layout (no hand) with the hand on
    /ltdm/end_effector/measured: the node log's trials, and `ltdm analyze`'s numbers. Also
    read in small batches."""
    import ltdm_control.logread as logread

    run, log, node = live
    bag = _bag(run, tmp_path / "bag", storage=storage, states=states)
    got = read_log(bag)
    _same_trials(got, node)
    assert _metrics(bag) == _metrics(log)
    if storage == "mcap":  # the bag's MCAP file on its own: this package's MCAP reader
        _same_trials(read_log(next(bag.glob("*.mcap"))), node)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(logread, "BAG_BATCH", 337)
        streamed = [(tr.k, tr.complete, tr.end_ns, len(tr)) for tr in LogStream(bag)]
    assert streamed == [(tr.k, tr.complete, tr.end_ns, len(tr)) for tr in node.trials]


_MEAS = topics.MEASUREMENT.name


def _period(stamp):
    return (stamp - BASE_NS) // 1_000_000


#: Bags whose every period is in the measurement or the separate topics (or both), but not
#: all in either: (states, drop(topic, stamp)).
_PATCHED = {
    "the measurement started later": (
        "both",
        lambda t, s: t == _MEAS and _period(s) < 1500,
    ),
    "the separate topics started later": ("both", lambda t, s: t in _SEPARATE and _period(s) < 1500),
    "no separate states, the measurement's hand started later": (
        {_MEAS, topics.JOINT_STATES.name, topics.MUSCLE_STATES.name, topics.EE_MEASURED.name},
        lambda t, s: (t == _MEAS and _period(s) < 1500) or (t in _SEPARATE[:2] and _period(s) >= 1500),
    ),
    "each lost some, not the same": (
        "both",
        lambda t, s: (t == _MEAS and _period(s) % 10 == 3) or (t in _SEPARATE and _period(s) % 10 == 7),
    ),
    "no muscle states": ({_MEAS, topics.JOINT_STATES.name, topics.EE_MEASURED.name}, None),
}


@pytest.mark.parametrize("case", list(_PATCHED))
@pytest.mark.parametrize("batch", [50_000, 337])
def test_a_period_missing_from_one_state_source_is_read_from_the_other(
    live, tmp_path, monkeypatch, case, batch
):
    """A bag with /ltdm/measurement beside the separate state topics, where one of them started
    later (a recorder's discovery), lost messages (best effort) or was not recorded: every
    period comes from whichever has it, the separate topic's where both do; the node log's
    trials, whatever the batch boundaries."""
    import ltdm_control.logread as logread

    run, log, node = live
    states, drop = _PATCHED[case]
    bag = _bag(run, tmp_path / "bag", states=states, drop=drop)
    monkeypatch.setattr(logread, "BAG_BATCH", batch)
    _same_trials(read_log(bag), node)
    if batch == 337:
        assert _metrics(bag) == _metrics(log)


@pytest.mark.parametrize("batch", [50_000, 337])
def test_hand_positions_the_measurement_lost_come_from_the_hand_topic(live, tmp_path, monkeypatch, batch):
    """The measurement (best effort) lost every tenth period, /ltdm/end_effector/measured none:
    every hand sample is read, so the trials have all their samples (the states of the lost
    periods are held from the period before: nothing else has them)."""
    import ltdm_control.logread as logread

    run, log, node = live
    bag = _bag(
        run,
        tmp_path / "bag",
        states={_MEAS, topics.EE_MEASURED.name},
        drop=lambda t, s: t == _MEAS and _period(s) % 10 == 3,
    )
    monkeypatch.setattr(logread, "BAG_BATCH", batch)
    got = read_log(bag)
    assert [(tr.k, tr.complete) for tr in got.trials] == [(t.k, t.complete) for t in node.trials]
    for a, b in zip(node.trials, got.trials, strict=True):
        np.testing.assert_array_equal(b.stamp_ns, a.stamp_ns)
        np.testing.assert_array_equal(b.ee, a.ee)
    assert _metrics(bag) == _metrics(log)


def test_a_state_topic_of_another_type_is_named_not_a_traceback(live, tmp_path):
    """/ltdm/measurement or /ltdm/joint_states recorded with another message type: a
    ControlError naming the topic, its type and the one expected."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from ltdm_control import ControlError

    run, log, node = live
    store = run.types.store
    point = convert.CdrWriter.point_stamped().fill(BASE_NS, np.zeros(3))
    array = run.types.serialize(convert.float_array_msg(np.zeros(25), "x", 25, types=run.types))
    for topic, typename, data in (
        (topics.MEASUREMENT.name, "std_msgs/msg/Float64MultiArray", array),
        (topics.MEASUREMENT.name, "geometry_msgs/msg/PointStamped", point),
        (topics.JOINT_STATES.name, "geometry_msgs/msg/PointStamped", point),
        (topics.MUSCLE_STATES.name, "std_msgs/msg/Float64MultiArray", array),
    ):
        path = tmp_path / f"{topic.replace('/', '_')}-{typename.replace('/', '_')}"
        with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
            c = w.add_connection(topic, typename, typestore=store)
            w.write(c, 1, data)
        want = next(t.type for t in (topics.MEASUREMENT, *topics.RECORDED) if t.name == topic)
        with pytest.raises(ControlError, match=f"{topic} has type {typename}, expected {want}"):
            read_log(path, require=())


def test_the_measurement_is_read_on_the_fast_layouts_and_the_slow_path_agrees(live, tmp_path, monkeypatch):
    """The sim's measurement bytes fit the reader's fixed layouts (no message decoded one by
    one), and the per-message decoder, which other layouts get, gives the same trials."""
    import ltdm_control.logread as logread

    run, log, node = live
    bag = _bag(run, tmp_path / "bag", states="measurement")
    slow, calls = logread._decode_slow, []

    def counted(ch, rows, *args):
        calls.append(ch.topic)
        return slow(ch, rows, *args)

    monkeypatch.setattr(logread, "_decode_slow", counted)
    read_log(bag)
    assert topics.MEASUREMENT.name not in calls
    monkeypatch.setattr(logread, "_decode_fixed", lambda *args: None)
    _same_trials(read_log(bag), node)
    assert topics.MEASUREMENT.name in calls


def test_a_measurement_bag_that_lost_the_hand_entries_says_so(live, tmp_path):
    """The driver's layout and no /ltdm/end_effector/measured: no hand position anywhere, and
    the reader says which topic it wants (not a trial of NaN)."""
    from ltdm_control import ControlError

    run, log, node = live
    bag = _bag(run, tmp_path / "bag", states="driver", drop=lambda topic, _: topic == topics.EE_MEASURED.name)
    with pytest.raises(ControlError, match=topics.EE_MEASURED.name):
        read_log(bag)


def test_read_in_small_batches_the_trials_are_the_same(live, tmp_path, monkeypatch):
    """The bag read a few hundred messages at a time (a summary, its state and the samples
    before them in different batches): the same trials."""
    import ltdm_control.logread as logread

    run, log, node = live
    bag = _bag(run, tmp_path / "bag")
    monkeypatch.setattr(logread, "BAG_BATCH", 337)
    got = [(tr.k, tr.complete, tr.end_ns, len(tr)) for tr in LogStream(bag)]
    assert got == [(tr.k, tr.complete, tr.end_ns, len(tr)) for tr in node.trials]


def test_lost_hand_and_desired_messages_do_not_move_the_trials_end(live, tmp_path):
    """Best-effort topics: the bag lost the hand position of a few samples of trial 0 (its last
    among them) and the desired point of others. The trial's measurements are counted on both:
    it still ends at its last sample, with the samples the bag has."""
    run, log, node = live
    tr0 = node.trials[0]
    s = tr0.stamp_ns
    no_hand = {int(s[5]), int(s[500]), int(s[-1])}
    no_desired = {int(s[6]), int(s[700]), int(s[-2])}

    def drop(topic, stamp):
        return (topic == topics.EE_MEASURED.name and stamp in no_hand) or (
            topic == topics.EE_DESIRED.name and stamp in no_desired
        )

    got = read_log(_bag(run, tmp_path / "lossy", drop=drop))
    assert got.iterations == node.iterations
    b = got.trials[0]
    keep = ~np.isin(s, list(no_hand))
    np.testing.assert_array_equal(b.stamp_ns, s[keep])
    assert (b.start_ns, b.end_ns) == (tr0.start_ns, tr0.end_ns)
    np.testing.assert_array_equal(b.ee, tr0.ee[keep])
    for a, c in zip(node.trials[1:], got.trials[1:], strict=True):
        np.testing.assert_array_equal(c.stamp_ns, a.stamp_ns)


def test_thinned_desired_points_still_end_the_trials_at_their_last_sample(live, tmp_path):
    """``monitor_every:=10``: the desired points of every 10th answer only (the count is the hand
    positions')."""
    run, log, node = live
    got = read_log(_bag(run, tmp_path / "thin", monitor_every=10))
    assert got.iterations == node.iterations
    for a, b in zip(node.trials, got.trials, strict=True):
        np.testing.assert_array_equal(b.stamp_ns, a.stamp_ns)
        assert b.end_ns == a.end_ns and b.summary == a.summary
        np.testing.assert_array_equal(b.ee, a.ee)


def test_without_the_summaries_the_state_ends_the_trial_as_before(live, tmp_path):
    """A bag without /ltdm/iteration: nothing says where a trial ended before the controller's
    state, so the state ends it (the hold's samples in it), and the trial before "paused 2" reads
    as cut short (as the state says)."""
    run, log, node = live
    got = read_log(_bag(run, tmp_path / "bare", drop=lambda topic, _: topic == topics.ITERATION.name))
    assert got.iterations == [(0, True), (1, False), (1, False), (2, True)]
    holds = run.hold_steps
    extra = [holds[0], 0, holds[1], holds[2]]  # the state after each, that many periods later
    for a, b, more in zip(node.trials, got.trials, extra, strict=True):
        assert len(b) == len(a) + more, (a.k, len(a), len(b), more)
        np.testing.assert_array_equal(b.stamp_ns[: len(a)], a.stamp_ns)


def test_analyze_says_a_bags_muscle_error_is_not_recorded_instead_of_nan(live, tmp_path, capsys):
    """The node publishes no desired muscle lengths, so a bag of its topics has none: the table's
    muscle column said "nan" for every trial (an MCAP review); the node's own log has them."""
    from ltdm_bringup.cli import main

    run, log, node = live
    bag = _bag(run, tmp_path / "bag")
    assert main(["analyze", str(bag)]) == 0
    rows = [ln for ln in capsys.readouterr().out.splitlines() if ln[:5].strip().isdigit()]
    assert rows and all("not recorded" in ln and "nan" not in ln for ln in rows), rows
    assert main(["analyze", str(log)]) == 0
    rows = [ln for ln in capsys.readouterr().out.splitlines() if ln[:5].strip().isdigit()]
    assert rows and not any("not recorded" in ln for ln in rows), rows
