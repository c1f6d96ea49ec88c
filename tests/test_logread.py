"""Streaming log reader: one trial at a time, same values as the in-memory read, bounded memory."""

import tracemalloc

import numpy as np
import pytest
from ltdm_control.logread import LogStream, read_log
from ltdm_control.recording import Recorder

from ltdm_control import ControlError
from ltdm_msgs_py import arm, convert, topics

STEPS = 2000
ITERS = 8
GAP = 3.0  # s between trial starts (the trials last STEPS ms)


def _write(path, steps=STEPS, iters=ITERS, chunk_size=32 * 1024, seed=3):
    """A Recorder log of ``iters`` trials; returns [(k, t (N,), {field: (N, n)})]."""
    rng = np.random.default_rng(seed)
    expected = []
    with Recorder(path, metadata={"controller": "ddilc"}, chunk_size=chunk_size) as rec:
        for k in range(iters):
            t0 = GAP * k
            rec.begin_iteration(k, t0)
            ts = t0 + np.arange(steps) * arm.CONTROL_PERIOD
            data = {
                "q": rng.uniform(-1, 1, (steps, 7)),
                "dq": rng.normal(size=(steps, 7)),
                "length": rng.uniform(0.2, 0.4, (steps, 15)),
                "velocity": rng.normal(size=(steps, 15)),
                "tension": rng.uniform(2, 300, (steps, 15)),
                "length_desired": rng.uniform(0.2, 0.4, (steps, 15)),
                "command": rng.uniform(2, 300, (steps, 15)),
                "activation": rng.uniform(0, 1, (steps, 15)),
                "ee": rng.normal(size=(steps, 3)),
                "ee_desired": rng.normal(size=(steps, 3)),
            }
            for i, t in enumerate(ts):
                rec.write_step(t, **{f: v[i] for f, v in data.items()})
            summary = dict(iteration=k, mean_mm=k + 0.5, rms_mm=1, max_mm=2, mean_pct=0, samples=1)
            rec.end_iteration(k, t0 + steps * arm.CONTROL_PERIOD, summary=summary)
            expected.append((k, ts, data))
    return expected


def _same(trial, k, ts, data):
    assert trial.k == k and trial.complete and len(trial) == len(ts)
    np.testing.assert_allclose(trial.t, ts, rtol=0, atol=1e-9)
    for f, v in data.items():
        np.testing.assert_array_equal(getattr(trial, f), v, err_msg=f"k={k} {f}")


@pytest.fixture(scope="module")
def many_chunks(tmp_path_factory):
    path = tmp_path_factory.mktemp("logread") / "run.mcap"
    return path, _write(path)


def test_stream_yields_every_trial_exactly(many_chunks):
    path, expected = many_chunks
    stream = LogStream(path)
    got = list(stream)
    assert len(got) == ITERS
    for tr, (k, ts, data) in zip(got, expected, strict=True):
        _same(tr, k, ts, data)
        assert tr.summary["mean_mm"] == k + 0.5
    assert stream.iterations == [(k, True) for k in range(ITERS)]
    assert stream.experiment["controller"] == "ddilc"
    assert not stream.truncated
    assert stream.message_count == ITERS * (STEPS * 7 + 1)
    # A second pass reads the file again and gives the same
    again = list(stream)
    np.testing.assert_array_equal(again[-1].command, got[-1].command)


def test_only_reads_up_to_the_wanted_trial(many_chunks):
    path, expected = many_chunks
    stream = LogStream(path, only={2})
    got = list(stream)
    assert [tr.k for tr in got] == [2]
    _same(got[0], *expected[2])
    # it stopped after trial 2: the later trials were never split off
    assert [k for k, _ in stream.iterations] == [0, 1, 2]
    log = read_log(path, only={1, 5})
    assert [tr.k for tr in log.trials] == [1, 5]
    assert [k for k, _ in log.iterations] == list(range(6))


def test_stream_holds_about_one_trial_in_memory(tmp_path):
    """Peak traced memory of streaming stays near one trial; read_log's grows with the log."""
    path = tmp_path / "big.mcap"
    _write(path, steps=3000, iters=12, chunk_size=256 * 1024)
    per_trial = 3000 * (7 * 2 + 15 * 7 + 3 * 2 + 1) * 8  # decoded float64 bytes of one trial

    def peak(fn):
        tracemalloc.start()
        try:
            fn()
            return tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()

    def stream():
        n = 0
        for tr in LogStream(path):
            n += len(tr)
        assert n == 12 * 3000

    streamed = peak(stream)
    whole = peak(lambda: read_log(path))
    assert whole > 10 * per_trial
    print(f"peak: streamed {streamed / per_trial:.2f}, read_log {whole / per_trial:.2f} trials")
    assert streamed < 5 * per_trial, (streamed / per_trial, whole / per_trial)


def test_a_corrupt_chunk_is_passed_over_and_its_trial_cut_short(tmp_path):
    """A log whose tail chunk is damaged: every trial comes out, the ones it does not touch
    exact, the one it belongs to cut short saying so (tests/test_log_damage.py has the rest);
    ``strict``: the trials before it come out, then a clear error."""
    path = tmp_path / "damaged.mcap"
    expected = _write(path, steps=1500, iters=4, chunk_size=64 * 1024)
    data = bytearray(path.read_bytes())
    pos = 8  # walk the records to find the chunks
    chunks = []
    while pos < len(data):
        op = data[pos]
        length = int.from_bytes(data[pos + 1 : pos + 9], "little")
        if op == 0x06:
            chunks.append((pos, length))
        if op == 0x0F:
            break
        pos += 9 + length
    assert len(chunks) > 8
    pos, length = chunks[-2]
    data[pos + 9 + length - 50] ^= 0xFF  # inside the compressed bytes of the next-to-last chunk
    path.write_bytes(bytes(data))
    stream = LogStream(path)
    got = list(stream)
    assert [(tr.k, tr.complete) for tr in got] == [(0, True), (1, True), (2, True), (3, False)]
    for tr, exp in zip(got[:3], expected, strict=False):
        _same(tr, *exp)
    (damage,) = stream.damaged
    assert (damage.kind, damage.offset, damage.lost) == ("chunk", pos, True)
    assert got[3].reason == f"log damaged: {damage.text()}" and 0 < len(got[3]) < 1500
    got = []
    with pytest.raises(ControlError, match=f"chunk at byte {pos} "):
        for tr in LogStream(path, strict=True):
            got.append(tr)
    assert len(got) >= 2
    for tr, exp in zip(got, expected, strict=False):
        _same(tr, *exp)


def test_sparse_topics_hold_across_chunks_and_trials(tmp_path):
    """Joint states at 20 Hz, end effector at 1 kHz: zero-order hold on the stamps, also across
    chunk and trial boundaries, NaN before the first joint state."""
    path = tmp_path / "sparse.mcap"
    rng = np.random.default_rng(5)
    ee_t, js_t, js_q = [], [], []
    with Recorder(path, chunk_size=8 * 1024) as rec:
        for k in range(3):
            t0 = 2.0 * k
            rec.begin_iteration(k, t0)
            for i in range(1000):
                t = t0 + i * 1e-3
                if (k, i) != (0, 0) and i % 50 == 7:
                    q = rng.normal(size=7)
                    rec.write_message(
                        topics.JOINT_STATES, t, convert.joint_state_msg(t, arm.JOINT_NAMES, q, np.zeros(7))
                    )
                    js_t.append(t)
                    js_q.append(q)
                p = rng.normal(size=3)
                rec.write_message(topics.EE_MEASURED, t, convert.point_stamped_msg(t, p))
                rec.write_message(topics.EE_DESIRED, t, convert.point_stamped_msg(t, p))
                ee_t.append(t)
            rec.end_iteration(k, t0 + 1.0)
    js_t, js_q, ee_t = np.array(js_t), np.array(js_q), np.array(ee_t)
    trials = list(LogStream(path))
    assert [tr.k for tr in trials] == [0, 1, 2]
    t_all = np.concatenate([tr.t for tr in trials])
    q_all = np.concatenate([tr.q for tr in trials])
    np.testing.assert_allclose(t_all, ee_t, atol=1e-9)
    idx = np.searchsorted(js_t, ee_t + 1e-12, side="right") - 1
    assert (idx < 0).sum() == 7  # before the first joint state
    np.testing.assert_array_equal(np.isnan(q_all[:, 0]), idx < 0)
    np.testing.assert_array_equal(q_all[idx >= 0], js_q[idx[idx >= 0]])
    assert np.isnan(trials[0].length).all()  # never recorded


def test_missing_required_topic_is_reported_before_any_trial(tmp_path):
    path = tmp_path / "no_desired.mcap"
    with Recorder(path) as rec:
        rec.begin_iteration(0, 0.0)
        for i in range(10):
            t = i * 1e-3
            rec.write_message(topics.EE_MEASURED, t, convert.point_stamped_msg(t, np.zeros(3)))
        rec.end_iteration(0, 0.01)
    with pytest.raises(ControlError, match="no messages on /ltdm/end_effector/desired"):
        next(iter(LogStream(path)))


def _odd_values(rng, shape):
    """Normal values with the float bit patterns a decoder may spoil mixed in: -0.0, NaNs with
    payloads and either sign, infinities, subnormals."""
    v = rng.normal(size=shape)
    odd = np.array(
        [0x8000000000000000, 0x7FF8000000000001, 0xFFF0000000ABCDEF, 0x7FF0000000000000, 1, 0x800F]
    )
    picks = rng.random(shape) < 0.05
    v[picks] = odd.view(np.float64)[rng.integers(0, len(odd), picks.sum())]
    return v


def _bits(a):
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)


def test_values_are_the_recorded_bits_also_where_messages_break_the_fixed_layout(tmp_path):
    """Every value comes out bit for bit as recorded (-0.0, NaN payloads, subnormals), also in
    chunks where a few messages do not fit the fixed layout (another frame id: decoded one by
    one) or carry other alignment padding (not part of the layout: decoded with the rest)."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    rng = np.random.default_rng(11)
    steps, iters = 1200, 3
    src, path = tmp_path / "rec.mcap", tmp_path / "edited.mcap"
    written = []
    with Recorder(src, metadata={"controller": "ddilc"}, chunk_size=48 * 1024) as rec:
        for k in range(iters):
            t0 = 2.0 * k
            rec.begin_iteration(k, t0)
            ts = t0 + np.arange(steps) * arm.CONTROL_PERIOD
            widths = {"q": 7, "dq": 7, "ee": 3, "ee_desired": 3}
            fields = ("q", "dq", "length", "velocity", "tension", "length_desired", "command", "activation")
            data = {f: _odd_values(rng, (steps, widths.get(f, 15))) for f in (*fields, "ee", "ee_desired")}
            for i, t in enumerate(ts):
                rec.write_step(t, **{f: v[i] for f, v in data.items()})
            rec.end_iteration(k, ts[-1] + arm.CONTROL_PERIOD)
            written.append((k, ts, data))
    seen: dict[str, int] = {}
    with open(src, "rb") as fin, open(path, "wb") as fout:
        reader = make_reader(fin)
        w = Writer(fout, chunk_size=48 * 1024)
        w.start(profile="ros2", library="test")
        for name, meta in ((m.name, m.metadata) for m in reader.iter_metadata()):
            w.add_metadata(name, meta)
        ids: dict[str, int] = {}
        for schema, ch, m in reader.iter_messages(log_time_order=False):
            if ch.topic not in ids:
                sid = w.register_schema(schema.name, schema.encoding, schema.data)
                ids[ch.topic] = w.register_channel(ch.topic, ch.message_encoding, sid)
            i = seen[ch.topic] = seen.get(ch.topic, -1) + 1
            data = bytearray(m.data)
            if ch.topic == topics.EE_MEASURED.name and i in (700, 701, 1900, 3000):
                data[16:25] = b"ltdm_bose"  # a foreign frame id of the same length
            if ch.topic == topics.EE_DESIRED.name and i in (800, 2500):
                data[26:28] = b"\xaa\x55"  # the padding before the point
            w.add_message(ids[ch.topic], m.log_time, bytes(data), m.publish_time, m.sequence)
        w.finish()
    got = list(LogStream(path))
    assert [tr.k for tr in got] == list(range(iters))
    for tr, (k, ts, data) in zip(got, written, strict=True):
        assert tr.complete and len(tr) == steps
        np.testing.assert_array_equal(tr.stamp_ns, np.round(ts * 1e9).astype(np.int64))
        for f, v in data.items():
            np.testing.assert_array_equal(_bits(getattr(tr, f)), _bits(v), err_msg=f"k={k} {f}")


def test_experiment_states_read_without_the_typestore_are_its_strings():
    """The experiment states' own decoder gives the typestore's text, and hands it what it
    does not read (other text, padding, big-endian, bad bytes) for the same answer or error."""
    from ltdm_control.logread import _string_data
    from ltdm_msgs_py.msgtypes import plain_types

    types = plain_types()
    for text in ["running 0", "done 12", "", "returning 3", "h\u00e9llo", "a\x00b"]:
        raw = bytes(
            types.store.serialize_cdr(types.make("std_msgs/msg/String", data=text), "std_msgs/msg/String")
        )
        assert _string_data(raw) == text == types.deserialize(raw, "std_msgs/msg/String").data
        big = bytes(
            types.store.serialize_cdr(
                types.make("std_msgs/msg/String", data=text), "std_msgs/msg/String", little_endian=False
            )
        )
        assert _string_data(big) == text
    padded = b"\x00\x01\x00\x00\x0a\x00\x00\x00running 0\x00\x00\x00"  # rclpy's slack after it
    assert _string_data(padded) == types.deserialize(padded, "std_msgs/msg/String").data
    for bad in (b"\x00\x01\x00\x00\x0a\x00\x00\x00running 0X", b"\x00\x01\x00\x00\x02\x00\x00\x00x"):
        with pytest.raises(Exception) as mine:
            _string_data(bad)
        with pytest.raises(Exception) as theirs:
            types.deserialize(bad, "std_msgs/msg/String")
        assert (type(mine.value), str(mine.value)) == (type(theirs.value), str(theirs.value))


def test_sorted_runs_are_the_gather_by_the_order():
    """A chunk's groups put in time order by runs of rows give the gather's rows, ties included."""
    from ltdm_control.logread import _sorted_runs

    rng = np.random.default_rng(4)
    answered = 0
    for _ in range(400):
        sizes = rng.integers(0, rng.choice([6, 60]), rng.integers(1, 5)).tolist()
        ts = rng.integers(0, 8, sum(sizes)) if rng.random() < 0.5 else np.arange(sum(sizes))[::-1]
        if rng.random() < 0.5:
            ts = np.sort(ts)
        vals = rng.normal(size=(sum(sizes), 2))
        order = np.argsort(ts, kind="stable")
        runs = _sorted_runs(order, sizes)
        if runs is None:  # none, or too many runs: the caller gathers
            continue
        answered += 1
        ends = np.cumsum([0, *sizes])
        groups = [vals[a:b] for a, b in zip(ends[:-1], ends[1:], strict=True)]
        got = np.concatenate([groups[g][lo:hi] for g, lo, hi in runs])
        np.testing.assert_array_equal(got, vals[order])
    assert 100 < answered < 400
