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


def test_trials_before_a_corrupt_chunk_are_delivered(tmp_path):
    """A log whose tail chunk is damaged: the trials before it come out, then a clear error."""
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
    got = []
    with pytest.raises(ControlError, match="chunk at byte"):
        for tr in LogStream(path):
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
