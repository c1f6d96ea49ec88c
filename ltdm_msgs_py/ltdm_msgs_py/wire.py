"""UDP wire format between the high-level PC and the LTDM-Arm's EtherCAT hub.

One datagram is one packet. Every packet is little-endian, has a fixed size
for its type, and is laid out as::

    header (16 bytes) | payload (fixed per type) | CRC-32 (4 bytes)

The CRC-32 (zlib / ISO-HDLC polynomial, as ``zlib.crc32``) covers header and
payload. The written specification with byte tables and the versioning rules
is ``docs/wire_format.md``; this module is its reference implementation.

Packets are frozen dataclasses. Array fields are read-only numpy arrays
(float64 or uint16) of fixed shape. Constructing a packet validates it
(finite values, shapes, integer ranges), so an invalid packet can neither be
built nor encoded; :func:`decode` checks magic, version, type, length and
CRC and rejects non-finite floats. Every failure raises
:class:`ltdm_msgs_py.errors.WireError` (and nothing else) with a message
saying what was wrong.

Units: SI. Tensions N, motor positions rad, motor velocities rad/s, joint
angles rad, joint velocities rad/s, time stamps ns (uint64).

Sessions and sequence numbers: each side picks a random non-zero 32-bit
session id when it starts and numbers its packets 0, 1, 2, ... (uint32,
wrapping) within that session. A hub that restarts has a new session id, so
the host can tell a restart from reordering. Use :func:`seq_newer` to compare
sequence numbers across the wrap.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, fields
from typing import ClassVar

import numpy as np

from . import arm
from .errors import WireError

#: Four bytes at the start of every packet.
MAGIC = b"LTDM"
#: The protocol version this module speaks (one byte; see docs/wire_format.md).
PROTOCOL_VERSION = 1
#: Versions this module can decode. A new version that changes a layout is a new number.
SUPPORTED_VERSIONS = frozenset({1})

N_MUSCLES = arm.N_MUSCLES
N_JOINTS = arm.N_JOINTS

# Packet types.
HELLO = 1
HELLO_ACK = 2
HEARTBEAT = 3
COMMAND = 4
FEEDBACK = 5

# COMMAND flags (uint32).
FLAG_ENABLE = 1 << 0  #: apply the setpoints (else the hub holds pretension)
FLAG_ESTOP = 1 << 1  #: software e-stop: the hub latches its e-stop
FLAG_RESET = 1 << 2  #: clear a latched e-stop/fault (if its cause is gone)
COMMAND_FLAGS_MASK = FLAG_ENABLE | FLAG_ESTOP | FLAG_RESET

# FEEDBACK / HEARTBEAT hub status bits (uint32).
STATUS_ESTOP = 1 << 0  #: e-stop active (latched)
STATUS_ETHERCAT_FAULT = 1 << 1  #: EtherCAT bus error / slave lost
STATUS_OVERTEMP = 1 << 2  #: a drive or the hub is too hot
STATUS_POWER_FAULT = 1 << 3  #: motor supply out of range
STATUS_CHANNEL_FAULT = 1 << 4  #: at least one channel has a fault bit set
STATUS_ENABLED = 1 << 5  #: the hub applies the host's setpoints
STATUS_COMMAND_TIMEOUT = 1 << 6  #: no valid command within the hub's timeout: pretension held
STATUS_COMMAND_REJECTED = 1 << 7  #: the last command was out of range and ignored
#: Status bits that mean "the hub is in a fault" (the driver goes to FAULT on any).
STATUS_FAULT_MASK = STATUS_ETHERCAT_FAULT | STATUS_OVERTEMP | STATUS_POWER_FAULT | STATUS_CHANNEL_FAULT

# Per-channel fault bits (uint16 per muscle channel).
CH_OVERCURRENT = 1 << 0
CH_ENCODER = 1 << 1
CH_TENSION_SENSOR = 1 << 2
CH_CABLE_SLACK = 1 << 3
CH_OVERTEMP = 1 << 4
CH_FOLLOWING_ERROR = 1 << 5
CH_COMM = 1 << 6

STATUS_NAMES = {
    STATUS_ESTOP: "estop",
    STATUS_ETHERCAT_FAULT: "ethercat_fault",
    STATUS_OVERTEMP: "overtemp",
    STATUS_POWER_FAULT: "power_fault",
    STATUS_CHANNEL_FAULT: "channel_fault",
    STATUS_ENABLED: "enabled",
    STATUS_COMMAND_TIMEOUT: "command_timeout",
    STATUS_COMMAND_REJECTED: "command_rejected",
}
#: The hub status bits this protocol version defines; the others are undefined (a hub that sets
#: one speaks another dialect than it says, and the driver goes to FAULT on it).
STATUS_KNOWN_MASK = sum(STATUS_NAMES)
CHANNEL_FAULT_NAMES = {
    CH_OVERCURRENT: "overcurrent",
    CH_ENCODER: "encoder",
    CH_TENSION_SENSOR: "tension_sensor",
    CH_CABLE_SLACK: "cable_slack",
    CH_OVERTEMP: "overtemp",
    CH_FOLLOWING_ERROR: "following_error",
    CH_COMM: "comm",
}

_HEADER = struct.Struct("<4sBBHII")  # magic, version, type, payload length, session, sequence
_CRC = struct.Struct("<I")
HEADER_SIZE = _HEADER.size
CRC_SIZE = _CRC.size

_U32 = 0xFFFFFFFF
#: FEEDBACK.command_seq of a hub that has accepted no command of this host yet; never the
#: number of a command (the host skips it; a hub drops a command that carries it)
NO_ECHO = 0xFFFFFFFF
#: A receive buffer (bytes) that holds any UDP datagram, so that an oversized one is dropped
#: with its real length said (a smaller buffer cuts it silently at its own size).
MAX_DATAGRAM = 65536
_U64 = 0xFFFFFFFFFFFFFFFF
_F64 = np.dtype("<f8")
_U16 = np.dtype("<u2")

#: Hub identity string length in HELLO_ACK (bytes, ASCII, NUL padded).
HUB_ID_SIZE = 16


def flag_names(bits: int, names: dict[int, str]) -> list[str]:
    """Names of the bits set in ``bits`` (unknown bits as ``bit<n>``)."""
    out = [name for bit, name in names.items() if bits & bit]
    known = 0
    for bit in names:
        known |= bit
    rest = bits & ~known
    n = 0
    while rest:
        if rest & 1:
            out.append(f"bit{n}")
        rest >>= 1
        n += 1
    return out


def seq_newer(a: int, b: int) -> bool:
    """True if uint32 sequence number ``a`` comes after ``b`` (RFC 1982 serial arithmetic)."""
    d = (a - b) & _U32
    return 0 < d < 0x80000000


def seq_distance(a: int, b: int) -> int:
    """Signed distance ``a - b`` of two uint32 sequence numbers across the wrap."""
    d = (a - b) & _U32
    return d - 0x100000000 if d >= 0x80000000 else d


def _check_uint(name: str, value, bits: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise WireError(f"{name} must be an integer, got {value!r}")
    v = int(value)
    if not 0 <= v < (1 << bits):
        raise WireError(f"{name}={v} does not fit in uint{bits}")
    return v


def _check_session(value) -> int:
    v = _check_uint("session", value, 32)
    if v == 0:
        raise WireError("session id 0: session ids are non-zero")
    return v


def _check_array(name: str, value, n: int, dtype) -> np.ndarray:
    try:
        arr = np.array(value, dtype=dtype)
    except (TypeError, ValueError, OverflowError) as exc:
        raise WireError(f"{name}: not an array of numbers ({exc})") from None
    if arr.shape != (n,):
        raise WireError(f"{name}: expected shape ({n},), got {arr.shape}")
    if dtype is _F64 and not np.isfinite(arr).all():
        bad = int(np.flatnonzero(~np.isfinite(arr))[0])
        raise WireError(f"{name}[{bad}]={arr[bad]} is not finite")
    arr.setflags(write=False)
    return arr


def _new(cls, **values):
    """Build a packet from already validated values (the decoder's fast path)."""
    obj = object.__new__(cls)
    for k, v in values.items():
        object.__setattr__(obj, k, v)
    return obj


class _Packet:
    """Common behaviour: value equality over all fields (arrays compared element-wise)."""

    TYPE: ClassVar[int]
    _PAYLOAD: ClassVar[struct.Struct]

    def __eq__(self, other) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for f in fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray):
                if not np.array_equal(a, b):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]

    def encode(self) -> bytes:
        """The datagram of this packet (header, payload, CRC-32)."""
        return encode(self)


@dataclass(frozen=True, eq=False)
class Hello(_Packet):
    """Host -> hub: open a session and offer protocol versions.

    Attributes:
        session: host session id (uint32, non-zero).
        seq: host sequence number (uint32).
        host_time_ns: host clock (ns).
        version_min, version_max: range of protocol versions the host speaks.
    """

    TYPE: ClassVar[int] = HELLO
    _PAYLOAD: ClassVar[struct.Struct] = struct.Struct("<QBB6x")

    session: int
    seq: int
    host_time_ns: int
    version_min: int = PROTOCOL_VERSION
    version_max: int = PROTOCOL_VERSION

    def __post_init__(self) -> None:
        _check_session(self.session)
        _check_uint("seq", self.seq, 32)
        _check_uint("host_time_ns", self.host_time_ns, 64)
        _check_uint("version_min", self.version_min, 8)
        _check_uint("version_max", self.version_max, 8)
        if self.version_min > self.version_max:
            raise WireError(f"version_min {self.version_min} > version_max {self.version_max}")


@dataclass(frozen=True, eq=False)
class HelloAck(_Packet):
    """Hub -> host: the session is open; the hub's identity and geometry.

    Attributes:
        session: hub session id (uint32, non-zero; new on every hub start).
        seq: hub sequence number.
        hub_time_ns: hub clock (ns).
        version: the protocol version the hub chose (0 = none in common: refused).
        echo_session: the host session id of the HELLO answered.
        hub_id: hub identity, ASCII, at most 16 bytes.
        firmware: hub firmware version (uint32, opaque).
        n_muscles, n_joints: channels the hub serves (must be 15 and 7).
        rate_hz: the hub's cycle rate (Hz, uint16).
    """

    TYPE: ClassVar[int] = HELLO_ACK
    _PAYLOAD: ClassVar[struct.Struct] = struct.Struct(f"<QII{HUB_ID_SIZE}sIBBHB7x")

    session: int
    seq: int
    hub_time_ns: int
    version: int
    echo_session: int
    hub_id: str
    firmware: int = 0
    n_muscles: int = N_MUSCLES
    n_joints: int = N_JOINTS
    rate_hz: int = int(arm.CONTROL_RATE)

    def __post_init__(self) -> None:
        _check_session(self.session)
        _check_uint("seq", self.seq, 32)
        _check_uint("hub_time_ns", self.hub_time_ns, 64)
        _check_uint("version", self.version, 8)
        _check_uint("echo_session", self.echo_session, 32)
        _check_uint("firmware", self.firmware, 32)
        _check_uint("n_muscles", self.n_muscles, 8)
        _check_uint("n_joints", self.n_joints, 8)
        _check_uint("rate_hz", self.rate_hz, 16)
        if not isinstance(self.hub_id, str):
            raise WireError(f"hub_id must be a string, got {self.hub_id!r}")
        try:
            raw = self.hub_id.encode("ascii")
        except UnicodeEncodeError:
            raise WireError(f"hub_id {self.hub_id!r} is not ASCII") from None
        if len(raw) > HUB_ID_SIZE or b"\0" in raw:
            raise WireError(f"hub_id {self.hub_id!r}: at most {HUB_ID_SIZE} ASCII bytes, no NUL")


@dataclass(frozen=True, eq=False)
class Heartbeat(_Packet):
    """Either direction: keep-alive while no command/feedback flows; the hub answers one.

    Attributes:
        session, seq: the sender's session id and sequence number.
        time_ns: sender clock (ns).
        status: hub status bits (STATUS_*) from the hub, 0 from the host.
        echo_seq: sequence number of the heartbeat answered (0 if none).
    """

    TYPE: ClassVar[int] = HEARTBEAT
    _PAYLOAD: ClassVar[struct.Struct] = struct.Struct("<QII")

    session: int
    seq: int
    time_ns: int
    status: int = 0
    echo_seq: int = 0

    def __post_init__(self) -> None:
        _check_session(self.session)
        _check_uint("seq", self.seq, 32)
        _check_uint("time_ns", self.time_ns, 64)
        _check_uint("status", self.status, 32)
        _check_uint("echo_seq", self.echo_seq, 32)


@dataclass(frozen=True, eq=False)
class Command(_Packet):
    """Host -> hub: tension setpoints for the 15 muscles.

    Attributes:
        session, seq: host session id and command sequence number.
        host_time_ns: host clock when sent (ns).
        flags: FLAG_* bits.
        tensions: setpoints (N), shape (15,), finite, read-only float64. The
            codec only requires finite values; limits are the driver's and the
            hub's business (the hub rejects out-of-range setpoints).
    """

    TYPE: ClassVar[int] = COMMAND
    _PAYLOAD: ClassVar[struct.Struct] = struct.Struct(f"<QI4x{N_MUSCLES}d")

    session: int
    seq: int
    host_time_ns: int
    flags: int
    tensions: np.ndarray

    def __post_init__(self) -> None:
        _check_session(self.session)
        _check_uint("seq", self.seq, 32)
        _check_uint("host_time_ns", self.host_time_ns, 64)
        _check_uint("flags", self.flags, 32)
        if self.flags & ~COMMAND_FLAGS_MASK:
            raise WireError(f"flags 0x{self.flags:x}: unknown bits set")
        object.__setattr__(self, "tensions", _check_array("tensions", self.tensions, N_MUSCLES, _F64))


_FB_FLOATS = 3 * N_MUSCLES + 2 * N_JOINTS
#: The FEEDBACK's float64 fields in their order: (name, length).
_FB_FLOAT_FIELDS = (
    ("tension", N_MUSCLES),
    ("motor_pos", N_MUSCLES),
    ("motor_vel", N_MUSCLES),
    ("joint_pos", N_JOINTS),
    ("joint_vel", N_JOINTS),
)
_CMD_FLOAT_FIELDS = (("tensions", N_MUSCLES),)


def _field_at(fields: tuple[tuple[str, int], ...], k: int) -> str:
    """``name[i]`` of float number ``k`` of a packet's ``fields`` ((name, length) in order)."""
    for name, n in fields:
        if k < n:
            return f"{name}[{k}]"
        k -= n
    raise AssertionError("float index outside the fields")  # pragma: no cover - the callers' counts


@dataclass(frozen=True, eq=False)
class Feedback(_Packet):
    """Hub -> host: one hub cycle's measurements.

    Attributes:
        session, seq: hub session id and feedback sequence number.
        command_seq: sequence number of the last valid command the hub applied
            (echo; 0xFFFFFFFF before the first).
        status: hub status bits (STATUS_*).
        hub_time_ns: hub clock at the measurement (ns).
        commands_received: valid commands received in this hub session (uint32).
        rx_errors: invalid datagrams received in this hub session (uint32).
        tension: measured cable tensions (N), shape (15,).
        motor_pos: motor (spool) angles (rad), shape (15,).
        motor_vel: motor (spool) velocities (rad/s), shape (15,).
        joint_pos: joint angles (rad), shape (7,).
        joint_vel: joint velocities (rad/s), shape (7,).
        channel_faults: per-channel fault bits (CH_*), shape (15,), uint16.
    """

    TYPE: ClassVar[int] = FEEDBACK
    _PAYLOAD: ClassVar[struct.Struct] = struct.Struct(f"<IIQII{_FB_FLOATS}d{N_MUSCLES}H2x")

    session: int
    seq: int
    command_seq: int
    status: int
    hub_time_ns: int
    commands_received: int
    rx_errors: int
    tension: np.ndarray
    motor_pos: np.ndarray
    motor_vel: np.ndarray
    joint_pos: np.ndarray
    joint_vel: np.ndarray
    channel_faults: np.ndarray

    def __post_init__(self) -> None:
        _check_session(self.session)
        for name in ("seq", "command_seq", "status", "commands_received", "rx_errors"):
            _check_uint(name, getattr(self, name), 32)
        _check_uint("hub_time_ns", self.hub_time_ns, 64)
        for name, n in _FB_FLOAT_FIELDS:
            object.__setattr__(self, name, _check_array(name, getattr(self, name), n, _F64))
        raw = self.channel_faults
        try:
            wide = np.array(raw, dtype=np.int64)
        except (TypeError, ValueError, OverflowError) as exc:
            raise WireError(f"channel_faults: not an array of integers ({exc})") from None
        if wide.shape != (N_MUSCLES,):
            raise WireError(f"channel_faults: expected shape ({N_MUSCLES},), got {wide.shape}")
        if np.asarray(raw).dtype.kind not in "iub" or (wide < 0).any() or (wide > 0xFFFF).any():
            raise WireError("channel_faults: values must be integers in [0, 65535]")
        object.__setattr__(self, "channel_faults", _check_array("channel_faults", wide, N_MUSCLES, _U16))


#: Packet class of each type.
PACKET_TYPES: dict[int, type[_Packet]] = {c.TYPE: c for c in (Hello, HelloAck, Heartbeat, Command, Feedback)}
#: Payload size of each type (bytes).
PAYLOAD_SIZES = {t: c._PAYLOAD.size for t, c in PACKET_TYPES.items()}
#: Datagram size of each type (bytes).
PACKET_SIZES = {t: HEADER_SIZE + s + CRC_SIZE for t, s in PAYLOAD_SIZES.items()}
MAX_PACKET_SIZE = max(PACKET_SIZES.values())

_FB_HEAD = struct.Struct("<IIQII")
_FB_FLOAT_OFF = HEADER_SIZE + _FB_HEAD.size
_FB_U16_OFF = _FB_FLOAT_OFF + 8 * _FB_FLOATS
_CMD_HEAD = struct.Struct("<QI4x")
_CMD_FLOAT_OFF = HEADER_SIZE + _CMD_HEAD.size
_CMD_FULL = struct.Struct("<" + _HEADER.format[1:] + Command._PAYLOAD.format[1:])
_FB_FULL = struct.Struct("<" + _HEADER.format[1:] + Feedback._PAYLOAD.format[1:])


def _finish(body: bytes | bytearray) -> bytes:
    return bytes(body) + _CRC.pack(zlib.crc32(body))


def encode(packet: _Packet) -> bytes:
    """Encode a packet into its datagram. Raises WireError if it is not a packet."""
    t = type(packet)
    if t is Command:
        body = _CMD_FULL.pack(
            MAGIC,
            PROTOCOL_VERSION,
            COMMAND,
            Command._PAYLOAD.size,
            packet.session,
            packet.seq,
            packet.host_time_ns,
            packet.flags,
            *packet.tensions.tolist(),
        )
        return body + _CRC.pack(zlib.crc32(body))
    if t is Feedback:
        body = _FB_FULL.pack(
            MAGIC,
            PROTOCOL_VERSION,
            FEEDBACK,
            Feedback._PAYLOAD.size,
            packet.session,
            packet.seq,
            packet.command_seq,
            packet.status,
            packet.hub_time_ns,
            packet.commands_received,
            packet.rx_errors,
            *packet.tension.tolist(),
            *packet.motor_pos.tolist(),
            *packet.motor_vel.tolist(),
            *packet.joint_pos.tolist(),
            *packet.joint_vel.tolist(),
            *packet.channel_faults.tolist(),
        )
        return body + _CRC.pack(zlib.crc32(body))
    if t is Hello:
        payload = Hello._PAYLOAD.pack(packet.host_time_ns, packet.version_min, packet.version_max)
    elif t is HelloAck:
        payload = HelloAck._PAYLOAD.pack(
            packet.hub_time_ns,
            packet.version,
            packet.echo_session,
            packet.hub_id.encode("ascii"),
            packet.firmware,
            packet.n_muscles,
            packet.n_joints,
            packet.rate_hz,
            0,
        )
    elif t is Heartbeat:
        payload = Heartbeat._PAYLOAD.pack(packet.time_ns, packet.status, packet.echo_seq)
    else:
        raise WireError(f"cannot encode {type(packet).__name__}: not a wire packet")
    header = _HEADER.pack(MAGIC, PROTOCOL_VERSION, t.TYPE, len(payload), packet.session, packet.seq)
    return _finish(header + payload)


def _floats(data, offset: int, what: str, fields: tuple[tuple[str, int], ...]) -> np.ndarray:
    """The float64 at ``offset``: the fields ``(name, length)`` one after another."""
    arr = np.frombuffer(data, dtype=_F64, count=sum(n for _, n in fields), offset=offset)
    if not np.isfinite(arr).all():
        bad = np.flatnonzero(~np.isfinite(arr))
        said = ", ".join(f"{_field_at(fields, int(k))}={arr[k]}" for k in bad)
        raise WireError(f"{what}: {said} {'is' if len(bad) == 1 else 'are'} not finite")
    if arr.flags.writeable:  # a bytearray/memoryview source: copy so the packet owns its data
        arr = arr.copy()
        arr.setflags(write=False)
    return arr


def peek_header(data: bytes | bytearray | memoryview) -> tuple[int, int, int, int, int]:
    """Check and return the header (version, type, payload length, session, seq) only.

    Does not check the CRC: use :func:`decode` to accept a packet.
    """
    if len(data) < HEADER_SIZE:
        raise WireError(f"datagram of {len(data)} bytes is shorter than the {HEADER_SIZE}-byte header")
    magic, version, ptype, length, session, seq = _HEADER.unpack_from(data, 0)
    if magic != MAGIC:
        raise WireError(f"bad magic {bytes(magic)!r} (expected {MAGIC!r})")
    if version not in SUPPORTED_VERSIONS:
        raise WireError(
            f"unsupported protocol version {version} (this side speaks {sorted(SUPPORTED_VERSIONS)})"
        )
    if ptype not in PAYLOAD_SIZES:
        raise WireError(f"unknown packet type {ptype}")
    expected = PAYLOAD_SIZES[ptype]
    if length != expected:
        raise WireError(
            f"{PACKET_TYPES[ptype].__name__}: header says payload of {length} bytes, expected {expected}"
        )
    return version, ptype, length, session, seq


def decode(data: bytes | bytearray | memoryview) -> _Packet:
    """Decode one datagram into a packet, or raise WireError saying what is wrong.

    Checks, in order: header size, magic, version, type, payload length in the
    header, datagram length, CRC-32, a non-zero session id, then reserved bytes
    and the fields (finite floats, known flags, valid identity); HELLO, HELLO_ACK and
    HEARTBEAT: their fields, then their reserved bytes.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError(f"expected bytes, got {type(data).__name__}")
    if isinstance(data, memoryview):
        data = data.tobytes()
    version, ptype, length, session, seq = peek_header(data)
    total = HEADER_SIZE + length + CRC_SIZE
    if len(data) != total:
        what = "truncated" if len(data) < total else "oversized"
        raise WireError(
            f"{PACKET_TYPES[ptype].__name__}: {what} datagram of {len(data)} bytes, expected {total}"
        )
    (crc,) = _CRC.unpack_from(data, total - CRC_SIZE)
    actual = zlib.crc32(memoryview(data)[: total - CRC_SIZE])
    if crc != actual:
        raise WireError(f"CRC mismatch: packet says 0x{crc:08x}, computed 0x{actual:08x}")
    if session == 0:
        raise WireError(f"{PACKET_TYPES[ptype].__name__}: session id 0 (session ids are non-zero)")
    if ptype == FEEDBACK:
        cseq, status, t_ns, n_rx, n_err = _FB_HEAD.unpack_from(data, HEADER_SIZE)
        if data[total - CRC_SIZE - 2 : total - CRC_SIZE] != b"\0\0":
            raise WireError("Feedback: reserved bytes are not zero")
        floats = _floats(data, _FB_FLOAT_OFF, "Feedback", _FB_FLOAT_FIELDS)
        faults = np.frombuffer(data, dtype=_U16, count=N_MUSCLES, offset=_FB_U16_OFF)
        if faults.flags.writeable:
            faults = faults.copy()
            faults.setflags(write=False)
        m, j = N_MUSCLES, N_JOINTS
        return _new(
            Feedback,
            session=session,
            seq=seq,
            command_seq=cseq,
            status=status,
            hub_time_ns=t_ns,
            commands_received=n_rx,
            rx_errors=n_err,
            tension=floats[0:m],
            motor_pos=floats[m : 2 * m],
            motor_vel=floats[2 * m : 3 * m],
            joint_pos=floats[3 * m : 3 * m + j],
            joint_vel=floats[3 * m + j : 3 * m + 2 * j],
            channel_faults=faults,
        )
    if ptype == COMMAND:
        t_ns, flags = _CMD_HEAD.unpack_from(data, HEADER_SIZE)
        if data[_CMD_FLOAT_OFF - 4 : _CMD_FLOAT_OFF] != b"\0\0\0\0":
            raise WireError("Command: reserved bytes are not zero")
        tensions = _floats(data, _CMD_FLOAT_OFF, "Command", _CMD_FLOAT_FIELDS)
        if flags & ~COMMAND_FLAGS_MASK:
            raise WireError(f"Command: unknown flag bits 0x{flags & ~COMMAND_FLAGS_MASK:x}")
        return _new(Command, session=session, seq=seq, host_time_ns=t_ns, flags=flags, tensions=tensions)
    cls = PACKET_TYPES[ptype]
    values = cls._PAYLOAD.unpack_from(data, HEADER_SIZE)
    try:
        packet = _decode_small(ptype, session, seq, values)
    except WireError as exc:
        raise WireError(f"{cls.__name__}: {exc}") from None
    if packet.encode() != bytes(data):  # only reserved (padding) bytes can differ
        raise WireError(f"{cls.__name__}: reserved bytes are not zero")
    return packet


def _decode_small(ptype: int, session: int, seq: int, values: tuple) -> _Packet:
    if ptype == HELLO:
        t_ns, vmin, vmax = values
        return Hello(session, seq, t_ns, vmin, vmax)
    if ptype == HELLO_ACK:
        t_ns, ver, echo, raw_id, fw, nm, nj, rate, _ = values
        hub_id = raw_id.rstrip(b"\0")
        try:
            text = hub_id.decode("ascii")
        except UnicodeDecodeError:
            raise WireError(f"hub_id {hub_id!r} is not ASCII") from None
        return HelloAck(session, seq, t_ns, ver, echo, text, fw, nm, nj, rate)
    t_ns, status, echo = values
    return Heartbeat(session, seq, t_ns, status, echo)


# --- hub units: motor (spool) angle <-> muscle length --------------------------------------------


# Made once (the driver converts every feedback): read-only, shape (15,).
_SPOOL_RADIUS = np.broadcast_to(np.asarray(arm.SPOOL_RADIUS, float), (N_MUSCLES,))
_LENGTH_AT_ZERO = np.broadcast_to(np.asarray(arm.MUSCLE_LENGTH_AT_ZERO, float), (N_MUSCLES,))


def spool_radius() -> np.ndarray:
    """Spool radius of each motor (m), shape (15,) (read-only), from arm.SPOOL_RADIUS."""
    return _SPOOL_RADIUS


def length_at_zero() -> np.ndarray:
    """Muscle length at zero motor angle (m), shape (15,) (read-only), from arm.MUSCLE_LENGTH_AT_ZERO."""
    return _LENGTH_AT_ZERO


def motor_from_length(length, velocity=None) -> tuple[np.ndarray, np.ndarray | None]:
    """Motor angle (rad) and velocity (rad/s) of muscle length (m) and velocity (m/s), shapes (15,).

    ``motor_pos = (MUSCLE_LENGTH_AT_ZERO - length) / SPOOL_RADIUS``: reeling in
    (positive motor angle) shortens the muscle.
    """
    r = spool_radius()
    pos = (length_at_zero() - np.asarray(length, float)) / r
    vel = None if velocity is None else -np.asarray(velocity, float) / r
    return pos, vel


def length_from_motor(motor_pos, motor_vel=None) -> tuple[np.ndarray, np.ndarray | None]:
    """Muscle length (m) and velocity (m/s) of motor angle (rad) and velocity (rad/s), shapes (15,)."""
    r = _SPOOL_RADIUS
    length = _LENGTH_AT_ZERO - np.asarray(motor_pos, float) * r
    vel = None if motor_vel is None else -np.asarray(motor_vel, float) * r
    return length, vel
