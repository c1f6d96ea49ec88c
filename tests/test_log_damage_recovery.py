"""Damage an unfinished log (a killed run's: no DataEnd, summary or footer) byte by byte and read
it back: what was written and is intact is read, what was lost is said, never as a silent
truncation.

1. a damaged length field of a chunk or of a trial's ``ltdm_iteration`` metadata record is read
   past by the record's own sizes: every trial is read and scored, the damage listed (nothing
   lost); bytes that put the walk out of step are damage "from byte N to M", and the trial
   after them is still read and scored;
2. a damaged message index (its entries' length, its opcode, its length field) loses nothing:
   it holds no data, and the chunk after it reads;
3. a file cut in the middle of a chunk says where ("truncated at byte N, in a chunk from
   t = ... s") and keeps the whole records of the part of the chunk it has;
4. ``ltdm replay`` of a log damaged in one trial replays another, undamaged one, and refuses
   the damaged one, saying why;
5. the run's header counts a record of an unknown opcode once as a "record".

Each test writes its own small log (``Recorder``: 2 trials of 1000 steps, ~3 chunks each).
"""

import struct

import numpy as np
import pytest
from conftest import write_random_log
from ltdm_control.analysis import analyze
from ltdm_control.logread import LogStream, read_log

from ltdm_control import ControlError

TRIALS, STEPS = 2, 1000
CHUNK = 1024 * 1024  # uncompressed bytes: ~3 chunks per trial, each of several zstd blocks
T0 = 5.0  # s between trial starts


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """{compression: (intact finished file's bytes, its records [(offset, opcode, length)] up to
    DataEnd, {k: intact trial})}."""
    out = {}
    for comp in ("zstd", ""):
        path = tmp_path_factory.mktemp("recovery") / f"run_{comp or 'plain'}.mcap"
        _write(path, comp)
        data = path.read_bytes()
        out[comp] = (data, _records(data), {tr.k: tr for tr in read_log(path).trials})
    return out


_LOG = dict(trials=TRIALS, steps=STEPS, chunk_size=CHUNK, t0=T0)


def _write(path, compression):
    """A finished Recorder log of TRIALS trials of STEPS steps (random values)."""
    write_random_log(path, compression=compression, **_LOG, seed=3, metadata={"controller": "ddilc"})


def _records(data):
    """[(offset, opcode, body length)] of the data-section records, DataEnd last."""
    out, pos = [], 8
    while True:
        op, length = struct.unpack_from("<BQ", data, pos)
        out.append((pos, op, length))
        if op == 0x0F:
            return out
        pos += 9 + length


def _of_trial(recs, k, op):
    """The offsets of the records of opcode ``op`` of trial ``k`` (its chunks, their message
    indexes, its ``ltdm_iteration`` record: those after trial k-1's record, up to its own)."""
    metas = [p for p, o, _n in recs if o == 0x0C]
    first_chunk = next(p for p, o, _n in recs if o == 0x06)
    bounds = [first_chunk] + [p for p in metas if p > first_chunk]
    lo, hi = bounds[k], bounds[k + 1]
    return [p for p, o, _n in recs if o == op and lo <= p <= hi]


def _unfinished(tmp_path, data, recs, edits=(), cut=None, name="unf.mcap"):
    """A killed run's copy: ``data`` up to its DataEnd (or ``cut``), ``edits`` [(offset, XOR
    mask or bytes to write there)] applied."""
    blob = bytearray(data[: recs[-1][0] if cut is None else cut])
    for at, what in edits:
        if isinstance(what, int):
            blob[at] ^= what
        else:
            blob[at : at + len(what)] = what
    path = tmp_path / name
    path.write_bytes(bytes(blob))
    return path


def _same(trial, ref):
    for f in ("stamp_ns", "ee", "q", "tension", "command", "activation"):
        np.testing.assert_array_equal(getattr(trial, f), getattr(ref, f), err_msg=f"k={trial.k} {f}")


def _all_read_and_scored(path, intact):
    """Every trial read whole and complete, and ``ltdm analyze`` scores them all; the report."""
    stream = LogStream(path)
    trials = list(stream)
    assert [(tr.k, tr.complete) for tr in trials] == [(k, True) for k in range(TRIALS)], [
        (tr.k, tr.complete, tr.reason) for tr in trials
    ]
    for tr in trials:
        _same(tr, intact[tr.k])
        assert tr.summary is not None and tr.summary["mean_mm"] == tr.k + 1.0
    report = analyze(path)
    (run,) = report.runs
    assert [m.k for m in run.metrics] == list(range(TRIALS)) and run.cut_short == []
    return stream, report


# ------------------------------------------------------------------ 1. damaged length fields


@pytest.mark.parametrize(
    "byte, mask",
    [(2, 0x44), (3, 0x01), (6, 0x10)],  # into the next records' bytes, shorter/longer, past the end
)
def test_a_damaged_chunk_length_in_an_unfinished_log_loses_no_trial(logs, tmp_path, byte, mask):
    data, recs, intact = logs["zstd"]
    at = _of_trial(recs, 0, 0x06)[-1]  # trial 0's last chunk: trial 1 after it
    path = _unfinished(tmp_path, data, recs, [(at + byte, mask)])
    stream, report = _all_read_and_scored(path, intact)
    (d,) = stream.damaged
    assert (d.kind, d.offset, d.lost) == ("chunk", at, False), d
    assert d.reason.startswith("its length field says ") and "read by those" in d.reason, d
    assert stream.truncated and stream.truncation == ""
    assert len(read_log(path).complete_trials()) == TRIALS  # strict: nothing was lost
    assert f"   damaged: chunk at byte {at}: its length field says " in report.table()


def test_a_damaged_iteration_record_length_in_an_unfinished_log_is_read_by_its_name_and_map(logs, tmp_path):
    data, recs, intact = logs["zstd"]
    (at,) = _of_trial(recs, 0, 0x0C)[-1:]  # trial 0's ltdm_iteration record
    path = _unfinished(tmp_path, data, recs, [(at + 1, 0x04)])
    stream, _report = _all_read_and_scored(path, intact)
    (d,) = stream.damaged
    assert (d.kind, d.offset, d.lost) == ("metadata", at, False) and "name and map" in d.reason, d
    assert [int(r["k"]) for r in stream.metadata["ltdm_iteration"]] == [0, 1]


def test_bytes_that_put_the_walk_out_of_step_are_damage_from_byte_to_byte_not_a_truncation(logs, tmp_path):
    """Trial 0's ltdm_iteration record overwritten from its opcode on (no record there, a length
    past the file's end): the walk scans on to trial 1's first chunk, says the bytes in between
    are damaged, and trial 1 is read and scored."""
    data, recs, intact = logs["zstd"]
    (at,) = _of_trial(recs, 0, 0x0C)[-1:]
    nxt = _of_trial(recs, 1, 0x06)[0]
    path = _unfinished(tmp_path, data, recs, [(at, b"\xff" * 16)])
    stream, report = _all_read_and_scored(path, intact)
    (d,) = stream.damaged
    assert d.offset == at and d.lost and f"log damaged from byte {at} to {nxt}" in d.reason, d
    assert d.start_ns is not None and d.end_ns is not None  # between the trials' data
    table = report.table()
    assert f"({path}, 2 iterations, truncated, damaged: 1 record (opcode 0xff) lost)" in table, table
    assert f"   damaged: record (opcode 0xff) at byte {at} (t = " in table


# ------------------------------------------------------------------ 2. a damaged message index


@pytest.mark.parametrize(
    "where, mask",
    [(11, 0x10), (0, 0x34), (2, 0x01)],  # its entries' length, its opcode (0x33), its length field
)
def test_a_damaged_message_index_in_an_unfinished_log_loses_nothing(logs, tmp_path, where, mask):
    data, recs, intact = logs["zstd"]
    at = _of_trial(recs, 0, 0x07)[0]  # after trial 0's first chunk: in the middle of the trial
    path = _unfinished(tmp_path, data, recs, [(at + where, mask)])
    stream, _report = _all_read_and_scored(path, intact)
    (d,) = stream.damaged
    assert (d.kind, d.offset, d.lost) == ("message index", at, False), d
    assert "nothing lost" in d.reason
    assert len(read_log(path).complete_trials()) == TRIALS


@pytest.mark.parametrize("trial", [0, 1])
def test_a_size_that_runs_past_the_end_with_records_after_it_is_damage_not_the_cut(logs, tmp_path, trial):
    """A message index of an unfinished log whose length field and entries' size are both
    damaged (one byte deleted in a review's case), the entries' size running past the file's
    end: that was taken as the cut, so every later trial silently vanished. Records that check
    after it make it damage.
    (The trial the damaged index is in is still marked cut short: the bytes a resync passes
    over count as lost, even where they were only a message index; a known leftover.)"""
    data, recs, intact = logs["zstd"]
    small = {p for p, op, n in recs if op == 0x07 and n < 64}  # an index of one entry (a 31-byte record)
    at = next(p for p in _of_trial(recs, trial, 0x07) if p in small)
    blob = bytearray(data[: recs[-1][0]])
    blob[at + 1 : at + 9] = struct.pack("<Q", 1 << 56)  # its length field
    blob[at + 11 : at + 15] = struct.pack("<I", 0x80000006)  # its entries' size (after the channel id)
    path = tmp_path / "damaged.mcap"
    path.write_bytes(bytes(blob))
    log = read_log(path, strict=False)
    assert [t.k for t in log.trials] == list(range(TRIALS)), log.damaged
    for t in log.trials:
        assert len(t) == len(intact[t.k])  # every sample read
        if t.k != trial:
            assert t.complete
            _same(t, intact[t.k])
    assert log.truncation == "" and [d.offset for d in log.damaged] == [at], log.damaged


def _channel_at(data, recs, topic):
    """The byte offset of the channel record on ``topic`` in the data section."""
    for pos, op, _n in recs:
        if op == 0x04:
            (n,) = struct.unpack_from("<I", data, pos + 13)
            if data[pos + 17 : pos + 17 + n].decode() == topic:
                return pos
    raise AssertionError(f"no channel on {topic}")


@pytest.mark.parametrize("damage", ["topic", "id"])
def test_a_damaged_channel_record_in_an_unfinished_log_is_said_not_dropped_silently(logs, tmp_path, damage):
    """A flipped bit in a channel's topic name, or its id changed, parses cleanly: every message
    of that channel was dropped without a word (the experiment state's: the trials merged into
    one 'complete' trial). A Recorder log's channel on a topic none of its own, or messages on
    an id no channel declares, is damage now: the trials from there on are cut short."""
    data, recs, _intact = logs["zstd"]
    at = _channel_at(data, recs, "/ltdm/experiment/state")
    where = at + 17 + 6 if damage == "topic" else at + 9  # a letter of its topic; its id's low byte
    path = _unfinished(tmp_path, data, recs, [(where, 0x10)])
    log = read_log(path, strict=False)
    assert log.trials and not any(t.complete for t in log.trials), [(t.k, t.complete) for t in log.trials]
    (d,) = [d for d in log.damaged if d.kind == "channel"]
    assert d.lost and d.end_ns is None
    assert ("none of its topics" if damage == "topic" else "which no channel record declares") in d.reason
    with pytest.raises(ControlError, match="channel"):
        read_log(path)


# ------------------------------------------------------------------ 3. cut in a chunk


@pytest.mark.parametrize("compression", ["zstd", ""])
def test_a_log_cut_in_a_chunk_says_where_and_keeps_its_whole_records(logs, tmp_path, compression):
    data, recs, intact = logs[compression]
    at = _of_trial(recs, 1, 0x06)[1]  # trial 1's second chunk
    length = next(n for p, _o, n in recs if p == at)
    cut = at + (9 + length) * 3 // 4
    before = list(LogStream(_unfinished(tmp_path, data, recs, cut=at, name="at.mcap")))
    path = _unfinished(tmp_path, data, recs, cut=cut)
    stream = LogStream(path)
    trials = list(stream)
    assert [(tr.k, tr.complete) for tr in trials] == [(0, True), (1, False)]
    _same(trials[0], intact[0])
    tr, ref, upto = trials[1], intact[1], len(before[1])
    assert upto < len(tr) < len(ref), (upto, len(tr), len(ref))  # more than the chunks before it
    np.testing.assert_array_equal(tr.stamp_ns, ref.stamp_ns[: len(tr)])  # and only what was written
    np.testing.assert_array_equal(tr.ee, ref.ee[: len(tr)])
    assert stream.truncated and stream.damaged == []
    assert stream.truncation.startswith(f"truncated at byte {cut}, in a chunk from t = 5."), stream.truncation
    assert "read, those after lost" in stream.truncation
    assert f"   {stream.truncation}" in analyze(path).table()


def test_a_log_whose_states_were_all_lost_is_no_complete_trial(logs, tmp_path):
    """The first chunk (with "running 0") fails its CRC and the file ends before any other state:
    no state is read, so the log is one trial, and it overlaps the lost chunk: cut short, not
    complete with the samples of the chunk after it."""
    data, recs, _intact = logs["zstd"]
    first, second = _of_trial(recs, 0, 0x06)[:2]
    length = next(n for p, _o, n in recs if p == first)
    cut = next(p for p, o, _n in recs if o == 0x07 and p > second)  # after the second chunk, whole
    path = _unfinished(tmp_path, data, recs, [(first + 9 + length // 2, 0x01)], cut=cut)
    (tr,) = list(LogStream(path))
    assert not tr.complete and tr.reason.startswith(f"log damaged: chunk at byte {first} "), tr.reason


# ------------------------------------------------------------------ 4. replay of a damaged log


def test_replay_takes_an_undamaged_iteration_of_a_damaged_log_and_refuses_the_damaged_one(tmp_path, capsys):
    pytest.importorskip("mujoco")
    from pathlib import Path

    from ltdm_bringup.cli import main

    demo = Path(__file__).resolve().parents[1] / "ltdm_bringup" / "ltdm_bringup" / "config" / "demo.yaml"
    short = ["--config", str(demo), "--set", "trajectory.duration=1.0", "experiment.return_mode=reset"]
    log = tmp_path / "run.mcap"
    assert main(["run", "--iterations", "2", "--out", str(log), *short]) == 0
    data = log.read_bytes()
    recs = _records(data)
    at = _of_trial(recs, 0, 0x06)[0]
    length = next(n for p, _o, n in recs if p == at)
    bad = tmp_path / "bad.mcap"
    blob = bytearray(data)
    blob[at + 9 + length // 2] ^= 0x01  # trial 0's chunk fails its CRC
    bad.write_bytes(bytes(blob))
    capsys.readouterr()
    assert main(["replay", str(bad), "--iteration", "1", "--out", str(tmp_path / "r1.mcap")]) == 0
    (tr,) = read_log(tmp_path / "r1.mcap").complete_trials()
    assert tr.summary is not None
    capsys.readouterr()
    assert main(["replay", str(bad), "--iteration", "0", "--out", str(tmp_path / "r0.mcap")]) == 2
    err = capsys.readouterr().err
    assert f"no complete iteration 0: it was cut short (log damaged: chunk at byte {at} " in err, err
    assert "(complete: 1)" in err and not (tmp_path / "r0.mcap").exists()


# ------------------------------------------------------------------ 5. the header's count


def test_the_runs_header_counts_records_of_no_known_kind_once_as_records(tmp_path):
    from ltdm_control.analysis import _damage_note
    from ltdm_control.logread import Damage, Log

    damaged = [Damage(10, "record (opcode 0xd7)", "x"), Damage(20, "record", "y"), Damage(30, "record", "z")]
    damaged += [
        Damage(40, "metadata", "w"),
        Damage(50, "chunk", "v"),
        Damage(60, "message index", "u", lost=False),
    ]
    log = Log(path=tmp_path / "x.mcap", trials=[], damaged=damaged)
    assert (
        _damage_note(log) == ", damaged: 1 record (opcode 0xd7), 2 records, 1 metadata record, 1 chunk lost"
    )
