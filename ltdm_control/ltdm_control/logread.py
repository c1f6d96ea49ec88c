"""Reading experiment logs back, one trial at a time.

:class:`LogStream` walks a log (our MCAP files, ``ros2 bag record`` bags as MCAP or
sqlite3, single file or bag folder) once, chunk by chunk, and yields one
:class:`Trial` at a time: memory holds the trial being assembled plus about
``HOLD_MARGIN_NS`` of data after it, not the whole log. A 100-iteration x 60 s log
is ~5 GB on disk and ~15 GB decoded; a trial of it is ~50 MB.
:func:`read_log` is the all-in-memory form (a :class:`Log` with every trial) for
short logs and tests.

Fixed layouts (``recording.fixed_layouts()``) are decoded with vectorised numpy
straight from the CDR bytes; a run of identical record structures in a chunk (the
Recorder's control steps) is decoded as one block; anything else falls back to a
per-message decode with full checks. The tension command may also come in the controller
node's impedance layout (``command_stiffness``: 60 values, see ``docs/ros.md``); the
trial's ``command`` is then its tension row.

Alignment: the time base of a trial is the measured end-effector stamps; every other
topic is aligned to it by zero-order hold on its header stamp (log time for
Float64MultiArray), NaN before its first message. What the controller sends during a trial
(the desired point and lengths, the tension command, the activation: :data:`PER_TRIAL`) is
not carried into the next trial: NaN from a trial's start until that trial's own first
message of the topic (a bag that lost it, best-effort or thinned by ``monitor_every``, must
not score the start against the previous trial's end point). The measured states (joints,
muscles) are held across a trial's start like anywhere else: the arm's state goes on.
Trials are split at the ``running k`` experiment-state messages (ended by the next state
message, or the log end: then ``complete=False``); with no state messages the whole log is
one trial k=0.

Why a trial was cut short (``Trial.reason``) is read from its ``ltdm_iteration`` metadata
record (our logs since the reason was recorded; "" for older logs, bags, complete trials and
a trial the log ends in). The driver-state changes the controller node recorded on
``topics.DRIVER_STATE`` (also from a bag that recorded that topic) are
``LogStream.driver_states`` / ``Log.driver_states``: (stamp ns, text) in time order, on the
trials' time axis.
"""

from __future__ import annotations

import bisect
import itertools
import os
import struct
import zlib
from collections.abc import Callable, Collection, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from ltdm_msgs_py.convert import FixedLayout
from ltdm_msgs_py.errors import ConversionError
from ltdm_msgs_py.msgtypes import plain_types

from ltdm_msgs_py import arm, command, topics

from . import ControlError
from .recording import EVENT_TOPICS, LOG_TOPICS, MAGIC, MUSCLE_DESIRED, SUMMARY_FIELDS, fixed_layouts

#: A trial is handed out once the log's time has run this far past its end (ns), so
#: messages stamped before the end but written a little later (bag recorders) are in.
HOLD_MARGIN_NS = 1_000_000_000

#: Bags are read in batches of this many messages.
BAG_BATCH = 50_000

#: (topic, CDR blocks per message, values per block, Trial fields) of the aligned series.
_SERIES = (
    (topics.EE_DESIRED, 1, 3, ("ee_desired",)),
    (topics.JOINT_STATES, 2, arm.N_JOINTS, ("q", "dq")),
    (topics.MUSCLE_STATES, 3, arm.N_MUSCLES, ("length", "velocity", "tension")),
    (MUSCLE_DESIRED, 1, arm.N_MUSCLES, ("length_desired",)),
    (topics.TENSION_COMMAND, 1, arm.N_MUSCLES, ("command",)),
    (topics.ACTIVATION, 1, arm.N_MUSCLES, ("activation",)),
)

#: Series of the controller's own output in a trial: not held across a trial's start
#: (NaN until the trial's first message of the topic), see the module docstring.
PER_TRIAL = frozenset(
    t.name for t in (topics.EE_DESIRED, MUSCLE_DESIRED, topics.TENSION_COMMAND, topics.ACTIVATION)
)

#: Other layouts a topic may come in (``ros2 bag record`` of the controller node), tried after
#: the Recorder's: the impedance command (``command_stiffness``, 60 values: dims ("field", 4,
#: 60), ("muscles", 15, 15)), whose first row (block) is the tension command.
_ALT_LAYOUTS = {topics.TENSION_COMMAND.name: (FixedLayout.impedance_command(),)}

#: What the width error adds for a topic with alternative layouts.
_ALT_NOTE = {
    topics.TENSION_COMMAND.name: (
        f" (or {len(command.FIELDS) * arm.N_MUSCLES} in the impedance command layout, dims"
        f" ({command.FIELD_LABEL!r}, {len(command.FIELDS)}, {len(command.FIELDS) * arm.N_MUSCLES}),"
        f" ('muscles', {arm.N_MUSCLES}, {arm.N_MUSCLES}), data_offset 0)"
    )
}


@dataclass
class Trial:
    """One trial (iteration) of a log. Arrays have N rows, one per control step.

    Attributes:
        k: iteration index.
        complete: False if the trial was not ended (e.g. the run was killed).
        t: time (s), (N,).
        q, dq: joint angles (rad) / velocities (rad/s), (N, 7).
        length, velocity, tension: measured muscle lengths (m), velocities (m/s), tensions (N), (N, 15).
        length_desired: desired muscle lengths (m), (N, 15) (NaN if not recorded).
        command: tension command (N), (N, 15) (of an impedance command: its tension row);
            activation: (N, 15).
        ee, ee_desired: measured / desired end-effector position (m), (N, 3).
            length_desired, command, activation and ee_desired are NaN from the trial's
            start until the trial's own first message of each (``PER_TRIAL``: never held
            from before the trial); the measured states are held from before it.
        summary: the recorded /ltdm/iteration summary {field: value}, or None.
        stamp_ns: the samples' stamps (ns), (N,) int64: ``t`` exactly (``t`` near 1.8e9 s on
            a wall-clock run resolves only ~240 ns; join with other recordings on these).
        reason: why the trial was cut short, as recorded ("driver state 'fault'",
            "operator command 'pause'", ...); "" for a complete trial, and for one whose log
            says no reason (older logs, bags, a log that ends in the trial).
        start_ns: the stamp (ns) of the trial's start (its "running k" state), or None (a log
            without experiment states).
        end_ns: the stamp (ns) of the state that ended it ("done k", "abandoned k", ...), or
            None when the log ends in the trial (or has no experiment states).
    """

    k: int
    complete: bool
    t: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    length: np.ndarray
    velocity: np.ndarray
    tension: np.ndarray
    length_desired: np.ndarray
    command: np.ndarray
    activation: np.ndarray
    ee: np.ndarray
    ee_desired: np.ndarray
    summary: dict[str, float] | None = None
    stamp_ns: np.ndarray | None = None
    reason: str = ""
    start_ns: int | None = None
    end_ns: int | None = None

    def __len__(self) -> int:
        return len(self.t)


@dataclass
class Log:
    """A log read back: trials plus the file's metadata.

    Attributes:
        path: the file or bag folder.
        trials: the trials in order (only those asked for, if read with ``only``).
        metadata: MCAP metadata records, name -> [dict, ...] (empty for sqlite3 bags).
        truncated: the file ended mid-record or without a summary (a killed run).
        message_count: messages decoded.
        iterations: (k, complete) of every trial in the log, also those not kept.
        driver_states: the recorded driver-state changes, [(stamp ns, text)] in time order
            (empty if none were recorded: ``ltdm run``, older logs).
    """

    path: Path
    trials: list[Trial]
    metadata: dict[str, list[dict[str, str]]] = field(default_factory=dict)
    truncated: bool = False
    message_count: int = 0
    iterations: list[tuple[int, bool]] = field(default_factory=list)
    driver_states: list[tuple[int, str]] = field(default_factory=list)

    @property
    def experiment(self) -> dict[str, str]:
        """The "ltdm_experiment" metadata record ({} if none)."""
        return _experiment(self.metadata)

    def complete_trials(self) -> list[Trial]:
        """Trials that were ended properly."""
        return [tr for tr in self.trials if tr.complete]


def _experiment(metadata) -> dict[str, str]:
    recs = metadata.get("ltdm_experiment") or [{}]
    return recs[0]


# ============================================================================= raw messages


#: (OR, AND) over the rows of a group of CDR rows, per byte column: ((L,), (L,)) uint8.
Bounds = tuple[np.ndarray, np.ndarray]


def _column_bounds(rows: np.ndarray) -> Bounds:
    """(OR, AND) over the rows of ``rows`` (R, L) uint8 per column, each (L,) uint8.

    A column holds the byte v in every row iff both are v (OR == v: no row has a bit v has
    not; AND == v: every row has v's bits). Rows are taken 8 at a time (rows 8 L long), so the
    reductions run over long rows: one fast pass over a chunk's control steps for all topics.
    """
    r, w = rows.shape
    g = r // 8 * 8
    if g:
        wide = rows[:g].reshape(g // 8, 8 * w)
        o = np.bitwise_or.reduce(np.bitwise_or.reduce(wide, axis=0).reshape(8, w), axis=0)
        a = np.bitwise_and.reduce(np.bitwise_and.reduce(wide, axis=0).reshape(8, w), axis=0)
    else:
        o, a = np.zeros(w, np.uint8), np.full(w, 0xFF, np.uint8)
    if g < r:
        o |= np.bitwise_or.reduce(rows[g:], axis=0)
        a &= np.bitwise_and.reduce(rows[g:], axis=0)
    return o, a


class _Channel:
    """Raw messages of one channel not yet decoded: blocks of equal-length CDR rows."""

    def __init__(self, topic: str, typename: str):
        self.topic, self.typename = topic, typename
        # (log_time (n,), rows (n, L) uint8, the rows' column bounds or None)
        self.blocks: list[tuple[np.ndarray, np.ndarray, Bounds | None]] = []
        self.singles: list[tuple[int, bytes]] = []

    def __bool__(self) -> bool:
        return bool(self.blocks or self.singles)

    def rows(self) -> list[tuple[np.ndarray, np.ndarray, Bounds | None]]:
        """All messages as (log_times, rows, bounds) groups of equal length, singles stacked
        (their bounds None: not computed)."""
        out = list(self.blocks)
        by_len: dict[int, list[tuple[int, bytes]]] = {}
        for t, d in self.singles:
            by_len.setdefault(len(d), []).append((t, d))
        for length, items in by_len.items():
            ts = np.array([t for t, _ in items], dtype=np.int64)
            rows = np.frombuffer(b"".join(d for _, d in items), dtype=np.uint8).reshape(len(items), length)
            out.append((ts, rows, None))
        return out

    def take(self) -> _Channel:
        """A channel holding the pending messages; this one is left empty."""
        out = _Channel(self.topic, self.typename)
        out.blocks, out.singles = self.blocks, self.singles
        self.blocks, self.singles = [], []
        return out


def _read_str(buf, pos):
    (n,) = struct.unpack_from("<I", buf, pos)
    return bytes(buf[pos + 4 : pos + 4 + n]).decode(), pos + 4 + n


#: One batch of a source: {topic: pending raw messages}, and the latest log time read (ns).
Batch = tuple[dict[str, _Channel], int]


def _has_footer(fh, size: int) -> bool:
    """Whether the file ends with a footer record and the closing magic."""
    tail = 9 + 20 + len(MAGIC)  # footer: opcode, length, summary start, offset start, CRC
    if size < tail + len(MAGIC):
        return False
    here = fh.tell()
    try:
        fh.seek(size - tail)
        data = fh.read(tail)
    finally:
        fh.seek(here)
    op, length = struct.unpack_from("<BQ", data, 0)
    return op == 0x02 and length == 20 and data[-len(MAGIC) :] == MAGIC


def _ends_trial(k: int, state: str) -> bool:
    """Whether experiment state ``state``, right after "running k", says trial k ran to its end.

    Our logs: "done k" (cut short: "abandoned k"). The controller's EXPERIMENT_STATE topic in a
    bag: the phase and the next iteration, "returning k+1" or "done k+1" after a complete
    trial; "paused k", "stopped k" or "idle" after one cut short.
    """
    word, _, num = state.partition(" ")
    try:
        n = int(num)
    except ValueError:
        return False
    if word == "done":
        return n in (k, k + 1)
    return word in ("returning", "running") and n > k


class _McapSource:
    """Sequential MCAP reader that tolerates a truncated tail.

    Yields one :data:`Batch` per chunk (and per ``BAG_BATCH`` unchunked messages);
    fills :attr:`metadata` as it passes metadata records.
    """

    def __init__(self, path: Path):
        self.path = path
        self.schemas: dict[int, str] = {}
        self.channels: dict[int, _Channel] = {}
        self.metadata: dict[str, list[dict[str, str]]] = {}
        self.truncated = False
        self.profile = ""
        self._latest = 0
        self._loose = 0

    def batches(self) -> Iterator[Batch]:
        # Plain reads, record by record (not mmap): the resident memory stays one chunk.
        with open(self.path, "rb") as fh:
            n = os.fstat(fh.fileno()).st_size
            if fh.read(8) != MAGIC:
                raise ControlError(f"{self.path}: not an MCAP file")
            pos, ended = 8, False
            while pos < n:
                if pos + 9 > n:
                    self.truncated = True
                    break
                op, length = struct.unpack("<BQ", fh.read(9))
                if pos + 9 + length > n:
                    self.truncated = True
                    break
                if op == 0x0F:
                    # DataEnd: the summary section and the footer must follow, else the
                    # writer did not finish (what came before it is complete, though)
                    ended = _has_footer(fh, n)
                    break
                body = fh.read(length)
                if op == 0x06:
                    self._chunk(body, 0, length, pos)
                    yield self._pending()
                else:
                    self._record(op, body, 0, length)
                    if self._loose >= BAG_BATCH:
                        yield self._pending()
                pos += 9 + length
            if not ended:
                self.truncated = True
            yield self._pending()

    def _pending(self) -> Batch:
        self._loose = 0
        return {ch.topic: ch.take() for ch in self.channels.values() if ch}, self._latest

    def _record(self, op, buf, body, length):
        if op == 0x01:
            self.profile, _ = _read_str(buf, body)
        elif op == 0x03:
            (sid,) = struct.unpack_from("<H", buf, body)
            name, _ = _read_str(buf, body + 2)
            self.schemas[sid] = name
        elif op == 0x04:
            cid, sid = struct.unpack_from("<HH", buf, body)
            topic, p = _read_str(buf, body + 4)
            enc, _ = _read_str(buf, p)
            if cid not in self.channels and enc == "cdr":
                self.channels[cid] = _Channel(topic, self.schemas.get(sid, ""))
        elif op == 0x05:
            cid, _seq, t = struct.unpack_from("<HIQ", buf, body)
            self._latest = max(self._latest, t)
            ch = self.channels.get(cid)
            if ch is not None:
                ch.singles.append((t, bytes(buf[body + 22 : body + length])))
                self._loose += 1
        elif op == 0x0C:
            name, p = _read_str(buf, body)
            (mlen,) = struct.unpack_from("<I", buf, p)
            p, end, d = p + 4, p + 4 + mlen, {}
            while p < end:
                k, p = _read_str(buf, p)
                v, p = _read_str(buf, p)
                d[k] = v
            self.metadata.setdefault(name, []).append(d)

    def _chunk(self, data, body, length, at):
        """The chunk record whose body starts at ``data[body]`` (the record at file byte ``at``)."""
        _t0, t1, usize, crc = struct.unpack_from("<QQQI", data, body)
        comp, p = _read_str(data, body + 28)
        (csize,) = struct.unpack_from("<Q", data, p)
        # zstd reads straight from the record's bytes (a slice would copy them)
        raw = memoryview(data)[p + 8 : p + 8 + csize] if comp == "zstd" else data[p + 8 : p + 8 + csize]
        try:
            if comp == "zstd":
                import zstandard

                raw = zstandard.ZstdDecompressor().decompress(raw, max_output_size=usize)
            elif comp == "lz4":
                import lz4.frame

                raw = lz4.frame.decompress(raw)
            elif comp != "":
                raise ControlError(f"{self.path}: unknown chunk compression {comp!r}")
        except ControlError:
            raise
        except Exception as exc:
            raise ControlError(f"{self.path}: corrupt chunk at byte {at}: {exc}") from None
        if len(raw) != usize or (crc and zlib.crc32(raw) != crc):
            raise ControlError(f"{self.path}: chunk at byte {at} fails its size/CRC check")
        self._records(bytes(raw))
        self._latest = max(self._latest, t1)

    def _records(self, buf: bytes) -> None:
        arr = np.frombuffer(buf, dtype=np.uint8)
        n, pos = len(buf), 0
        last: dict[tuple[int, int], int] = {}
        while pos < n:
            op, length = struct.unpack_from("<BQ", buf, pos)
            body = pos + 9
            if op == 0x05:
                cid = struct.unpack_from("<H", buf, body)[0]
                key = (cid, length)
                prev = last.get(key)
                last[key] = pos
                if prev is not None:
                    jumped = self._periodic(buf, arr, prev, pos)
                    if jumped:
                        pos += jumped
                        last.clear()
                        continue
            self._record(op, buf, body, length)
            pos = body + length
        self._loose = 0

    def _periodic(self, buf, arr, start, pos) -> int:
        """If the records in [start, pos) repeat from pos on, decode all repeats at once; bytes consumed."""
        period = pos - start
        n = len(buf)
        # Structure of one period: (offset, channel, length) of each record.
        recs, p = [], start
        while p < pos:
            op, length = struct.unpack_from("<BQ", buf, p)
            if op != 0x05:
                return 0
            recs.append((p - start, struct.unpack_from("<H", buf, p + 9)[0], length))
            p += 9 + length
        struct_cols = np.concatenate([np.arange(o, o + 11) for o, _, _ in recs])
        reps = (n - pos) // period
        if reps < 1:
            return 0
        proto = arr[start:pos][struct_cols]
        if not np.array_equal(arr[pos : pos + period][struct_cols], proto):
            return 0
        block = arr[pos : pos + reps * period].reshape(reps, period)
        o, a = _column_bounds(block)
        if not (np.array_equal(o[struct_cols], proto) and np.array_equal(a[struct_cols], proto)):
            ok = np.all(block[:, struct_cols] == proto, axis=1)  # where the repeats end
            good = int(np.argmin(ok))
            block = block[:good]  # the first instance [start, pos) was read record by record
            o, a = _column_bounds(block)
        good = len(block)
        for off, cid, length in recs:
            ch = self.channels.get(cid)
            if ch is None:
                continue
            ts = block[:, off + 15 : off + 23].copy().view("<u8")[:, 0].astype(np.int64)
            cols = slice(off + 31, off + 9 + length)
            ch.blocks.append((ts, block[:, cols], (o[cols], a[cols])))
        return good * period


class _BagSource:
    """Raw messages of a rosbag2 bag (folder, .mcap or .db3) via rosbags, in batches."""

    def __init__(self, path: Path):
        self.path = path
        self.metadata: dict[str, list[dict[str, str]]] = {}
        self.truncated = False

    def batches(self) -> Iterator[Batch]:
        from rosbags.rosbag2 import Reader
        from rosbags.rosbag2.errors import ReaderError

        target = self.path.parent if self.path.suffix == ".db3" else self.path
        try:
            with Reader(target) as reader:
                chans = {c.topic: _Channel(c.topic, c.msgtype) for c in reader.connections}
                names = {t.name for t in (*LOG_TOPICS, *EVENT_TOPICS)}
                wanted = [c for c in reader.connections if c.topic in names]
                n, latest = 0, 0
                for conn, t, raw in reader.messages(connections=wanted):
                    chans[conn.topic].singles.append((t, bytes(raw)))
                    latest, n = max(latest, t), n + 1
                    if n % BAG_BATCH == 0:
                        yield {k: ch.take() for k, ch in chans.items() if ch}, latest
                yield {k: ch.take() for k, ch in chans.items() if ch}, latest
        except ReaderError as exc:
            raise ControlError(f"{self.path}: not a readable rosbag2 bag: {exc}") from None
        except FileNotFoundError as exc:  # a folder without metadata.yaml: rosbags' own words
            raise ControlError(
                f"{self.path}: not a rosbag2 bag (a folder with metadata.yaml) nor an MCAP file: {exc}"
            ) from None


# ============================================================================= decoding


class _FastLayout:
    """A :class:`FixedLayout` that checks and decodes many rows in a few numpy passes.

    ``FixedLayout.decode`` compares each run of constant bytes (one per name of a JointState)
    on its own, over a contiguous copy of the rows. Here all of them are checked at once on the
    rows' :func:`_column_bounds` (the OR and the AND of every byte column, computed once for a
    chunk's block of control steps): wherever the layout has a constant byte (its template,
    not the stamp, the floats or the alignment padding: the bytes ``FixedLayout.matches``
    checks) both must be the template's byte. Rows that pass give the same stamps and floats
    as ``FixedLayout.decode``, read from the rows in place (strided views); any other rows go
    to ``FixedLayout.decode`` itself, for its answer or its error.
    """

    def __init__(self, layout: FixedLayout):
        self.layout = layout
        const = np.ones(layout.size, dtype=bool)
        if layout.stamp_offset is not None:
            const[layout.stamp_offset : layout.stamp_offset + 8] = False
        for off, n in layout.blocks:
            const[off : off + 8 * n] = False
        const[layout.padding] = False
        idx = np.flatnonzero(const)
        self.lo, self.hi = (int(idx[0]), int(idx[-1]) + 1) if len(idx) else (0, 0)
        tmpl = np.frombuffer(layout.template, dtype=np.uint8)
        self.template = tmpl[self.lo : self.hi].copy()
        self.mask = np.where(const, 0xFF, 0).astype(np.uint8)[self.lo : self.hi]

    def decode(
        self, rows: np.ndarray, bounds: Bounds | None = None
    ) -> tuple[np.ndarray | None, list[np.ndarray]]:
        """``FixedLayout.decode(rows)``: rows (N, size) uint8 -> (stamps ns (N,) int64 or None,
        [float64 blocks (N, n)]); ConversionError if a row is not of the layout.

        ``bounds``: the rows' :func:`_column_bounds` if known (else computed here).
        """
        lay = self.layout
        if rows.dtype != np.uint8 or rows.ndim != 2 or rows.shape[1] != lay.size or not len(rows):
            return lay.decode(rows)
        if self.hi > self.lo:
            lo, hi, t = self.lo, self.hi, self.template
            if bounds is None:
                o = np.bitwise_or.reduce(rows[:, lo:hi], axis=0)
                a = np.bitwise_and.reduce(rows[:, lo:hi], axis=0)
            else:
                o, a = bounds[0][lo:hi], bounds[1][lo:hi]
            if (((o ^ t) | (a ^ t)) & self.mask).any():
                return lay.decode(rows)  # some row is not of this layout: its own check and error
        stamps = None
        if lay.stamp_offset is not None:
            o = lay.stamp_offset
            sec = rows[:, o : o + 4].view("<i4")[:, 0].astype(np.int64)
            nsec = rows[:, o + 4 : o + 8].view("<u4")[:, 0].astype(np.int64)
            stamps = sec * 1_000_000_000 + nsec
        # the bytes copied row by row (a memcpy each), then seen as floats
        out = [
            np.array(rows[:, off : off + 8 * n]).view("<f8").astype(np.float64, copy=False)
            for off, n in lay.blocks
        ]
        return stamps, out


def _decode_fixed(
    layouts: Sequence[_FastLayout], rows: np.ndarray, n_blocks: int, bounds: Bounds | None = None
):
    """(stamps or None, [blocks (M, n)]) of ``rows`` by the first of ``layouts`` all of them
    match, keeping its first ``n_blocks`` blocks; None if none does (``bounds``: the rows'
    :func:`_column_bounds`, or None)."""
    for layout in layouts:
        try:
            stamps, blocks = layout.decode(rows, bounds)  # checks every constant byte
        except ConversionError:
            continue
        return stamps, blocks[:n_blocks]
    return None


def _decode_parts(ch: _Channel, layouts: Sequence[_FastLayout], n_blocks: int, log_times: list | None = None):
    """(stamps or log_times ns (M,), [parts of each block]) of a channel, sorted by time.

    Each block (M, n) comes as parts [(m_i, n), ...] (sum m_i = M, the same for every block)
    whose concatenation is the block: runs of rows of the decoded groups, not copied together.
    ``layouts``: the fixed layouts to try in order (of each, the first ``n_blocks`` float
    blocks are kept); rows none of them fits are decoded one by one (:func:`_decode_slow`).
    ``log_times``: a list that receives the log times (M,) in the same order.
    """
    ts_all, blocks_all, logs_all = [], [[] for _ in range(n_blocks)], []
    for log_t, rows, bounds in ch.rows():
        logs_all.append(log_t)
        got = _decode_fixed(layouts, rows, n_blocks, bounds)
        if got is not None:
            stamps, blocks = got
        else:
            stamps, blocks = _decode_slow(ch, rows, log_t, n_blocks)
        ts_all.append(log_t if stamps is None else stamps)
        for i, b in enumerate(blocks):
            blocks_all[i].append(b)
    if not ts_all:
        if log_times is not None:
            log_times.append(np.zeros(0, np.int64))
        return np.zeros(0, np.int64), [[np.zeros((0, 0))] for _ in range(n_blocks)]
    ts = np.concatenate(ts_all)
    order = np.argsort(ts, kind="stable")
    if log_times is not None:
        log_times.append(np.concatenate(logs_all)[order])
    runs = _sorted_runs(order, [len(t) for t in ts_all])
    for b in blocks_all:
        shapes = {v.shape[1:] for v in b if len(v)}
        if len(shapes) > 1:  # messages of several sizes (another writer joined the bag)
            raise _WidthError(shapes)
    if runs is None:
        return ts[order], [[np.concatenate(b)[order]] for b in blocks_all]
    if len(runs) == 1 and runs[0] == (0, 0, len(ts)):  # one group, in order: as decoded
        return ts, [[b[0]] for b in blocks_all]
    return ts[order], [[b[g][lo:hi] for g, lo, hi in runs] for b in blocks_all]


#: At most this many runs make :func:`_sorted_runs`'s answer (else: a gather by the order).
MAX_RUNS = 32


def _sorted_runs(order: np.ndarray, sizes: Sequence[int]) -> list[tuple[int, int, int]] | None:
    """The rows ``order`` (M,) picks from groups of ``sizes`` rows laid end to end, as runs
    (group, first row, end row) of consecutive rows, in order; None if more than MAX_RUNS.

    The concatenation of the runs' rows is the concatenation of the groups indexed by
    ``order``, without the gather. A Recorder chunk's topic has two groups, the repeats as a
    block and the first step (read record by record, so a single): two runs, first then block.
    """
    if not len(order):
        return None
    breaks = np.flatnonzero(np.diff(order) != 1) + 1
    if len(breaks) >= MAX_RUNS:
        return None
    starts = [0, *breaks.tolist()]
    stops = [*starts[1:], len(order)]
    ends = list(itertools.accumulate(sizes))
    runs = []
    for a, b, lo in zip(starts, stops, order[starts].tolist(), strict=True):
        hi = lo + (b - a)  # rows [lo, hi) of the concatenation
        while lo < hi:  # split at the groups' ends
            g = bisect.bisect_right(ends, lo)
            start = ends[g - 1] if g else 0
            end = min(hi, ends[g])
            runs.append((g, lo - start, end - start))
            lo = end
        if len(runs) > MAX_RUNS:
            return None
    return runs


def _string_data(raw: bytes) -> str:
    """The text of a std_msgs/String from its CDR bytes (an experiment state).

    The plain little-endian CDR of ASCII text (what the Recorder and rclpy write: the
    encapsulation, the length with the NUL, the text, the NUL, nothing after) is read here;
    anything else goes to the typestore's decoder (for its answer or error). The typestore
    takes ~0.1 s to build, so a log of ours never builds it.
    """
    if len(raw) >= 9 and raw[:4] == b"\x00\x01\x00\x00" and raw[-1] == 0:
        (n,) = struct.unpack_from("<I", raw, 4)
        text = raw[8:-1]
        if n == len(raw) - 8 and text.isascii():
            return text.decode("ascii")
    return plain_types().deserialize(raw, "std_msgs/msg/String").data


class _WidthError(Exception):
    """Messages of one topic with different numbers of values: ``shapes`` (a set of tuples)."""

    def __init__(self, shapes: set[tuple[int, ...]]):
        super().__init__(shapes)
        self.shapes = shapes


def _decode_slow(ch: _Channel, rows: np.ndarray, log_t: np.ndarray, n_blocks: int):
    """Per-message decode (other layouts, e.g. foreign frame ids) with full checks.

    Header stamps where the type has a header, else ``log_t`` (Float64MultiArray).
    """
    from ltdm_msgs_py import convert

    types = plain_types()
    stamps, cols = [], [[] for _ in range(n_blocks)]
    try:
        for row in rows:
            msg = convert.deserialize(row.tobytes(), ch.typename, types)
            if ch.typename == "sensor_msgs/msg/JointState":
                names = arm.JOINT_NAMES if ch.topic == topics.JOINT_STATES.name else arm.MUSCLE_NAMES
                _t, *vals = convert.joint_state_to_arrays(msg, names)
                stamps.append(convert.time_to_ns(msg.header.stamp))
            elif ch.typename == "geometry_msgs/msg/PointStamped":
                _, p = convert.point_stamped_to_numpy(msg)
                vals = [p]
                stamps.append(convert.time_to_ns(msg.header.stamp))
            elif ch.typename == "std_msgs/msg/Float64MultiArray":
                vals = [_float_array_values(msg, ch.topic)]
            else:
                want = next((t.type for t in topics.RECORDED if t.name == ch.topic), "")
                expected = f", expected {want}" if want else ""
                raise ControlError(f"topic {ch.topic} has type {ch.typename}{expected}")
            for i in range(n_blocks):
                cols[i].append(vals[i])
    except ConversionError as exc:
        raise ControlError(f"topic {ch.topic}: {exc}") from None
    st = np.array(stamps, dtype=np.int64) if stamps else np.asarray(log_t, np.int64)
    for c in cols:
        shapes = {np.shape(v) for v in c}
        if len(shapes) > 1:
            raise _WidthError(shapes)
    return st, [np.array(c, dtype=float).reshape(len(rows), -1) for c in cols]


def _float_array_values(msg, topic: str) -> np.ndarray:
    """The values of a Float64MultiArray (n,): all of them, or of a tension command in the
    impedance layout (:func:`ltdm_msgs_py.convert.impedance_command_msg`) its tension row (15,)."""
    data = np.asarray(msg.data, dtype=float)
    if topic != topics.TENSION_COMMAND.name:
        return data
    n, rows = arm.N_MUSCLES, len(command.FIELDS)
    dims = tuple((d.label, d.size, d.stride) for d in msg.layout.dim)
    if (
        dims == ((command.FIELD_LABEL, rows, rows * n), ("muscles", n, n))
        and msg.layout.data_offset == 0
        and data.size == rows * n
    ):
        return data[:n]
    return data  # another layout: its size is checked (and reported) by the caller


class _Series:
    """Decoded messages of one topic not yet handed out: stamps (M,) ns, values [(M, width)].

    Held as pieces (a batch's runs of rows, each sorted by stamp, in order) until a trial
    needs them.
    """

    def __init__(self, n_blocks: int):
        self.ts: list[np.ndarray] = []
        self.vals: list[list[np.ndarray]] = [[] for _ in range(n_blocks)]
        self.seen = False
        self._ordered = True  # the batches follow each other in time

    def add(self, ts: np.ndarray, parts: list[list[np.ndarray]]) -> None:
        """Add one batch sorted by stamp: stamps (M,) ns, each block as parts [(m_i, width)]
        (the same lengths for every block, sum M), held as they are."""
        if len(ts):
            if self.ts and ts[0] < self.ts[-1][-1]:
                self._ordered = False
            self.seen = True
            start = 0
            for m in (len(v) for v in parts[0]):
                self.ts.append(ts[start : start + m])
                start += m
            for dst, p in zip(self.vals, parts, strict=True):
                dst.extend(p)

    def arrays(self) -> tuple[np.ndarray, list[np.ndarray]]:
        """Everything held, sorted by stamp (stable), as one array per block."""
        if not self.ts:
            return np.zeros(0, np.int64), [np.zeros((0, 0)) for _ in self.vals]
        if len(self.ts) == 1:
            return self.ts[0], [v[0] for v in self.vals]
        ts = np.concatenate(self.ts)
        vals = [np.concatenate(v) for v in self.vals]
        if not self._ordered:
            order = np.argsort(ts, kind="stable")
            ts, vals = ts[order], [v[order] for v in vals]
            self._ordered = True
        self.ts, self.vals = [ts], [[v] for v in vals]
        return ts, vals

    def stamps(self) -> np.ndarray:
        """Every stamp held (M,) ns, sorted (stable); the values stay in their batches."""
        if not self._ordered:
            return self.arrays()[0]
        if len(self.ts) == 1:
            return self.ts[0]
        return np.concatenate(self.ts) if self.ts else np.zeros(0, np.int64)

    def rows(self, block: int, lo: int, hi: int) -> np.ndarray:
        """A new array of rows [lo, hi) of block ``block``, as in ``arrays()[1][block][lo:hi]``
        (0 <= lo < hi <= M), copied from the batches that hold them (no gather, no concatenation
        of all)."""
        if not self._ordered:
            self.arrays()
        parts, start = [], 0
        for v in self.vals[block]:
            end = start + len(v)
            if end > lo and start < hi:
                parts.append(v[max(lo - start, 0) : min(hi, end) - start])
            start = end
            if start >= hi:
                break
        return np.concatenate(parts)

    def drop_before(self, cut: int, keep_last: bool) -> None:
        """Forget rows stamped before ``cut`` ns (all but the last of them if ``keep_last``)."""
        if not self.ts:
            return
        if self._ordered:  # cheap exits: nothing (more) to forget
            first = self.ts[0]
            if first[0] >= cut:
                return
            second = first[1] if len(first) > 1 else self.ts[1][0] if len(self.ts) > 1 else cut
            if keep_last and second >= cut:  # only the one row to keep is before cut
                return
        ts = self.stamps()  # sorted now
        i = int(np.searchsorted(ts, cut, side="left"))
        if keep_last and i > 0:
            i -= 1
        if i >= len(ts):  # everything goes: hold no empty arrays (the cheap exits read [0])
            self.ts, self.vals = [], [[] for _ in self.vals]
        elif i:  # whole batches before row i go; of the batch that holds it, the rest is copied
            j, start = 0, 0
            while start + len(self.ts[j]) <= i:
                start += len(self.ts[j])
                j += 1
            k = i - start
            self.ts = [self.ts[j][k:].copy() if k else self.ts[j], *self.ts[j + 1 :]]
            self.vals = [[v[j][k:].copy() if k else v[j], *v[j + 1 :]] for v in self.vals]


# ============================================================================= streaming


class LogStream:
    """The trials of a log, read in one pass with one trial in memory at a time.

    Iterate to get :class:`Trial` objects in order (each iteration re-reads the
    file); :attr:`metadata`, :attr:`truncated`, :attr:`message_count`,
    :attr:`iterations` and :attr:`driver_states` (the recorded driver-state changes,
    [(stamp ns, text)] in time order) describe what the last pass has read so far (all of
    the log once it ends). Our Recorder writes the experiment metadata before any message,
    so :attr:`experiment` is there when the first trial is.

    Args:
        path: an MCAP file written by the Recorder or ``ros2 bag record``, a rosbag2
            sqlite3 ``.db3`` file, or a rosbag2 bag folder.
        require: topics that must have messages (ControlError before the first trial).
        only: iteration indices to hand out (None: all). The others are still read
            (their span is needed) but not assembled. Every run of a wanted k is handed
            out, also one cut short (``complete=False``); the pass ends once each wanted
            k has had a complete run (a cut-short run of k is usually repeated later).

    Raises (when iterated):
        ControlError: missing file, not a log (foreign file), corrupt chunk, missing
            topics, messages of the wrong size.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        require: Collection[topics.Topic] = (topics.EE_MEASURED, topics.EE_DESIRED),
        only: Collection[int] | None = None,
    ):
        self.path = Path(path)
        self.require = tuple(require)
        self.only = None if only is None else {int(k) for k in only}
        self.metadata: dict[str, list[dict[str, str]]] = {}
        self.truncated = False
        self.message_count = 0
        self.iterations: list[tuple[int, bool]] = []
        self.driver_states: list[tuple[int, str]] = []

    @property
    def experiment(self) -> dict[str, str]:
        """The "ltdm_experiment" metadata record ({} if none (yet))."""
        return _experiment(self.metadata)

    def as_log(self, trials: list[Trial]) -> Log:
        """A :class:`Log` of ``trials`` (read from this stream) with what the pass has read."""
        return Log(
            path=self.path,
            trials=trials,
            metadata=self.metadata,
            truncated=self.truncated,
            message_count=self.message_count,
            iterations=self.iterations,
            driver_states=list(self.driver_states),
        )

    def _source(self):
        path = self.path
        if not path.exists():
            raise ControlError(f"{path}: no such file or bag folder")
        head = b""
        if path.is_file():
            with open(path, "rb") as fh:
                head = fh.read(8)
        if head == MAGIC:
            return _McapSource(path)
        if path.is_dir() or path.suffix == ".db3":
            return _BagSource(path)
        raise ControlError(f"{path}: neither an MCAP file nor a rosbag2 bag")

    def __iter__(self) -> Iterator[Trial]:
        src = self._source()
        self.metadata = src.metadata
        self.message_count = 0
        self.iterations = []
        self.truncated = False
        asm = _Assembler(self.path, self.only, self._count, src.metadata)
        self.driver_states = asm.driver_states  # filled as the pass reads them
        checked = False
        wanted = None if self.only is None else set(self.only)
        try:
            for batch, latest in src.batches():
                asm.add(batch)
                for trial in asm.ready(asm.latest_stamp(latest)):
                    if not checked:
                        self._check_required(asm)
                        checked = True
                    yield trial
                    if wanted is not None and trial.complete:  # a cut-short k may be repeated
                        wanted.discard(trial.k)
                if wanted is not None and not wanted and self.only:
                    return
            self.truncated = src.truncated
            if not checked:
                self._check_required(asm)
            yield from asm.ready(None)
        finally:
            self.truncated = self.truncated or src.truncated
            self.iterations = list(asm.iterations)

    def _count(self, n: int) -> None:
        self.message_count += n

    def _check_required(self, asm: _Assembler) -> None:
        missing = [t.name for t in self.require if not asm.seen(t.name)]
        if missing:
            cut = " (the file is truncated: cut before any of them reached it)" if self.truncated else ""
            raise ControlError(f"{self.path}: no messages on {', '.join(missing)}{cut}")


class _Assembler:
    """Decoded series and experiment-state events -> trials, as the data arrives."""

    def __init__(
        self,
        path: Path,
        only: set[int] | None,
        count: Callable[[int], None],
        metadata: dict[str, list[dict[str, str]]] | None = None,
    ):
        self.path, self.only, self.count = path, only, count
        self.metadata = metadata if metadata is not None else {}  # the source's, filled as it reads
        self._reasons: dict[tuple[int, int], str] = {}  # (k, start ns) -> reason, of cut-short trials
        self._n_iteration_records = 0  # ltdm_iteration records already put into _reasons
        self.driver_states: list[tuple[int, str]] = []
        fixed = fixed_layouts()  # topic -> the layouts to try, the Recorder's first
        self.layouts = {
            name: tuple(_FastLayout(x) for x in (lay, *_ALT_LAYOUTS.get(name, ())))
            for name, lay in fixed.items()
        }
        self.ee = _Series(1)
        self.series = {topic.name: (_Series(nb), width, names) for topic, nb, width, names in _SERIES}
        self.summaries: dict[int, dict[str, float]] = {}
        self.events: list[tuple[int, str]] = []
        self.n_spans_done = 0  # spans (trials) already handed out or skipped
        self.iterations: list[tuple[int, bool]] = []
        self.first_ee: int | None = None
        self.last_ee: int | None = None
        # Bags: log times are the recorder's receive times, on its own clock (the wall clock,
        # unless `ros2 bag record --use-sim-time`), while the samples are placed by their header
        # stamps (the sim's clock). Once a hand message's log time differs from its stamp, the
        # log times of the experiment states and of the headerless topics (command, activation)
        # are put on the stamp axis: the stamp of the latest hand message received before.
        self.map_log_times = False
        self._ee_log = np.zeros(0, np.int64)  # this batch's hand messages by log time (+ the last before)
        self._ee_stamp = np.zeros(0, np.int64)

    def seen(self, topic: str) -> bool:
        if topic == topics.EE_MEASURED.name:
            return self.ee.seen
        if topic in self.series:
            return self.series[topic][0].seen
        return topic == topics.ITERATION.name and bool(self.summaries)

    def _to_stamps(self, log_t: np.ndarray) -> np.ndarray:
        """Log times (M,) ns -> the stamp of the latest hand message logged at or before each.

        Before the first hand message: the first one's stamp (none at all: unchanged).
        """
        if not self.map_log_times or not len(self._ee_log):
            return log_t
        i = np.searchsorted(self._ee_log, log_t, side="right") - 1
        return self._ee_stamp[np.clip(i, 0, None)]

    def _decode(self, ch: _Channel, topic: topics.Topic, n_blocks: int, width: int, log_times=None):
        """(stamps (M,) ns, [parts of each block: [(m_i, width), ...]]), see :func:`_decode_parts`."""
        try:
            ts, parts = _decode_parts(ch, self.layouts.get(topic.name, ()), n_blocks, log_times)
        except _WidthError as exc:  # some of one size, some of another (another writer joined)
            sizes = " and ".join(str(sh) for sh in sorted(exc.shapes))
            raise self._width_error(topic, f"messages of {sizes} values", width) from None
        except ControlError as exc:  # a message that does not decode: say in which file
            raise ControlError(f"{self.path}: {exc}") from None
        self.count(len(ts))
        for p in parts:
            if len(ts) and p[0].shape[1:] != (width,):  # the parts agree (checked there)
                raise self._width_error(topic, f"{p[0].shape[1:]} values per message", width)
        return ts, parts

    def _width_error(self, topic: topics.Topic, what: str, width: int) -> ControlError:
        return ControlError(
            f"{self.path}: {topic.name} has {what}, expected {width}{_ALT_NOTE.get(topic.name, '')}"
        )

    def add(self, batch: dict[str, _Channel]) -> None:
        """Decode one batch of raw messages into the series, summaries and events."""
        ch = batch.get(topics.EE_MEASURED.name)
        if ch:
            logs: list = []
            ts, vals = self._decode(ch, topics.EE_MEASURED, 1, 3, logs)
            self._note_ee_clock(ts, logs[0])
            self.ee.add(ts, vals)
            if len(ts):
                self.first_ee = int(ts[0]) if self.first_ee is None else min(self.first_ee, int(ts[0]))
                self.last_ee = int(ts[-1]) if self.last_ee is None else max(self.last_ee, int(ts[-1]))
        for topic, nb, width, _names in _SERIES:
            ch = batch.get(topic.name)
            if ch:
                ts, vals = self._decode(ch, topic, nb, width)
                if topic.type == "std_msgs/msg/Float64MultiArray" and self.map_log_times:
                    ts = self._to_stamps(ts)  # headerless: placed by log time, now on the stamp axis
                self.series[topic.name][0].add(ts, vals)
        ch = batch.get(topics.ITERATION.name)
        if ch:
            _, (parts,) = self._decode(ch, topics.ITERATION, 1, len(SUMMARY_FIELDS))
            for row in np.concatenate(parts):
                self.summaries[int(row[0])] = dict(zip(SUMMARY_FIELDS, map(float, row), strict=True))
        ch = batch.get(topics.EXPERIMENT_STATE.name)
        if ch:
            new = []
            for t, rows, _ in ch.rows():
                for ti, row in zip(self._to_stamps(t), rows, strict=True):
                    new.append((int(ti), _string_data(row.tobytes())))
            self.events.extend(new)
            self.events.sort(key=lambda e: e[0])
        ch = batch.get(topics.DRIVER_STATE.name)
        if ch:  # rare (a change of the driver's state), so as the experiment states
            for t, rows, _ in ch.rows():
                for ti, row in zip(self._to_stamps(t), rows, strict=True):
                    self.driver_states.append((int(ti), _string_data(row.tobytes())))
            self.driver_states.sort(key=lambda e: e[0])

    def _note_ee_clock(self, stamps: np.ndarray, log_t: np.ndarray) -> None:
        """Keep this batch's hand messages by log time (see ``map_log_times``)."""
        if not len(stamps):
            return
        if not self.map_log_times:
            if not (log_t != stamps).any():  # our own logs: log time = stamp, nothing to map
                return
            self.map_log_times = True
        order = np.argsort(log_t, kind="stable")
        keep = slice(-1, None) if len(self._ee_log) else slice(0, 0)  # the last one before this batch
        self._ee_log = np.concatenate([self._ee_log[keep], log_t[order]])
        self._ee_stamp = np.concatenate([self._ee_stamp[keep], stamps[order]])

    def latest_stamp(self, latest: int | None) -> int | None:
        """The latest log time read (ns), on the axis the trials are cut on."""
        if latest is None or not self.map_log_times:
            return latest
        return int(self._to_stamps(np.array([latest], np.int64))[0])

    def _spans(self, final: bool) -> list[tuple[int, int, int, bool, int | None, int | None]]:
        # A trial ends at the next experiment state; it is complete only if that state says it
        # ran to its end (see _ends_trial), not if it was paused, stopped or abandoned.
        """(k, t0, t1, complete, start state ns, end state ns) of every trial whose end is
        known (all if ``final``): its samples are those stamped in [t0, t1) ns; the stamps of
        the states that start ("running k") and end it, None where there is none (a log without
        states; the log ends in the trial)."""
        starts = [(i, t, s) for i, (t, s) in enumerate(self.events) if s.startswith("running ")]
        t_end = self.last_ee + 1 if self.last_ee is not None else 0
        if not starts:
            return [(0, self.first_ee or 0, t_end, True, None, None)] if final else []
        spans = []
        for i, t, s in starts:
            try:
                k = int(s.split()[1])
            except (IndexError, ValueError):
                raise ControlError(f"experiment state {s!r} is not 'running <k>'") from None
            if i + 1 < len(self.events):
                t_next, s_next = self.events[i + 1]
                spans.append((k, t, t_next + 1, _ends_trial(k, s_next), t, t_next))
            elif final:
                spans.append((k, t, t_end, False, t, None))
        return spans

    def ready(self, latest: int | None) -> Iterator[Trial]:
        """Trials whose data is all in: ended at least HOLD_MARGIN_NS before ``latest`` (None: log end)."""
        spans = self._spans(final=latest is None)
        for k, t0, t1, complete, start_ns, end_ns in spans[self.n_spans_done :]:
            if latest is not None and latest < t1 + HOLD_MARGIN_NS:
                break
            self.n_spans_done += 1
            self.iterations.append((k, complete))
            if self.only is None or k in self.only:
                yield self._trial(k, t0, t1, complete, start_ns, end_ns)
            self._forget(t1)
        if latest is not None:
            pending = spans[self.n_spans_done :]
            # data before the next trial's start is never needed again
            nxt = [sp[1] for sp in pending]
            if not nxt and self.events and self.events[-1][1].startswith("running "):
                nxt = [self.events[-1][0]]
            if nxt:
                self._forget(min(nxt))

    def _forget(self, cut: int) -> None:
        self.ee.drop_before(cut, keep_last=False)
        for s, _, _ in self.series.values():
            s.drop_before(cut, keep_last=True)

    def _reason(self, k: int, start_ns: int | None) -> str:
        """The recorded reason of the cut-short trial ``k`` that started at ``start_ns`` ("" if none).

        From the ``ltdm_iteration`` metadata records (read so far: a trial's record follows the
        chunk of its end, and the trial is handed out only once the log has gone on past it).
        """
        if start_ns is None:
            return ""
        recs = self.metadata.get("ltdm_iteration", ())
        for rec in recs[self._n_iteration_records :]:
            if rec.get("complete") == "False":
                try:
                    key = (int(rec["k"]), int(rec["start_ns"]))
                except (KeyError, ValueError):
                    continue
                self._reasons[key] = rec.get("reason", "")
        self._n_iteration_records = len(recs)
        return self._reasons.get((k, start_ns), "")

    def _trial(
        self, k: int, t0: int, t1: int, complete: bool, start_ns: int | None = None, end_ns: int | None = None
    ) -> Trial:
        ee_t, (ee,) = self.ee.arrays()
        if not len(ee_t):
            ee = np.zeros((0, 3))
        sel = (ee_t >= t0) & (ee_t < t1)  # a cut-off last trial's t1 is past the log's last sample
        t = ee_t[sel]
        out = {"ee": ee[sel]}
        increasing = len(t) > 0 and bool((t[1:] > t[:-1]).all())
        for topic, (s, width, names) in self.series.items():
            ts = s.stamps()
            if not len(ts):
                for nm in names:
                    out[nm] = np.full((len(t), width), np.nan)
                continue
            # held from the first message on; the controller's outputs only from the trial's own
            first = int(np.searchsorted(ts, t0, side="left")) if topic in PER_TRIAL else 0
            # one message per sample, in a row (the Recorder's steps): copy rows [i0, i0 + n)
            i0 = _same_stamps(ts, t, increasing)
            if i0 is None:  # the sample-and-hold index of each sample, and a gather
                idx = np.searchsorted(ts, t, side="right") - 1
                n = len(t)
                if n and idx[0] >= 0 and idx[-1] - idx[0] == n - 1 and not (idx[1:] == idx[:-1]).any():
                    i0 = int(idx[0])
            for j, nm in enumerate(names):
                if i0 is not None:
                    col = s.rows(j, i0, i0 + len(t))
                    col[: max(first - i0, 0)] = np.nan  # idx = i0 + arange(n) < first
                else:
                    col = s.arrays()[1][j][np.clip(idx, 0, None)]
                    col[idx < first] = np.nan
                out[nm] = col
        # the summary of k belongs to the run of k that completed (a cut-short run has none)
        summary = self.summaries.get(k) if complete else None
        reason = "" if complete else self._reason(k, start_ns)
        return Trial(
            k=k,
            complete=complete,
            t=t / 1e9,
            summary=summary,
            stamp_ns=t,
            reason=reason,
            start_ns=start_ns,
            end_ns=end_ns,
            **out,
        )


def _same_stamps(ts: np.ndarray, t: np.ndarray, increasing: bool) -> int | None:
    """i0 such that ``searchsorted(ts, t, "right") - 1`` is ``i0 + arange(len(t))``, found
    without that search: ``ts[i0:i0 + n]`` is ``t`` (strictly ``increasing``, n > 0) and
    ``ts[i0 + n]`` (if any) is later than ``t[-1]``; None when that is not so.

    ``ts`` (M,) and ``t`` (n,) ns, ``ts`` sorted.
    """
    if not increasing:
        return None
    n = len(t)
    i0 = int(np.searchsorted(ts, t[0], side="right")) - 1
    if i0 < 0 or i0 + n > len(ts) or (i0 + n < len(ts) and ts[i0 + n] <= t[-1]):
        return None
    return i0 if np.array_equal(ts[i0 : i0 + n], t) else None


def read_log(
    path: str | os.PathLike,
    *,
    require: Collection[topics.Topic] = (topics.EE_MEASURED, topics.EE_DESIRED),
    only: Collection[int] | None = None,
) -> Log:
    """Read a log into memory: every trial (or those in ``only``), see :class:`LogStream`.

    A 100-iteration x 60 s log needs ~15 GB this way; iterate a :class:`LogStream`
    instead to hold one trial at a time.

    Raises:
        ControlError: missing file, not a log (foreign file), corrupt chunk, missing topics.
    """
    stream = LogStream(path, require=require, only=only)
    return stream.as_log(list(stream))
