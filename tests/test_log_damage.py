"""Damaged logs: what the reader recovers, judged by mcap's own reader.

Small Recorder logs (three trials, chunks of a few steps) are damaged byte by byte, read back
with ``LogStream`` / ``read_log`` / ``analyze``, and checked against what mcap's reader
(``mcap.reader.make_reader``, which finds the chunks by its summary's chunk indexes) decodes
of the intact file, leaving out the chunks the damage made unreadable:

1. a chunk whose opcode byte is damaged is read by its chunk index (an unfinished copy, with
   no summary, says the chunk is lost instead of skipping it silently);
2. a damaged record-length field is no truncation of a finished file: every chunk is read;
3. one flipped byte in a metadata record or a chunk header is a ControlError naming the file,
   the record and its byte offset (``read_log``, strict) or is passed over (``LogStream``),
   never a traceback;
4. a damaged data-section channel record gives way to the summary's copy;
5. a chunk that fails its CRC is passed over: the trials elsewhere are read, the trial it
   belongs to is cut short ("log damaged: ..."), ``ltdm analyze`` says so and exits 0;

and a seeded fuzz of single-byte changes outside the chunks' payloads gives a ControlError or
a read whose complete trials are the intact file's, nothing else.
"""

import random
import struct
from dataclasses import dataclass

import numpy as np
import pytest
from conftest import write_random_log
from ltdm_control.analysis import analyze
from ltdm_control.logread import Damage, LogStream, read_log
from ltdm_control.recording import Recorder

from ltdm_control import ControlError
from ltdm_msgs_py import arm, topics

TRIALS, STEPS = 3, 100
CHUNK = 32 * 1024  # uncompressed bytes: ~16 steps, so ~7 chunks per trial
T0 = 10.0  # s between trial starts


_LOG = dict(trials=TRIALS, steps=STEPS, chunk_size=CHUNK, t0=T0)


def _write(path, compression="zstd"):
    """A finished Recorder log of TRIALS trials of STEPS steps (random values)."""
    write_random_log(
        path, compression=compression, **_LOG, seed=7, metadata={"controller": "ddilc", "model": "test"}
    )


@dataclass
class Layout:
    """Where a log's records are: ``records`` [(byte offset, opcode, body length)] of its data
    section up to DataEnd, in order; ``summary_start`` (byte) and the file's ``size``."""

    records: list[tuple[int, int, int]]
    summary_start: int
    size: int

    def of(self, op):
        """[(offset, body length)] of the data-section records of opcode ``op``."""
        return [(p, n) for p, o, n in self.records if o == op]

    @property
    def data_end(self):
        """The byte offset of the DataEnd record (an unfinished copy ends there)."""
        return self.of(0x0F)[0][0]


def _layout(data):
    records, pos = [], 8
    while True:
        op, length = struct.unpack_from("<BQ", data, pos)
        records.append((pos, op, length))
        pos += 9 + length
        if op == 0x0F:
            return Layout(records, pos, len(data))


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """{compression: (path, bytes, Layout, mcap's decode of it)} of the intact logs."""
    out = {}
    for comp in ("zstd", ""):
        path = tmp_path_factory.mktemp("damage") / f"run_{comp or 'plain'}.mcap"
        _write(path, comp)
        data = path.read_bytes()
        out[comp] = (path, data, _layout(data), _mcap_decode(path))
    return out


# ------------------------------------------------------------------ the independent judge


def _mcap_decode(path):
    """What mcap's reader decodes of ``path``: ([(topic, log time ns, decoded message)] in log-time
    order, [(name, {key: value})] of its metadata, {chunk offset: (message start, end ns)} of
    its summary's chunk indexes)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        chunks = {
            ci.chunk_start_offset: (ci.message_start_time, ci.message_end_time)
            for ci in reader.get_summary().chunk_indexes
        }
        decoded = reader.iter_decoded_messages(log_time_order=True)
        msgs = [(ch.topic, m.log_time, d) for _s, ch, m, d in decoded]
        meta = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
    return msgs, meta, chunks


def _messages(decoded):
    """The messages of an mcap decode as [(topic, log time ns, text of the message)]."""
    return [(topic, t, repr(m)) for topic, t, m in decoded[0]]


def _stamp(msg):
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def _judge(decoded, lost=()):
    """The trials of an mcap decode, without the messages of the chunks at the offsets ``lost``:
    ({k: {"start", "end" (ns, from its ltdm_iteration record), "stamp" (N,) ns, "ee" (N, 3),
    "q" (N, 7), "tension" (N, 15), "command" (N, 15)}}, [(first, last ns) of each lost chunk])."""
    msgs, meta, chunks = decoded
    gone = [chunks[off] for off in lost]
    keep = [(topic, t, m) for topic, t, m in msgs if not any(a <= t <= b for a, b in gone)]
    by_stamp = {}
    for topic, t, m in keep:
        if topic == topics.JOINT_STATES.name:
            by_stamp.setdefault(_stamp(m), {})["q"] = list(m.position)
        elif topic == topics.MUSCLE_STATES.name:
            by_stamp.setdefault(_stamp(m), {})["tension"] = list(m.effort)
        elif topic == topics.TENSION_COMMAND.name:
            by_stamp.setdefault(t, {})["command"] = list(m.data)
    hand = topics.EE_MEASURED.name
    ee = [(_stamp(m), [m.point.x, m.point.y, m.point.z]) for tp, _t, m in keep if tp == hand]
    trials = {}
    for name, rec in meta:
        if name != "ltdm_iteration":
            continue
        k, s, e = int(rec["k"]), int(rec["start_ns"]), int(rec["end_ns"])
        rows = [(st, p) for st, p in ee if s <= st <= e]
        trials[k] = {
            "start": s,
            "end": e,
            "stamp": np.array([st for st, _ in rows], np.int64),
            "ee": np.array([p for _, p in rows]).reshape(-1, 3),
            **{
                f: np.array([by_stamp[st][f] for st, _ in rows]).reshape(len(rows), -1)
                for f in ("q", "tension", "command")
            },
        }
    return trials, gone


def _check(trials, judged):
    """The trials read are the judge's: every trial (also a damaged one), the same samples; a
    trial is complete iff no lost chunk's time overlaps it, and else says the log is damaged."""
    want, gone = judged
    got = {tr.k: tr for tr in trials}
    assert sorted(got) == sorted(want), (sorted(got), sorted(want))
    for k, w in want.items():
        tr = got[k]
        damaged = any(a <= w["end"] and b >= w["start"] for a, b in gone)
        assert tr.complete == (not damaged), (k, tr.complete, tr.reason)
        if damaged:
            assert tr.reason.startswith("log damaged: "), tr.reason
        else:
            assert tr.reason == "" and tr.summary is not None and tr.summary["mean_mm"] == k + 1.0
        np.testing.assert_array_equal(tr.stamp_ns, w["stamp"], err_msg=f"k={k}")
        for f in ("ee", "q", "tension", "command"):
            np.testing.assert_array_equal(getattr(tr, f), w[f], err_msg=f"k={k} {f}")


def _damaged(tmp_path, data, edits, name="bad.mcap", cut=None):
    """A copy of ``data`` with ``edits`` [(offset, XOR mask)] applied (and cut at ``cut``)."""
    blob = bytearray(data)
    for at, mask in edits:
        blob[at] ^= mask
    path = tmp_path / name
    path.write_bytes(bytes(blob[:cut]))
    return path


def _read(path, **kw):
    stream = LogStream(path, **kw)
    return stream, list(stream)


def _chunk_of_trial(lay, k, which):
    """The offset of the first / a middle / the last chunk of trial ``k`` (by the Recorder's
    order: every trial's chunks, then its ltdm_iteration metadata record)."""
    per, cur = [[]], 0
    for p, o, _n in lay.records:
        if o == 0x06:
            per[cur].append(p)
        elif o == 0x0C and per[cur]:  # a trial's metadata record follows its last chunk
            cur += 1
            per.append([])
    chunks = per[k]
    assert len(chunks) >= 3, chunks
    return {"first": chunks[0], "middle": chunks[len(chunks) // 2], "last": chunks[-1]}[which]


# ------------------------------------------------------------------ 1. a damaged opcode


@pytest.mark.parametrize("new_op", [0x0A, 0x07, 0x00])
@pytest.mark.parametrize("which", ["first", "middle"])
def test_a_chunk_whose_opcode_is_damaged_is_read_by_its_chunk_index(logs, tmp_path, new_op, which):
    _path, data, lay, decoded = logs["zstd"]
    at = _chunk_of_trial(lay, 1, which)
    bad = _damaged(tmp_path, data, [(at, 0x06 ^ new_op)])
    stream, trials = _read(bad)
    _check(trials, _judge(decoded))  # nothing lost
    (d,) = stream.damaged
    assert (d.kind, d.offset, d.lost) == ("chunk", at, False) and "opcode" in d.reason, d
    assert not stream.truncated
    assert len(read_log(bad).complete_trials()) == TRIALS  # strict: nothing was lost
    # without the summary (an unfinished copy) the chunk is lost, and said so, not skipped
    cut = _damaged(tmp_path, data, [(at, 0x06 ^ new_op)], "cut.mcap", cut=lay.data_end)
    stream, trials = _read(cut)
    assert stream.truncated and [x.offset for x in stream.damaged] == [at] and stream.damaged[0].lost
    _check(trials, _judge(decoded, lost=[at]))


# ------------------------------------------------------------------ 2. a damaged length field


@pytest.mark.parametrize("byte, mask", [(1, 0x01), (1, 0x80), (7, 0x01), (8, 0x40)])
@pytest.mark.parametrize("which", ["first", "last"])
def test_a_damaged_chunk_length_is_no_truncation_of_a_finished_file(logs, tmp_path, byte, mask, which):
    _path, data, lay, decoded = logs["zstd"]
    at = _chunk_of_trial(lay, 1, which)
    bad = _damaged(tmp_path, data, [(at + byte, mask)])
    stream, trials = _read(bad)
    assert not stream.truncated
    _check(trials, _judge(decoded))
    (d,) = stream.damaged
    assert (d.kind, d.offset, d.lost) == ("chunk", at, False) and "length field" in d.reason, d
    if (byte, mask) == (1, 0x01):  # one byte more: mcap's reader too reads every message
        assert _messages(_mcap_decode(bad)) == _messages(decoded)


def test_a_damaged_metadata_length_is_read_by_its_metadata_index(logs, tmp_path):
    path, data, lay, decoded = logs["zstd"]
    at = lay.of(0x0C)[2][0]  # trial 0's ltdm_iteration record
    bad = _damaged(tmp_path, data, [(at + 1, 0x04)])  # its length field, 4 bytes longer
    stream, trials = _read(bad)
    _check(trials, _judge(decoded))
    assert not stream.truncated and len(stream.metadata["ltdm_iteration"]) == TRIALS  # read by its index
    (d,) = stream.damaged
    assert (d.kind, d.offset, d.lost) == ("metadata", at, False) and "length field" in d.reason


# ------------------------------------------------------------------ 3. never a traceback


def _meta_string_length(lay):
    at, _ = lay.of(0x0C)[2]  # trial 0's ltdm_iteration record: name, then the map's first key
    return at + 9 + 4 + len("ltdm_iteration") + 4 + 1, 0x08  # the first key's length, + 2 KiB


def _meta_utf8(lay):
    at, _ = lay.of(0x0C)[2]
    return at + 9 + 4 + len("ltdm_iteration") + 4 + 4, 0xFF  # the first key's first byte


def _chunk_compression_length(lay):
    at = _chunk_of_trial(lay, 1, "middle")
    return at + 9 + 28, 0x40  # the compression name's length


def _chunk_compression_name(lay):
    at = _chunk_of_trial(lay, 1, "middle")
    return at + 9 + 28 + 4, 0x20  # "zstd" -> "Zstd"


def _schema_name(lay):
    at, _ = lay.of(0x03)[0]
    return at + 9 + 2 + 4, 0x80  # the first byte of its type name: no UTF-8 any more


@pytest.mark.parametrize(
    "where, kind, lost",
    [
        (_meta_string_length, "metadata", True),
        (_meta_utf8, "metadata", True),
        (_chunk_compression_length, "chunk", False),
        (_chunk_compression_name, "chunk", False),
        (_schema_name, "schema", False),
    ],
)
def test_a_flipped_byte_in_a_record_is_a_control_error_or_passed_over(logs, tmp_path, where, kind, lost):
    _path, data, lay, decoded = logs["zstd"]
    at, mask = where(lay)
    record = max(p for p, _o, _n in lay.records if p <= at)
    bad = _damaged(tmp_path, data, [(at, mask)])
    stream, trials = _read(bad)
    _check(trials, _judge(decoded))  # a metadata record lost, or a copy stood in: no trial touched
    (d,) = stream.damaged
    assert (d.kind, d.offset, d.lost) == (kind, record, lost), d
    if lost:  # strict: a ControlError naming the file, the record and where it is
        with pytest.raises(ControlError, match=rf"^{bad}: {kind} at byte {record}: "):
            read_log(bad)
        assert len(stream.metadata["ltdm_iteration"]) == TRIALS - 1
    else:
        read_log(bad)
    # an unfinished copy (read record by record): no traceback either
    cut = _damaged(tmp_path, data, [(at, mask)], "cut.mcap", cut=lay.data_end)
    stream, trials = _read(cut)
    assert stream.truncated and [x.offset for x in stream.damaged] == [record]
    if kind == "chunk":  # no chunk index to read it by: lost, and its trial cut short
        _check(trials, _judge(decoded, lost=[record]))


# ------------------------------------------------------------------ 4. a damaged channel record


def test_a_damaged_channel_record_gives_way_to_the_summarys_copy(logs, tmp_path):
    _path, data, lay, decoded = logs["zstd"]
    name = topics.EE_MEASURED.name.encode()
    at = next(p for p, _n in lay.of(0x04) if data[p + 9 + 8 : p + 9 + 8 + len(name)] == name)
    bad = _damaged(tmp_path, data, [(at + 9 + 8 + 5, 0x20)])  # "/ltdm/end..." -> "/ltdM/end..."
    stream, trials = _read(bad)
    _check(trials, _judge(decoded))
    (d,) = stream.damaged
    assert (d.kind, d.offset, d.lost) == ("channel", at, False) and "summary's copy" in d.reason
    assert _messages(_mcap_decode(bad)) == _messages(decoded)  # mcap's reader takes the summary's too


# ------------------------------------------------------------------ 5. a chunk failing its CRC


def _flip_payload(data, at):
    """(offset, mask) of one bit in the middle of the chunk record at ``at``'s records."""
    (length,) = struct.unpack_from("<Q", data, at + 1)
    (clen,) = struct.unpack_from("<I", data, at + 9 + 28)
    start = at + 9 + 28 + 4 + clen + 8
    return start + (at + 9 + length - start) // 2, 0x01


@pytest.mark.parametrize("compression", ["zstd", ""])
@pytest.mark.parametrize("which", ["first", "middle", "last"])  # its "running 1" / steps / "done 1"
def test_a_chunk_failing_its_crc_is_passed_over_and_its_trial_cut_short(logs, tmp_path, compression, which):
    _path, data, lay, decoded = logs[compression]
    at = _chunk_of_trial(lay, 1, which)
    bad = _damaged(tmp_path, data, [_flip_payload(data, at)])
    stream, trials = _read(bad)
    _check(trials, _judge(decoded, lost=[at]))
    (d,) = stream.damaged
    assert isinstance(d, Damage) and (d.kind, d.offset, d.lost) == ("chunk", at, True)
    assert (d.start_ns, d.end_ns) == decoded[2][at]  # the chunk index's message times
    if compression == "":
        assert "fails its CRC check" in d.reason  # uncompressed, the CRC is the only check
    assert (1, False) in stream.iterations and not stream.truncated
    assert [tr.k for tr in trials if not tr.complete] == [1]
    # read_log is strict: the CRC's refusal, naming the file and the chunk
    with pytest.raises(ControlError, match=rf"^{bad}: chunk at byte {at} \(t = .*\): "):
        read_log(bad)
    log = read_log(bad, strict=False)
    assert log.damaged == [d] and [tr.complete for tr in log.trials] == [True, False, True]


def test_a_lost_chunk_is_in_ltdm_analyze_and_the_exit_status_is_0(logs, tmp_path):
    """As a truncated log: the intact trials scored, the header and a line saying what was
    lost where, the damaged trial listed cut short; exit status 0."""
    _path, data, lay, _decoded = logs["zstd"]
    at = _chunk_of_trial(lay, 1, "middle")
    bad = _damaged(tmp_path, data, [_flip_payload(data, at)])
    report = analyze(bad)
    (run,) = report.runs
    assert [m.k for m in run.metrics] == [0, 2] and [c.k for c in run.cut_short] == [1]
    table = report.table()
    assert f"== ddilc  ({bad}, 2 iterations, damaged: 1 chunk lost)" in table, table
    assert f"log damaged: chunk at byte {at} (t = 10." in run.cut_short[0].line()
    assert f"   damaged: chunk at byte {at} (t = 10." in table
    pytest.importorskip("mujoco")
    from ltdm_bringup.cli import main

    assert main(["analyze", str(bad)]) == 0


def test_a_log_whose_only_chunk_is_lost_is_listed_with_nothing_to_tabulate(tmp_path):
    """Nothing of the samples left: the trial (found by its ltdm_iteration record) is listed
    cut short by the damage, the error of a strict read says the file is damaged."""
    path = tmp_path / "one.mcap"
    with Recorder(path, metadata={"controller": "ddilc"}) as rec:  # 4 MB chunks: one
        rec.begin_iteration(0, 0.0)
        for i in range(50):
            rec.write_step(i * arm.CONTROL_PERIOD, q=np.zeros(7), dq=np.zeros(7), length=np.full(15, 0.3),
                           velocity=np.zeros(15), tension=np.full(15, 5.0), length_desired=np.full(15, 0.3),
                           command=np.full(15, 5.0), activation=np.zeros(15), ee=np.zeros(3),
                           ee_desired=np.zeros(3))  # fmt: skip
        rec.end_iteration(0, 50 * arm.CONTROL_PERIOD)
    data = path.read_bytes()
    ((at, _n),) = _layout(data).of(0x06)
    bad = _damaged(tmp_path, data, [_flip_payload(data, at)])
    report = analyze(bad)
    ((where, why),) = report.incomplete
    assert where == bad
    assert why.startswith(f"no complete trial (k=0 cut short: log damaged: chunk at byte {at} "), why
    assert f"== ddilc  ({bad}, damaged: 1 chunk lost): no complete trial" in report.table()
    with pytest.raises(ControlError, match=rf"no messages on .* \(the file is damaged: chunk at byte {at} "):
        read_log(bad, strict=False)


def test_an_unfinished_copy_with_a_chunk_failing_its_crc_keeps_the_truncation_and_the_rest(logs, tmp_path):
    """No summary: the chunk is lost from after the last message read before it to the next
    chunk read (its own header's times within that); the file is still read as truncated."""
    _path, data, lay, decoded = logs["zstd"]
    at = _chunk_of_trial(lay, 1, "middle")
    cut = _damaged(tmp_path, data, [_flip_payload(data, at)], cut=lay.data_end)
    stream, trials = _read(cut)
    assert stream.truncated
    _check(trials, _judge(decoded, lost=[at]))
    (d,) = stream.damaged
    t0, t1 = decoded[2][at]
    assert d.lost and d.start_ns <= t0 and d.end_ns >= t1 and d.end_ns - d.start_ns < 0.1e9, d


def test_a_damaged_summary_is_passed_over_and_its_chunks_read_without_it(logs, tmp_path):
    _path, data, lay, decoded = logs["zstd"]
    in_summary = lay.summary_start + (lay.size - lay.summary_start) // 2
    bad = _damaged(tmp_path, data, [(in_summary, 0x10)])
    stream, trials = _read(bad)
    _check(trials, _judge(decoded))
    (d,) = stream.damaged
    assert (d.kind, d.lost) == ("summary", False) and "CRC" in d.reason and not stream.truncated
    # and a chunk failing its CRC as well: lost by its own header's times
    at = _chunk_of_trial(lay, 2, "middle")
    bad = _damaged(tmp_path, data, [(in_summary, 0x10), _flip_payload(data, at)])
    stream, trials = _read(bad)
    _check(trials, _judge(decoded, lost=[at]))
    assert [(x.kind, x.offset) for x in stream.damaged if x.lost] == [("chunk", at)]


def test_an_unfinished_file_keeps_its_truncation(logs, tmp_path):
    """No footer (a killed run): cut inside a chunk, the trials before it are read, complete,
    the file truncated, no damage said."""
    _path, data, lay, decoded = logs["zstd"]
    at = _chunk_of_trial(lay, 2, "middle")
    cut = _damaged(tmp_path, data, [], cut=at + 100)
    stream, trials = _read(cut)
    assert stream.truncated and stream.damaged == []
    want, _ = _judge(decoded)
    assert [(tr.k, tr.complete) for tr in trials] == [(0, True), (1, True), (2, False)]
    for tr in trials[:2]:
        np.testing.assert_array_equal(tr.ee, want[tr.k]["ee"])


# ------------------------------------------------------------------ fuzz


def _regions(lay):
    """Byte ranges outside the chunks' payloads: the records before the first chunk (header,
    schemas, channels, the first metadata), the metadata records, the chunk headers (up to
    their payload), the summary section and the footer."""
    first_chunk = lay.of(0x06)[0][0]
    out = {"header, schemas, channels": [(8, first_chunk)]}
    out["metadata"] = [(p, p + 9 + n) for p, n in lay.of(0x0C)]
    out["chunk headers"] = [(p, p + 9 + 28 + 4 + 4 + 8) for p, _n in lay.of(0x06)]
    out["summary, footer"] = [(lay.data_end, lay.size)]
    return out


def test_single_byte_changes_are_a_control_error_or_a_faithful_read(logs, tmp_path):
    """300 seeded single-byte changes over a finished log's non-payload regions, 75 over an
    unfinished copy: each gives a ControlError or a read; a finished file's complete trials are
    then the intact file's, exactly."""
    path, data, lay, _decoded = logs["zstd"]
    intact = {tr.k: tr for tr in LogStream(path)}
    fields = ("stamp_ns", "q", "dq", "length", "velocity", "tension", "length_desired", "command",
              "activation", "ee", "ee_desired")  # fmt: skip
    rng = random.Random(20261225)
    regions = _regions(lay)
    outcomes = {}
    for n, (cut, per_region) in enumerate([(None, 75), (lay.data_end, 25)]):
        for name, spans in regions.items():
            if cut is not None and name == "summary, footer":
                continue
            for _ in range(per_region):
                a, b = rng.choice(spans)
                at = rng.randrange(a, b)
                bad = _damaged(tmp_path, data, [(at, rng.randrange(1, 256))], f"f{n}.mcap", cut=cut)
                stream = LogStream(bad)
                try:
                    trials = list(stream)
                except ControlError:
                    outcomes[name, "ControlError"] = outcomes.get((name, "ControlError"), 0) + 1
                    continue
                outcomes[name, "read"] = outcomes.get((name, "read"), 0) + 1
                assert all(isinstance(d, Damage) for d in stream.damaged)
                if cut is None:
                    for tr in trials:
                        if tr.complete:
                            ref = intact[tr.k]
                            for f in fields:
                                assert np.array_equal(getattr(tr, f), getattr(ref, f)), (name, at, tr.k, f)
    assert sum(outcomes.values()) == 4 * 75 + 3 * 25, outcomes
