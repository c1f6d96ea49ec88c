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
trial's ``command`` is then its tension row. The joint and muscle states and the hand are also
read from ``topics.MEASUREMENT`` (a bag of what the controller takes; the sim's has the hand,
the driver's none): a period the separate topics (``JOINT_STATES``, ``MUSCLE_STATES``,
``EE_MEASURED``) do not have is taken from the measurement, so that a bag with both, one of
which started later or lost messages, has every period once (the separate topic's where both
do: the same values).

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
one trial k=0. In a bag of the controller node's topics (no Recorder "done k"), that next state
("returning k+1", "done k+1") comes only after the learning update, which the node spreads over
the control periods after the trial while it holds the arm: a trial whose /ltdm/iteration
summary is in the bag ends at its summary's ``samples``-th measurement instead (the trial the
node's own log has), and is complete whatever state followed (a pause during the update is
"paused k+1"). Without a summary (a trial cut short, a bag without the topic) the state ends it.

Damaged files (a flipped or overwritten byte, not only a cut tail): a finished MCAP file is
read by its summary (the schemas and channels from its copies; every chunk and metadata record
at the offset and length its index gives), so a damaged record loses only itself; a chunk that
fails its CRC, size or decompression, or a record that does not parse, is passed over and
listed in ``LogStream.damaged`` / ``Log.damaged`` (:class:`Damage`: byte offset, kind, the
log-time range lost, reason), and a trial that overlaps lost data is handed out cut short
("log damaged: ..."). An unfinished file (no footer: a killed run) is read record by record up
to its first incomplete record, ``truncated``; each record's length field is checked against
its own inner sizes (a chunk's compressed size, a metadata record's name and map, a message
index's entries), so a damaged length is read past (nothing lost), and a walk that lost its step
scans forward to the next record that checks: the bytes in between are damage ("log damaged
... from byte N to M"), never a truncation that drops the trials after them. A damaged message
index loses nothing (it holds no data) when a record that checks follows it. A file cut in a
chunk keeps the whole records of the chunk's part it has (zstd, uncompressed), and
``Log.truncation`` says where it was cut and what was lost. No damage is a Python traceback:
what cannot be passed over is a ControlError naming the file, the record and its byte offset.
:func:`read_log` is strict by default (ControlError at damage that loses data).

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
import re
import struct
import zlib
from collections.abc import Callable, Collection, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from ltdm_msgs_py.convert import (
    MEASUREMENT_HAND,
    MEASUREMENT_JOINTS,
    MEASUREMENT_MUSCLES,
    MEASUREMENT_NAMES,
    MEASUREMENT_NAMES_HAND,
    FixedLayout,
)
from ltdm_msgs_py.errors import ConversionError
from ltdm_msgs_py.msgtypes import plain_types

from ltdm_msgs_py import arm, command, topics

from . import ControlError
from .recording import (
    EVENT_TOPICS,
    LIBRARY,
    LOG_FORMAT,
    LOG_TOPICS,
    MAGIC,
    METADATA_CRC,
    MUSCLE_DESIRED,
    SUMMARY_FIELDS,
    fixed_layouts,
    metadata_crc,
)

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

#: The one state message a period of the sim and the driver (topics.MEASUREMENT): its periods
#: the separate state topics lack are read from it (:meth:`_Assembler._merge_measurement`); its
#: layouts, with the hand (the sim's, 25 names) or without (the driver's, 22).
_MEASUREMENT_LAYOUTS = tuple(
    FixedLayout.joint_state(names, fields=3) for names in (MEASUREMENT_NAMES_HAND, MEASUREMENT_NAMES)
)
_MEASUREMENT_WIDTHS = (len(MEASUREMENT_NAMES_HAND), len(MEASUREMENT_NAMES))

#: The message type of each topic the reader decodes (another type is refused, named).
_TOPIC_TYPES = {t.name: t.type for t in (*LOG_TOPICS, *EVENT_TOPICS, topics.MEASUREMENT)}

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
        summary: the recorded /ltdm/iteration summary {field: value} of this run of k, or None.
        stamp_ns: the samples' stamps (ns), (N,) int64: ``t`` exactly (``t`` near 1.8e9 s on
            a wall-clock run resolves only ~240 ns; join with other recordings on these).
        reason: why the trial was cut short, as recorded ("driver state 'fault'",
            "operator command 'pause'", ...); "" for a complete trial, and for one whose log
            says no reason (older logs, bags, a log that ends in the trial). A trial that
            overlaps data the log lost to damage (see :class:`LogStream`) is cut short with
            "log damaged: <the damage>" (and "; <the recorded reason>" if there is one).
        start_ns: the stamp (ns) of the trial's start (its "running k" state), or None (a log
            without experiment states).
        end_ns: the stamp (ns) of the state that ended it ("done k", "abandoned k", ...), or
            None when the log ends in the trial (or has no experiment states). Of a bag's trial
            ended by its summary: the stamp of its last measurement (the controller's state came
            later, after its learning update), where the node's own log has its "done k".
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
        damaged: the damaged parts of the file passed over, [:class:`Damage`] in file order
            (empty for an intact file; :func:`read_log` raises at damage that loses data,
            unless ``strict=False``).
        truncation: where an unfinished file was cut in the middle of a record and what of it
            was lost ("truncated at byte N, in a chunk from t = ... s to t = ... s (...): its
            messages up to t = ... s read, those after lost"); "" if it was not (cut between
            records, in a message index, or not truncated).
    """

    path: Path
    trials: list[Trial]
    metadata: dict[str, list[dict[str, str]]] = field(default_factory=dict)
    truncated: bool = False
    message_count: int = 0
    iterations: list[tuple[int, bool]] = field(default_factory=list)
    driver_states: list[tuple[int, str]] = field(default_factory=list)
    damaged: list[Damage] = field(default_factory=list)
    truncation: str = ""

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


#: One batch of a source: {topic: pending raw messages}, and the latest log time read (ns).
Batch = tuple[dict[str, _Channel], int]


# ============================================================================= MCAP records

_HEAD = struct.Struct("<BQ")  # a record's opcode and body length (bytes)
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
_HH = struct.Struct("<HH")
_CHUNK_HEAD = struct.Struct("<QQQI")  # message start and end time (ns), uncompressed size, CRC-32
_MESSAGE_HEAD = struct.Struct("<HIQ")  # channel id, sequence, log time (ns) (publish time follows)
_FOOTER_BODY = struct.Struct("<QQI")  # summary start, summary offset start, summary CRC-32

#: The kinds of record of the MCAP spec, by opcode (the names the damage reports use).
_KIND = {
    0x01: "header",
    0x02: "footer",
    0x03: "schema",
    0x04: "channel",
    0x05: "message",
    0x06: "chunk",
    0x07: "message index",
    0x08: "chunk index",
    0x09: "attachment",
    0x0A: "attachment index",
    0x0B: "statistics",
    0x0C: "metadata",
    0x0D: "metadata index",
    0x0E: "summary offset",
    0x0F: "data end",
}

#: The opcodes of the records the spec has in the data section (the others: the summary's, or none).

#: Chunk compressions this reader decompresses.
_COMPRESSIONS = ("", "zstd", "lz4")


#: The inner sizes of the records that have them, after the opcode and length (what the walk of
#: a file checks a record's length field against): a byte count of fixed fields, "s" a u32 byte
#: length and that many bytes (a string, a map, a message index's entries), "q" the same with a
#: u64 length (a chunk's records, an attachment's data).
_SHAPES = {
    0x01: ("s", "s"),  # header: profile, library
    0x03: (2, "s", "s", "s"),  # schema: id, name, encoding, data
    0x04: (4, "s", "s", "s"),  # channel: id, schema id, topic, message encoding, metadata
    0x06: (28, "s", "q"),  # chunk: message times, uncompressed size, CRC, compression, records
    0x07: (2, "s"),  # message index: channel id, entries
    0x09: (16, "s", "s", "q", 4),  # attachment: times, name, media type, data, CRC
    0x0C: ("s", "s"),  # metadata: name, map
    0x0F: (4,),  # data end: the data section's CRC
}

#: What the damage notes call those sizes.
_SIZES = {
    0x01: "strings",
    0x03: "fields",
    0x04: "fields",
    0x06: "header's sizes",
    0x07: "entries",
    0x09: "fields",
    0x0C: "name and map",
    0x0F: "CRC",
}

#: Where a record may start, for the scan of a walk out of step (candidates only, each then
#: checked with the record after it): a chunk (zstd, lz4 or uncompressed) or a metadata record
#: or message index of less than 4 GiB, a DataEnd.
_SYNC = re.compile(
    rb"(?=\x06.{4}\x00{4}.{28}(?:\x04\x00{3}zstd|\x03\x00{3}lz4|\x00{4})|[\x07\x0c].{4}\x00{4}|\x0f\x04\x00{7})",
    re.DOTALL,
)

#: The scan reads the file this many bytes at a time.
_SCAN_BLOCK = 1 << 20


def _past(length: int, end: int) -> str:
    """The damage note of a length field that runs past ``end``."""
    return f"its length field ({length} bytes) runs past byte {end}"


def _mismatch(note: str) -> str:
    """The first part of a walk's note on a record whose length field and own sizes disagree
    ("its length field says N bytes, its name and map M"), without what it was read by."""
    return note.rsplit(": read by ", 1)[0]


def _whole_records(raw) -> tuple[int, int]:
    """(bytes, latest message log time ns or 0) of the whole records at the start of ``raw``
    (the part of a chunk's records a cut file still has)."""
    pos, last, n = 0, 0, len(raw)
    while pos + 9 <= n:
        op, length = _HEAD.unpack_from(raw, pos)
        if pos + 9 + length > n:
            break
        if op == 0x05 and length >= 22:
            last = max(last, _U64.unpack_from(raw, pos + 9 + 6)[0])
        pos += 9 + length
    return pos, last


def _kind(op: int) -> str:
    return _KIND.get(op, f"record (opcode {op:#04x})")


class _Bad(Exception):
    """A record (or a part of one) that does not parse or check; the text says what is wrong."""


def _fields(st: struct.Struct, buf, pos: int, end: int) -> tuple:
    """``st.unpack_from(buf, pos)`` of fields that lie within ``buf[:end]``; else _Bad."""
    if pos + st.size > end:
        raise _Bad(f"a field at its byte {pos} runs past its end (byte {end})")
    return st.unpack_from(buf, pos)


def _read_str(buf, pos: int, end: int) -> tuple[str, int]:
    """The string (u32 byte length, UTF-8 bytes) at ``buf[pos]``, within ``buf[:end]``: (text,
    the position after it); _Bad if it runs past ``end`` or is not UTF-8."""
    (n,) = _fields(_U32, buf, pos, end)
    if pos + 4 + n > end:
        raise _Bad(f"a string of {n} bytes at its byte {pos} runs past its end (byte {end})")
    try:
        return bytes(buf[pos + 4 : pos + 4 + n]).decode(), pos + 4 + n
    except UnicodeDecodeError as exc:
        raise _Bad(f"a string at its byte {pos} is not UTF-8 ({exc.reason})") from None


def _read_map(buf, pos: int, end: int) -> tuple[dict[str, str], int]:
    """The string -> string map (u32 byte length, then key, value, ...) at ``buf[pos]``, within
    ``buf[:end]``: (map, the position after it); _Bad if any part of it does not parse."""
    (n,) = _fields(_U32, buf, pos, end)
    p, stop = pos + 4, pos + 4 + n
    if stop > end:
        raise _Bad(f"a map of {n} bytes at its byte {pos} runs past its end (byte {end})")
    out = {}
    while p < stop:
        k, p = _read_str(buf, p, stop)
        v, p = _read_str(buf, p, stop)
        out[k] = v
    return out, stop


def _metadata_record(buf, end: int, crc_required: bool = False) -> tuple[str, dict[str, str]]:
    """(name, map) of the metadata record ``buf[:end]`` (header included); _Bad unless its name
    and map fill it exactly, and its :data:`~ltdm_control.recording.METADATA_CRC` entry matches
    them. ``crc_required``: the file is an ``ltdm-log 2`` (its "ltdm_code" record says so), in
    which every record has that entry; else one without it is an older log's, taken as it is.
    The map is returned without the entry."""
    name, p = _read_str(buf, 9, end)
    values, p = _read_map(buf, p, end)
    if p != end:
        raise _Bad(f"its map ends at its byte {p}, the record at byte {end}")
    crc = values.pop(METADATA_CRC, None)
    if crc is None and (crc_required or (name == "ltdm_code" and values.get("format") == LOG_FORMAT)):
        raise _Bad(
            f"it has no {METADATA_CRC} entry, which every record of an {LOG_FORMAT} log has (a changed byte)"
        )
    if crc is not None and crc != metadata_crc(name, values):
        raise _Bad(f"its {METADATA_CRC} {crc} does not match its name and entries (a changed byte)")
    return name, values


def _chunk_header(buf, end: int) -> tuple[int, int, int, int, str, int, int]:
    """(message start ns, message end ns, uncompressed size, CRC-32, compression, payload start,
    payload size (bytes)) of the chunk record ``buf[:end]`` (header included); _Bad if they do
    not parse or the payload runs past ``end``."""
    t0, t1, usize, crc = _fields(_CHUNK_HEAD, buf, 9, end)
    comp, p = _read_str(buf, 9 + _CHUNK_HEAD.size, end)
    (csize,) = _fields(_U64, buf, p, end)
    if p + 8 + csize > end:
        raise _Bad(f"its compressed size ({csize} bytes) runs past its end (byte {end})")
    return t0, t1, usize, crc, comp, p + 8, csize


def _decompress(payload, comp: str, usize: int, crc: int):
    """The records of a chunk: its ``payload`` (bytes-like) decompressed (``comp``: "zstd",
    "lz4" or "" for none), checked against its uncompressed size ``usize`` (bytes) and its
    CRC-32 ``crc`` (0: none recorded); _Bad saying which check fails."""
    try:
        if comp == "zstd":
            import zstandard

            raw = zstandard.ZstdDecompressor().decompress(payload, max_output_size=usize)
        elif comp == "lz4":
            import lz4.frame

            raw = lz4.frame.decompress(bytes(payload))
        elif comp == "":
            raw = payload
        else:
            raise _Bad(f"unknown compression {comp!r} (zstd, lz4 or none)")
    except _Bad:
        raise
    except Exception as exc:  # the decompressors' own errors (and a damaged size's MemoryError)
        raise _Bad(f"does not decompress ({comp}: {exc})") from None
    if len(raw) != usize:
        raise _Bad(f"fails its size check (its records are {len(raw)} bytes, {usize} recorded)")
    if crc:
        got = zlib.crc32(raw)
        if got != crc:
            raise _Bad(f"fails its CRC check (CRC-32 {got:#010x} of its records, {crc:#010x} recorded)")
    return raw


def _when(ns: int) -> str:
    """A log time (ns) for people: "t = 12.345 s", or the UTC date and time (ms) of a wall-clock
    time (from 1e9 s on, as ``analysis.format_stamp``)."""
    if ns >= 10**18:
        import datetime

        sec, rest = divmod(int(ns), 1_000_000_000)
        d = datetime.datetime.fromtimestamp(sec, tz=datetime.timezone.utc)
        return f"{d:%Y-%m-%d %H:%M:%S}.{rest // 1_000_000:03d} UTC"
    return f"t = {ns * 1e-9:.3f} s"


@dataclass
class Damage:
    """A damaged part of an MCAP log, passed over while reading it (see :class:`LogStream`).

    Attributes:
        offset: byte offset in the file of the damaged record.
        kind: what it is ("chunk", "metadata", "channel", "schema", "header", "message",
            "message index", "summary", "footer", "statistics", "record" for bytes that are no
            record the reader can tell).
        reason: what is wrong ("fails its CRC check (...)", "its length field (...) runs past
            byte N", ...).
        start_ns, end_ns: the log-time range (ns, both included) of the messages lost with it:
            a chunk's from the summary's chunk index; without one (an unfinished file), from
            the latest message read before it to the first of the next chunk read (and the
            chunk's own header where that is usable); ``end_ns`` None: to the end of the log
            (no chunk was read after it); both None when no messages were lost (a metadata
            record) or the time is not known.
        lost: False when nothing was lost: a copy stood in (the summary's copy of a channel,
            the chunk index's offset and length of a chunk whose opcode or length field is
            damaged) and every byte that matters was checked and read.
    """

    offset: int
    kind: str
    reason: str
    start_ns: int | None = None
    end_ns: int | None = None
    lost: bool = True

    def text(self) -> str:
        """One line for people: "chunk at byte 1234 (t = 3.302 s to t = 4.105 s): fails ..."."""
        when = ""
        if self.start_ns is not None:
            upto = _when(self.end_ns) if self.end_ns is not None else "the log's end"
            when = f" ({_when(self.start_ns)} to {upto})"
        return f"{self.kind} at byte {self.offset}{when}: {self.reason}"


@dataclass
class _ChunkIndex:
    """A Chunk Index record of the summary: message start / end time (ns), the chunk record's
    offset and length (bytes, header included), the length of its message indexes after it,
    its compression and compressed / uncompressed size (bytes)."""

    t0: int
    t1: int
    offset: int
    length: int
    index_length: int
    compression: str
    csize: int
    usize: int

    @property
    def payload(self) -> int:
        """Where the compressed records start in the chunk record (bytes from its start)."""
        return 9 + _CHUNK_HEAD.size + 4 + len(self.compression.encode()) + 8


@dataclass
class _Summary:
    """What the summary section of a finished file says (``usable`` False: not to be trusted,
    e.g. it fails its CRC; then only ``data_end`` is set).

    ``data_end``: where the data section ends (byte). ``schemas`` / ``channels``: the summary's
    copies of those records (whole records, header included) by id. ``chunks`` /
    ``metadata``: the Chunk Index records, the Metadata Index records ((offset, length,
    name)), in file order. ``counts``: the Statistics' message count per channel id (None: no
    Statistics). ``complete``: the indexes cover every chunk, metadata record and channel of
    the file (as far as the Statistics tell).
    """

    data_end: int
    usable: bool = False
    schemas: dict[int, bytes] = field(default_factory=dict)
    channels: dict[int, bytes] = field(default_factory=dict)
    chunks: list[_ChunkIndex] = field(default_factory=list)
    metadata: list[tuple[int, int, str]] = field(default_factory=list)
    counts: dict[int, int] | None = None
    complete: bool = False


def _parse_summary(buf, end: int, data_end: int) -> _Summary:
    """The summary records ``buf[:end]`` (those before the summary offsets), of a file whose
    data section ends at byte ``data_end``; _Bad if any of them does not parse or an index does
    not fit the data section."""
    s = _Summary(data_end=data_end, usable=True)
    stats = None
    pos = 0
    while pos < end:
        op, length = _fields(_HEAD, buf, pos, end)
        stop = pos + 9 + length
        if stop > end:
            raise _Bad(f"its {_kind(op)} record at its byte {pos} runs past its end")
        rec = bytes(buf[pos:stop])
        n = len(rec)
        if op == 0x03:
            (sid,) = _fields(_U16, rec, 9, n)
            _read_str(rec, 11, n)
            s.schemas[sid] = rec
        elif op == 0x04:
            cid, _sid = _fields(_HH, rec, 9, n)
            _, p = _read_str(rec, 13, n)
            _, p = _read_str(rec, p, n)
            _read_map(rec, p, n)
            s.channels[cid] = rec
        elif op == 0x08:
            t0, t1, offset, clen = _fields(struct.Struct("<QQQQ"), rec, 9, n)
            (mlen,) = _fields(_U32, rec, 41, n)
            p = 45 + mlen
            (ilen,) = _fields(_U64, rec, p, n)
            comp, p = _read_str(rec, p + 8, n)
            csize, usize = _fields(struct.Struct("<QQ"), rec, p, n)
            ci = _ChunkIndex(t0, t1, offset, clen, ilen, comp, csize, usize)
            if ci.payload + csize != clen:
                raise _Bad(f"the chunk index of byte {offset} has a chunk length that its sizes do not fill")
            s.chunks.append(ci)
        elif op == 0x0D:
            offset, mlen = _fields(struct.Struct("<QQ"), rec, 9, n)
            name, _ = _read_str(rec, 25, n)
            s.metadata.append((offset, mlen, name))
        elif op == 0x0B:
            stats = _fields(struct.Struct("<QHIIII"), rec, 9, n)
            (mlen,) = _fields(_U32, rec, 9 + 26 + 16, n)
            p, stop_map = 9 + 26 + 16 + 4, 9 + 26 + 16 + 4 + mlen
            if stop_map > n:
                raise _Bad("its statistics' channel counts run past their record")
            s.counts = {}
            pair = struct.Struct("<HQ")
            while p < stop_map:
                cid, count = _fields(pair, rec, p, stop_map)
                s.counts[cid] = count
                p += pair.size
        pos = stop
    s.chunks.sort(key=lambda c: c.offset)
    s.metadata.sort()
    # the indexed records lie in the data section, one after another
    spans = sorted([(c.offset, c.length) for c in s.chunks] + [(o, n) for o, n, _ in s.metadata])
    prev = 8
    for offset, length in spans:
        if offset < prev or length < 9 or offset + length > data_end:
            raise _Bad(
                f"an index says a record of {length} bytes is at byte {offset}: not in the data section"
            )
        prev = offset + length
    if stats is not None:
        _n, _schemas, n_channels, _att, n_metadata, n_chunks = stats
        s.complete = (
            bool(s.chunks and s.channels)
            and n_chunks == len(s.chunks)
            and n_metadata == len(s.metadata)
            and n_channels <= len(s.channels)
        )
    else:  # (a file that indexes its chunks indexes them all)
        s.complete = bool(s.chunks and s.channels)
    return s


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
    """MCAP reader: by the summary's indexes where the file is finished, else record by record.

    A finished file (a footer, and a summary section that passes its CRC) is read by its
    summary: the schemas and channels are the summary's copies (a data-section copy that
    differs is damage, and passed over), every chunk and metadata record is read at the offset
    and length its index gives (so a damaged opcode or length field loses nothing), and the
    records between the indexed ones are read one after another up to the next indexed one
    (a record that runs past it, or past the data section, is damage: the rest of that stretch
    is passed over). A file whose footer is there but whose summary is not usable is read
    record by record up to its footer; what runs past that is damage. An unfinished file (no
    footer: a killed run) is read record by record up to the first record that checks and runs
    past the file's end (``truncated``; :attr:`truncation` says what of a record cut there was
    lost); a length field that disagrees with its record's own sizes, or a walk out of step, is
    damage, read past (see :meth:`_walk`).

    A chunk that fails its CRC, size or decompression, and any record that does not parse, is
    passed over and listed in :attr:`damaged` (:class:`Damage`); ``strict``: ControlError at
    the first damage that loses data instead. Yields one :data:`Batch` per chunk (and per
    ``BAG_BATCH`` unchunked messages); fills :attr:`metadata` as it passes metadata records.
    """

    def __init__(self, path: Path, strict: bool = False):
        self.path = path
        self.strict = strict
        self.schemas: dict[int, str] = {}
        self.channels: dict[int, _Channel] = {}
        self.metadata: dict[str, list[dict[str, str]]] = {}
        self.truncated = False
        self.truncation = ""  # where an unfinished file was cut in a record, and what was lost
        self.damaged: list[Damage] = []
        self.profile = ""
        self._size = 0
        self._latest = 0
        self._loose = 0
        self._seen: dict[int, int] = {}  # messages read per channel id (all channels)
        self._declared: set[int] = set()  # the channel ids of the channel records read (any encoding)
        self._orphans: set[int] = set()  # channel ids with messages but no channel record, said
        self._ours = False  # a Recorder log (its header's library): its channels are known
        self._copies: dict[int, dict[int, bytes]] = {}  # opcode -> id -> the summary's record
        self._open: list[tuple[Damage, int | None]] = []  # lost, their end not known yet
        self._chunked = False  # chunks seen (or indexed): a loose message is then damage

    # ------------------------------------------------------------------ the passes
    def batches(self) -> Iterator[Batch]:
        # Plain reads, record by record (not mmap): the resident memory stays one chunk.
        with open(self.path, "rb") as fh:
            n = self._size = os.fstat(fh.fileno()).st_size
            if fh.read(8) != MAGIC:
                raise ControlError(f"{self.path}: not an MCAP file")
            summary = self._summary(fh, n)
            if summary is None:  # unfinished: up to the first record past the end
                yield from self._walk(fh, 8, n, bounded=False)
                self.truncated = True  # (a DataEnd without the footer: the writer did not finish)
            elif summary.usable:
                yield from self._indexed(fh, summary)
            else:
                yield from self._walk(fh, 8, summary.data_end, bounded=True)
            self._open = []  # lost up to the log's end
            yield self._pending()

    def _summary(self, fh, n: int) -> _Summary | None:
        """The summary of a finished file (``usable`` False if it cannot be trusted: damage
        noted), None for an unfinished one (no footer)."""
        if not _has_footer(fh, n):
            return None
        foot = n - len(MAGIC) - 9 - 20
        fh.seek(foot + 9)
        start, offsets, crc = _FOOTER_BODY.unpack(fh.read(_FOOTER_BODY.size))
        without = _Summary(data_end=foot)
        if start == 0:  # finished without a summary section
            return without
        if not 8 <= start <= foot or not (offsets == 0 or start <= offsets <= foot):
            self._damage(
                foot,
                "footer",
                f"its summary offsets ({start}, {offsets}) are not in the file: read without the summary",
                lost=False,
            )
            return without
        fh.seek(start)
        blob = fh.read(foot + 9 + 16 - start)  # the summary, and the footer up to its CRC
        if crc and zlib.crc32(blob) != crc:
            self._damage(
                start, "summary", "the summary section fails its CRC check: read without it", lost=False
            )
            return without
        try:
            s = _parse_summary(blob, (offsets or foot) - start, data_end=start)
        except (_Bad, struct.error) as exc:
            self._damage(
                start, "summary", f"the summary section does not parse ({exc}): read without it", lost=False
            )
            return without
        return s

    def _indexed(self, fh, s: _Summary) -> Iterator[Batch]:
        """The data section of a finished file by its summary ``s`` (see the class)."""
        self._copies = {0x03: s.schemas, 0x04: s.channels}
        self._chunked = bool(s.chunks)
        for rec in s.schemas.values():
            self._record(0x03, rec, 9, len(rec))
        for rec in s.channels.values():
            self._record(0x04, rec, 9, len(rec))
        items = sorted(
            [(c.offset, c) for c in s.chunks] + [(m[0], m) for m in s.metadata], key=lambda x: x[0]
        )
        pos = 8
        for i, (offset, item) in enumerate(items):
            if offset > pos:
                yield from self._walk(fh, pos, offset, bounded=True, spare=s.complete)
            if isinstance(item, _ChunkIndex):
                self._indexed_chunk(fh, item)
                yield self._pending()
                pos = offset + item.length
                nxt = items[i + 1][0] if i + 1 < len(items) else s.data_end
                if pos + item.index_length <= nxt:  # its message indexes: not needed
                    pos += item.index_length
            else:
                self._indexed_metadata(fh, *item)
                pos = offset + item[1]
        if pos < s.data_end:
            yield from self._walk(fh, pos, s.data_end, bounded=True, spare=s.complete)
        self._check_counts(s)

    def _walk(self, fh, pos: int, end: int, bounded: bool, spare: bool = False) -> Iterator[Batch]:
        """The records in [pos, end) one after another, up to a DataEnd record.

        ``bounded``: ``end`` is a record boundary (the next indexed record, the end of a
        finished file's data section): a record past it is damage; else ``end`` is the end of
        an unfinished file: a record that checks and runs past it is where the file was cut
        (:meth:`_cut_in`). ``spare``: the summary's copies and indexes stand in for what is in
        [pos, end) (damage there loses nothing).

        Each record with inner sizes (a chunk's compressed size, a metadata record's name and
        map, a message index's entries, ...: ``_SHAPES``) is checked against its length field.
        Where the two disagree one of them is damaged: the walk goes on at the end of the one
        where a record that checks starts (:meth:`_pick`; the inner sizes' first), and notes
        what it did (nothing lost if the record then reads). A record that leads to no such
        place (garbage lengths, an opcode of none, a damaged length of a record without inner
        sizes) puts the walk out of step: :meth:`_resync` scans forward for the next record
        that checks and notes the bytes in between as damage ("from byte N to M"). Why: an
        unfinished file (a killed run) has no index to stand in, and one damaged length field
        must not make the rest of the log vanish as a "truncation"; the file is called cut
        only at a record that checks, or where nothing that checks follows.
        """
        while pos is not None and pos < end:
            if pos + 9 > end:
                if not bounded:
                    self.truncated = True  # (in a record's opcode and length: nothing known lost)
                else:
                    why = f"the {end - pos} bytes before byte {end} are no record"
                    self._lost_here(pos, "record", why, spare)
                return
            fh.seek(pos)
            op, length = _HEAD.unpack(fh.read(9))
            stop = pos + 9 + length
            if op not in _SHAPES or (op == 0x0F and length != 4):
                if op == 0x05 and not self._chunked:  # a loose message: nothing to check it by
                    if stop > end and not bounded:
                        self._cut_at(pos, end, "message", "it is lost")
                        return
                    if stop > end:
                        pos = self._resync(fh, pos, end, bounded, spare, "message", _past(length, end))
                        continue
                    fh.seek(pos)
                    self._top_record(op, fh.read(9 + length), pos, spare)
                    if self._loose >= BAG_BATCH:
                        yield self._pending()
                    pos = stop
                else:
                    pos = self._odd(fh, op, pos, stop, end, bounded, spare)
                continue
            own = self._extent(fh, op, pos)
            if op == 0x0F and own == stop:  # DataEnd: the summary section follows
                return
            nxt, found = (stop, None) if own == stop else self._pick(fh, pos, (own, stop), end, bounded)
            if nxt is None:  # neither its length field nor its own sizes lead to a record
                sizes = f"its {_SIZES[op]} ({own - pos - 9})"
                why = f"its length field ({length} bytes) and {sizes} lead to no record"
                pos = self._resync(fh, pos, end, bounded, spare, _kind(op), why, found)
                continue
            if nxt > end:
                if not bounded:
                    yield from self._cut_in(fh, op, pos, end)
                    return
                pos = self._resync(fh, pos, end, bounded, spare, _kind(op), _past(length, end))
                continue
            note = ""  # which of the two is damaged, and which the record was read by
            if nxt != stop:
                note = (
                    f"its length field says {length} bytes, its {_SIZES[op]} {own - pos - 9}: read by those"
                )
            elif own != stop:
                note = f"its {_SIZES[op]} say {own - pos - 9} bytes, its length field {length}: read by that"
            if op == 0x07:
                if (nxt - pos - 15) % 16 or self._is_chunk(fh, pos, nxt):
                    pos = self._odd(fh, op, pos, nxt, end, bounded, spare)
                    continue
                if note:  # (a record that checks starts at nxt: the walk is in step)
                    why = f"{_mismatch(note)}: passed over to byte {nxt} (it holds no data: nothing lost)"
                    self._damage(pos, "message index", why, lost=False)
            elif op == 0x06:
                self._chunked = True
                fh.seek(pos)
                self._chunk(fh.read(nxt - pos), pos, spare, note)
                yield self._pending()
            else:
                fh.seek(pos)
                self._top_record(op, fh.read(nxt - pos), pos, spare, note)
                if self._loose >= BAG_BATCH:
                    yield self._pending()
            pos = nxt

    def _odd(self, fh, op: int, pos: int, stop: int, end: int, bounded: bool, spare: bool) -> int | None:
        """A record the walk cannot take as it is, at byte ``pos`` (its length field says it
        ends at ``stop``): a private record (opcode 0x80-0xFF), an opcode of none, a message in
        a chunked file, a DataEnd or message index whose sizes are wrong; where the walk goes on
        (None: nowhere, the walk ends).

        In step (a record that checks starts at ``stop``) its body tells what it was: a chunk
        whose opcode is damaged (lost: no index to read it by), a message index's (nothing
        lost: it holds no data), a metadata record's (lost, named), else an unknown record
        (lost; in a chunked file no messages with it: they are all in chunks, and the chunks
        around it are in step). Out of step: :meth:`_resync`.
        """
        length = stop - pos - 9
        if op >= 0x80:
            what = f"a private record (opcode {op:#04x})"
        elif op == 0x05:
            what = "a message outside the chunks of a chunked file (a damaged record?)"
        elif op == 0x07:
            what = "its length fields disagree (a damaged record?)"
        elif op == 0x0F:
            what = f"a data end record of {length} bytes (4 in the spec)"
        else:
            what = f"its opcode {op:#04x} is no data-section record's"
        if not (stop <= end and self._checks_at(fh, stop, end, bounded)):
            why = f"{what}, and its length field ({length} bytes) leads to no record"
            kind = _kind(op) if op != 0x0F else "record"
            if stop > end and not bounded and op >= 0x80:  # a private record cut by the file's end?
                q = self._scan(fh, pos + 1, end, bounded)
                if q is None:  # (nothing after it checks: the cut)
                    self._cut_at(pos, end, kind, "it is lost")
                    return None
                return self._resync(fh, pos, end, bounded, spare, kind, why, q)
            return self._resync(fh, pos, end, bounded, spare, kind, why)
        if op >= 0x80:  # (private records: passed over)
            return stop
        if op == 0x05:
            self._damage(pos, "message", what + ": passed over", lost=False)
            return stop
        if self._is_chunk(fh, pos, stop):
            fh.seek(pos + 9)
            times = _CHUNK_HEAD.unpack(fh.read(_CHUNK_HEAD.size))[:2]
            if spare:
                why = f"{what}; its body is a chunk's that no chunk index lists: passed over"
                self._damage(pos, "chunk", why, lost=False)
            else:
                self._lost_chunk(pos, f"{what}; its body is a chunk's (no index to read it by)", times)
            return stop
        if self._extent(fh, 0x07, pos) == stop and length >= 6 and (length - 6) % 16 == 0:
            why = f"{what}; its body is a message index's: passed over (it holds no data: nothing lost)"
            self._damage(pos, "message index", why, lost=False)
            return stop
        meta = None
        if self._extent(fh, 0x0C, pos) == stop:
            fh.seek(pos)
            try:
                meta, _ = _metadata_record(fh.read(9 + length), 9 + length)
            except (_Bad, struct.error):
                pass
        if meta is not None:
            self._damage(
                pos,
                "metadata",
                f"{what}; its body is the metadata record {meta!r}: passed over",
                lost=not spare,
            )
        elif self._chunked and not spare:  # in step: what it was is lost, not a chunk
            self._damage(
                pos, "record", f"{what}: passed over (no chunk is lost with it: the walk is in step after it)"
            )
        else:
            self._lost_here(pos, "record", f"{what}: passed over", spare)
        return stop

    def _resync(
        self,
        fh,
        pos: int,
        end: int,
        bounded: bool,
        spare: bool,
        kind: str,
        why: str,
        found: int | None = None,
    ) -> int | None:
        """The walk is out of step at byte ``pos`` (a ``kind`` record, ``why``): where it goes
        on, the next record that checks after ``pos`` (:meth:`_scan`), the bytes in between
        noted as damage (lost: from after the latest message read to the next chunk read).
        None when nothing up to ``end`` checks: damaged to ``end`` (in an unfinished file, to
        its end: damage, not a truncation, as the walk lost its step before it). ``found``: that
        next record, if already scanned for."""
        q = found if found is not None else self._scan(fh, pos + 1, end, bounded)
        if q is None:
            if not bounded:
                self.truncated = True  # (no footer: it is unfinished as well)
            upto = f"to byte {end}" + ("" if bounded else ", the file's end")
            self._lost_here(
                pos, kind, f"{why}: log damaged from byte {pos} {upto} (no record checks after it)", spare
            )
            return None
        self._lost_here(
            pos, kind, f"{why}: log damaged from byte {pos} to {q}, the next record that checks", spare
        )
        return q

    def _pick(
        self, fh, pos: int, stops: tuple[int, int], end: int, bounded: bool
    ) -> tuple[int | None, int | None]:
        """Of the two ends the record at byte ``pos`` may have (its own sizes', its length
        field's), the first one at which a record that checks starts (or ``end``); in an
        unfinished file its own sizes' end if that is past the file's and no record that checks
        follows anywhere after ``pos`` (the file was cut in it: a damaged size that merely runs
        past the end, with valid records after it, is damage, not the cut); else None. With it,
        the record that checks after ``pos`` if that was scanned for (for :meth:`_resync`)."""
        for q in stops:
            if q <= end and self._checks_at(fh, q, end, bounded):
                return q, None
        if not bounded and stops[0] > end:
            found = self._scan(fh, pos + 1, end, bounded)
            return (stops[0] if found is None else None), found
        return None, None

    def _extent(self, fh, op: int, pos: int) -> int:
        """Where the record at byte ``pos`` ends by its own inner sizes (``_SHAPES[op]``), not
        by its length field; past the file's end if they run past it."""
        p = pos + 9
        for f in _SHAPES[op]:
            if isinstance(f, int):
                p += f
                continue
            st = _U32 if f == "s" else _U64
            fh.seek(p)
            raw = fh.read(st.size)
            if len(raw) < st.size:
                return max(p, self._size) + 1
            p += st.size + st.unpack(raw)[0]
        return p

    def _is_chunk(self, fh, pos: int, stop: int) -> bool:
        """Whether the bytes at ``pos`` are the body of a chunk record that ends at ``stop``: its
        sizes end there and its compression is one this reader knows."""
        if self._extent(fh, 0x06, pos) != stop:
            return False
        fh.seek(pos + 9 + _CHUNK_HEAD.size)
        raw = fh.read(8)
        n = _U32.unpack_from(raw)[0] if len(raw) >= 4 else -1
        return 0 <= n <= 4 and raw[4 : 4 + n].decode("latin-1") in _COMPRESSIONS

    def _checks_at(self, fh, q: int, end: int, bounded: bool, deep: bool = False) -> bool:
        """Whether a record that checks starts at byte ``q`` (or ``q`` is ``end``): a chunk of a
        known compression, a metadata record, a message index, a schema, channel, header or
        attachment whose inner sizes end where its length field says, a DataEnd; a message only
        in an unchunked file (it has nothing to check). ``deep``: and so does the next one
        (for a place found by scanning). In an unfinished file a record that runs past its end
        checks (the cut)."""
        if q == end:
            return True
        if q + 9 > end:
            return not bounded and q < end
        fh.seek(q)
        op, length = _HEAD.unpack(fh.read(9))
        stop = q + 9 + length
        if op == 0x05:
            ok = not self._chunked and not deep and length >= 22
        elif op == 0x06:
            ok = self._is_chunk(fh, q, stop)
        elif op in _SHAPES:
            ok = self._extent(fh, op, q) == stop
            ok = ok and (op != 0x07 or (length - 6) % 16 == 0) and (op != 0x0F or length == 4)
        else:
            ok = False
        if not ok:
            return False
        if stop > end:
            return not bounded
        return not deep or self._checks_at(fh, stop, end, bounded)

    def _scan(self, fh, start: int, end: int, bounded: bool) -> int | None:
        """The first byte in [start, end) at which a record that checks starts and is followed
        by one (a chunk, a metadata record, a message index or a DataEnd: ``_SYNC`` finds the
        candidates), None if there is none."""
        p = start
        while p < end:
            fh.seek(p)
            buf = fh.read(min(_SCAN_BLOCK + 64, end - p))
            for m in _SYNC.finditer(buf):
                if m.start() >= _SCAN_BLOCK:
                    break
                if self._checks_at(fh, p + m.start(), end, bounded, deep=True):
                    return p + m.start()
            p += _SCAN_BLOCK
        return None

    def _cut_at(self, pos: int, end: int, kind: str, lost: str) -> None:
        """The unfinished file ends at byte ``end`` in the ``kind`` record at byte ``pos``: it is
        truncated there, and :attr:`truncation` says so (``lost``: what of the record is)."""
        self.truncated = True
        self.truncation = f"truncated at byte {end}, in a {kind} record at byte {pos}: {lost}"

    def _cut_in(self, fh, op: int, pos: int, end: int) -> Iterator[Batch]:
        """The record at byte ``pos`` (one that checks) runs past the unfinished file's end:
        the file was cut in it. Of a chunk (a truncated copy, a full disk) the whole records
        its compressed part gives are read (zstd by a streaming decompressor; uncompressed as
        they are; lz4 not), and :attr:`truncation` says where the file was cut and what of the
        chunk is lost."""
        if op == 0x07:
            self.truncated = True  # (a message index holds no data: nothing lost)
            return
        if op != 0x06:
            self._cut_at(pos, end, _kind(op), "it is lost")
            return
        fh.seek(pos)
        data = fh.read(end - pos)
        (length,) = _U64.unpack_from(data, 1)
        self.truncated = True
        where = f"truncated at byte {end}, in a chunk at byte {pos}"
        try:
            t0, t1, _usize, _crc = _fields(_CHUNK_HEAD, data, 9, len(data))
            comp, p = _read_str(data, 9 + _CHUNK_HEAD.size, len(data))
            _fields(_U64, data, p, len(data))
        except _Bad:
            self.truncation = f"{where}, in its header: its messages are lost"
            return
        where = f"truncated at byte {end}, in a chunk from {_when(t0)} to {_when(t1)} (at byte {pos}"
        where += f", {end - pos} of its {9 + length} bytes)"
        raw = b""
        try:
            if comp == "zstd":
                import zstandard

                raw = zstandard.ZstdDecompressor().decompressobj().decompress(bytes(data[p + 8 :]))
            elif comp == "":
                raw = data[p + 8 :]
        except Exception:  # the decompressor's own errors: the part in the file is damaged too
            raw = b""
        n, last = _whole_records(raw)
        if n:
            try:
                self._take_records(bytes(raw[:n]))
            except _Bad:
                n = 0
        if not n or not last:
            self.truncation = f"{where}: its messages are lost"
            return
        self._latest = max(self._latest, last)
        self._close_open(t0)
        self.truncation = f"{where}: its messages up to {_when(last)} read, those after lost"
        yield self._pending()

    # ------------------------------------------------------------------ records
    def _pending(self) -> Batch:
        self._loose = 0
        return {ch.topic: ch.take() for ch in self.channels.values() if ch}, self._latest

    def _record(self, op, buf, body, end):
        """Take the record whose body is ``buf[body:end]``; _Bad (or struct.error) if it does
        not parse."""
        if op == 0x05:
            if end - body < 22:
                raise _Bad(f"a message record of {end - body} bytes is shorter than its header")
            cid, _seq, t = _MESSAGE_HEAD.unpack_from(buf, body)
            self._latest = max(self._latest, t)
            self._seen[cid] = self._seen.get(cid, 0) + 1
            ch = self.channels.get(cid)
            if ch is not None:
                ch.singles.append((t, bytes(buf[body + 22 : end])))
                self._loose += 1
        elif op == 0x01:
            self.profile, p = _read_str(buf, body, end)
            self._ours = _read_str(buf, p, end)[0] == LIBRARY
        elif op == 0x03:
            (sid,) = _fields(_U16, buf, body, end)
            name, _ = _read_str(buf, body + 2, end)
            self.schemas.setdefault(sid, name)
        elif op == 0x04:
            cid, sid = _fields(_HH, buf, body, end)
            topic, p = _read_str(buf, body + 4, end)
            enc, p = _read_str(buf, p, end)
            _read_map(buf, p, end)
            self._declared.add(cid)
            if cid not in self.channels and enc == "cdr":
                self.channels[cid] = _Channel(topic, self.schemas.get(sid, ""))
        elif op == 0x0C:
            name, values = _metadata_record(buf, end, self._crc_required())
            self.metadata.setdefault(name, []).append(values)

    def _top_record(self, op: int, data: bytes, at: int, spare: bool, note: str = "") -> None:
        """A record outside chunks (header included in ``data``), at file byte ``at``; ``note``:
        what is wrong with its length field (it was read by its own sizes, or the other way
        round), noted if the record then reads (nothing lost), said with the damage if not."""
        copies = self._copies.get(op)
        if copies and len(data) >= 11:
            (rid,) = _U16.unpack_from(data, 9)
            copy = copies.get(rid)
            if copy is not None:  # the summary's copy is the one read
                if copy != data:
                    self._damage(
                        at,
                        _kind(op),
                        f"differs from the summary's copy of {_kind(op)} {rid}, which is used",
                        lost=False,
                    )
                return
        try:
            self._record(op, data, 9, len(data))
        except (_Bad, struct.error) as exc:
            why = (f"{_mismatch(note)}; " if note else "") + f"does not parse ({exc}): passed over"
            if op == 0x05:
                self._lost_here(at, "message", why, False)
            elif op == 0x04 and not spare:  # every message of the channel is lost: the whole log
                self._damage(at, "channel", why, 0, None)
            else:  # a header's profile is not used; a schema's name only names the type
                self._damage(at, _kind(op), why, lost=op == 0x0C or (op == 0x03 and not spare))
            return
        if note:
            self._damage(at, _kind(op), note, lost=False)

    def _indexed_metadata(self, fh, offset: int, length: int, name: str) -> None:
        """The metadata record its index says is ``length`` bytes (header included) at byte
        ``offset``, named ``name``."""
        fh.seek(offset)
        data = fh.read(length)
        notes = []
        op, body = _HEAD.unpack_from(data, 0)
        if op != 0x0C:
            notes.append(f"its opcode is {op:#04x}, not 0x0c (metadata)")
        if body != length - 9:
            notes.append(f"its length field says {body} bytes, its metadata index {length - 9}")
        try:
            got, values = _metadata_record(data, length, self._crc_required())
        except (_Bad, struct.error) as exc:
            self._damage(offset, "metadata", f"{name!r}: {'; '.join([*notes, str(exc)])}: passed over")
            return
        if got != name:
            notes.append(f"its name reads {got!r}, its metadata index says {name!r}")
        self.metadata.setdefault(name, []).append(values)
        if notes:
            self._damage(
                offset, "metadata", f"{name!r}: {'; '.join(notes)}: read by its metadata index", lost=False
            )

    def _indexed_chunk(self, fh, ci: _ChunkIndex) -> None:
        """The chunk its chunk index ``ci`` locates, read by the index's offset, length, sizes
        and compression (the chunk's own header fields are only compared with them)."""
        if ci.compression not in _COMPRESSIONS:
            raise ControlError(
                f"{self.path}: chunk at byte {ci.offset}: unknown chunk compression {ci.compression!r}"
                " (zstd, lz4 or none)"
            )
        fh.seek(ci.offset)
        data = fh.read(ci.length)
        notes = []
        op, body = _HEAD.unpack_from(data, 0)
        if op != 0x06:
            notes.append(f"its opcode is {op:#04x}, not 0x06 (chunk)")
        if body != ci.length - 9:
            notes.append(f"its length field says {body} bytes, its chunk index {ci.length - 9}")
        t0, t1, usize, crc = _CHUNK_HEAD.unpack_from(data, 9)
        try:
            _, _, _, _, comp, p, csize = _chunk_header(data, ci.length)
            if (comp, p, csize) != (ci.compression, ci.payload, ci.csize):
                notes.append("its compression or compressed size differs from its chunk index's")
        except _Bad as exc:
            notes.append(f"its header does not parse ({exc})")
        if usize != ci.usize:
            notes.append(f"its uncompressed size field says {usize}, its chunk index {ci.usize}")
        if (t0, t1) != (ci.t0, ci.t1):
            notes.append("its time range differs from its chunk index's")
        payload = memoryview(data)[ci.payload : ci.payload + ci.csize]
        if self._take_chunk(payload, ci.compression, ci.usize, crc, ci.offset, (ci.t0, ci.t1), notes):
            if notes:
                self._damage(ci.offset, "chunk", f"{'; '.join(notes)}: read by its chunk index", lost=False)

    def _chunk(self, data: bytes, at: int, spare: bool = False, note: str = "") -> bool:
        """The chunk record ``data`` (header included) at file byte ``at``, found by walking;
        whether it was read (else damage noted). Its records are the bytes after its compressed
        size field up to the end of ``data`` (the walk has checked that end against its length
        field and its compressed size: ``note`` says what was wrong, noted if the chunk then
        reads, nothing lost). ``spare``: the chunk indexes list every chunk written, so one
        that does not read is none of them (nothing lost)."""
        prefix = f"{_mismatch(note)}; " if note else ""
        try:
            t0, t1, usize, crc = _fields(_CHUNK_HEAD, data, 9, len(data))
            comp, p = _read_str(data, 9 + _CHUNK_HEAD.size, len(data))
            _fields(_U64, data, p, len(data))
            payload = memoryview(data)[p + 8 :]
        except _Bad as exc:
            t0 = t1 = usize = crc = comp = payload = None
            why = f"its header does not parse ({exc})"
        if payload is not None:
            if self._take_chunk(payload, comp, usize, crc, at, (t0, t1), None, spare, prefix):
                if note:
                    self._damage(at, "chunk", note, lost=False)
                return True
            why = "it does not read"
        if spare:
            self._damage(at, "record", f"a chunk no chunk index lists, and {why}: passed over", lost=False)
        elif t0 is None:
            times = _CHUNK_HEAD.unpack_from(data, 9)[:2] if len(data) >= 9 + _CHUNK_HEAD.size else None
            self._lost_chunk(at, prefix + why, times)
        return False

    def _take_chunk(
        self, payload, comp, usize, crc, at, times, notes: list[str] | None, quiet=False, prefix=""
    ) -> bool:
        """Decompress, check and take one chunk's records; False (damage noted unless ``quiet``)
        if it fails.

        ``times``: its message start and end (ns); ``notes``: None for a chunk found by walking
        (its times from its own header, not to be trusted), else what is wrong with its header
        (it was located by the summary's chunk index, whose times are exact).
        """
        try:
            raw = _decompress(payload, comp, usize, crc)
            self._take_records(bytes(raw))
        except _Bad as exc:
            if quiet:
                pass
            elif notes is None:
                self._lost_chunk(at, prefix + str(exc), times)
            else:
                self._latest = max(self._latest, times[1])
                self._damage(at, "chunk", "; ".join([*notes, str(exc)]) + ": passed over", *times)
            return False
        self._latest = max(self._latest, times[1])
        self._close_open(times[0])
        self._check_orphans(at, times[0])
        return True

    def _crc_required(self) -> bool:
        """Whether the metadata records are all to have their crc32 entry (an ``ltdm-log 2``)."""
        return any(v.get("format") == LOG_FORMAT for v in self.metadata.get("ltdm_code", ()))

    def _check_orphans(self, at: int, t0: int) -> None:
        """Messages on a channel id no channel record declares (once per id): its channel record
        is damaged (its id changed, or it was lost), and every message on it is lost from the
        chunk at byte ``at`` (messages from ``t0`` ns) on: said, not dropped without a word."""
        for cid in sorted(self._seen.keys() - self._declared - self._orphans):
            self._orphans.add(cid)
            why = (
                f"{self._seen[cid]} message(s) on channel id {cid} in the chunk at this byte, which no "
                "channel record declares (a damaged or lost channel record): its messages are lost"
            )
            self._damage(at, "channel", why, t0, None)
        if not self._ours:
            return
        for cid in sorted(self._seen.keys() - self._orphans):  # a Recorder log's: only its topics
            ch = self.channels.get(cid)
            if ch is not None and ch.topic not in _TOPIC_TYPES:
                self._orphans.add(cid)
                why = (
                    f"channel {cid} of this Recorder log (its messages in the chunk at this byte on) is on "
                    f"{ch.topic!r}, none of its topics (a damaged channel record): those of the topic it was "
                    "are lost"
                )
                self._damage(at, "channel", why, t0, None)

    def _close_open(self, t0: int) -> None:
        """A chunk whose messages start at ``t0`` (ns) was read: the data lost before it (whose
        end was not known) ends before ``t0``."""
        for d, t1 in self._open:
            d.end_ns = max(t0 - 1, t1 if t1 is not None else 0, d.start_ns)
        self._open = []

    def _take_records(self, raw: bytes) -> None:
        """The records of a chunk, all or none (_Bad if one does not parse)."""
        marks = [(ch, len(ch.blocks), len(ch.singles)) for ch in self.channels.values()]
        seen, latest = dict(self._seen), self._latest
        try:
            self._records(raw)
        except (_Bad, struct.error) as exc:
            for ch, n_blocks, n_singles in marks:
                del ch.blocks[n_blocks:], ch.singles[n_singles:]
            self._seen, self._latest = seen, latest
            raise _Bad(f"its records do not parse ({exc})") from None

    def _records(self, buf: bytes) -> None:
        arr = np.frombuffer(buf, dtype=np.uint8)
        n, pos = len(buf), 0
        last: dict[tuple[int, int], int] = {}
        while pos < n:
            op, length = _HEAD.unpack_from(buf, pos)
            body = pos + 9
            if body + length > n:
                raise _Bad(f"a {_kind(op)} record at byte {pos} of its records runs past their end")
            if op == 0x05:
                cid = _U16.unpack_from(buf, body)[0]
                key = (cid, length)
                prev = last.get(key)
                last[key] = pos
                if prev is not None:
                    jumped = self._periodic(buf, arr, prev, pos)
                    if jumped:
                        pos += jumped
                        last.clear()
                        continue
            self._record(op, buf, body, body + length)
            pos = body + length
        self._loose = 0

    def _periodic(self, buf, arr, start, pos) -> int:
        """If the records in [start, pos) repeat from pos on, decode all repeats at once; bytes consumed."""
        period = pos - start
        n = len(buf)
        # Structure of one period: (offset, channel, length) of each record.
        recs, p = [], start
        while p < pos:
            op, length = _HEAD.unpack_from(buf, p)
            if op != 0x05:
                return 0
            recs.append((p - start, _U16.unpack_from(buf, p + 9)[0], length))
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
            self._seen[cid] = self._seen.get(cid, 0) + good
            ch = self.channels.get(cid)
            if ch is None:
                continue
            ts = block[:, off + 15 : off + 23].copy().view("<u8")[:, 0].astype(np.int64)
            cols = slice(off + 31, off + 9 + length)
            ch.blocks.append((ts, block[:, cols], (o[cols], a[cols])))
        return good * period

    # ------------------------------------------------------------------ damage
    def _damage(self, offset, kind, reason, start=None, end=None, lost=True) -> Damage:
        """Note damage (see :class:`Damage`); ControlError instead if ``strict`` and data are lost."""
        d = Damage(int(offset), kind, reason, start, end, lost)
        self.damaged.append(d)
        if self.strict and lost:
            raise ControlError(f"{self.path}: {d.text()}")
        return d

    def _lost_chunk(self, at: int, reason: str, times: tuple[int, int] | None) -> None:
        """A chunk found by walking that cannot be read: lost from after the latest message read
        (or its own header's start, if earlier) to before the next chunk read (or its header's
        end, if later)."""
        start, t1 = self._after_latest(), None
        if times is not None and times[0] <= times[1]:
            start, t1 = min(start, times[0]), times[1]
        self._open.append((self._damage(at, "chunk", reason + ": passed over", start), t1))

    def _lost_here(self, at: int, kind: str, reason: str, spare: bool) -> None:
        """Bytes from ``at`` on that cannot be read: nothing lost if ``spare``, else what was
        logged after the latest message read, up to the next chunk read."""
        if spare:
            self._damage(at, kind, reason, lost=False)
        else:
            self._open.append((self._damage(at, kind, reason, self._after_latest()), None))

    def _after_latest(self) -> int:
        """Where lost data may start (ns): after the latest message read (0 if none was)."""
        return self._latest + 1 if self._latest else 0

    def _check_counts(self, s: _Summary) -> None:
        """After a whole pass by the summary: the messages read per channel against its Statistics
        (not when chunks were lost: those are counted there)."""
        if s.counts is None or any(d.lost and d.kind == "chunk" for d in self.damaged):
            return
        diff = {
            cid: (n, self._seen.get(cid, 0)) for cid, n in s.counts.items() if self._seen.get(cid, 0) != n
        }
        if diff:
            fewer = any(got < n for n, got in diff.values())
            what = ", ".join(f"channel {cid}: {got} of {n}" for cid, (n, got) in sorted(diff.items())[:4])
            self._damage(
                s.data_end,
                "statistics",
                f"the messages read are not those the summary counts ({what})",
                lost=fewer,
            )


class _BagSource:
    """Raw messages of a rosbag2 bag (folder, .mcap or .db3) via rosbags, in batches."""

    def __init__(self, path: Path):
        self.path = path
        self.metadata: dict[str, list[dict[str, str]]] = {}
        self.truncated = False
        self.truncation = ""
        self.damaged: list[Damage] = []  # (rosbags raises at a damaged file)

    def batches(self) -> Iterator[Batch]:
        from rosbags.rosbag2 import Reader
        from rosbags.rosbag2.errors import ReaderError

        target = self.path.parent if self.path.suffix == ".db3" else self.path
        try:
            with Reader(target) as reader:
                chans = {c.topic: _Channel(c.topic, c.msgtype) for c in reader.connections}
                names = {t.name for t in (*LOG_TOPICS, *EVENT_TOPICS, topics.MEASUREMENT)}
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
        except FileNotFoundError as exc:
            meta = target / "metadata.yaml"
            if target.is_dir() and not meta.exists():  # rosbags says "Expected metadata file '.'"
                lone = " (a .db3 is read as its folder's bag)" if self.path.suffix == ".db3" else ""
                raise ControlError(
                    f"{self.path}: not a rosbag2 bag: {meta} is missing{lone}; "
                    f"`ros2 bag reindex {target}` writes it, or give an MCAP file"
                ) from None
            raise ControlError(f"{self.path}: not a readable rosbag2 bag: {exc}") from None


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

    want = _TOPIC_TYPES.get(ch.topic)
    if want is not None and ch.typename != want:  # (a wrong type's fields would be misread)
        raise ControlError(f"topic {ch.topic} has type {ch.typename}, expected {want}")
    types = plain_types()
    stamps, cols = [], [[] for _ in range(n_blocks)]
    try:
        for row in rows:
            msg = convert.deserialize(row.tobytes(), ch.typename, types)
            if ch.typename == "sensor_msgs/msg/JointState" and ch.topic == topics.MEASUREMENT.name:
                convert.msg_to_measurement(msg)  # its names checked (22 or 25), with its error
                _t, *vals = convert.joint_state_to_arrays(msg, MEASUREMENT_NAMES_HAND[: len(msg.name)])
                stamps.append(convert.time_to_ns(msg.header.stamp))
            elif ch.typename == "sensor_msgs/msg/JointState":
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

    def clear(self) -> None:
        """Forget every row (``seen`` stays)."""
        self.ts, self.vals, self._ordered = [], [[] for _ in self.vals], True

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
    file); :attr:`metadata`, :attr:`truncated`, :attr:`damaged`, :attr:`message_count`,
    :attr:`iterations` and :attr:`driver_states` (the recorded driver-state changes,
    [(stamp ns, text)] in time order) describe what the last pass has read so far (all of
    the log once it ends). Our Recorder writes the experiment metadata before any message,
    so :attr:`experiment` is there when the first trial is.

    A damaged MCAP file (a flipped or overwritten byte; see :class:`_McapSource`) is read as
    far as it can be: a finished file by its summary's indexes, so that every chunk and
    metadata record the damage did not touch is read. What was passed over is listed in
    :attr:`damaged` (:class:`Damage`: byte offset, kind, log-time range, reason). A trial whose
    span overlaps data lost there (a chunk that fails its CRC, size or decompression) is
    handed out cut short (``complete=False``) with the reason "log damaged: <the damage>"
    (and the recorded reason after it, if any); the trials elsewhere are read as if the file
    were intact. An experiment state ("running k", "done k") lost with a chunk is put back from
    the trial's ``ltdm_iteration`` metadata record, so the trial it started or ended is still
    found (and handed out cut short).

    Args:
        path: an MCAP file written by the Recorder or ``ros2 bag record``, a rosbag2
            sqlite3 ``.db3`` file, or a rosbag2 bag folder.
        require: topics that must have messages (ControlError before the first trial).
        only: iteration indices to hand out (None: all). The others are still read
            (their span is needed) but not assembled. Every run of a wanted k is handed
            out, also one cut short (``complete=False``); the pass ends once each wanted
            k has had a complete run (a cut-short run of k is usually repeated later).
        strict: raise ControlError at the first damage that loses data (a chunk that fails
            its CRC, a metadata record that does not parse, ...) instead of passing it over.

    Raises (when iterated):
        ControlError: missing file, not a log (foreign file), missing topics, messages of
            the wrong size; damage, if ``strict``.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        require: Collection[topics.Topic] = (topics.EE_MEASURED, topics.EE_DESIRED),
        only: Collection[int] | None = None,
        strict: bool = False,
    ):
        self.path = Path(path)
        self.require = tuple(require)
        self.only = None if only is None else {int(k) for k in only}
        self.strict = bool(strict)
        self.metadata: dict[str, list[dict[str, str]]] = {}
        self.truncated = False
        self.truncation = ""
        self.damaged: list[Damage] = []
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
            damaged=list(self.damaged),
            truncation=self.truncation,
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
            return _McapSource(path, strict=self.strict)
        if path.is_dir() or path.suffix == ".db3":
            return _BagSource(path)
        raise ControlError(f"{path}: neither an MCAP file nor a rosbag2 bag")

    def __iter__(self) -> Iterator[Trial]:
        src = self._source()
        self.metadata = src.metadata
        self.message_count = 0
        self.iterations = []
        self.truncated = False
        self.truncation = ""
        self.damaged = src.damaged  # filled as the pass reads
        asm = _Assembler(self.path, self.only, self._count, src.metadata, src.damaged)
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
            self.truncation = src.truncation
            self.iterations = list(asm.iterations)

    def _count(self, n: int) -> None:
        self.message_count += n

    def _check_required(self, asm: _Assembler) -> None:
        missing = [t.name for t in self.require if not asm.seen(t.name)]
        if missing:
            cut = " (the file is truncated: cut before any of them reached it)" if self.truncated else ""
            lost = [d for d in self.damaged if d.lost]
            if lost:
                more = f", and {len(lost) - 1} more" if len(lost) > 1 else ""
                cut += f" (the file is damaged: {lost[0].text()}{more})"
            raise ControlError(f"{self.path}: no messages on {', '.join(missing)}{cut}")


class _Assembler:
    """Decoded series and experiment-state events -> trials, as the data arrives."""

    def __init__(
        self,
        path: Path,
        only: set[int] | None,
        count: Callable[[int], None],
        metadata: dict[str, list[dict[str, str]]] | None = None,
        damaged: list[Damage] | None = None,
    ):
        self.path, self.only, self.count = path, only, count
        self.metadata = metadata if metadata is not None else {}  # the source's, filled as it reads
        self.damaged = damaged if damaged is not None else []  # the source's, filled as it reads
        self._handed_t1: int | None = None  # the end (ns) of the last span handed out
        self._reasons: dict[tuple[int, int], str] = {}  # (k, start ns) -> reason, of cut-short trials
        self._n_iteration_records = 0  # ltdm_iteration records already put into _reasons
        self.driver_states: list[tuple[int, str]] = []
        fixed = fixed_layouts()  # topic -> the layouts to try, the Recorder's first
        self.layouts = {
            name: tuple(_FastLayout(x) for x in (lay, *_ALT_LAYOUTS.get(name, ())))
            for name, lay in fixed.items()
        }
        self.layouts[topics.MEASUREMENT.name] = tuple(_FastLayout(x) for x in _MEASUREMENT_LAYOUTS)
        # The joint and muscle states and the hand read from MEASUREMENT, held apart until
        # ready() merges them into their topics' series where those have no row of the stamp
        # (a bag with both has each period twice; one that lost some of either, or started
        # one of them later, has each period once after the merge)
        self.from_measurement = {
            topics.JOINT_STATES.name: _Series(2),
            topics.MUSCLE_STATES.name: _Series(3),
            topics.EE_MEASURED.name: _Series(1),
        }
        self.ee = _Series(1)
        self.series = {topic.name: (_Series(nb), width, names) for topic, nb, width, names in _SERIES}
        self.summaries: dict[int, dict[str, float]] = {}
        # (stamp ns, k, summary) of every summary read, in time order: a trial's own summary is
        # the one of its k between its start and the state after its end (a k repeats)
        self.timed_summaries: list[tuple[int, int, dict[str, float]]] = []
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
        held = self.from_measurement.get(topic)
        if held is not None and held.seen:
            return True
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

    def _decode(self, ch: _Channel, topic: topics.Topic, n_blocks: int, width, log_times=None):
        """(stamps (M,) ns, [parts of each block: [(m_i, width), ...]]), see :func:`_decode_parts`.

        ``width``: the values per block, or a tuple of the widths allowed (one per channel)."""
        widths = width if isinstance(width, tuple) else (width,)
        try:
            ts, parts = _decode_parts(ch, self.layouts.get(topic.name, ()), n_blocks, log_times)
        except _WidthError as exc:  # some of one size, some of another (another writer joined)
            sizes = " and ".join(str(sh) for sh in sorted(exc.shapes))
            raise self._width_error(topic, f"messages of {sizes} values", width) from None
        except ControlError as exc:  # a message that does not decode: say in which file
            raise ControlError(f"{self.path}: {exc}") from None
        self.count(len(ts))
        for p in parts:
            if len(ts) and p[0].shape[1:] not in [(w,) for w in widths]:  # the parts agree (checked there)
                raise self._width_error(topic, f"{p[0].shape[1:]} values per message", width)
        return ts, parts

    def _width_error(self, topic: topics.Topic, what: str, width) -> ControlError:
        expected = " or ".join(map(str, width)) if isinstance(width, tuple) else width
        return ControlError(
            f"{self.path}: {topic.name} has {what}, expected {expected}{_ALT_NOTE.get(topic.name, '')}"
        )

    def _add_measurement(self, ch: _Channel, hands: list) -> None:
        """The joint and muscle states (and the sim's hand) of a MEASUREMENT channel, into
        :attr:`from_measurement`; the hand's (stamps, log times) appended to ``hands``."""
        logs: list = []
        ts, (pos, vel, eff) = self._decode(ch, topics.MEASUREMENT, 3, _MEASUREMENT_WIDTHS, logs)
        if not len(ts):
            return

        def cols(parts, where):
            return [p[:, where] for p in parts]

        j, m, into = MEASUREMENT_JOINTS, MEASUREMENT_MUSCLES, self.from_measurement
        into[topics.JOINT_STATES.name].add(ts, [cols(pos, j), cols(vel, j)])
        into[topics.MUSCLE_STATES.name].add(ts, [cols(pos, m), cols(vel, m), cols(eff, m)])
        if pos[0].shape[1] == len(MEASUREMENT_NAMES_HAND):
            into[topics.EE_MEASURED.name].add(ts, [cols(pos, MEASUREMENT_HAND)])
            hands.append((ts, logs[0]))

    def _note_hands(self, hands: list) -> None:
        """This batch's hand messages, (stamps, log times) of either topic: the log-time mapping
        and the first and last hand stamps."""
        ts = np.concatenate([t for t, _ in hands])
        if not len(ts):
            return
        self._note_ee_clock(ts, np.concatenate([lt for _, lt in hands]))
        lo, hi = int(ts.min()), int(ts.max())
        self.first_ee = lo if self.first_ee is None else min(self.first_ee, lo)
        self.last_ee = hi if self.last_ee is None else max(self.last_ee, hi)

    def _merge_measurement(self, upto: int | None) -> None:
        """Move the rows of :attr:`from_measurement` stamped before ``upto`` ns (all: None) into
        their topics' series, but for stamps those already have (the separate topic's row is
        kept: the same values where a bag has both)."""
        for name, held in self.from_measurement.items():
            if not held.ts:
                continue
            ts, vals = held.arrays()
            n = len(ts) if upto is None else int(np.searchsorted(ts, upto, side="left"))
            if not n:
                continue
            into = self.ee if name == topics.EE_MEASURED.name else self.series[name][0]
            have = into.stamps()
            keep = ~np.isin(ts[:n], have) if len(have) else np.ones(n, bool)
            if keep.any():
                into.add(ts[:n][keep], [[v[:n][keep]] for v in vals])
            if upto is None:
                held.clear()
            else:
                held.drop_before(upto, keep_last=False)

    def add(self, batch: dict[str, _Channel]) -> None:
        """Decode one batch of raw messages into the series, summaries and events."""
        hands: list = []
        ch = batch.get(topics.MEASUREMENT.name)
        if ch:
            self._add_measurement(ch, hands)
        ch = batch.get(topics.EE_MEASURED.name)
        if ch:
            logs: list = []
            ts, vals = self._decode(ch, topics.EE_MEASURED, 1, 3, logs)
            self.ee.add(ts, vals)
            hands.append((ts, logs[0]))
        if hands:
            self._note_hands(hands)
        for topic, nb, width, _names in _SERIES:
            ch = batch.get(topic.name)
            if ch:
                ts, vals = self._decode(ch, topic, nb, width)
                if topic.type == "std_msgs/msg/Float64MultiArray" and self.map_log_times:
                    ts = self._to_stamps(ts)  # headerless: placed by log time, now on the stamp axis
                self.series[topic.name][0].add(ts, vals)
        ch = batch.get(topics.ITERATION.name)
        if ch:
            ts, (parts,) = self._decode(ch, topics.ITERATION, 1, len(SUMMARY_FIELDS))
            for ti, row in zip(self._to_stamps(ts), np.concatenate(parts), strict=True):
                summary = dict(zip(SUMMARY_FIELDS, map(float, row), strict=True))
                self.summaries[int(row[0])] = summary
                self.timed_summaries.append((int(ti), int(row[0]), summary))
            self.timed_summaries.sort(key=lambda e: e[0])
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

    def _spans(self, final: bool) -> list[_Span]:
        # A trial ends at the next experiment state; it is complete only if that state says it
        # ran to its end (see _ends_trial), not if it was paused, stopped or abandoned. Where
        # that state is the controller's (a bag), the trial's summary may end it earlier: see
        # _cut.
        """The :class:`_Span` of every trial whose end state is known (all if ``final``)."""
        starts = [(i, t, s) for i, (t, s) in enumerate(self.events) if s.startswith("running ")]
        t_end = self.last_ee + 1 if self.last_ee is not None else 0
        if not starts:
            return [_Span(0, self.first_ee or 0, t_end, True, None, None)] if final else []
        spans = []
        for i, t, s in starts:
            try:
                k = int(s.split()[1])
            except (IndexError, ValueError):
                raise ControlError(f"experiment state {s!r} is not 'running <k>'") from None
            if i + 1 < len(self.events):
                t_next, s_next = self.events[i + 1]
                after = self.events[i + 2][0] if i + 2 < len(self.events) else None
                spans.append(_Span(k, t, t_next + 1, _ends_trial(k, s_next), t, t_next, s_next, after))
            elif final:
                spans.append(_Span(k, t, t_end, False, t, None))
        return spans

    def _summary_of(self, sp: _Span) -> dict[str, float] | None:
        """The summary of trial ``sp`` (None if none was read): the first of its k stamped from
        its start up to the experiment state after the one that ended it (the controller sends
        it just before that end state; a recorder may receive the two in either order)."""
        if sp.end_ns is None:
            return None
        hi = max(sp.after, sp.t1) if sp.after is not None else None
        first = bisect.bisect_left(self.timed_summaries, sp.t0, key=lambda e: e[0])
        for ts, k, summary in self.timed_summaries[first:]:
            if hi is not None and ts >= hi:
                break
            if k == sp.k:
                return summary
        return None

    def _cut(self, sp: _Span, summary: dict[str, float]) -> int | None:
        """The stamp (ns) of the last measurement of trial ``sp`` by its ``summary``, where the
        state that ended it came later than that (None: the end state's span stands).

        The controller node (a bag of its topics) sends the summary and its next state
        ("returning k+1", "done k+1") only after the learning update, which it spreads over
        later control periods while it holds the arm (``spread_learning``): the hold's samples
        come before that state. The trial is its ``samples`` measurements from its start: the
        finite hand positions stamped from its "running k" on, and the desired hand positions
        (stamped by the controller with the measurement it answered) where they are on the hand
        positions' stamps, so that a hand message the bag lost still counts (a desired one it
        lost, too); a hand position that is not finite is not counted (the summary leaves it
        out). Desired points on other stamps (a separate hand sensor, ``ee_source: sensor``)
        are counted alone. Fewer than ``samples`` measurements in the span (lost messages):
        None.
        """
        n = summary.get("samples", float("nan"))
        if not np.isfinite(n) or n < 1:
            return None
        n = int(round(n))
        ee_t, (ee,) = self.ee.arrays()
        lo, hi = np.searchsorted(ee_t, (sp.t0, sp.t1), side="left")
        t = ee_t[lo:hi]
        ok = np.isfinite(ee[lo:hi]).all(axis=1) if len(t) else np.zeros(0, bool)
        hand, lost = t[ok], t[~ok]
        d = self.series[topics.EE_DESIRED.name][0].stamps()
        d = d[np.searchsorted(d, sp.t0, side="left") : np.searchsorted(d, sp.t1, side="left")]
        if not len(d):
            stamps = np.unique(hand)
        elif len(hand) and np.isin(d, t).mean() >= 0.5:  # on the hand's stamps
            stamps = np.setdiff1d(np.union1d(hand, d), lost)
        else:
            stamps = np.unique(d)
        if len(stamps) < n:
            return None
        return int(stamps[n - 1])

    def ready(self, latest: int | None) -> Iterator[Trial]:
        """Trials whose data is all in: ended at least HOLD_MARGIN_NS before ``latest`` (None: log end)."""
        # rows of the measurement up to HOLD_MARGIN_NS before the latest: their topics' rows
        # of the same periods are in by then, as a trial's data is when it is handed out
        self._merge_measurement(None if latest is None else latest - HOLD_MARGIN_NS)
        lost = self._lost() if self.damaged else []
        if lost:
            self._restore_states(lost)
        spans = self._spans(final=latest is None)
        for sp in spans[self.n_spans_done :]:
            k, t0, t1, complete, start_ns, end_ns = sp.k, sp.t0, sp.t1, sp.complete, sp.start_ns, sp.end_ns
            if latest is not None and latest < t1 + HOLD_MARGIN_NS:  # (its summary is in then)
                break
            self.n_spans_done += 1
            self._handed_t1 = t1 if self._handed_t1 is None else max(self._handed_t1, t1)
            summary = self._summary_of(sp)
            # Our Recorder's "done k" / "abandoned k" is the trial's end (at its last sample).
            # After the controller's state (a bag), a summary says the trial ran to its end and
            # was learned from, whatever the state: a pause during the update is "paused k+1".
            word, _, num = (sp.end_state or "").partition(" ")
            by_state = word in ("done", "abandoned") and num == str(k)
            complete = complete or (summary is not None and not by_state)
            # (a trial of a log without experiment states (start_ns None) is the whole log: data
            # lost before its first sample is its too, e.g. a lost first chunk with "running 0")
            whole = start_ns is None
            hit = [d for d, lo, hi in lost if lo < t1 and (hi is None or hi >= t0 or whole)]
            complete = complete and not hit
            self.iterations.append((k, complete))
            if self.only is None or k in self.only:
                cut = self._cut(sp, summary) if summary is not None and not by_state else None
                if cut is not None:  # its end, as the controller's own log has it
                    t1, end_ns = cut + 1, cut
                yield self._trial(k, t0, t1, complete, start_ns, end_ns, hit, summary)
            self._forget(t1)
        if latest is not None:
            pending = spans[self.n_spans_done :]
            # data before the next trial's start is never needed again
            nxt = [sp.t0 for sp in pending]
            if not nxt and self.events and self.events[-1][1].startswith("running "):
                nxt = [self.events[-1][0]]
            if nxt:
                self._forget(min(nxt))

    def _lost(self) -> list[tuple[Damage, int, int | None]]:
        """The damage that lost data of a known time: (damage, first ns, last ns or None: to the
        log's end), on the trials' time axis (a bag's log times mapped as its experiment states)."""
        out = []
        for d in self.damaged:
            if d.lost and d.start_ns is not None:
                hi = None if d.end_ns is None else self.latest_stamp(d.end_ns)
                out.append((d, self.latest_stamp(d.start_ns), hi))
        return out

    def _restore_states(self, lost: list[tuple[Damage, int, int | None]]) -> None:
        """Put back the experiment states lost with damaged data: the "running k" and "done k" /
        "abandoned k" that a trial's ``ltdm_iteration`` metadata record places in a lost time
        range and that are not among the states read (never before a span already handed out)."""
        recs = self.metadata.get("ltdm_iteration", ())
        if not recs:
            return
        have = set(self.events)
        added = False
        for rec in recs:
            try:
                k, s, e = int(rec["k"]), int(rec["start_ns"]), int(rec["end_ns"])
            except (KeyError, ValueError):
                continue
            end_word = "done" if rec.get("complete") == "True" else "abandoned"
            for t, text in ((s, f"running {k}"), (e, f"{end_word} {k}")):
                if (t, text) in have or (self._handed_t1 is not None and t < self._handed_t1):
                    continue
                if any(lo <= t and (hi is None or t <= hi) for _, lo, hi in lost):
                    self.events.append((t, text))
                    have.add((t, text))
                    added = True
        if added:
            self.events.sort(key=lambda ev: ev[0])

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
        self,
        k: int,
        t0: int,
        t1: int,
        complete: bool,
        start_ns: int | None = None,
        end_ns: int | None = None,
        damage: Sequence[Damage] = (),
        summary: dict[str, float] | None = None,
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
        if complete and summary is None:
            summary = self.summaries.get(k)
        elif not complete:
            summary = None
        reason = "" if complete else self._reason(k, start_ns)
        if damage:  # the log lost some of this trial's data
            more = f" (and {len(damage) - 1} more)" if len(damage) > 1 else ""
            reason = f"log damaged: {damage[0].text()}{more}" + (f"; {reason}" if reason else "")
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


@dataclass
class _Span:
    """A trial's place in the log: its samples are those stamped in [t0, t1) ns.

    ``start_ns`` / ``end_ns``: the stamps of the states that start ("running k") and end it,
    None where there is none (a log without states; the log ends in the trial); ``end_state``
    the text of the one that ended it, ``after`` the stamp of the state after that one (None:
    none yet).
    """

    k: int
    t0: int
    t1: int
    complete: bool
    start_ns: int | None
    end_ns: int | None
    end_state: str | None = None
    after: int | None = None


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
    strict: bool = True,
) -> Log:
    """Read a log into memory: every trial (or those in ``only``), see :class:`LogStream`.

    A 100-iteration x 60 s log needs ~15 GB this way; iterate a :class:`LogStream`
    instead to hold one trial at a time.

    ``strict`` (the default, unlike :class:`LogStream`'s): damage that loses data (a chunk that
    fails its CRC, size or decompression, a metadata record that does not parse, ...) is a
    ControlError naming the file, the record and its byte offset; damage a copy stood in for
    (listed in ``Log.damaged`` with ``lost=False``) is not. ``strict=False``: read what can be
    read, as :class:`LogStream` does (``Log.damaged``, the trials there cut short).

    Raises:
        ControlError: missing file, not a log (foreign file), damage (if ``strict``), missing
            topics.
    """
    stream = LogStream(path, require=require, only=only, strict=strict)
    return stream.as_log(list(stream))
