"""MCAP recording of experiments (rosbag2-compatible) and reading logs back fast.

Writing: :class:`Recorder` writes one MCAP file per run, profile "ros2",
``ros2msg`` schemas in the form rosbag2 specifies (its docs/message_definition_encoding.md;
not byte for byte the text its recorder writes, see :func:`message_definition`), CDR messages,
channel metadata ``offered_qos_profiles`` (rosbag2 Jazzy YAML) and ``topic_type_hash`` (RIHS01),
and MCAP metadata records with the experiment's parameters and code version.
It is its own small MCAP writer (the format is simple) because the hot path
matters: :meth:`Recorder.write_step` only copies the step's values into a
preallocated row; the steps of a chunk are encoded together when it closes
(7 fixed-layout messages per step, column slices into a repeated byte template)
and their message indexes are built as arrays. The bytes are the same as
encoding each step on its own.

Crash safety: schemas and channels are written (and flushed) before any chunk;
:meth:`Recorder.end_iteration` closes the chunk, writes the iteration's
metadata record and flushes, so a run killed with SIGKILL keeps every
iteration whose end had reached the file: all completed ones but, with the
writer thread (``background``, the default), one that ended in the last few
ms (:meth:`Recorder.sync` waits). The reader (:mod:`ltdm_control.logread`)
reads files without a summary section.

Recorded topics (``STEP_TOPICS`` every control step, at the control rate):

* ``/ltdm/joint_states`` JointState (7): position rad, velocity rad/s
* ``/ltdm/muscle_states`` JointState (15): length m, velocity m/s, tension N
* ``/ltdm/muscle_states/desired`` JointState (15): desired length m (position only)
* ``/ltdm/tension_command`` Float64MultiArray (15, N), ``/ltdm/activation`` (15, [0, 1])
* ``/ltdm/end_effector/measured`` and ``/desired`` PointStamped (m)

and per trial ``/ltdm/experiment/state`` ("running k" at the start, "done k"
at the end, "abandoned k" for a trial cut short) and ``/ltdm/iteration`` (the summary,
``topics.ITERATION`` layout). Each trial's end also writes an ``ltdm_iteration`` MCAP
metadata record: ``k``, ``start_ns``, ``end_ns`` (int ns, as text), ``complete``
("True"/"False") and, for a trial cut short only, ``reason`` (why, e.g. "driver state
'fault'", "operator command 'pause'"; logs written before it have no such key).
``log_time`` = ``publish_time`` = the step's time stamp (sim time) in ns.

``/ltdm/driver/state`` (``topics.DRIVER_STATE``, std_msgs/String, latched QoS): the
driver's (or the sim's) state as the controller node saw it, once when the log opens and at
each change (:meth:`Recorder.write_driver_state`), stamped on the log's time axis (the
latest measurement's stamp: see ``ltdm_control.controller_node.ControllerCore``). Only the
controller node writes it; its channel is registered with its first message, so a log of
``ltdm run`` (no driver) has no such channel and is byte for byte what it was before.

Times are given in float seconds ``t``; a caller that has the exact stamp in int ns (a
measurement from ROS topics, stamped near 1.8e9 s on the wall clock, where a float second
resolves only ~240 ns) also passes ``t_ns``, which is then what the records carry: the log's
stamps equal the driver's or sim's topic stamps, and a bag of those topics joins on them.
A caller gives ``t_ns`` to all of its records of a trial or to none (trial boundaries are
compared with step stamps).

Reading: :mod:`ltdm_control.logread` (``LogStream``: one trial at a time;
``read_log``: all in memory) reads (a) our files, (b) bags of ``ros2 bag
record`` on the same topics, MCAP or sqlite3, single file or bag folder.
"""

from __future__ import annotations

import functools
import json
import os
import queue
import struct
import subprocess
import threading
import zlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from ltdm_msgs_py.convert import FixedLayout, ns_from_sec
from ltdm_msgs_py.msgtypes import plain_types

from ltdm_msgs_py import arm, topics

from . import ControlError

MUSCLE_DESIRED = topics.Topic(
    f"{topics.NAMESPACE}/muscle_states/desired", "sensor_msgs/msg/JointState", topics.SENSOR
)

#: Topics written at every control step, in this order.
STEP_TOPICS = (
    topics.JOINT_STATES,
    topics.MUSCLE_STATES,
    MUSCLE_DESIRED,
    topics.TENSION_COMMAND,
    topics.ACTIVATION,
    topics.EE_MEASURED,
    topics.EE_DESIRED,
)
#: Every topic of a log whose channel is registered when the log opens.
LOG_TOPICS = (*STEP_TOPICS, topics.ITERATION, topics.EXPERIMENT_STATE)
#: Topics registered with their first message (the controller node's driver-state changes).
EVENT_TOPICS = (topics.DRIVER_STATE,)

#: Fields of the /ltdm/iteration summary (topics.ITERATION), in order.
SUMMARY_FIELDS = ("iteration", "mean_mm", "rms_mm", "max_mm", "mean_pct", "samples")

MAGIC = b"\x89MCAP0\r\n"
_INF_DURATION = {"sec": 9223372036, "nsec": 854775807}  # rclpy's "infinite" Duration, as rosbag2 writes it


def fixed_layouts() -> dict[str, FixedLayout]:
    """The fixed CDR layout of each recorded topic that has one (topic name -> layout); a new
    dict of the layouts built once per process (read-only; ~5 ms to build)."""
    return dict(_fixed_layouts())


@functools.cache
def _fixed_layouts() -> dict[str, FixedLayout]:
    return {
        topics.JOINT_STATES.name: FixedLayout.joint_state(arm.JOINT_NAMES, fields=2),
        topics.MUSCLE_STATES.name: FixedLayout.joint_state(arm.MUSCLE_NAMES, fields=3),
        MUSCLE_DESIRED.name: FixedLayout.joint_state(arm.MUSCLE_NAMES, fields=1),
        topics.TENSION_COMMAND.name: FixedLayout.float_array("muscles", arm.N_MUSCLES),
        topics.ACTIVATION.name: FixedLayout.float_array("muscles", arm.N_MUSCLES),
        topics.EE_MEASURED.name: FixedLayout.point_stamped(),
        topics.EE_DESIRED.name: FixedLayout.point_stamped(),
        topics.ITERATION.name: FixedLayout.float_array("iteration", len(SUMMARY_FIELDS)),
    }


def qos_yaml(spec: topics.QosSpec) -> str:
    """rosbag2 (Jazzy) ``offered_qos_profiles`` YAML for one publisher with ``spec``."""
    d = _INF_DURATION
    dur = f"\n    sec: {d['sec']}\n    nsec: {d['nsec']}"
    return (
        f"- history: {spec.history}\n  depth: {spec.depth}\n  reliability: {spec.reliability}\n"
        f"  durability: {spec.durability}\n  deadline:{dur}\n  lifespan:{dur}\n  liveliness: automatic\n"
        f"  liveliness_lease_duration:{dur}\n  avoid_ros_namespace_conventions: false"
    )


def message_definition(typename: str) -> str:
    """The complete ``ros2msg`` definition of ``typename``, in the form rosbag2 specifies.

    The top-level .msg first, then each dependency after a line of 80 '=' and
    ``MSG: pkg/msg/Name`` (rosbag2's docs/message_definition_encoding.md). The fields are
    those of the .msg files, from rosbags' type store: every reader decodes them alike. The
    text is not byte for byte what ``ros2 bag record`` (Jazzy) writes, which copies the .msg
    files with their comments, names dependencies as the fields spell them (``MSG:
    std_msgs/Header``) and orders them alphabetically (an MCAP review): a tool that compares
    schemas as text sees two versions of one type when it merges our log with such a bag.
    """
    text, _ = plain_types().store.generate_msgdef(typename, ros_version=2)
    out = []
    for line in text.split("\n"):
        if line.startswith("MSG: ") and "/msg/" not in line:
            pkg, name = line[5:].split("/")
            line = f"MSG: {pkg}/msg/{name}"
        out.append(line)
    return "\n".join(out).rstrip("\n") + "\n"


@functools.cache
def code_version() -> str:
    """``git describe --always --dirty`` of this source tree, or the package version.

    Asked once per process (the code that runs is the code imported): a ``git`` subprocess is
    ~25 ms, and the controller node on the arm opens its log from the driver's 1 kHz cycle (a
    concurrency review: the first trial's start blocked the cycle 37-57 ms, and the driver
    faulted). :func:`prepare` asks it ahead."""
    try:
        out = subprocess.run(
            ["git", "describe", "--always", "--dirty", "--tags"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=10,
        )
        if out.returncode == 0 and out.stdout.strip():
            return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return "ltdm_control (no git)"


def prepare(compression: str = "zstd") -> None:
    """Do ahead what opening the first :class:`Recorder` would do once per process: the code
    version (a ``git`` subprocess), the compressor's import (zstandard's is ~0.2 s) and the
    fixed layouts. The controller node calls it as it starts, so that a log opened in the
    driver's cycle (``direct_driver``) costs milliseconds."""
    code_version()
    _fixed_layouts()
    if compression == "zstd":
        import zstandard  # noqa: F401
    elif compression == "lz4":
        import lz4.frame  # noqa: F401


# ----------------------------------------------------------------------------- MCAP primitives


def check_log_folder(folder: str | os.PathLike, what: str = "record.dir") -> None:
    """Refuse, before a run, a log folder the recorder could not write to.

    The folder may be missing (it is then created, so its nearest existing parent must be a
    writable folder); if it exists it must be a writable folder. ``~`` is expanded.

    Raises:
        ControlError: naming ``what``, the path and what is wrong.
    """
    given = os.fspath(folder)
    p = Path(os.path.expanduser(given))
    head = f"{what} {given}"
    if p.exists():
        if not p.is_dir():
            raise ControlError(f"{head}: not a folder (a file is there)")
        if not os.access(p, os.W_OK | os.X_OK):
            raise ControlError(f"{head}: the folder is not writable")
        return
    parent = p.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise ControlError(f"{head}: cannot be created ({parent} is not a folder)")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ControlError(f"{head}: cannot be created ({parent} is not writable)")


def _s(text: str) -> bytes:
    raw = text.encode()
    return struct.pack("<I", len(raw)) + raw


def _map(d: Mapping[str, str]) -> bytes:
    body = b"".join(_s(str(k)) + _s(str(v)) for k, v in d.items())
    return struct.pack("<I", len(body)) + body


#: The MCAP header's library of a Recorder log (its channels are then only :data:`LOG_TOPICS`'
#: and :data:`EVENT_TOPICS`').
LIBRARY = "ltdm_control recording"

#: The log format the "ltdm_code" record names: "ltdm-log 2" logs have :data:`METADATA_CRC` in
#: every metadata record (a record of one without it is damage: its key was changed); "ltdm-log
#: 1" logs (before 2026-12-25) have none.
LOG_FORMAT = "ltdm-log 2"

#: The entry of every metadata record the Recorder writes that holds the CRC-32 (8 hex digits)
#: of its name and other entries (:func:`metadata_crc`): a changed byte in a run's parameters
#: (``ltdm replay`` runs them again) is found, as a chunk's CRC finds one in the data.
METADATA_CRC = "crc32"


def metadata_crc(name: str, values: Mapping[str, str]) -> str:
    """The CRC-32 (8 lowercase hex digits) of a metadata record's ``name`` and ``values`` (its
    entries other than :data:`METADATA_CRC`), over their JSON in key order (UTF-8)."""
    entries = sorted((k, v) for k, v in values.items() if k != METADATA_CRC)
    return f"{zlib.crc32(json.dumps([name, entries]).encode()):08x}"


def _record(op: int, body: bytes) -> bytes:
    return struct.pack("<BQ", op, len(body)) + body


#: "No exact stamp given" in the pending steps' ns column (no real stamp is this negative).
_NO_NS = np.iinfo(np.int64).min


def _ns_of_seconds(t: np.ndarray) -> np.ndarray:
    """:func:`~ltdm_msgs_py.convert.ns_from_sec` of every time (s) of ``t`` (B,): int64 (B,) ns.

    The product rounded where it is unambiguous (within 1/16 ns of the exact one, below 1.1e6 s),
    ``ns_from_sec`` where not: the steps' stamps and the trial records' (given as float seconds)
    are the same nearest ns, so a trial's first step is not 1 ns before its start.
    """
    p = t * 1e9
    n = np.rint(p)
    odd = ~((np.abs(p) < 1.1e15) & (np.abs(p - n) < 0.4375))
    out = n.astype(np.int64)
    for k in np.flatnonzero(odd):
        out[k] = ns_from_sec(float(t[k]))
    return out


def _stamp_ns(t: float, t_ns: int | None) -> int:
    """A record's stamp (ns): the exact ``t_ns`` when given, else ``t`` s rounded to the ns."""
    if t_ns is not None:
        return int(t_ns)
    return ns_from_sec(t)


def _msg_record(channel: int, seq: int, t_ns: int, data: bytes) -> bytes:
    return struct.pack("<BQHIQQ", 0x05, 22 + len(data), channel, seq, t_ns, t_ns) + data


class _StepEncoder:
    """The 7 message records of one control step: a byte template and where the values go.

    Steps are encoded in blocks (:meth:`encode_block`): the template repeated once per
    step, then each contiguous run of value bytes copied in as one column slice over
    all the block's steps.
    """

    #: The per-step stamp values besides the floats: sequence number, log and publish
    #: time (ns), header stamp (sec, nanosec), little-endian as in the records.
    _META = np.dtype([("seq", "<u4"), ("log", "<u8"), ("pub", "<u8"), ("sec", "<i4"), ("nsec", "<u4")])

    def __init__(self, channels: list[int], layouts: list[FixedLayout]):
        parts, self.rec_offsets = [], []
        # (destination in the step's bytes, source in [float bytes | 28 meta bytes], length)
        runs: list[tuple[int, int, int]] = []
        floats = 0
        pos = 0
        nf_total = sum(n for lay in layouts for _, n in lay.blocks)
        meta = 8 * nf_total
        for ch, lay in zip(channels, layouts, strict=True):
            rec = _msg_record(ch, 0, 0, lay.template)
            self.rec_offsets.append(pos)
            runs.append((pos + 11, meta, 20))  # seq u32, log_time u64, publish_time u64
            base = pos + 31
            if lay.stamp_offset is not None:
                runs.append((base + lay.stamp_offset, meta + 20, 8))  # header stamp sec, nanosec
            for off, n in lay.blocks:
                runs.append((base + off, 8 * floats, 8 * n))
                floats += n
            parts.append(rec)
            pos += len(rec)
        self.template = np.frombuffer(b"".join(parts), dtype=np.uint8).copy()
        self.size = len(self.template)
        self.n_floats = floats
        self._runs = tuple(runs)

    def encode_block(self, seq0: int, t_ns: np.ndarray, floats: np.ndarray) -> bytes:
        """The records of ``len(t_ns)`` consecutive steps, as bytes.

        Args:
            seq0: sequence number of the first step (the next ones count up).
            t_ns: log times (ns), shape (B,) int64.
            floats: the steps' values in recording order, shape (B, n_floats) float64.
        """
        b = len(t_ns)
        meta = np.empty(b, dtype=self._META)
        meta["seq"] = (seq0 + np.arange(b)) & 0xFFFFFFFF
        meta["log"] = t_ns
        meta["pub"] = t_ns
        meta["sec"], meta["nsec"] = np.divmod(t_ns, 1_000_000_000)
        src = np.concatenate(
            (
                np.ascontiguousarray(floats, dtype="<f8").view(np.uint8).reshape(b, -1),
                meta.view(np.uint8).reshape(b, self._META.itemsize),
            ),
            axis=1,
        )
        out = np.tile(self.template, (b, 1))
        for dst, at, n in self._runs:
            out[:, dst : dst + n] = src[:, at : at + n]
        return out.tobytes()


class Recorder:
    """Write one experiment run to an MCAP file.

    Use as a context manager::

        with Recorder("run.mcap", metadata={"controller": "ddilc", ...}) as rec:
            rec.begin_iteration(0, t)
            rec.write_step(t, q=..., dq=..., length=..., ...)   # every control step
            rec.end_iteration(0, t, summary={...})

    Args:
        path: the .mcap file to create.
        metadata: experiment description (parameters, controller, model ...):
            written as MCAP metadata record "ltdm_experiment" (values as strings,
            nested values as JSON), plus "ltdm_code" with the code version.
        overwrite: replace an existing file (else ControlError).
        compression: "zstd" (default), "lz4" or "" (none).
        chunk_size: close a chunk when its uncompressed size exceeds this (bytes).
        background: encode, compress and write closed chunks (and everything after them)
            on one writer thread, in order, as rosbag2's writer thread does; the control
            loop only copies each step's values into a row. False: every write happens in
            the calling thread before it returns.
            A write error (disk full ...) is raised as ControlError by the next call
            (``write_step`` included). With the writer thread a trial's last chunk reaches
            the file a few ms after ``end_iteration`` returns; :meth:`sync` waits for it (the
            session does before it saves a learned state to a file, and after the last trial).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        metadata: Mapping[str, Any] | None = None,
        *,
        overwrite: bool = False,
        compression: str = "zstd",
        chunk_size: int = 4 * 1024 * 1024,
        background: bool = True,
    ):
        self.path = Path(path)
        if compression == "zstd":
            import zstandard

            self._compress = zstandard.ZstdCompressor(level=1).compress
        elif compression == "lz4":
            import lz4.frame

            self._compress = lz4.frame.compress
        elif compression == "":
            self._compress = bytes
        else:
            raise ControlError(f"unknown MCAP compression {compression!r} (zstd, lz4 or '')")
        self._compression = compression
        self._chunk_size = int(chunk_size)
        try:
            self._f = open(self.path, "wb" if overwrite else "xb")  # noqa: SIM115 - closed in close()
        except FileExistsError:
            raise ControlError(f"{self.path} exists (pass overwrite=True to replace it)") from None
        except OSError as exc:
            raise ControlError(f"cannot create {self.path}: {exc}") from None
        self._pos = 0
        self._schemas: dict[str, int] = {}
        self._schema_records: list[bytes] = []
        self._channels: dict[str, int] = {}
        self._channel_records: list[bytes] = []
        self._seq: dict[int, int] = {}
        self._counts: dict[int, int] = {}
        self._chunk_indexes: list[bytes] = []
        self._metadata_indexes: list[bytes] = []
        self._t_min, self._t_max = None, None
        self._iteration: int | None = None
        self._iteration_start = 0
        self._closed = False
        self._jobs: queue.Queue | None = None  # the writer thread's work (None: write inline)
        self._io_error: BaseException | None = None
        self._reset_chunk()
        self._io(self._write, MAGIC + _record(0x01, _s("ros2") + _s(LIBRARY)))
        self._layouts = fixed_layouts()
        for topic in LOG_TOPICS:
            self.channel(topic)
        chans = [self._channels[t.name] for t in STEP_TOPICS]
        self._step = _StepEncoder(chans, [self._layouts[t.name] for t in STEP_TOPICS])
        self._step_channels = chans
        self._step_seq = 0
        # Steps not yet encoded (written by _encode_steps, at the latest when the chunk is full):
        # their values (B, n_floats), times (B,) s and exact stamps (B,) ns where the caller
        # gave them (_NO_NS where not). A chunk never holds more steps than this.
        cap = self._chunk_size // self._step.size + 2
        self._pending = np.empty((cap, self._step.n_floats))
        self._pending_t = np.empty(cap)
        self._pending_ns = np.full(cap, _NO_NS, dtype=np.int64)
        self._n_pending = 0
        meta = {
            k: v if isinstance(v, str) else json.dumps(v, sort_keys=True, default=str)
            for k, v in (metadata or {}).items()
        }
        # ltdm_code first: its format tells a reader that every record after it has its crc32
        self.write_metadata("ltdm_code", {"version": code_version(), "format": LOG_FORMAT})
        self.write_metadata("ltdm_experiment", meta)
        self._io(self._f.flush)
        # From here on every file write goes through _io: queued to the writer thread, or inline.
        if background:
            self._jobs = queue.Queue()
            self._writer = threading.Thread(target=self._write_jobs, name="ltdm-recorder", daemon=True)
            self._writer.start()

    # ------------------------------------------------------------------ low level
    def _write(self, data: bytes) -> None:
        self._f.write(data)
        self._pos += len(data)

    def _io(self, fn, *args) -> None:
        """Run the file work ``fn(*args)`` after all earlier file work (see ``background``)."""
        if self._io_error is not None:
            raise ControlError(f"{self.path}: writing the log failed: {self._io_error}")
        jobs = self._jobs
        if jobs is None:
            try:
                fn(*args)
            except OSError as exc:
                self._io_error = exc
                raise ControlError(f"{self.path}: writing the log failed: {exc}") from None
        else:
            jobs.put((fn, args))

    def _write_jobs(self) -> None:
        """The writer thread: file work in order; after an error only the bookkeeping goes on."""
        jobs = self._jobs
        while True:
            job = jobs.get()
            try:
                if job is None:
                    return
                if self._io_error is None:
                    fn, args = job
                    fn(*args)
            except BaseException as exc:  # noqa: BLE001 - reported to the caller by _io / sync / close
                self._io_error = exc
            finally:
                jobs.task_done()

    def sync(self) -> None:
        """Wait until everything written so far is in the file (and flushed); raise a write error."""
        self._check_open()
        self.flush_chunk()
        self._io(self._f.flush)
        if self._jobs is not None:
            self._jobs.join()
        if self._io_error is not None:
            raise ControlError(f"{self.path}: writing the log failed: {self._io_error}")

    def _reset_chunk(self) -> None:
        self._chunk: list = []  # records (bytes) and step blocks (see _encode_steps)
        self._chunk_len = 0
        self._chunk_t0, self._chunk_t1 = None, None
        self._index: dict[int, list[tuple[int, int]]] = {}
        # Encoded step blocks of this chunk: (log times (B,) ns, offset of the first step in the chunk)
        self._step_blocks: list[tuple[np.ndarray, int]] = []

    def channel(self, topic: topics.Topic) -> int:
        """Register ``topic`` (schema + channel records); return its channel id."""
        if topic.name in self._channels:
            return self._channels[topic.name]
        sid = self._schemas.get(topic.type)
        if sid is None:
            sid = len(self._schemas) + 1
            rec = _record(
                0x03,
                struct.pack("<H", sid) + _s(topic.type) + _s("ros2msg") + _s(message_definition(topic.type)),
            )
            self._schemas[topic.type] = sid
            self._schema_records.append(rec)
            self._io(self._write, rec)
        cid = len(self._channels) + 1
        meta = {
            "offered_qos_profiles": qos_yaml(topic.qos),
            "topic_type_hash": plain_types().store.hash_rihs01(topic.type),
        }
        rec = _record(0x04, struct.pack("<HH", cid, sid) + _s(topic.name) + _s("cdr") + _map(meta))
        self._channels[topic.name] = cid
        self._channel_records.append(rec)
        self._seq[cid] = 0
        self._counts[cid] = 0
        self._io(self._write, rec)
        return cid

    def _span(self, t_ns: int) -> None:
        if self._chunk_t0 is None:
            self._chunk_t0 = t_ns
        self._chunk_t0 = min(self._chunk_t0, t_ns)
        self._chunk_t1 = t_ns if self._chunk_t1 is None else max(self._chunk_t1, t_ns)

    def write_raw(self, topic: topics.Topic, t_ns: int, data: bytes) -> None:
        """Write one CDR-encoded message on ``topic`` at ``t_ns`` (log and publish time)."""
        self._check_open()
        self._encode_steps()  # keep the order of writing in the chunk
        cid = self.channel(topic)
        self._index.setdefault(cid, []).append((t_ns, self._chunk_len))
        rec = _msg_record(cid, self._seq[cid], t_ns, data)
        self._seq[cid] += 1
        self._counts[cid] += 1
        self._chunk.append(rec)
        self._chunk_len += len(rec)
        self._span(t_ns)
        if self._chunk_len >= self._chunk_size:
            self.flush_chunk()

    def write_message(self, topic: topics.Topic, t: float, msg: Any, *, t_ns: int | None = None) -> None:
        """Write a message object (either provider) on ``topic`` at ``t`` s (``t_ns``: exact, ns)."""
        from ltdm_msgs_py.convert import serialize

        self.write_raw(topic, _stamp_ns(t, t_ns), serialize(msg))

    def write_metadata(self, name: str, values: Mapping[str, Any]) -> None:
        """Write an MCAP metadata record (outside chunks; string values), with its
        :data:`METADATA_CRC` entry (MCAP gives metadata records no CRC of their own)."""
        self._check_open()
        self.flush_chunk()
        strings = {k: str(v) for k, v in values.items()}
        if METADATA_CRC in strings:
            raise ControlError(f"write_metadata {name!r}: {METADATA_CRC!r} is the record's own entry")
        strings[METADATA_CRC] = metadata_crc(name, strings)
        rec = _record(0x0C, _s(name) + _map(strings))
        self._io(self._write_metadata_record, name, rec)

    def _write_metadata_record(self, name: str, rec: bytes) -> None:
        offset = self._pos
        self._write(rec)
        self._metadata_indexes.append(_record(0x0D, struct.pack("<QQ", offset, len(rec)) + _s(name)))

    def flush_chunk(self) -> None:
        """Close the open chunk (with its message indexes) and flush the file."""
        self._encode_steps()
        if not self._chunk:
            return
        # Message indexes: per channel, (log time, offset in the chunk) sorted by time, then offset.
        index: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        size = self._step.size
        for cid, rel in zip(self._step_channels, self._step.rec_offsets, strict=True):
            if self._step_blocks:
                times = [t for t, _ in self._step_blocks]
                offs = [off + rel + size * np.arange(len(t), dtype=np.int64) for t, off in self._step_blocks]
                index[cid] = (times, offs)
        for cid, entries in self._index.items():
            times, offs = index.setdefault(cid, ([], []))
            times.append(np.array([t for t, _ in entries], dtype=np.int64))
            offs.append(np.array([o for _, o in entries], dtype=np.int64))
        records, t0, t1 = self._chunk, self._chunk_t0, self._chunk_t1
        self._reset_chunk()
        self._io(self._write_chunk, records, t0, t1, index)

    def _write_chunk(self, records: list, t0: int, t1: int, index: dict) -> None:
        """Compress and write one chunk, its message indexes (``index``: channel -> (times,
        offsets), lists of int64 arrays) and the file flush; keep its chunk index."""
        encode = self._step.encode_block
        raw = b"".join(r if isinstance(r, bytes) else encode(*r) for r in records)
        data = self._compress(raw)
        body = (
            struct.pack("<QQQI", t0, t1, len(raw), zlib.crc32(raw))
            + _s(self._compression)
            + struct.pack("<Q", len(data))
        )
        chunk_start = self._pos
        rec = _record(0x06, body + data)
        self._write(rec)
        idx_start = self._pos
        offsets = {}
        for cid, (times, offs) in sorted(index.items()):
            t, o = np.concatenate(times), np.concatenate(offs)
            order = np.lexsort((o, t))
            arr = np.empty((len(t), 2), dtype="<u8")
            arr[:, 0], arr[:, 1] = t[order], o[order]
            offsets[cid] = self._pos
            self._write(_record(0x07, struct.pack("<HI", cid, arr.nbytes) + arr.tobytes()))
        idx_len = self._pos - idx_start
        omap = b"".join(struct.pack("<HQ", c, o) for c, o in offsets.items())
        self._chunk_indexes.append(
            _record(
                0x08,
                struct.pack("<QQQQ", t0, t1, chunk_start, len(rec))
                + struct.pack("<I", len(omap))
                + omap
                + struct.pack("<Q", idx_len)
                + _s(self._compression)
                + struct.pack("<QQ", len(data), len(raw)),
            )
        )
        self._t_min = t0 if self._t_min is None else min(self._t_min, t0)
        self._t_max = t1 if self._t_max is None else max(self._t_max, t1)
        self._f.flush()

    @property
    def chunk_size(self) -> int:
        """Uncompressed bytes after which a chunk closes (fixed: the step buffer is sized by it)."""
        return self._chunk_size

    def _check_open(self) -> None:
        if self._closed:
            raise ControlError(f"{self.path}: recorder is closed")

    # ------------------------------------------------------------------ experiment API
    def write_step(
        self,
        t: float,
        *,
        q,
        dq,
        length,
        velocity,
        tension,
        length_desired,
        command,
        activation,
        ee,
        ee_desired,
        t_ns: int | None = None,
    ) -> None:
        """Record one control step at ``t`` s (sim time).

        Args:
            t_ns: the exact stamp (ns) when the caller has it; the record's stamp then.
            q, dq: joint angles (rad) and velocities (rad/s), shape (7,).
            length, velocity, tension: measured muscle lengths (m), velocities (m/s),
                tensions (N), shape (15,).
            length_desired: desired muscle lengths y_d(t) (m), shape (15,).
            command: tension command (N), shape (15,).
            activation: activations u(t) in [0, 1], shape (15,).
            ee, ee_desired: measured and desired end-effector position (m), shape (3,).
        """
        if self._closed:
            self._check_open()
        if self._io_error is not None:  # the writer thread failed: say so at the next step
            raise ControlError(f"{self.path}: writing the log failed: {self._io_error}")
        j = self._n_pending
        parts = (q, dq, length, velocity, tension, length_desired, command, activation, ee, ee_desired)
        try:
            np.concatenate(parts, out=self._pending[j])
        except (ValueError, TypeError) as exc:
            raise ControlError(
                f"write_step: array sizes {[np.size(p) for p in parts]}, "
                f"expected [7, 7, 15, 15, 15, 15, 15, 15, 3, 3] ({exc})"
            ) from None
        self._pending_t[j] = t
        if t_ns is not None:
            self._pending_ns[j] = t_ns
        j += 1
        self._n_pending = j
        if self._chunk_len + j * self._step.size >= self._chunk_size:
            self.flush_chunk()

    def step_rows(self) -> tuple[np.ndarray, np.ndarray, int, int] | None:
        """Where a compiled loop writes steps itself: ``(rows, times, j, free)``, or None.

        ``rows`` (R, 110) and ``times`` (R,) s are the pending steps (stamped from ``times``: no
        exact ns here); a loop writes step number
        ``j + s`` (s < ``free``) as :meth:`write_step` would (the columns in its argument order),
        then calls :meth:`steps_written`. ``free`` (>= 0) is how many steps fit *before* the one
        that closes the chunk: that step, which writes the file and may fail, is left to
        :meth:`write_step`. None when steps cannot be taken now (closed, or the writer thread
        failed): :meth:`write_step` says why.
        """
        if self._closed or self._io_error is not None:
            return None
        j = self._n_pending
        # write_step closes the chunk after the step that makes _chunk_len + j * size >= chunk_size.
        last = -(-(self._chunk_size - self._chunk_len) // self._step.size)
        return self._pending, self._pending_t, j, max(min(last - 1, len(self._pending)) - j, 0)

    def steps_written(self, k: int) -> None:
        """``k`` steps put into :meth:`step_rows`'s rows: the same as that many :meth:`write_step` calls."""
        j = self._n_pending + int(k)
        self._n_pending = j
        if self._chunk_len + j * self._step.size >= self._chunk_size:
            self.flush_chunk()

    def _encode_steps(self) -> None:
        """Put the pending steps into the open chunk (before any other record, and at a flush).

        They go in as a block ``(seq0, t_ns, values)`` that :meth:`_write_chunk` encodes (on
        the writer thread, when there is one); the pending rows start in a fresh buffer.
        """
        b = self._n_pending
        if not b:
            return
        t_ns = _ns_of_seconds(self._pending_t[:b])
        exact = self._pending_ns[:b]
        given = exact != _NO_NS
        if given.any():
            t_ns[given] = exact[given]
            exact[:] = _NO_NS
        self._chunk.append((self._step_seq, t_ns, self._pending[:b]))
        self._pending = np.empty_like(self._pending)  # the block keeps the old rows
        self._step_blocks.append((t_ns, self._chunk_len))
        self._step_seq += b
        for cid in self._step_channels:
            self._counts[cid] += b
        self._chunk_len += b * self._step.size
        self._span(int(t_ns.min()))
        self._span(int(t_ns.max()))
        self._n_pending = 0

    def begin_iteration(self, k: int, t: float, *, t_ns: int | None = None) -> None:
        """Mark the start of trial ``k`` at ``t`` s ("running k" on the experiment state topic)."""
        from ltdm_msgs_py.convert import string_msg

        start = _stamp_ns(t, t_ns)
        self.write_message(topics.EXPERIMENT_STATE, t, string_msg(f"running {k}"), t_ns=start)
        self._iteration, self._iteration_start = int(k), start

    def write_iteration(
        self, t: float, summary: Mapping[str, float] | Any, *, t_ns: int | None = None
    ) -> None:
        """Write a trial summary on /ltdm/iteration (``SUMMARY_FIELDS``; dict or (6,) array)."""
        if isinstance(summary, Mapping):
            try:
                values = [float(summary[k]) for k in SUMMARY_FIELDS]
            except KeyError as exc:
                raise ControlError(f"iteration summary lacks {exc}") from None
        else:
            values = np.asarray(summary, dtype=float)
            if values.shape != (len(SUMMARY_FIELDS),):
                raise ControlError(f"iteration summary: expected {len(SUMMARY_FIELDS)} values")
        self.write_raw(
            topics.ITERATION,
            _stamp_ns(t, t_ns),
            self._layouts[topics.ITERATION.name].encode(0, np.asarray(values, "<f8")),
        )

    def end_iteration(
        self,
        k: int,
        t: float,
        summary: Mapping[str, float] | None = None,
        *,
        complete: bool = True,
        reason: str = "",
        t_ns: int | None = None,
    ) -> None:
        """End trial ``k`` at ``t`` s: summary (optional), the end state, close the chunk, metadata, flush.

        The end state is "done k" for a trial that ran to its end, "abandoned k" for one cut
        short (``complete=False``: paused, stopped, shut down), which the reader keeps apart
        from the repeat of the same k. ``reason``: why a trial was cut short (short text),
        written as the ``reason`` of its ``ltdm_iteration`` metadata record (also when "");
        a complete trial has none (ControlError if one is given).
        """
        from ltdm_msgs_py.convert import string_msg

        if complete and reason:
            raise ControlError(f"end_iteration: trial {k} is complete, yet a reason was given: {reason!r}")
        end = _stamp_ns(t, t_ns)
        if summary is not None:
            self.write_iteration(t, summary, t_ns=end)
        word = "done" if complete else "abandoned"
        self.write_message(topics.EXPERIMENT_STATE, t, string_msg(f"{word} {k}"), t_ns=end)
        start = self._iteration_start if self._iteration == k else end
        meta = {"k": int(k), "start_ns": start, "end_ns": end, "complete": str(bool(complete))}
        if not complete:  # (a complete trial's record stays as it was)
            meta["reason"] = str(reason)
        self.write_metadata("ltdm_iteration", meta)
        self._iteration = None
        self._io(self._f.flush)

    def write_driver_state(self, t: float, text: str, *, t_ns: int | None = None) -> None:
        """Record the driver's state ``text`` (``topics.DRIVER_STATES``) at ``t`` s (``t_ns``: exact).

        On ``topics.DRIVER_STATE`` (std_msgs/String), its channel registered with the first
        one; the open chunk is closed and flushed after it (a state change is rare, and one
        while no trial runs would otherwise wait in memory for the next trial's end).
        """
        from ltdm_msgs_py.convert import string_msg

        self.write_message(topics.DRIVER_STATE, t, string_msg(str(text)), t_ns=t_ns)
        self.flush_chunk()

    # ------------------------------------------------------------------ closing
    def close(self) -> None:
        """Flush the last chunk, wait for the writer thread, write the summary section and footer.

        Raises:
            ControlError: a write failed (the file is closed; what reached it stays readable).
        """
        if self._closed:
            return
        try:
            try:
                self.flush_chunk()
            finally:
                if self._jobs is not None:
                    self._jobs.put(None)
                    self._writer.join()
                    self._jobs = None
            self._io(self._write_summary)
        finally:  # whatever failed above, the file is closed (no descriptor left behind)
            self._closed = True
            try:
                self._f.close()
            except OSError as exc:  # the buffered rest could not be written
                if self._io_error is None:
                    self._io_error = exc
                    raise ControlError(f"{self.path}: writing the log failed: {exc}") from None

    def _write_summary(self) -> None:
        """DataEnd, the summary section (schemas, channels, statistics, indexes) and the footer."""
        self._write(_record(0x0F, struct.pack("<I", 0)))  # DataEnd (no data CRC)
        summary_start = self._pos
        groups = []
        # The footer's CRC of the summary's bytes as they are written (never read back by the
        # path: the file may have been moved or replaced since it was opened).
        crc = 0

        def put(data: bytes) -> None:
            nonlocal crc
            crc = zlib.crc32(data, crc)
            self._write(data)

        def group(op, records):
            if records:
                start = self._pos
                put(b"".join(records))
                groups.append((op, start, self._pos - start))

        group(0x03, self._schema_records)
        group(0x04, self._channel_records)
        cmap = b"".join(struct.pack("<HQ", c, n) for c, n in sorted(self._counts.items()))
        stats = struct.pack(
            "<QHIIII",
            sum(self._counts.values()),
            len(self._schemas),
            len(self._channels),
            0,
            len(self._metadata_indexes),
            len(self._chunk_indexes),
        )
        stats += struct.pack("<QQ", self._t_min or 0, self._t_max or 0) + struct.pack("<I", len(cmap)) + cmap
        group(0x0B, [_record(0x0B, stats)])
        group(0x08, self._chunk_indexes)
        group(0x0D, self._metadata_indexes)
        offsets_start = self._pos
        put(b"".join(_record(0x0E, struct.pack("<BQQ", op, s, n)) for op, s, n in groups))
        # Footer CRC covers the summary section through summary_offset_start.
        head = struct.pack("<BQQQ", 0x02, 20, summary_start, offsets_start)
        self._write(head + struct.pack("<I", zlib.crc32(head, crc)) + MAGIC)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
