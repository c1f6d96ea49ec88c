"""Log reader defects a review found: ``only`` and a cut-short run, impedance commands in bags,
the controller's outputs held across a trial's start."""

from pathlib import Path

import numpy as np
import pytest
from ltdm_control.analysis import analyze, trial_metrics
from ltdm_control.logread import LogStream, read_log
from ltdm_control.recording import MUSCLE_DESIRED, Recorder
from ltdm_msgs_py.msgtypes import plain_types

from ltdm_control import ControlError
from ltdm_msgs_py import arm, convert, topics

OFFSET_MM = 5.0  # the desired point is this far from the measured one, in every step
SPACING = 0.4  # m between the trials' paths: the previous trial's end point is ~400 mm away


def _steps(k, n):
    """Step data of trial ``k``: {field: (n, width)}; ee_desired is OFFSET_MM from ee."""
    rng = np.random.default_rng(10 + k)
    s = np.linspace(0.0, 1.0, n)
    ee = np.stack([SPACING * k + 0.02 * np.cos(s), 0.02 * np.sin(s), 0.5 + 0 * s], axis=1)
    return {
        "q": rng.uniform(-1, 1, (n, 7)),
        "dq": rng.normal(size=(n, 7)),
        "length": rng.uniform(0.2, 0.4, (n, 15)),
        "velocity": rng.normal(size=(n, 15)),
        "tension": rng.uniform(2, 300, (n, 15)),
        "length_desired": rng.uniform(0.2, 0.4, (n, 15)),
        "command": rng.uniform(2, 300, (n, 15)),
        "activation": rng.uniform(0, 1, (n, 15)),
        "ee": ee,
        "ee_desired": ee + [OFFSET_MM / 1000.0, 0.0, 0.0],
    }


def _write(path, runs, gap=2.0, chunk_size=64 * 1024):
    """A Recorder log of ``runs`` [(k, steps, complete)], one every ``gap`` s.

    Returns [(k, complete, t (N,) s, {field: (N, width)})] as written.
    """
    out = []
    with Recorder(path, metadata={"controller": "ddilc"}, chunk_size=chunk_size) as rec:
        for j, (k, n, complete) in enumerate(runs):
            t0 = 0.001 + gap * j
            data = _steps(k, n)
            ts = t0 + np.arange(n) * arm.CONTROL_PERIOD
            rec.begin_iteration(k, t0)
            for i, t in enumerate(ts):
                rec.write_step(t, **{f: v[i] for f, v in data.items()})
            summary = dict(
                iteration=k, mean_mm=OFFSET_MM, rms_mm=OFFSET_MM, max_mm=OFFSET_MM, mean_pct=0, samples=n
            )
            rec.end_iteration(k, ts[-1], summary if complete else None, complete=complete)
            out.append((k, complete, ts, data))
    return out


def _to_bag(log, bag, edit=None):
    """Copy the Recorder log ``log`` into a rosbag2 MCAP bag folder ``bag`` (rosbags' writer).

    ``edit(topic, i, t_ns, data)``: the bytes to write for the ``i``-th message of ``topic``
    (its CDR ``data``, logged at ``t_ns``), or None to leave it out (a lost message).
    """
    from mcap.reader import make_reader
    from rosbags.rosbag2 import StoragePlugin, Writer

    store = plain_types().store
    seen: dict[str, int] = {}
    with open(log, "rb") as fh, Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {}
        for schema, ch, m in make_reader(fh).iter_messages(log_time_order=True):
            i = seen[ch.topic] = seen.get(ch.topic, -1) + 1
            data = m.data if edit is None else edit(ch.topic, i, m.log_time, m.data)
            if data is None:
                continue
            if ch.topic not in conns:
                conns[ch.topic] = w.add_connection(ch.topic, schema.name, typestore=store)
            w.write(conns[ch.topic], m.log_time, data)
    return bag


def _same(trial, k, complete, ts, data):
    assert (trial.k, trial.complete, len(trial)) == (k, complete, len(ts))
    np.testing.assert_allclose(trial.t, ts, rtol=0, atol=1e-9)
    for f, v in data.items():
        np.testing.assert_array_equal(getattr(trial, f), v, err_msg=f"k={k} {f}")


# ============================================================== 1: only= and a cut-short run


def test_only_goes_on_past_a_cut_short_run_to_its_completed_repeat(tmp_path):
    """0 done, 1 abandoned, 1 done, 2 done: ``only={1}`` hands out both runs of 1 (the complete
    one is what replay and sweep take), and still ends the pass after the complete one."""
    path = tmp_path / "ab.mcap"
    runs = [(0, 300, True), (1, 120, False), (1, 300, True), (2, 300, True), (3, 300, True)]
    written = _write(path, runs, chunk_size=8 * 1024)
    assert read_log(path).iterations == [(k, c) for k, _, c in runs]

    log = read_log(path, only={1})
    assert [(tr.k, tr.complete) for tr in log.trials] == [(1, False), (1, True)]
    _same(log.trials[0], *written[1])
    _same(log.trials[1], *written[2])
    assert log.trials[0].summary is None and log.trials[1].summary["samples"] == 300
    # what `ltdm replay --iteration 1` and the replay sweep look up
    done = {tr.k: tr for tr in log.complete_trials()}
    assert set(done) == {1} and len(done[1]) == 300

    stream = LogStream(path, only={1})
    assert [(tr.k, tr.complete) for tr in stream] == [(1, False), (1, True)]
    assert stream.iterations[:3] == [(0, True), (1, False), (1, True)]
    assert (3, True) not in stream.iterations  # the pass ended after the complete run of 1

    # several wanted: each until its complete run
    log = read_log(path, only={0, 1})
    assert [(tr.k, tr.complete) for tr in log.trials] == [(0, True), (1, False), (1, True)]


def test_only_a_cut_short_run_never_repeated_is_handed_out_and_the_log_read_to_its_end(tmp_path):
    path = tmp_path / "cut.mcap"
    written = _write(path, [(0, 200, True), (1, 150, False), (2, 200, True)])
    log = read_log(path, only={1})
    assert [(tr.k, tr.complete) for tr in log.trials] == [(1, False)]
    _same(log.trials[0], *written[1])
    assert log.complete_trials() == []
    assert log.iterations == [(0, True), (1, False), (2, True)]


# ============================================================== 2: impedance commands in bags

N, ROWS = arm.N_MUSCLES, 4


def _local_term():
    """A valid local term (stiffness N/m, length m, sustained N), each (15,)."""
    return np.full(N, 100.0), np.full(N, 0.3), np.full(N, 20.0)


def test_bag_of_the_controller_nodes_impedance_commands_reads_their_tensions(tmp_path):
    """``ros2 bag record`` of the controller with ``command_stiffness`` (the default): 60 values
    per /ltdm/tension_command; the trial's ``command`` is their tension row."""
    log = tmp_path / "run.mcap"
    written = _write(log, [(0, 200, True), (1, 200, True)])
    writer = convert.CdrWriter.impedance_command()  # the controller node's bytes
    stiff, length, sustained = _local_term()

    def impedance(topic, i, t_ns, data):
        if topic != topics.TENSION_COMMAND.name:
            return data
        tension = np.frombuffer(data[-8 * N :], "<f8")
        return bytes(writer.fill(tension, stiff, length, sustained + i))

    bag = _to_bag(log, tmp_path / "bag60", impedance)
    got = read_log(bag)
    assert [tr.k for tr in got.trials] == [0, 1]
    for tr, exp in zip(got.trials, written, strict=True):
        _same(tr, *exp)
    report = analyze([bag])
    assert [m.samples for m in report.runs[0].metrics] == [200, 200]
    assert report.runs[0].final.mean_mm == pytest.approx(OFFSET_MM)


def test_impedance_commands_the_fast_decoder_does_not_take_are_read_one_by_one(tmp_path):
    """Big-endian CDR (another writer): not the fixed layout's bytes; the per-message decode
    takes the tension row of the impedance layout too."""
    log = tmp_path / "run.mcap"
    written = _write(log, [(0, 100, True)])
    types = plain_types()

    def big_endian(topic, i, t_ns, data):
        if topic != topics.TENSION_COMMAND.name:
            return data
        tension = np.frombuffer(data[-8 * N :], "<f8")
        msg = convert.impedance_command_msg(tension, *_local_term(), types=types)
        return bytes(types.store.serialize_cdr(msg, topics.TENSION_COMMAND.type, little_endian=False))

    (tr,) = read_log(_to_bag(log, tmp_path / "be", big_endian)).trials
    _same(tr, *written[0])


@pytest.mark.parametrize(
    "dims, n_values, shape",
    [
        ((("muscles", 30, 30),), 30, "(30,)"),  # a plain command of the wrong size
        ((("rows", ROWS, ROWS * N), ("muscles", N, N)), ROWS * N, "(60,)"),  # 60 values, not our dims
        ((("field", 3, 3 * N), ("muscles", N, N)), 3 * N, "(45,)"),
    ],
)
def test_other_command_layouts_are_refused_with_what_is_accepted(tmp_path, dims, n_values, shape):
    log = tmp_path / "run.mcap"
    _write(log, [(0, 50, True)])
    types = plain_types()
    mad = [types.make("std_msgs/msg/MultiArrayDimension", label=a, size=b, stride=c) for a, b, c in dims]
    layout = types.make("std_msgs/msg/MultiArrayLayout", dim=mad, data_offset=0)
    msg = types.make("std_msgs/msg/Float64MultiArray", layout=layout, data=types.float_seq(np.ones(n_values)))
    raw = convert.serialize(msg)

    def other(topic, i, t_ns, data):
        return raw if topic == topics.TENSION_COMMAND.name else data

    bag = _to_bag(log, tmp_path / "bad", other)
    with pytest.raises(ControlError) as err:
        read_log(bag)
    words = str(err.value)
    assert f"/ltdm/tension_command has {shape} values per message, expected 15" in words
    assert "or 60 in the impedance command layout, dims ('field', 4, 60), ('muscles', 15, 15)" in words


# ============================================================== 3: nothing held across a trial's start

STEPS = 300


def _k3(tmp_path):
    return _write(tmp_path / "k3.mcap", [(0, STEPS, True), (1, STEPS, True), (2, STEPS, True)])


def test_a_lost_first_message_of_a_trial_is_nan_not_the_previous_trials_value(tmp_path):
    """A best-effort bag lost trial 1's first desired point (and its first command, activation,
    desired lengths): NaN there, not trial 0's end point (~400 mm away) scored as an error."""
    written = _k3(tmp_path)
    t_start = int(round(written[1][2][0] * 1e9))
    per_trial = {
        topics.EE_DESIRED.name,
        topics.TENSION_COMMAND.name,
        topics.ACTIVATION.name,
        MUSCLE_DESIRED.name,
    }
    lost = {
        topics.EE_DESIRED.name: 1,
        topics.TENSION_COMMAND.name: 2,
        topics.ACTIVATION.name: 3,
        MUSCLE_DESIRED.name: 4,
    }
    lost[topics.JOINT_STATES.name] = 1  # a measured state: held across the start (the arm goes on)

    def drop(topic, i, t_ns, data):
        n = lost.get(topic, 0)
        return None if t_start <= t_ns < t_start + n * 1_000_000 else data

    bag = _to_bag(tmp_path / "k3.mcap", tmp_path / "drop", drop)
    trials = read_log(bag).trials
    tr, (_, _, _, exp) = trials[1], written[1]
    for field, topic in (
        ("ee_desired", topics.EE_DESIRED),
        ("command", topics.TENSION_COMMAND),
        ("activation", topics.ACTIVATION),
        ("length_desired", MUSCLE_DESIRED),
    ):
        n = lost[topic.name]
        assert topic.name in per_trial
        assert np.isnan(getattr(tr, field)[:n]).all(), field
        np.testing.assert_array_equal(getattr(tr, field)[n:], exp[field][n:], err_msg=field)
    np.testing.assert_array_equal(tr.q[0], written[0][3]["q"][-1])  # held from trial 0
    np.testing.assert_array_equal(tr.q[1:], exp["q"][1:])
    for other in (0, 2):
        _same(trials[other], *written[other])

    m = trial_metrics(tr)
    assert m.samples == STEPS - 1
    assert m.mean_mm == pytest.approx(OFFSET_MM) and m.max_mm == pytest.approx(OFFSET_MM)
    assert m.rms_mm == pytest.approx(OFFSET_MM)
    assert [x.samples for x in analyze([bag]).runs[0].metrics] == [STEPS, STEPS - 1, STEPS]


def test_thinned_desired_points_start_at_the_trials_own_first_one(tmp_path):
    """monitor_every:=10 keeps every 10th desired point and activation; here the first kept
    one of each trial is its 6th step: the 5 before are NaN (left out of the error), the rest held
    from the trial's own messages."""
    written = _k3(tmp_path)
    per_trial = (topics.EE_DESIRED.name, topics.ACTIVATION.name)

    def thin(topic, i, t_ns, data):
        return data if topic not in per_trial or i % STEPS % 10 == 5 else None

    trials = read_log(_to_bag(tmp_path / "k3.mcap", tmp_path / "thin", thin)).trials
    for tr, (_, _, _, exp) in zip(trials, written, strict=True):
        for field in ("ee_desired", "activation"):
            got = getattr(tr, field)
            assert np.isnan(got[:5]).all() and np.isfinite(got[5:]).all(), field
            np.testing.assert_array_equal(got[5::10], exp[field][5::10])
            np.testing.assert_array_equal(got[9::10], exp[field][5::10])  # held within the trial
        m = trial_metrics(tr)
        assert m.samples == STEPS - 5
        assert m.max_mm < OFFSET_MM + 1.0  # not ~400 mm: no other trial's point


def test_a_trial_without_any_desired_point_has_no_samples_and_the_analysis_goes_on(tmp_path):
    """All of the last trial's desired points lost: its hand error is NaN with samples == 0 (not
    the error to trial 1's end point), the table says so and the plots are drawn."""
    written = _k3(tmp_path)
    t_last = int(round(written[2][2][0] * 1e9))

    def drop(topic, i, t_ns, data):
        return None if topic == topics.EE_DESIRED.name and t_ns >= t_last else data

    bag = _to_bag(tmp_path / "k3.mcap", tmp_path / "none", drop)
    tr = read_log(bag).trials[2]
    assert len(tr) == STEPS and np.isnan(tr.ee_desired).all()
    report = analyze([bag])
    metrics = report.runs[0].metrics
    assert [m.samples for m in metrics] == [STEPS, STEPS, 0]
    assert metrics[1].mean_mm == pytest.approx(OFFSET_MM)
    last = metrics[2]
    assert np.isnan([last.mean_mm, last.rms_mm, last.max_mm, last.mean_pct]).all()
    row = [ln for ln in report.table().splitlines() if ln.split()[:1] == ["2"]]
    assert len(row) == 1 and row[0].split()[1:4] == ["nan", "nan", "nan"] and row[0].split()[-1] == "0"
    paths = report.plots(tmp_path / "plots")
    assert paths and all(Path(p).stat().st_size > 0 for p in paths)


@pytest.mark.parametrize("every", [2, 7])
def test_a_bag_with_commands_of_mixed_sizes_is_refused_with_what_is_accepted(tmp_path, every):
    """Some /ltdm/tension_command messages of 15 values, some of 30 (another writer joined):
    the same clear error as for all of one wrong size, not numpy's concatenate error."""
    log = tmp_path / "run.mcap"
    _write(log, [(0, 50, True)])
    types = plain_types()
    mad = [types.make("std_msgs/msg/MultiArrayDimension", label="muscles", size=30, stride=30)]
    layout = types.make("std_msgs/msg/MultiArrayLayout", dim=mad, data_offset=0)
    msg = types.make("std_msgs/msg/Float64MultiArray", layout=layout, data=types.float_seq(np.ones(30)))
    raw = convert.serialize(msg)

    def mixed(topic, i, t_ns, data):
        return raw if topic == topics.TENSION_COMMAND.name and i % every == 1 else data

    bag = _to_bag(log, tmp_path / "mixed", mixed)
    with pytest.raises(ControlError) as err:
        read_log(bag)
    words = str(err.value)
    assert "/ltdm/tension_command has messages of (15,) and (30,) values, expected 15" in words, words
    assert "or 60 in the impedance command layout" in words


def test_a_bag_spanning_a_learning_reset_is_analysed_as_its_learning_runs(tmp_path):
    """``ros2 bag record`` across a ``reset``: complete trials 0, 1, then 0, 1, 2 (a cut-short
    1 repeated in between). The table repeated k and the trend ran across both runs; now each
    learning run is a run of its own, with its own first and last trial."""
    from ltdm_control.analysis import analyze_stream

    path = tmp_path / "reset.mcap"
    runs = [(0, 200, True), (1, 120, False), (1, 200, True), (0, 200, True), (1, 200, True), (2, 200, True)]
    _write(path, runs)
    bag = _to_bag(path, tmp_path / "bag")
    report = analyze([bag])
    assert [r.name for r in report.runs] == ["bag (learning run 1 of 2)", "bag (learning run 2 of 2)"]
    assert [[m.k for m in r.metrics] for r in report.runs] == [[0, 1], [0, 1, 2]]
    first, second = report.runs
    assert [tr.k for tr in first.log.trials] == [0, 1] and [tr.k for tr in second.log.trials] == [0, 2]
    table = report.table()
    assert "learning run 2 of 2" in table and "over 3 trials" in table and "over 5 trials" not in table
    # one learning run (no reset): one run, named as before; analyze_stream keeps the whole log
    _write(tmp_path / "plain.mcap", runs[:3])
    (only,) = analyze([tmp_path / "plain.mcap"]).runs
    assert only.name == "ddilc" and [m.k for m in only.metrics] == [0, 1]
    whole = analyze_stream(LogStream(bag))
    assert [m.k for m in whole.metrics] == [0, 1, 0, 1, 2]
    # with the cut-short trials: the one after the reset (0, cut) belongs to the second run
    from ltdm_control.analysis import analyze_stream_runs

    cut = [(0, 200, True), (1, 200, True), (0, 120, False), (0, 200, True), (1, 200, True)]
    _write(tmp_path / "cut.mcap", cut)
    got = analyze_stream_runs(LogStream(tmp_path / "cut.mcap"), include_incomplete=True)
    assert [[(m.k, m.samples) for m in r.metrics] for r in got] == [
        [(0, 200), (1, 200)],
        [(0, 120), (0, 200), (1, 200)],
    ]
