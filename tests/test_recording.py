"""MCAP recording read back by independent readers; rosbag2 bags; crash safety; refusal of bad files."""

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import kill_leftovers
from ltdm_control.logread import read_log
from ltdm_control.recording import MUSCLE_DESIRED, STEP_TOPICS, Recorder, message_definition
from ltdm_msgs_py.msgtypes import plain_types

from ltdm_control import ControlError
from ltdm_msgs_py import arm, convert, topics

STEPS = 300
ITERS = 3


def _step(rng):
    return dict(
        q=rng.uniform(0, 1, 7),
        dq=rng.normal(size=7),
        length=rng.uniform(0.2, 0.4, 15),
        velocity=rng.normal(size=15),
        tension=rng.uniform(2, 300, 15),
        length_desired=rng.uniform(0.2, 0.4, 15),
        command=rng.uniform(2, 300, 15),
        activation=rng.uniform(0, 1, 15),
        ee=rng.normal(size=3),
        ee_desired=rng.normal(size=3),
    )


def _record(path, steps=STEPS, iters=ITERS, seed=1, **kw):
    """Write a log; return the expected data [(k, [(t, step dict)...])]."""
    rng = np.random.default_rng(seed)
    expected = []
    with Recorder(
        path, metadata={"controller": "ddilc", "gains": {"beta": 0.3}, "model": "test"}, **kw
    ) as rec:
        for k in range(iters):
            t0 = 10.0 * k
            rec.begin_iteration(k, t0)
            rows = []
            for i in range(steps):
                t = t0 + i * arm.CONTROL_PERIOD
                s = _step(rng)
                rec.write_step(t, **s)
                rows.append((t, s))
            rec.end_iteration(k, t0 + steps * arm.CONTROL_PERIOD, summary=_summary(k))
            expected.append((k, rows))
    return expected


def _summary(k):
    return {
        "iteration": k,
        "mean_mm": 1.0 + k,
        "rms_mm": 2.0,
        "max_mm": 3.0,
        "mean_pct": 0.1,
        "samples": STEPS,
    }


def _check_trials(log, expected):
    assert [tr.k for tr in log.trials] == [k for k, _ in expected]
    for tr, (_, rows) in zip(log.trials, expected, strict=True):
        assert len(tr) == len(rows)
        np.testing.assert_allclose(tr.t, [t for t, _ in rows], rtol=0, atol=1e-9)
        for key in rows[0][1]:
            np.testing.assert_array_equal(getattr(tr, key), np.array([s[key] for _, s in rows]), err_msg=key)


@pytest.fixture(scope="module")
def log_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    # Small chunks: several chunks per trial, and periodic runs cut at chunk ends.
    return path, _record(path, chunk_size=64 * 1024)


def test_read_log_returns_exact_values(log_file):
    path, expected = log_file
    log = read_log(path)
    assert not log.truncated
    _check_trials(log, expected)
    assert all(tr.complete for tr in log.trials)
    assert log.trials[2].summary["mean_mm"] == 3.0
    assert log.experiment["controller"] == "ddilc"
    assert log.experiment["gains"] == '{"beta": 0.3}'
    assert log.metadata["ltdm_code"][0]["version"]
    assert [int(m["k"]) for m in log.metadata["ltdm_iteration"]] == [0, 1, 2]


def test_mcap_reader_with_ros2_decoder_sees_the_same(log_file):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    path, expected = log_file
    flat = [(t, s) for _, rows in expected for t, s in rows]
    got = {t.name: [] for t in STEP_TOPICS}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert reader.get_header().profile == "ros2"
        assert summary.statistics.message_count == len(flat) * 7 + ITERS * 3
        for schema, channel, message, msg in reader.iter_decoded_messages():
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            assert message.log_time == message.publish_time
            if channel.topic in got:
                got[channel.topic].append((message.log_time, msg))
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert meta["ltdm_experiment"]["model"] == "test"
        for ch in summary.channels.values():
            qos = yaml.safe_load(ch.metadata["offered_qos_profiles"])
            topic = next(
                t for t in (*STEP_TOPICS, topics.ITERATION, topics.EXPERIMENT_STATE) if t.name == ch.topic
            )
            assert qos[0]["reliability"] == topic.qos.reliability and qos[0]["depth"] == topic.qos.depth
            assert qos[0]["history"] == topic.qos.history and qos[0]["durability"] == topic.qos.durability
            assert ch.metadata["topic_type_hash"].startswith("RIHS01_")
    ms = got[topics.MUSCLE_STATES.name]
    assert len(ms) == len(flat)
    for (log_time, msg), (t, s) in zip(ms, flat, strict=True):
        assert log_time == round(t * 1e9)
        assert list(msg.name) == list(arm.MUSCLE_NAMES)
        assert list(msg.position) == list(s["length"]) and list(msg.effort) == list(s["tension"])
    for (_, msg), (_, s) in zip(got[topics.TENSION_COMMAND.name], flat, strict=True):
        assert msg.layout.dim[0].label == "muscles"
        assert list(msg.data) == list(s["command"])
    for (_, msg), (_, s) in zip(got[topics.EE_DESIRED.name], flat, strict=True):
        assert [msg.point.x, msg.point.y, msg.point.z] == list(s["ee_desired"])
    for (_, msg), (_, s) in zip(got[MUSCLE_DESIRED.name], flat, strict=True):
        assert list(msg.position) == list(s["length_desired"]) and len(msg.velocity) == 0


def test_message_indexes_point_at_every_message_and_sequences_count_up(log_file):
    """Each chunk's message indexes (read with mcap's stream reader, CRCs checked) list every
    message of the chunk once, by channel, at its offset and log time, in time order; and each
    step topic's sequence numbers count 0, 1, 2 ... across chunks and trials."""
    import struct

    from mcap.records import Chunk, MessageIndex
    from mcap.stream_reader import StreamReader, get_chunk_data_stream

    path, expected = log_file
    n_steps = sum(len(rows) for _, rows in expected)
    seqs: dict[int, list[int]] = {}
    chunks = 0
    raw, found, indexed = b"", {}, set()

    def close_chunk():
        assert indexed == set(found), "a message of the chunk is in no index, or an index is off"

    for rec in StreamReader(str(path), emit_chunks=True, validate_crcs=True).records:
        if isinstance(rec, Chunk):
            if chunks:
                close_chunk()
            chunks += 1
            stream, n = get_chunk_data_stream(rec, validate_crc=True)
            raw = stream.read(n)
            found, indexed, pos = {}, set(), 0
            while pos < len(raw):
                op, length = struct.unpack_from("<BQ", raw, pos)
                assert op == 0x05
                ch, seq, log_time = struct.unpack_from("<HIQ", raw, pos + 9)
                found[pos] = (ch, log_time)
                seqs.setdefault(ch, []).append(seq)
                pos += 9 + length
        elif isinstance(rec, MessageIndex):
            times = [t for t, _ in rec.records]
            assert times == sorted(times)
            for t, off in rec.records:
                assert found[off] == (rec.channel_id, t)
                indexed.add(off)
    close_chunk()
    assert chunks > ITERS  # several chunks per trial
    step_channels = [seq for seq in seqs.values() if len(seq) == n_steps]
    assert len(step_channels) == len(STEP_TOPICS)
    for seq in step_channels:
        assert seq == list(range(n_steps))


def test_rosbags_anyreader_sees_the_same(log_file):
    from rosbags.highlevel import AnyReader

    path, expected = log_file
    flat = [(t, s) for _, rows in expected for t, s in rows]
    with AnyReader([Path(path)], default_typestore=plain_types().store) as reader:
        conns = {c.topic: c for c in reader.connections}
        assert conns[topics.TENSION_COMMAND.name].ext.offered_qos_profiles[0].reliability.name == "RELIABLE"
        joints = [
            reader.deserialize(raw, c.msgtype)
            for c, _, raw in reader.messages([conns[topics.JOINT_STATES.name]])
        ]
        acts = [
            reader.deserialize(raw, c.msgtype)
            for c, _, raw in reader.messages([conns[topics.ACTIVATION.name]])
        ]
    assert len(joints) == len(flat)
    for msg, act, (t, s) in zip(joints, acts, flat, strict=True):
        assert convert.time_to_ns(msg.header.stamp) == round(t * 1e9)
        np.testing.assert_array_equal(msg.position, s["q"])
        np.testing.assert_array_equal(msg.velocity, s["dq"])
        np.testing.assert_array_equal(act.data, s["activation"])


def test_schema_text_is_rosbag2_ros2msg():
    text = message_definition("sensor_msgs/msg/JointState")
    sections = text.split("=" * 80 + "\n")
    assert sections[0].startswith("std_msgs/Header header\n")
    assert {s.split("\n", 1)[0] for s in sections[1:]} == {
        "MSG: std_msgs/msg/Header",
        "MSG: builtin_interfaces/msg/Time",
    }


def test_existing_file_is_not_overwritten(tmp_path):
    path = tmp_path / "run.mcap"
    path.write_bytes(b"precious")
    with pytest.raises(ControlError, match="exists"):
        Recorder(path)
    assert path.read_bytes() == b"precious"
    _record(path, steps=5, iters=1, overwrite=True)
    assert len(read_log(path).trials[0]) == 5


@pytest.mark.timeout(120)
def test_sigkill_mid_iteration_keeps_completed_iterations(tmp_path):
    path = tmp_path / "killed.mcap"
    flag = tmp_path / "two_done"
    child = textwrap.dedent(
        f"""
        import numpy as np, pathlib
        from ltdm_control.recording import Recorder
        rng = np.random.default_rng(3)
        rec = Recorder({str(path)!r}, metadata={{"controller": "ddilc"}})
        k = 0
        while True:
            rec.begin_iteration(k, k * 10.0)
            for i in range(200 if k < 2 else 10**9):
                rec.write_step(k * 10.0 + i * 1e-3, q=rng.random(7), dq=rng.random(7), length=rng.random(15),
                               velocity=rng.random(15), tension=rng.random(15), length_desired=rng.random(15),
                               command=rng.random(15), activation=rng.random(15), ee=rng.random(3),
                               ee_desired=rng.random(3))
                if k == 2 and i == 3000:
                    # A chunk of the trial being killed is in the file (the writer thread writes
                    # closed chunks a few ms later; without this the kill may come first).
                    rec.sync()
                    pathlib.Path({str(flag)!r}).touch()
            rec.end_iteration(k, k * 10.0 + 0.2)
            k += 1
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", child], cwd=tmp_path)
    try:
        import time

        deadline = time.monotonic() + 90
        while not flag.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert flag.exists(), "child did not reach the third iteration"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        kill_leftovers(proc)
    log = read_log(path)
    assert log.truncated
    done = log.complete_trials()
    assert [tr.k for tr in done] == [0, 1]
    assert [len(tr) for tr in done] == [200, 200]
    rng = np.random.default_rng(3)
    first = rng.random(7)
    np.testing.assert_array_equal(done[0].q[0], first)
    # The killed iteration is reported, flagged incomplete, with whatever reached the disk.
    assert log.trials[-1].k == 2 and not log.trials[-1].complete


def _write_bag(path, storage, steps=50):
    from rosbags.rosbag2 import StoragePlugin, Writer

    types = plain_types()
    rng = np.random.default_rng(5)
    plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[storage]
    rows = []
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conns = {
            t.name: w.add_connection(t.name, t.type, typestore=types.store)
            for t in (*STEP_TOPICS, topics.EXPERIMENT_STATE)
        }
        w.write(conns[topics.EXPERIMENT_STATE.name], 0, types.serialize(convert.string_msg("running 4")))
        for i in range(steps):
            t = 1_000_000 * (i + 1)
            s = _step(rng)
            # Another frame id than ours: the reader must take the slow, checked path.
            ee = convert.point_stamped_msg(t, s["ee"], frame_id="world", ns=True)
            msgs = {
                topics.JOINT_STATES.name: convert.joints_msg(t, s["q"], s["dq"], ns=True),
                topics.MUSCLE_STATES.name: convert.muscles_msg(
                    t, s["length"], s["velocity"], s["tension"], ns=True
                ),
                MUSCLE_DESIRED.name: convert.muscles_msg(t, s["length_desired"], ns=True),
                topics.TENSION_COMMAND.name: convert.tension_command_msg(s["command"]),
                topics.ACTIVATION.name: convert.activation_msg(s["activation"]),
                topics.EE_MEASURED.name: ee,
                topics.EE_DESIRED.name: convert.point_stamped_msg(t, s["ee_desired"], ns=True),
            }
            for name, msg in msgs.items():
                w.write(conns[name], t, types.serialize(msg))
            rows.append((t / 1e9, s))
        w.write(conns[topics.EXPERIMENT_STATE.name], 10**9, types.serialize(convert.string_msg("done 4")))
    return [(4, rows)]


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_ros2_bag_folders_and_files(tmp_path, storage):
    bag = tmp_path / f"bag_{storage}"
    expected = _write_bag(bag, storage)
    _check_trials(read_log(bag), expected)
    single = next(bag.glob("*.mcap" if storage == "mcap" else "*.db3"))
    _check_trials(read_log(single), expected)


def test_writer_thread_and_inline_writes_give_the_same_file(tmp_path, monkeypatch):
    import ltdm_control.recording as recording

    monkeypatch.setattr(recording, "code_version", lambda: "test")
    a, b = tmp_path / "thread.mcap", tmp_path / "inline.mcap"
    _record(a, chunk_size=32 * 1024, background=True)
    _record(b, chunk_size=32 * 1024, background=False)
    assert a.read_bytes() == b.read_bytes()


def test_sync_puts_a_finished_trial_in_the_file_while_recording_goes_on(tmp_path):
    path = tmp_path / "open.mcap"
    rng = np.random.default_rng(2)
    with Recorder(path) as rec:
        rec.begin_iteration(0, 0.0)
        for i in range(50):
            rec.write_step(i * 1e-3, **_step(rng))
        rec.end_iteration(0, 0.05)
        rec.sync()
        log = read_log(path)  # no summary section yet
        assert [len(tr) for tr in log.complete_trials()] == [50]
        rec.begin_iteration(1, 1.0)
        rec.write_step(1.0, **_step(rng))
    assert [len(tr) for tr in read_log(path).trials] == [50, 1]


@pytest.mark.parametrize("background", [True, False])
@pytest.mark.timeout(120)
def test_a_failing_disk_is_a_control_error_and_earlier_trials_stay_readable(tmp_path, background):
    """The file size limit (RLIMIT_FSIZE, as a full disk) hits mid-run: a ControlError naming the
    file and the OS error, from a later call (the writer thread) or at once (inline)."""
    path = tmp_path / "full.mcap"
    child = textwrap.dedent(
        f"""
        import resource, signal, sys
        import numpy as np
        from ltdm_control import ControlError
        from ltdm_control.recording import Recorder
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (600_000, 600_000))
        rng = np.random.default_rng(0)
        step = lambda: dict(q=rng.random(7), dq=rng.random(7), length=rng.random(15), velocity=rng.random(15),
                            tension=rng.random(15), length_desired=rng.random(15), command=rng.random(15),
                            activation=rng.random(15), ee=rng.random(3), ee_desired=rng.random(3))
        rec = Recorder({str(path)!r}, chunk_size=64 * 1024, background={background})
        try:
            for k in range(100):
                rec.begin_iteration(k, k * 1.0)
                for i in range(100):
                    rec.write_step(k * 1.0 + i * 1e-3, **step())
                rec.end_iteration(k, k * 1.0 + 0.1)
            rec.close()
        except ControlError as exc:
            print("ERROR", exc)
            try:
                rec.close()
            except ControlError as again:
                print("CLOSE", again)
            sys.exit(3)
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", child], cwd=tmp_path, capture_output=True, text=True, timeout=100
    )
    assert out.returncode == 3, out.stdout + out.stderr
    assert "writing the log failed" in out.stdout and "File too large" in out.stdout
    assert str(path) in out.stdout
    log = read_log(path)
    assert log.truncated
    done = log.complete_trials()
    assert len(done) >= 3 and all(len(tr) == 100 for tr in done)


def test_bad_inputs_raise_control_error(tmp_path, log_file):
    with pytest.raises(ControlError, match="no such file"):
        read_log(tmp_path / "nope.mcap")
    foreign = tmp_path / "notes.txt"
    foreign.write_text("hello")
    with pytest.raises(ControlError, match="neither an MCAP file nor a rosbag2 bag"):
        read_log(foreign)
    # A chunk cut in half: the complete part before it is read, the file is flagged truncated.
    data = log_file[0].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    log = read_log(cut)
    assert log.truncated and 0 < sum(len(tr) for tr in log.trials) < STEPS * ITERS
    # Corrupt chunk payload: CRC or decompression failure is an error, not garbage.
    bad = bytearray(data)
    i = data.index(b"zstd") + 40
    bad[i : i + 16] = bytes(16)
    (tmp_path / "bad.mcap").write_bytes(bytes(bad))
    with pytest.raises(ControlError, match="chunk"):
        read_log(tmp_path / "bad.mcap")
    # A recording without the end-effector topics cannot be analysed.
    empty = tmp_path / "empty.mcap"
    with Recorder(empty):
        pass
    with pytest.raises(ControlError, match="no messages on /ltdm/end_effector/measured"):
        read_log(empty)
    with pytest.raises(ControlError, match="array sizes"), Recorder(tmp_path / "x.mcap") as rec:
        rec.write_step(0.0, **{**_step(np.random.default_rng(0)), "command": np.zeros(14)})


# ------------------------------------------------------------------ trials cut short, and odd logs


def test_a_paused_trial_reads_back_incomplete_and_apart_from_its_repeat(tmp_path):
    """A trial paused half-way and repeated after resume(): the partial run is its own
    incomplete trial without a summary; the repeat of the same k is the complete one."""
    from ltdm_bringup.runner import make_config
    from ltdm_control.analysis import analyze
    from ltdm_control.build import build_session, control_model
    from ltdm_control.session import drive
    from ltdm_sim.plant import ArmPlant
    from ltdm_sim.sim_node import plant_config_from_params

    cfg = make_config(
        {"experiment.iterations": 2, "trajectory.duration": 0.6, "experiment.return_mode": "reset"}
    )
    pc = plant_config_from_params(cfg.sim)
    plant = ArmPlant(pc)
    path = tmp_path / "paused.mcap"
    with Recorder(path) as rec:
        s = build_session(cfg.control, model=control_model(dt=pc.dt), recorder=rec)
        m = plant.reset(np.asarray(s.q0))
        s.start()
        m, _ = drive(s, plant, m, until=lambda s: s.k == 1 and s.phase == "running" and s._i == 150)
        s.pause()
        s.resume()
        m, _ = drive(s, plant, m)
        assert s.phase == "done" and s.k == 2
    log = read_log(path)
    assert log.iterations == [(0, True), (1, False), (1, True)]
    t0, t_cut, t1 = log.trials
    assert len(t_cut) == 150 and t_cut.summary is None and not t_cut.complete
    assert len(t0) == len(t1) == s.n and t1.summary is not None and t1.summary["iteration"] == 1
    assert t_cut.t[-1] < t1.t[0]
    (run,) = analyze([path]).runs
    assert [m.k for m in run.metrics] == [0, 1] and [m.samples for m in run.metrics] == [s.n, s.n]


@pytest.mark.parametrize(
    ("after", "complete"),
    [("returning 5", True), ("done 5", True), ("paused 4", False), ("stopped 4", False), ("idle", False)],
)
def test_bag_experiment_states_tell_a_complete_trial_from_a_cut_one(tmp_path, after, complete):
    """In a bag the controller's own EXPERIMENT_STATE topic ends a trial: "returning k+1" or
    "done k+1" after a complete one; "paused k", "stopped k" or "idle" after one cut short."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    types = plain_types()
    path = tmp_path / "bag"
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        state = w.add_connection(
            topics.EXPERIMENT_STATE.name, topics.EXPERIMENT_STATE.type, typestore=types.store
        )
        ee = w.add_connection(topics.EE_MEASURED.name, topics.EE_MEASURED.type, typestore=types.store)
        eed = w.add_connection(topics.EE_DESIRED.name, topics.EE_DESIRED.type, typestore=types.store)
        w.write(state, 0, types.serialize(convert.string_msg("running 4")))
        for i in range(20):
            t = 1_000_000 * (i + 1)
            w.write(ee, t, types.serialize(convert.point_stamped_msg(t, np.zeros(3), ns=True)))
            w.write(eed, t, types.serialize(convert.point_stamped_msg(t, np.ones(3) * 1e-3, ns=True)))
        w.write(state, 25_000_000, types.serialize(convert.string_msg(after)))
    log = read_log(path)
    assert log.iterations == [(4, complete)] and len(log.trials[0]) == 20


def test_trials_without_steps_between_trials_with_steps_are_no_crash(tmp_path):
    """Trials begun and ended without a step (stopped at once) leave no empty arrays behind
    that a later trial trips over."""
    from ltdm_control.analysis import analyze

    path = tmp_path / "empty.mcap"
    rng = np.random.default_rng(4)
    with Recorder(path) as rec:
        for k, steps in enumerate((100, 0, 0, 50)):
            t0 = 1.0 * k
            rec.begin_iteration(k, t0)
            for i in range(steps):
                rec.write_step(t0 + i * 1e-3, **_step(rng))
            rec.end_iteration(k, t0 + 0.2)
    log = read_log(path)
    assert [len(tr) for tr in log.trials] == [100, 0, 0, 50]
    (run,) = analyze([path]).runs
    assert [m.k for m in run.metrics] == [0, 3]


def test_a_trial_without_valid_hand_samples_is_reported_and_the_others_analysed(tmp_path):
    from ltdm_control.analysis import analyze

    path = tmp_path / "lost_marker.mcap"
    rng = np.random.default_rng(6)
    with Recorder(path) as rec:
        for k in range(3):
            rec.begin_iteration(k, 1.0 * k)
            for i in range(40):
                step = _step(rng)
                if k == 1:
                    step["ee"] = np.full(3, np.nan)  # the hand's sensor lost for the whole trial
                rec.write_step(1.0 * k + i * 1e-3, **step)
            rec.end_iteration(k, 1.0 * k + 0.05)
    (run,) = analyze([path]).runs
    assert [m.samples for m in run.metrics] == [40, 0, 40]
    assert np.isnan(run.metrics[1].mean_mm) and np.isfinite(run.metrics[2].mean_mm)


def test_close_after_a_failed_write_closes_the_file(tmp_path):
    """A write error (the disk full) is raised by close() too, and the file is closed all the same."""
    path = tmp_path / "full.mcap"
    rng = np.random.default_rng(8)
    rec = Recorder(path, chunk_size=16 * 1024)
    fd = rec._f.fileno()
    full = os.open("/dev/full", os.O_WRONLY)  # every write: ENOSPC
    try:
        os.dup2(full, fd)
    finally:
        os.close(full)
    rec.begin_iteration(0, 0.0)
    with pytest.raises(ControlError, match="writing the log failed"):
        for i in range(5000):
            rec.write_step(i * 1e-3, **_step(rng))
        rec.sync()
    with pytest.raises(ControlError, match="writing the log failed"):
        rec.close()
    assert rec._f.closed
    with pytest.raises(OSError):
        os.fstat(fd)  # the descriptor is gone, not left open
    rec.close()  # a second close is a no-op


def test_a_log_without_its_summary_section_reads_as_truncated(tmp_path, log_file):
    """DataEnd reached the file, the summary and the footer did not: the trials are all there,
    and the log says it was cut."""
    whole, expected = log_file
    data = whole.read_bytes()
    data_end = data.rindex(bytes([0x0F]) + (4).to_bytes(8, "little") + bytes(4))
    for cut in (data_end + 13, data_end + 13 + 50, len(data) - 1):
        part = tmp_path / f"cut{cut}.mcap"
        part.write_bytes(data[:cut])
        log = read_log(part)
        assert log.truncated, cut
        _check_trials(log, expected)
    assert not read_log(whole).truncated


@pytest.mark.parametrize("wall_clock", [False, True], ids=["sim-time bag", "wall-clock bag"])
def test_bag_log_times_on_another_clock_than_the_stamps_still_cut_the_trials_right(tmp_path, wall_clock):
    """`ros2 bag record` logs receive times: on the wall clock (without --use-sim-time), while the
    lock-step sim stamps its messages with sim time running 4x faster; with --use-sim-time, later
    than the stamp by the delivery latency. The experiment states and the headerless command
    land on the stamp axis at the sample they were sent for. As the controller node sends them:
    its summary and next state only after the learning update, ``hold`` periods after the trial's
    last sample (the arm held meanwhile, the desired point still sent); the trial is its summary's
    ``samples`` from its start. (Without the summary, the state ends the trial: see
    test_bag_trial_ends.py.)"""
    from rosbags.rosbag2 import StoragePlugin, Writer

    types = plain_types()
    wall0 = 1_765_000_000 * 10**9 if wall_clock else 0
    rate = 0.25 if wall_clock else 1.0  # wall s per sim s

    def log_time(stamp, extra_us):
        return int(wall0 + stamp * rate + 300_000 + extra_us * 1000)  # + 0.3 ms latency

    path = tmp_path / "bag"
    n, hold, expected = 200, 17, {}
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = {
            tp.name: w.add_connection(tp.name, tp.type, typestore=types.store)
            for tp in (
                topics.EE_MEASURED,
                topics.EE_DESIRED,
                topics.TENSION_COMMAND,
                topics.EXPERIMENT_STATE,
                topics.ITERATION,
            )
        }

        def put(topic, stamp, extra_us, msg):
            w.write(c[topic.name], log_time(stamp, extra_us), types.serialize(msg))

        t = 0
        for k in range(2):
            for i in range(2 * n + hold):  # the return phase, the trial, the learning update's hold
                t += 1_000_000
                put(topics.EE_MEASURED, t, 0, convert.point_stamped_msg(t, np.full(3, t * 1e-12), ns=True))
                # the controller's state, while it answers the sample t, before the command
                if i == n:
                    put(topics.EXPERIMENT_STATE, t, 20, convert.string_msg(f"running {k}"))
                if i == 2 * n + hold - 1:  # the update done: the summary, then the next state
                    row = np.array([k, 1.0, 1.0, 1.0, 0.1, n], dtype=float)
                    put(topics.ITERATION, t, 10, convert.float_array_msg(row, "iteration", 6, types=types))
                    put(topics.EXPERIMENT_STATE, t, 20, convert.string_msg(f"returning {k + 1}"))
                cmd = np.full(15, 3.0 + (t // 1_000_000) % 100)
                put(topics.TENSION_COMMAND, t, 40, convert.tension_command_msg(cmd))
                if i >= n:  # the desired point: from the trial's first answer to the state's
                    put(topics.EE_DESIRED, t, 41, convert.point_stamped_msg(t, np.zeros(3), ns=True))
                if n <= i < 2 * n:
                    expected.setdefault(k, []).append((t, cmd))
    log = read_log(path)
    assert log.iterations == [(0, True), (1, True)]
    for tr in log.trials:
        rows = expected[tr.k]
        assert len(tr) == n, (tr.k, len(tr))
        np.testing.assert_allclose(tr.t, [t * 1e-9 for t, _ in rows], rtol=0, atol=1e-12)
        np.testing.assert_array_equal(tr.command, np.array([cmd for _, cmd in rows]))
        assert tr.end_ns == rows[-1][0] and tr.summary["samples"] == n


def test_a_log_cut_before_its_first_chunk_says_so(tmp_path, log_file):
    whole, _ = log_file
    data = whole.read_bytes()
    first_chunk = data.index(bytes([0x06]), 8)
    part = tmp_path / "head.mcap"
    part.write_bytes(data[: first_chunk + 20])
    with pytest.raises(ControlError, match=r"no messages on .* \(the file is truncated"):
        read_log(part)


def test_steps_and_trial_records_given_in_seconds_get_the_same_nearest_ns(tmp_path):
    """Steps were stamped rint(t * 1e9) and the trial records ns_from_sec(t): past ~1e4 s of sim
    time (a long study) the two differ by 1 ns for some t, and a trial's first step could sit 1 ns
    before its own start. Every record's stamp is now the nearest ns of t's exact value."""
    from mcap.reader import make_reader

    rng = np.random.default_rng(4)
    starts = np.sort(rng.uniform(1e4, 1e6, 40))  # trial starts (s) where t * 1e9 rounds wrong at times
    path = tmp_path / "long.mcap"
    with Recorder(path) as rec:
        for k, t0 in enumerate(starts):
            rec.begin_iteration(k, t0)
            for i in range(3):
                rec.write_step(t0 + i * arm.CONTROL_PERIOD, **_step(rng))
            rec.end_iteration(k, t0 + 3 * arm.CONTROL_PERIOD, summary=_summary(k))
    steps, states = [], []
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            if channel.topic == topics.JOINT_STATES.name:
                steps.append(message.log_time)
            elif channel.topic == topics.EXPERIMENT_STATE.name:
                states.append(message.log_time)  # "running k", "done k"
    ts = [t0 + i * arm.CONTROL_PERIOD for t0 in starts for i in range(3)]
    want = [convert.ns_from_sec(t) for t in ts]
    assert steps == want
    assert steps[::3] == states[::2]  # each trial's first step is at its start, to the ns
    assert any(round(t * 1e9) != n for t, n in zip(ts, want, strict=True))  # where the old rule was off


@pytest.mark.parametrize("replaced", [False, True])
def test_a_log_moved_while_it_is_written_gets_its_own_summary_crc(tmp_path, replaced):
    """close() read the summary back *by the log's path* for the footer's CRC: a log moved (or
    its folder renamed) mid-run failed with "No such file" although every write had succeeded,
    and another file made at the old path gave the footer a CRC over that file's bytes, so the
    finished log read as damaged. The CRC now comes from the bytes written."""
    from mcap.reader import make_reader

    path, moved = tmp_path / "run.mcap", tmp_path / "moved.mcap"
    rng = np.random.default_rng(3)
    with Recorder(path, metadata={"test": "moved"}) as rec:
        rec.begin_iteration(0, 0.0)
        for i in range(200):
            rec.write_step(i * arm.CONTROL_PERIOD, **_step(rng))
        os.rename(path, moved)
        if replaced:
            path.write_bytes(b"another file at the old path " * 4000)
        rec.end_iteration(0, 200 * arm.CONTROL_PERIOD, summary=_summary(0))
    log = read_log(moved)
    assert not log.truncated and not log.damaged, log.damaged
    (trial,) = log.trials
    assert trial.complete and len(trial.t) == 200
    with open(moved, "rb") as f:  # an independent reader, checking the CRCs
        reader = make_reader(f, validate_crcs=True)
        assert reader.get_summary() is not None
        assert sum(1 for _ in reader.iter_messages()) > 200


@pytest.mark.parametrize("finished", [True, False])
def test_a_changed_byte_in_a_metadata_record_is_damage_not_another_parameter(tmp_path, finished):
    """MCAP gives metadata records no CRC: a byte changed in the run's parameters ("payload": 0.0
    read as 2.0) read back without a word, and `ltdm replay` would have run the other payload.
    Each record the Recorder writes has its crc32 entry now; the reader checks it, says the
    record is damaged and does not use it (independent readers see one more string entry)."""
    from mcap.reader import make_reader

    with Recorder(tmp_path / "params.mcap", metadata={"sim_params": {"payload": 0.0}, "note": "x"}) as rec:
        rec.begin_iteration(0, 0.0)
        for i in range(50):
            rec.write_step(i * arm.CONTROL_PERIOD, **_step(np.random.default_rng(1)))
        rec.end_iteration(0, 50 * arm.CONTROL_PERIOD, summary=_summary(0))
    path = tmp_path / "params.mcap"
    good = read_log(path)
    assert not good.damaged and json.loads(good.experiment["sim_params"]) == {"payload": 0.0}
    with open(path, "rb") as f:
        (meta,) = [r for r in make_reader(f).iter_metadata() if r.name == "ltdm_experiment"]
    assert set(meta.metadata) >= {"sim_params", "note", "crc32"}
    data = bytearray(path.read_bytes())
    if not finished:  # a killed run's file: no summary, no footer
        data = data[: data.rindex(b"\x0f\x04\x00\x00\x00\x00\x00\x00\x00")]
    at = data.index(b'"payload": 0.0')
    data[at + len(b'"payload": ')] = ord("2")
    path.write_bytes(bytes(data))
    bad = read_log(path, strict=False)
    assert "sim_params" not in bad.experiment  # not the changed value
    (hit,) = [d for d in bad.damaged if d.kind == "metadata"]
    assert "crc32" in hit.text() and "does not match" in hit.text(), hit.text()
    (trial,) = bad.trials
    assert trial.complete  # the data itself is intact
    # the key itself changed (crc32 -> crc3x): read unchecked as an old log's record, it took
    # the next changed digit for a parameter; an ltdm-log 2 file has the key in every record
    renamed = bytearray(path.read_bytes())
    renamed[at + len(b'"payload": ')] = ord("0")  # the value back, then the key's last letter
    key = renamed.index(b"crc32", renamed.index(b"ltdm_experiment"))
    renamed[key + 4] = ord("x")
    path.write_bytes(bytes(renamed))
    bad = read_log(path, strict=False)
    assert "sim_params" not in bad.experiment and "crc3x" not in bad.experiment
    (hit,) = [d for d in bad.damaged if d.kind == "metadata"]
    assert "it has no crc32 entry, which every record of an ltdm-log 2 log has" in hit.text(), hit.text()
