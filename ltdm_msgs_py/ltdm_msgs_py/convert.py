"""Conversions between numpy arrays and the common_interfaces messages of the LTDM topics.

Every builder takes a :class:`~ltdm_msgs_py.msgtypes.TypeProvider` (``types=``;
default: the ROS-free :func:`~ltdm_msgs_py.msgtypes.plain_types`) and every
reader infers the provider from the message, so the same code serves the nodes
(rclpy classes) and the ROS-free runner and analysis tools (rosbags classes).

Units: SI (s, m, rad, N). Times are float seconds or int nanoseconds.

Validation policy (NaN):

* **Commands** (tension command, activation) are rejected if any value is NaN
  or infinite, on encode and on decode: a NaN command must never reach a motor.
* **Measured data** (joint and muscle states, end-effector positions) may hold
  NaN: it is how a sensor dropout is recorded honestly, and the analysis masks
  it. An empty ``velocity``/``effort`` field of a JointState (allowed by its
  spec) decodes to an all-NaN array.
* Sizes and names are always checked: a 14- or 16-element command, or a
  JointState whose names differ from ``arm.JOINT_NAMES``/``arm.MUSCLE_NAMES``,
  raises :class:`~ltdm_msgs_py.errors.ConversionError` naming the problem.

Reusable messages: :class:`JointStateWriter`, :class:`FloatArrayWriter`,
:class:`PointStampedWriter` and :class:`ClockWriter` hold one preallocated message
each and update its stamp and floats in place (the node hot paths: rclpy
serialises at ``publish``, so reusing the object is safe). The message they return
equals the one the builder above gives for the same arguments (tested), with the
same checks (sizes; finiteness of commands).

Serialized hot paths: :class:`CdrWriter` fills the CDR bytes of one fixed layout in place
(for rclpy ``publish(bytes)``) with the writers' checks, and :class:`RawDecoder` decodes the
bytes of a ``raw=True`` subscription, fast when they have the expected layout and through
the full converter (same results, same errors) otherwise. The nodes use them so that no
rclpy message object is built per control period; the messages on the topics are the same.

Fast path: :class:`FixedLayout` precomputes the CDR bytes of the fixed layouts
recorded at every control step (JointState with fixed names, a labelled
Float64MultiArray of fixed size, PointStamped) and only packs the stamp and the
floats; ``FixedLayout.decode`` decodes many such messages at once with numpy.
Its bytes equal rosbags' ``serialize_cdr`` exactly, and rclpy's
``serialize_message`` on every byte that is not CDR alignment padding (Fast-CDR
leaves padding bytes uninitialised and returns a few bytes of slack at the end,
which CDR readers ignore).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from . import arm, command
from .errors import ConversionError
from .msgtypes import TypeProvider, plain_types, provider_of, typename_of
from .topics import BASE_FRAME

_NS = 1_000_000_000

# --------------------------------------------------------------------------- time


#: ns_from_sec's result is an int64 (the recorder's stamp columns; MCAP log times).
_NS_MIN, _NS_MAX = -(2**63), 2**63 - 1
#: Below this many ns the float product t * 1e9 is within 1/16 ns of the exact product.
_FAST_NS = 2.0**50


def ns_from_sec(t: float) -> int:
    """Float seconds -> int nanoseconds: the nearest ns to the float's exact value (ties to even).

    Exact for every float, not only where ``t * 1e9`` happens to round right (for t in
    1e4..1e6 s it is 1 ns off in some 4 % of cases; at epoch scale the product is a multiple
    of 256 ns). Each float step below is checked to leave the nearest ns unambiguous; exact
    integer arithmetic decides the rest (products near a half ns).

    Raises:
        ConversionError: ``t`` is not finite, or its ns do not fit an int64 (|t| >~ 9.2e9 s).
            Whether they fit a message stamp (int32 seconds) is :func:`time_msg`'s check.
    """
    p = t * 1e9
    if -_FAST_NS < p < _FAST_NS:  # |t| < 1.1e6 s: every time of a run
        n = round(p)
        d = p - n  # exact; p is within 1/16 ns of the exact product
        if -0.4375 < d < 0.4375:
            return n
    elif -9e9 < t < 9e9:  # whole seconds apart: t - s is exact, f * 1e9 within 1e-7 ns
        s = int(t)
        f = (t - s) * 1e9
        n = round(f)
        d = f - n
        if -0.4999 < d < 0.4999:
            return s * _NS + n
    return _ns_exact(t)


def _ns_exact(t: float) -> int:
    """:func:`ns_from_sec` in integer arithmetic, with its checks."""
    t = float(t)
    if not math.isfinite(t):
        raise ConversionError(f"time {t} is not finite")
    if not -1e10 < t < 1e10:  # before the integer arithmetic: 1e300 s is a 1000-bit number
        raise ConversionError(f"time {t} s does not fit int64 nanoseconds")
    num, den = t.as_integer_ratio()  # den is a power of two
    n, r = divmod(num * _NS, den)
    if 2 * r > den or (2 * r == den and n & 1):
        n += 1
    if not _NS_MIN <= n <= _NS_MAX:
        raise ConversionError(f"time {t} s does not fit int64 nanoseconds")
    return n


def time_msg(t: float | int, types: TypeProvider | None = None, *, ns: bool = False) -> Any:
    """A builtin_interfaces/Time from float seconds (or int ns if ``ns``).

    Negative times follow ROS: ``sec`` is floored, ``nanosec`` in [0, 1e9). Float seconds
    are rounded to the nearest ns (:func:`ns_from_sec`).

    Raises:
        ConversionError: not finite, or beyond int32 seconds.
    """
    types = types or plain_types()
    n = int(t) if ns else ns_from_sec(float(t))
    sec, nsec = divmod(n, _NS)
    if not -(2**31) <= sec < 2**31:
        raise ConversionError(f"time {n} ns does not fit builtin_interfaces/Time")
    return types.make("builtin_interfaces/msg/Time", sec=sec, nanosec=nsec)


def time_to_ns(stamp: Any) -> int:
    """builtin_interfaces/Time -> int nanoseconds."""
    return int(stamp.sec) * _NS + int(stamp.nanosec)


def time_to_sec(stamp: Any) -> float:
    """builtin_interfaces/Time -> float seconds."""
    return time_to_ns(stamp) / _NS


def clock_msg(t: float | int, types: TypeProvider | None = None, *, ns: bool = False) -> Any:
    """A rosgraph_msgs/Clock at ``t`` (float s, or int ns if ``ns``)."""
    types = types or plain_types()
    return types.make("rosgraph_msgs/msg/Clock", clock=time_msg(t, types, ns=ns))


def clock_to_sec(msg: Any) -> float:
    """rosgraph_msgs/Clock -> float seconds."""
    return time_to_sec(msg.clock)


def header_msg(t: float | int, frame_id: str = BASE_FRAME, types: TypeProvider | None = None, *, ns=False):
    """A std_msgs/Header stamped ``t`` (float s, or int ns if ``ns``)."""
    types = types or plain_types()
    return types.make("std_msgs/msg/Header", stamp=time_msg(t, types, ns=ns), frame_id=frame_id)


# --------------------------------------------------------------------------- arrays


def _vector(values: Any, n: int | None, what: str, *, finite: bool) -> np.ndarray:
    try:
        arr = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise ConversionError(f"{what}: not an array of numbers") from None
    if arr.ndim != 1:
        raise ConversionError(f"{what}: expected a 1-D array, got shape {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise ConversionError(f"{what}: expected {n} values, got {arr.shape[0]}")
    if finite and not _is_finite(arr):
        bad = int(np.flatnonzero(~np.isfinite(arr))[0])
        raise ConversionError(f"{what}: value {bad} is {arr[bad]} (commands must be finite)")
    return arr


def _check_names(got: Sequence[str], expected: Sequence[str], what: str) -> None:
    got = list(got)
    if got == list(expected):
        return
    if len(got) != len(expected):
        raise ConversionError(f"{what}: expected {len(expected)} names, got {len(got)}")
    for i, (g, e) in enumerate(zip(got, expected, strict=True)):
        if g != e:
            raise ConversionError(f"{what}: name {i} is {g!r}, expected {e!r}")


def joint_state_msg(
    t: float | int,
    names: Sequence[str],
    position: Any,
    velocity: Any = None,
    effort: Any = None,
    *,
    frame_id: str = BASE_FRAME,
    types: TypeProvider | None = None,
    ns: bool = False,
) -> Any:
    """A sensor_msgs/JointState.

    Args:
        t: stamp, float s (int ns if ``ns``).
        names: joint (or muscle) names, length n.
        position, velocity, effort: shape (n,) each; velocity/effort may be None (sent empty).
            NaN is allowed (measured data).
    """
    types = types or plain_types()
    n = len(names)
    fields = {}
    for key, val in (("position", position), ("velocity", velocity), ("effort", effort)):
        arr = np.zeros(0) if val is None else _vector(val, n, f"JointState.{key}", finite=False)
        fields[key] = types.float_seq(arr)
    return types.make(
        "sensor_msgs/msg/JointState",
        header=header_msg(t, frame_id, types, ns=ns),
        name=list(names),
        **fields,
    )


def joint_state_to_arrays(msg: Any, names: Sequence[str] | None = None) -> tuple[float, np.ndarray, ...]:
    """sensor_msgs/JointState -> (t s, position (n,), velocity (n,), effort (n,)).

    ``names`` (if given) must match the message's names exactly, in order.
    Empty velocity/effort decode to NaN arrays.
    """
    msg_names = list(msg.name)
    if names is not None:
        _check_names(msg_names, names, "JointState")
    n = len(msg_names)
    out = []
    for key in ("position", "velocity", "effort"):
        arr = np.asarray(getattr(msg, key), dtype=np.float64)
        if arr.size == 0 and key != "position":
            arr = np.full(n, np.nan)
        elif arr.shape != (n,):
            raise ConversionError(f"JointState.{key}: expected {n} values, got {arr.size}")
        out.append(arr.copy())
    return (time_to_sec(msg.header.stamp), *out)


def joints_msg(t, q, dq=None, tau=None, **kw) -> Any:
    """JointState of the 7 arm joints: q (7,) rad, dq (7,) rad/s, tau (7,) N m."""
    return joint_state_msg(t, arm.JOINT_NAMES, q, dq, tau, **kw)


def msg_to_joints(msg: Any) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """JointState of the 7 joints -> (t, q (7,), dq (7,), tau (7,)); names checked."""
    return joint_state_to_arrays(msg, arm.JOINT_NAMES)


def muscles_msg(t, length, velocity=None, tension=None, **kw) -> Any:
    """JointState of the 15 muscles: length (15,) m, velocity (15,) m/s, tension (15,) N."""
    return joint_state_msg(t, arm.MUSCLE_NAMES, length, velocity, tension, **kw)


def msg_to_muscles(msg: Any) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """JointState of the 15 muscles -> (t, length, velocity, tension), each (15,); names checked."""
    return joint_state_to_arrays(msg, arm.MUSCLE_NAMES)


#: MEASUREMENT's names without a hand (the driver's) and with it (the sim's).
MEASUREMENT_NAMES: tuple[str, ...] = (*arm.JOINT_NAMES, *arm.MUSCLE_NAMES)
MEASUREMENT_NAMES_HAND: tuple[str, ...] = (*MEASUREMENT_NAMES, *arm.HAND_NAMES)
#: Where each part sits in MEASUREMENT's position, velocity and effort arrays: the joints
#: (q, dq; no effort), the muscles (length, velocity, tension), the hand (position only).
MEASUREMENT_JOINTS = slice(0, arm.N_JOINTS)
MEASUREMENT_MUSCLES = slice(arm.N_JOINTS, arm.N_JOINTS + arm.N_MUSCLES)
MEASUREMENT_HAND = slice(len(MEASUREMENT_NAMES), len(MEASUREMENT_NAMES_HAND))
_MJ, _MM, _MH = MEASUREMENT_JOINTS, MEASUREMENT_MUSCLES, MEASUREMENT_HAND


def measurement_msg(
    t: float | int,
    q: Any,
    dq: Any,
    length: Any,
    velocity: Any,
    tension: Any,
    hand: Any = None,
    *,
    types: TypeProvider | None = None,
    ns: bool = False,
) -> Any:
    """MEASUREMENT: one JointState of a period's whole state (``topics.MEASUREMENT``).

    Args:
        t: stamp, float s (int ns if ``ns``).
        q, dq: (7,) rad, rad/s. length, velocity, tension: (15,) m, m/s, N.
        hand: (3,) m in the base frame, or None (no hand entries: the driver's message).
    NaN is allowed in every value (measured data); the entries nobody measures are NaN.
    """
    names = MEASUREMENT_NAMES if hand is None else MEASUREMENT_NAMES_HAND
    n = len(names)
    p, v, e = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
    values = (q, dq, length, velocity, tension) + (() if hand is None else (hand,))
    for (view, what), vals in zip(_measurement_slots(p, v, e, hand is not None), values, strict=True):
        _put(view, vals, what, False)
    return joint_state_msg(t, names, p, v, e, types=types, ns=ns)


def _measurement_slots(p: np.ndarray, v: np.ndarray, e: np.ndarray, hand: bool) -> list:
    """Where MEASUREMENT's parts go in its position, velocity and effort arrays: (view, name)
    of q, dq, muscle length, velocity, tension and (``hand``) the hand, in that order."""
    slots = [(p[_MJ], "q"), (v[_MJ], "dq"), (p[_MM], "muscle length")]
    slots += [(v[_MM], "muscle velocity"), (e[_MM], "tension")]
    if hand:
        slots.append((p[_MH], "hand"))
    return [(view, f"measurement {what}") for view, what in slots]


def msg_to_measurement(msg: Any) -> tuple[float, np.ndarray, ...]:
    """MEASUREMENT -> (t s, q (7,), dq (7,), length (15,), velocity (15,), tension (15,),
    hand (3,) or None): the names checked (the 22 of joints and muscles, or the 25 with the
    hand's); an empty velocity or effort decodes to NaN, as in :func:`joint_state_to_arrays`."""
    got = len(msg.name)
    names = MEASUREMENT_NAMES_HAND if got == len(MEASUREMENT_NAMES_HAND) else MEASUREMENT_NAMES
    if got not in (len(MEASUREMENT_NAMES), len(MEASUREMENT_NAMES_HAND)):
        raise ConversionError(
            f"measurement: {got} names, expected {len(MEASUREMENT_NAMES)} (the joints, then the "
            f"muscles) or {len(MEASUREMENT_NAMES_HAND)} (then {', '.join(arm.HAND_NAMES)})"
        )
    t, p, v, e = joint_state_to_arrays(msg, names)
    return t, *_measurement_parts(p, v, e)


def _measurement_parts(p: np.ndarray, v: np.ndarray, e: np.ndarray) -> tuple[np.ndarray | None, ...]:
    hand = p[_MH] if p.shape[0] == len(MEASUREMENT_NAMES_HAND) else None
    return p[_MJ], v[_MJ], p[_MM], v[_MM], e[_MM], hand


def float_array_msg(
    values: Any,
    label: str = "muscles",
    size: int | None = arm.N_MUSCLES,
    *,
    finite: bool = True,
    types: TypeProvider | None = None,
) -> Any:
    """A labelled 1-D std_msgs/Float64MultiArray: one dim (label, size, stride=size).

    Args:
        values: shape (size,). ``size=None`` accepts any length.
        finite: reject NaN/inf (True for commands).
    """
    types = types or plain_types()
    arr = _vector(values, size, f"Float64MultiArray[{label}]", finite=finite)
    n = arr.shape[0]
    dim = types.make("std_msgs/msg/MultiArrayDimension", label=label, size=n, stride=n)
    layout = types.make("std_msgs/msg/MultiArrayLayout", dim=[dim], data_offset=0)
    return types.make("std_msgs/msg/Float64MultiArray", layout=layout, data=types.float_seq(arr))


def float_array_to_numpy(
    msg: Any, label: str | None = "muscles", size: int | None = arm.N_MUSCLES, *, finite: bool = True
) -> np.ndarray:
    """Labelled Float64MultiArray -> array (size,); layout, label, size and (if ``finite``) NaN checked."""
    dims = list(msg.layout.dim)
    data = np.array(msg.data, dtype=np.float64)
    what = f"Float64MultiArray[{label}]"
    if len(dims) != 1:
        raise ConversionError(f"{what}: expected a 1-D layout, got {len(dims)} dims")
    dim = dims[0]
    if label is not None and dim.label != label:
        raise ConversionError(f"{what}: layout label is {dim.label!r}")
    if msg.layout.data_offset != 0:
        raise ConversionError(f"{what}: data_offset {msg.layout.data_offset} is not 0")
    if dim.size != data.size:
        raise ConversionError(f"{what}: layout size {dim.size} but {data.size} values")
    if dim.stride not in (0, dim.size):  # 1-D: the stride is the size (0: left unset)
        raise ConversionError(f"{what}: layout stride {dim.stride} is not the size {dim.size}")
    return _vector(data, size, what, finite=finite)


def tension_command_msg(tension: Any, **kw) -> Any:
    """Tension command (15,) N -> Float64MultiArray labelled "muscles" (finite values only)."""
    return float_array_msg(tension, "muscles", arm.N_MUSCLES, finite=True, **kw)


def msg_to_tension_command(msg: Any) -> np.ndarray:
    """Float64MultiArray -> tension command (15,) N; wrong size, label or NaN raise ConversionError."""
    return float_array_to_numpy(msg, "muscles", arm.N_MUSCLES, finite=True)


activation_msg = tension_command_msg
msg_to_activation = msg_to_tension_command


def impedance_command_msg(
    tension: Any, stiffness: Any, length: Any, sustained: Any, *, types: TypeProvider | None = None
) -> Any:
    """Tension command with its local term (``ltdm_msgs_py.command``) -> Float64MultiArray.

    ``tension`` (15,) N, ``stiffness`` (15,) N/m, ``length`` (15,) m, ``sustained`` (15,) N:
    60 values, dims ("field", 4, 60) and ("muscles", 15, 15), rows as ``command.FIELDS``.
    """
    types = types or plain_types()
    n = arm.N_MUSCLES
    t = _vector(tension, n, "tension command", finite=True)
    why = command.local_term_problem(stiffness, length, sustained)
    if why:
        raise ConversionError(why)
    data = np.concatenate([t] + [np.asarray(x, dtype=float) for x in (stiffness, length, sustained)])
    rows = len(command.FIELDS)
    dims = [
        types.make("std_msgs/msg/MultiArrayDimension", label=command.FIELD_LABEL, size=rows, stride=rows * n),
        types.make("std_msgs/msg/MultiArrayDimension", label="muscles", size=n, stride=n),
    ]
    layout = types.make("std_msgs/msg/MultiArrayLayout", dim=dims, data_offset=0)
    return types.make("std_msgs/msg/Float64MultiArray", layout=layout, data=types.float_seq(data))


def msg_to_command(msg: Any) -> tuple[np.ndarray, command.LocalTerm | None]:
    """TENSION_COMMAND -> (tension (15,) N, its ``command.LocalTerm`` or None).

    A plain command (one "muscles" dim of 15) has no local term; a command of
    :func:`impedance_command_msg`'s layout has one. A message without a layout (no dims, as
    ``ros2 topic pub ... "{data: [...]}"`` sends it) of exactly 15 values is a plain command
    too. Anything else, NaN, a negative or huge stiffness, a length that is no cable's, a
    sustained tension outside the cable limits: ConversionError saying what.
    """
    dims = list(msg.layout.dim)
    if not dims:
        if msg.layout.data_offset != 0:
            raise ConversionError(f"tension command: data_offset {msg.layout.data_offset} is not 0")
        data = np.array(msg.data, dtype=np.float64)
        return _vector(data, arm.N_MUSCLES, "tension command (no layout)", finite=True), None
    if len(dims) != 2:
        return msg_to_tension_command(msg), None
    what = "tension command with a local term"
    n, rows = arm.N_MUSCLES, len(command.FIELDS)
    want = ((command.FIELD_LABEL, rows, rows * n), ("muscles", n, n))
    got = tuple((d.label, d.size, d.stride) for d in dims)
    if got != want:
        raise ConversionError(f"{what}: layout {got} is not {want}")
    if msg.layout.data_offset != 0:
        raise ConversionError(f"{what}: data_offset {msg.layout.data_offset} is not 0")
    data = np.array(msg.data, dtype=np.float64)
    if data.size != rows * n:
        raise ConversionError(f"{what}: expected {rows * n} values, got {data.size}")
    t = _vector(data[:n], n, "tension command", finite=True)
    local = command.LocalTerm(data[n : 2 * n], data[2 * n : 3 * n], data[3 * n :])
    why = command.local_term_problem(*local)
    if why:
        raise ConversionError(why)
    return t, local


def point_stamped_msg(
    t: float | int, xyz: Any, *, frame_id: str = BASE_FRAME, types: TypeProvider | None = None, ns=False
) -> Any:
    """geometry_msgs/PointStamped at ``xyz`` (3,) m (NaN allowed: a lost marker)."""
    types = types or plain_types()
    p = _vector(xyz, 3, "PointStamped", finite=False)
    point = types.make("geometry_msgs/msg/Point", x=float(p[0]), y=float(p[1]), z=float(p[2]))
    return types.make(
        "geometry_msgs/msg/PointStamped", header=header_msg(t, frame_id, types, ns=ns), point=point
    )


def point_stamped_to_numpy(msg: Any) -> tuple[float, np.ndarray]:
    """PointStamped -> (t s, xyz (3,) m)."""
    p = msg.point
    return time_to_sec(msg.header.stamp), np.array([p.x, p.y, p.z], dtype=np.float64)


_LEVELS = {"OK": 0, "WARN": 1, "ERROR": 2, "STALE": 3}
_LEVEL_NAMES = {v: k for k, v in _LEVELS.items()}


def diagnostic_array_msg(
    t: float | int,
    statuses: Sequence[Mapping[str, Any]] | Mapping[str, Mapping[str, Any]],
    *,
    types=None,
    ns=False,
) -> Any:
    """diagnostic_msgs/DiagnosticArray from a plain description.

    Args:
        statuses: a list of dicts ``{"name", "level" ("OK"|"WARN"|"ERROR"|"STALE" or 0..3),
            "message", "hardware_id", "values": {key: value}}`` (only "name" is required),
            or a dict name -> such a dict.
    """
    types = types or plain_types()
    if isinstance(statuses, Mapping):
        statuses = [{"name": k, **v} for k, v in statuses.items()]
    out = []
    for i, s in enumerate(statuses):
        if not isinstance(s, Mapping) or "name" not in s:
            raise ConversionError(f"diagnostic status {i}: expected a dict with a 'name'")
        unknown = set(s) - {"name", "level", "message", "hardware_id", "values"}
        if unknown:
            raise ConversionError(f"diagnostic status {s['name']!r}: unknown keys {sorted(unknown)}")
        level = s.get("level", 0)
        if isinstance(level, str):
            if level.upper() not in _LEVELS:
                raise ConversionError(f"diagnostic status {s['name']!r}: unknown level {level!r}")
            level = _LEVELS[level.upper()]
        if isinstance(level, bool) or not isinstance(level, (int, np.integer)) or level not in _LEVEL_NAMES:
            raise ConversionError(f"diagnostic status {s['name']!r}: level {level!r} is not 0..3")
        values = [
            types.make("diagnostic_msgs/msg/KeyValue", key=str(k), value=str(v))
            for k, v in dict(s.get("values", {})).items()
        ]
        out.append(
            types.make(
                "diagnostic_msgs/msg/DiagnosticStatus",
                level=bytes([level]) if types.kind == "ros" else level,
                name=str(s["name"]),
                message=str(s.get("message", "")),
                hardware_id=str(s.get("hardware_id", "")),
                values=values,
            )
        )
    return types.make(
        "diagnostic_msgs/msg/DiagnosticArray", header=header_msg(t, "", types, ns=ns), status=out
    )


def diagnostic_array_to_dicts(msg: Any) -> list[dict[str, Any]]:
    """DiagnosticArray -> list of ``{"name", "level" (str), "message", "hardware_id", "values"}``."""
    out = []
    for s in msg.status:
        level = s.level[0] if isinstance(s.level, bytes) else int(s.level)
        out.append(
            {
                "name": s.name,
                "level": _LEVEL_NAMES.get(level, str(level)),
                "message": s.message,
                "hardware_id": s.hardware_id,
                "values": {kv.key: kv.value for kv in s.values},
            }
        )
    return out


def string_msg(text: str, types: TypeProvider | None = None) -> Any:
    """A std_msgs/String (no NUL characters: rclpy would cut the text at the first)."""
    text = str(text)
    if "\0" in text:
        raise ConversionError(f"String: NUL character at {text.index(chr(0))} in {text!r}")
    return (types or plain_types()).make("std_msgs/msg/String", data=text)


# --------------------------------------------------------------------------- reusable messages


def _is_finite(arr: np.ndarray) -> bool:
    """Whether every value of the 1-D float64 ``arr`` is finite.

    The sum of squares is finite when every value is (NaN and inf propagate, quietly);
    only if it is not (a bad value, or squares beyond 1e308) is the exact check run.
    """
    return math.isfinite(arr.dot(arr)) or bool(np.isfinite(arr).all())


def _float_block(msg: Any, field: str, n: int, types: TypeProvider) -> np.ndarray:
    """Set ``msg.<field>`` to n zeros and return a writable float64 view (n,) of the message's own storage."""
    setattr(msg, field, types.float_seq(np.zeros(n)))
    held = getattr(msg, field)  # the object the message keeps (rclpy keeps the array.array as given)
    view = held if isinstance(held, np.ndarray) else np.frombuffer(held, dtype=np.float64)
    if view.shape != (n,) or not view.flags.writeable:
        raise ConversionError(f"{type(msg).__name__}.{field}: cannot be updated in place")
    return view


def _put(view: np.ndarray, values: Any, what: str, finite: bool) -> None:
    arr = values if type(values) is np.ndarray and values.dtype == np.float64 else None
    if arr is None or arr.ndim != 1:
        arr = _vector(values, view.shape[0], what, finite=finite)
    elif arr.shape[0] != view.shape[0]:
        raise ConversionError(f"{what}: expected {view.shape[0]} values, got {arr.shape[0]}")
    elif finite and not _is_finite(arr):
        _vector(arr, None, what, finite=True)  # raises with the index and the value
    view[:] = arr


def _set_stamp(stamp: Any, stamp_ns: int) -> None:
    sec, nsec = divmod(int(stamp_ns), _NS)
    if not -(2**31) <= sec < 2**31:
        raise ConversionError(f"time {stamp_ns} ns does not fit builtin_interfaces/Time")
    stamp.sec = sec
    stamp.nanosec = nsec


class JointStateWriter:
    """One preallocated JointState with fixed names, updated in place at every step.

    ``fill(...)`` returns the *same* message object each time, with the new stamp and
    values; publish (rclpy serialises at ``publish``) or serialize it before the next
    ``fill``. The result equals :func:`joint_state_msg` of the same arguments.

    Args:
        names: joint or muscle names, length n.
        fields: 1..3: how many of position, velocity, effort are sent (the others empty).
        frame_id: header frame.
        types: provider (default plain).
    """

    def __init__(
        self,
        names: Sequence[str],
        fields: int = 3,
        *,
        frame_id: str = BASE_FRAME,
        types: TypeProvider | None = None,
    ) -> None:
        if fields not in (1, 2, 3):
            raise ConversionError(f"JointStateWriter: fields must be 1, 2 or 3, got {fields}")
        types = types or plain_types()
        self.names = tuple(names)
        n = len(self.names)
        self.msg = joint_state_msg(0, self.names, np.zeros(n), frame_id=frame_id, types=types, ns=True)
        keys = ("position", "velocity", "effort")
        self._views = tuple(_float_block(self.msg, keys[k], n, types) for k in range(fields))
        self._what = tuple(f"JointState.{keys[k]}" for k in range(fields))
        self._stamp = self.msg.header.stamp

    def fill(self, stamp_ns: int, *blocks: Any) -> Any:
        """The message at ``stamp_ns`` (int ns) with ``blocks`` = position, velocity, effort, each (n,).

        Exactly ``fields`` blocks; NaN allowed (measured data); wrong sizes raise ConversionError.
        """
        if len(blocks) != len(self._views):
            raise ConversionError(f"JointStateWriter: expected {len(self._views)} arrays, got {len(blocks)}")
        for view, vals, what in zip(self._views, blocks, self._what, strict=True):
            _put(view, vals, what, False)
        _set_stamp(self._stamp, stamp_ns)
        return self.msg


class FloatArrayWriter:
    """One preallocated labelled Float64MultiArray (see :func:`float_array_msg`), updated in place.

    Args:
        label, size: the one layout dimension (size values).
        finite: reject NaN/inf (True for commands: nothing is changed then).
        types: provider (default plain).
    """

    def __init__(
        self,
        label: str = "muscles",
        size: int = arm.N_MUSCLES,
        *,
        finite: bool = True,
        types: TypeProvider | None = None,
    ) -> None:
        types = types or plain_types()
        self.msg = float_array_msg(np.zeros(size), label, size, finite=False, types=types)
        self._view = _float_block(self.msg, "data", size, types)
        self._what = f"Float64MultiArray[{label}]"
        self.finite = bool(finite)

    def fill(self, values: Any) -> Any:
        """The message holding ``values`` (size,); the same object every call."""
        _put(self._view, values, self._what, self.finite)
        return self.msg


def tension_command_writer(types: TypeProvider | None = None) -> FloatArrayWriter:
    """A :class:`FloatArrayWriter` of the tension command (or activation): 15 finite values."""
    return FloatArrayWriter("muscles", arm.N_MUSCLES, finite=True, types=types)


class PointStampedWriter:
    """One preallocated PointStamped (see :func:`point_stamped_msg`), updated in place."""

    def __init__(self, frame_id: str = BASE_FRAME, *, types: TypeProvider | None = None) -> None:
        self.msg = point_stamped_msg(0, np.zeros(3), frame_id=frame_id, types=types, ns=True)
        self._stamp = self.msg.header.stamp
        self._point = self.msg.point

    def fill(self, stamp_ns: int, xyz: Any) -> Any:
        """The message at ``stamp_ns`` (int ns), ``xyz`` (3,) m (NaN allowed)."""
        fast = type(xyz) is np.ndarray and xyz.dtype == np.float64 and xyz.shape == (3,)
        x, y, z = (xyz if fast else _vector(xyz, 3, "PointStamped", finite=False)).tolist()
        _set_stamp(self._stamp, stamp_ns)
        pt = self._point
        pt.x = x
        pt.y = y
        pt.z = z
        return self.msg


class ClockWriter:
    """One preallocated rosgraph_msgs/Clock, updated in place."""

    def __init__(self, types: TypeProvider | None = None) -> None:
        self.msg = clock_msg(0, types, ns=True)
        self._stamp = self.msg.clock

    def fill(self, stamp_ns: int) -> Any:
        """The message at ``stamp_ns`` (int ns)."""
        _set_stamp(self._stamp, stamp_ns)
        return self.msg


# --------------------------------------------------------------------------- fast CDR


#: A builtin_interfaces/Time in CDR: int32 sec, uint32 nanosec.
_STAMP = struct.Struct("<iI")
_F8 = np.dtype(np.float64)


class _CdrBuilder:
    """Little-endian CDR (XCDR1 plain, as ROS 2 uses) with alignment bookkeeping."""

    def __init__(self) -> None:
        self.buf = bytearray(b"\x00\x01\x00\x00")  # encapsulation: CDR_LE
        self.padding: list[int] = []

    def align(self, n: int) -> None:
        while (len(self.buf) - 4) % n:
            self.padding.append(len(self.buf))
            self.buf.append(0)

    def u32(self, v: int) -> int:
        self.align(4)
        off = len(self.buf)
        self.buf += struct.pack("<I", v)
        return off

    def string(self, s: str) -> None:
        raw = s.encode() + b"\x00"
        self.u32(len(raw))
        self.buf += raw

    def f64s(self, n: int) -> int:
        self.u32(n)
        if n:
            self.align(8)
        off = len(self.buf)
        self.buf += bytes(8 * n)
        return off

    def f64_fixed(self, n: int) -> int:
        self.align(8)
        off = len(self.buf)
        self.buf += bytes(8 * n)
        return off


class FixedLayout:
    """Precomputed CDR of one fixed message layout; only stamp and floats vary.

    Build with :meth:`joint_state`, :meth:`float_array` or :meth:`point_stamped`.

    Attributes:
        typename: "pkg/msg/Name".
        template: the CDR bytes with zero stamp and zero floats.
        stamp_offset: byte offset of the header stamp (None: no header).
        blocks: ((offset, n), ...) byte offset and count of each float64 block.
        padding: indices of the alignment padding bytes (read-only int array).
    """

    def __init__(self, typename: str, b: _CdrBuilder, stamp_offset: int | None, blocks):
        self.typename = typename
        self.template = bytes(b.buf)
        self.size = len(self.template)
        self.stamp_offset = stamp_offset
        self.blocks = tuple(blocks)
        self.padding = np.array(b.padding, dtype=np.int64)
        self.padding.setflags(write=False)
        self.n_floats = sum(n for _, n in self.blocks)
        self._contig = all(
            self.blocks[i][0] + 8 * self.blocks[i][1] == self.blocks[i + 1][0]
            for i in range(len(self.blocks) - 1)
        )
        self._fmt = struct.Struct(f"<{self.n_floats}d")
        const = np.ones(self.size, dtype=bool)
        if stamp_offset is not None:
            const[stamp_offset : stamp_offset + 8] = False
        for off, n in self.blocks:
            const[off : off + 8 * n] = False
        const[self.padding] = False
        # Constant bytes as contiguous ranges: slices compare much faster than fancy indexing.
        edges = np.flatnonzero(np.diff(np.concatenate([[0], const.astype(np.int8), [0]])))
        tmpl = np.frombuffer(self.template, dtype=np.uint8)
        self._const_ranges = [
            (int(a), int(b), tmpl[a:b]) for a, b in zip(edges[::2], edges[1::2], strict=True)
        ]

    # -- builders
    @classmethod
    def joint_state(
        cls, names: Sequence[str], frame_id: str = BASE_FRAME, fields: int | Sequence[str] = 3
    ) -> FixedLayout:
        """JointState with fixed ``names``; ``fields``: the first 1..3 of position, velocity,
        effort, or the names of those filled (e.g. ``("effort",)``); the others empty."""
        present = _joint_fields(fields)
        b = _CdrBuilder()
        stamp = b.u32(0)
        b.u32(0)
        b.string(frame_id)
        b.u32(len(names))
        for nm in names:
            b.string(nm)
        n = len(names)
        blocks = [(b.f64s(n if k in present else 0), n if k in present else 0) for k in range(3)]
        return cls("sensor_msgs/msg/JointState", b, stamp, [bl for bl in blocks if bl[1]])

    @classmethod
    def float_array(cls, label: str = "muscles", size: int = arm.N_MUSCLES) -> FixedLayout:
        """Float64MultiArray with one dim (label, size, stride=size), data_offset 0."""
        b = _CdrBuilder()
        b.u32(1)
        b.string(label)
        b.u32(size)
        b.u32(size)
        b.u32(0)
        return cls("std_msgs/msg/Float64MultiArray", b, None, [(b.f64s(size), size)])

    @classmethod
    def impedance_command(cls) -> FixedLayout:
        """:func:`impedance_command_msg`'s layout: dims ("field", 4, 60), ("muscles", 15, 15);
        one float block per row of ``command.FIELDS``."""
        n, rows = arm.N_MUSCLES, len(command.FIELDS)
        b = _CdrBuilder()
        b.u32(2)
        b.string(command.FIELD_LABEL)
        b.u32(rows)
        b.u32(rows * n)
        b.string("muscles")
        b.u32(n)
        b.u32(n)
        b.u32(0)
        first = b.f64s(rows * n)
        return cls("std_msgs/msg/Float64MultiArray", b, None, [(first + 8 * n * r, n) for r in range(rows)])

    @classmethod
    def point_stamped(cls, frame_id: str = BASE_FRAME) -> FixedLayout:
        """PointStamped in ``frame_id``."""
        b = _CdrBuilder()
        stamp = b.u32(0)
        b.u32(0)
        b.string(frame_id)
        return cls("geometry_msgs/msg/PointStamped", b, stamp, [(b.f64_fixed(3), 3)])

    @classmethod
    def clock(cls) -> FixedLayout:
        """rosgraph_msgs/Clock (a stamp and nothing else)."""
        b = _CdrBuilder()
        stamp = b.u32(0)
        b.u32(0)
        return cls("rosgraph_msgs/msg/Clock", b, stamp, [])

    # -- encode
    def encode(self, stamp_ns: int, *blocks: Any) -> bytes:
        """CDR bytes of one message.

        Args:
            stamp_ns: header stamp (int ns; ignored when the type has no header).
            blocks: one array per float block, shapes (n,) in the order of ``blocks``
                (no size or NaN checks here: this is the recorder's hot path); none when
                the layout has no float block (:meth:`clock`, a JointState without names).

        Raises:
            ConversionError: ``stamp_ns`` does not fit builtin_interfaces/Time (int32 seconds).
        """
        buf = bytearray(self.template)
        if self.stamp_offset is not None:
            sec, nsec = divmod(int(stamp_ns), _NS)
            if not -(2**31) <= sec < 2**31:  # as _set_stamp and CdrWriter.fill: not a struct.error
                raise ConversionError(f"time {stamp_ns} ns does not fit builtin_interfaces/Time")
            _STAMP.pack_into(buf, self.stamp_offset, sec, nsec)
        if not self.blocks:  # a Clock, a JointState without names: the stamp is all there is
            pass
        elif self._contig:
            flat = (
                np.concatenate([np.asarray(x, dtype="<f8").ravel() for x in blocks])
                if len(blocks) > 1
                else blocks[0]
            )
            buf[self.blocks[0][0] : self.blocks[0][0] + 8 * self.n_floats] = np.asarray(
                flat, dtype="<f8"
            ).tobytes()
        else:
            for (off, n), x in zip(self.blocks, blocks, strict=True):
                buf[off : off + 8 * n] = np.asarray(x, dtype="<f8").tobytes()
        return bytes(buf)

    # -- decode
    def matches(self, rows: np.ndarray) -> np.ndarray:
        """Which rows (N, size) uint8 have this layout's constant bytes: bool (N,)."""
        if rows.ndim != 2 or rows.shape[1] != self.size:
            return np.zeros(len(rows), dtype=bool)
        ok = np.ones(len(rows), dtype=bool)
        for a, b, val in self._const_ranges:
            ok &= np.all(rows[:, a:b] == val, axis=1)
        return ok

    def decode(self, rows: np.ndarray) -> tuple[np.ndarray | None, list[np.ndarray]]:
        """Decode many messages at once.

        Args:
            rows: uint8 array (N, size), one message's CDR bytes per row.

        Returns:
            (stamps int64 ns (N,) or None, [float block arrays (N, n) ...]).

        Raises:
            ConversionError: if a row is not of this layout (other names, label, size...).
        """
        rows = np.ascontiguousarray(rows, dtype=np.uint8)
        ok = self.matches(rows)
        if not np.all(ok):
            bad = int(np.flatnonzero(~ok)[0]) if rows.ndim == 2 and rows.shape[1] == self.size else 0
            raise ConversionError(f"message {bad} is not a {self.typename} of the expected layout")
        stamps = None
        if self.stamp_offset is not None:
            o = self.stamp_offset
            sec = rows[:, o : o + 4].copy().view("<i4")[:, 0].astype(np.int64)
            nsec = rows[:, o + 4 : o + 8].copy().view("<u4")[:, 0].astype(np.int64)
            stamps = sec * _NS + nsec
        out = [rows[:, off : off + 8 * n].copy().view("<f8").astype(np.float64) for off, n in self.blocks]
        return stamps, out


# --------------------------------------------------------------------------- serialized hot paths
#
# The node hot paths publish CDR bytes and take CDR bytes (rclpy ``publish(bytes)`` and
# ``create_subscription(..., raw=True)``): no rclpy message object is built on either side.
# The bytes are those of the messages above (same type, same values; only the alignment
# padding differs, which Fast-CDR leaves uninitialised anyway), so a subscriber cannot tell.

_LITTLE = struct.pack("=d", 1.0) == struct.pack("<d", 1.0)  # CDR_LE floats are native floats


_JOINT_FIELDS = ("position", "velocity", "effort")


def _joint_fields(fields: int | Sequence[str]) -> frozenset[int]:
    """Indices into (position, velocity, effort) of a JointState layout's filled arrays."""
    if isinstance(fields, int) and not isinstance(fields, bool):
        if fields not in (1, 2, 3):
            raise ConversionError(f"CdrWriter: fields must be 1, 2 or 3, got {fields}")
        return frozenset(range(fields))
    names = tuple(fields)
    bad = [f for f in names if f not in _JOINT_FIELDS]
    idx = [_JOINT_FIELDS.index(f) for f in names if f in _JOINT_FIELDS]
    if bad or not names or idx != sorted(set(idx)):  # once each, in the message's order (fill's)
        raise ConversionError(
            f"CdrWriter: fields must name some of {_JOINT_FIELDS} once, in order, got {names}"
        )
    return frozenset(idx)


class CdrWriter:
    """One preallocated serialized message of a :class:`FixedLayout`, updated in place.

    ``fill(stamp_ns, *blocks)`` writes the stamp and the float blocks into the CDR buffer
    and returns its bytes, for ``rclpy`` ``Publisher.publish(bytes)``. The checks are those
    of the message writers above (:class:`JointStateWriter` ...): sizes always, finiteness if
    ``finite`` (commands). The bytes equal rosbags'
    ``serialize_cdr`` of the builder's message, and rclpy's on every non-padding byte.
    The bytes returned are a copy: publish them, keep them, the next fill does not change them.

    Build with :meth:`joint_state`, :meth:`float_array`, :meth:`tension_command`,
    :meth:`point_stamped` or :meth:`clock`.
    """

    def __init__(self, layout: FixedLayout, whats: Sequence[str], *, finite: bool = False) -> None:
        if not _LITTLE:  # pragma: no cover - every ROS 2 tier-1 platform is little-endian
            raise ConversionError("CdrWriter: needs a little-endian machine")
        if len(whats) != len(layout.blocks):
            raise ConversionError("CdrWriter: one name per float block")
        self.layout = layout
        self._buf = bytearray(layout.template)
        self._views = tuple(
            np.frombuffer(self._buf, dtype=np.float64, count=n, offset=off) for off, n in layout.blocks
        )
        self._whats = tuple(whats)
        self._stamp_offset = layout.stamp_offset
        self.finite = bool(finite)
        # fill's per-block loop: (view, its shape, the block's name for the errors)
        self._blocks = tuple((v, v.shape, w) for v, w in zip(self._views, self._whats, strict=True))

    @classmethod
    def joint_state(
        cls, names: Sequence[str], fields: int | Sequence[str] = 3, frame_id: str = BASE_FRAME
    ) -> CdrWriter:
        """JointState with fixed ``names``: the first ``fields`` (1..3) of position, velocity,
        effort, or those named (``("effort",)``: ``fill(stamp_ns, effort)``)."""
        present = _joint_fields(fields)
        if len(names) == 0:
            raise ConversionError("CdrWriter.joint_state: needs at least one name (a fixed-size state)")
        whats = [f"JointState.{_JOINT_FIELDS[k]}" for k in sorted(present)]
        return cls(FixedLayout.joint_state(names, frame_id, fields), whats)

    @classmethod
    def float_array(cls, label: str = "muscles", size: int = arm.N_MUSCLES, *, finite: bool = True):
        """Labelled Float64MultiArray (see :func:`float_array_msg`)."""
        return cls(FixedLayout.float_array(label, size), [f"Float64MultiArray[{label}]"], finite=finite)

    @classmethod
    def tension_command(cls) -> CdrWriter:
        """The tension command (or activation): 15 finite values, labelled "muscles"."""
        return cls.float_array("muscles", arm.N_MUSCLES, finite=True)

    @classmethod
    def impedance_command(cls) -> CdrWriter:
        """The tension command with its local term: ``fill(tension, stiffness, length, sustained)``,
        each (15,), finite (:func:`impedance_command_msg`; the term's ranges are the caller's)."""
        whats = [f"tension command {f}" for f in command.FIELDS]
        return cls(FixedLayout.impedance_command(), whats, finite=True)

    @classmethod
    def point_stamped(cls, frame_id: str = BASE_FRAME) -> CdrWriter:
        """PointStamped in ``frame_id`` (NaN allowed)."""
        return cls(FixedLayout.point_stamped(frame_id), ["PointStamped"])

    @classmethod
    def clock(cls) -> CdrWriter:
        """rosgraph_msgs/Clock."""
        return cls(FixedLayout.clock(), [])

    def fill(self, *args: Any) -> bytes:
        """CDR bytes with ``args`` = (stamp_ns, *blocks) for a stamped layout, else (*blocks,).

        Every fill writes the stamp and every block, so a rejected fill (ConversionError)
        leaves nothing behind that a later fill would publish.
        """
        offset = self._stamp_offset
        if offset is not None:
            if not args:
                raise ConversionError(f"CdrWriter({self.layout.typename}): a stamp first")
            blocks = args[1:]
        else:
            blocks = args
        spec = self._blocks
        if len(blocks) != len(spec):
            raise ConversionError(
                f"CdrWriter({self.layout.typename}): expected {len(spec)} arrays, got {len(blocks)}"
            )
        finite = self.finite
        for (view, shape, what), vals in zip(spec, blocks):  # noqa: B905 - lengths checked
            # Per-period hot path: a float64 array of the block's shape (finite if it must be:
            # x.x is finite exactly when every x is) is copied in as _put would; anything else
            # (a list, another dtype or size, a value to reject) goes through _put's checks.
            if (
                type(vals) is np.ndarray
                and vals.dtype is _F8
                and vals.shape == shape
                and (not finite or math.isfinite(vals.dot(vals)))
            ):
                view[:] = vals
            else:
                _put(view, vals, what, finite)
        if offset is not None:
            _pack_stamp(self._buf, offset, args[0])
        return bytes(self._buf)


def _pack_stamp(buf: bytearray, offset: int, stamp_ns: int) -> None:
    sec, nsec = divmod(int(stamp_ns), _NS)
    if not -(2**31) <= sec < 2**31:
        raise ConversionError(f"time {stamp_ns} ns does not fit builtin_interfaces/Time")
    _STAMP.pack_into(buf, offset, sec, nsec)


class MeasurementWriter:
    """MEASUREMENT's CDR bytes in one preallocated buffer (as :class:`CdrWriter`), for the
    driver's and the sim's per-period publish: :meth:`fill` writes the parts into their places
    (the entries nobody measures stay NaN) and returns the bytes.

    Args:
        hand: with the hand's three entries (the sim) or without (the driver).
    """

    def __init__(self, hand: bool) -> None:
        self.names = MEASUREMENT_NAMES_HAND if hand else MEASUREMENT_NAMES
        self.hand = bool(hand)
        self._writer = CdrWriter.joint_state(self.names, 3)
        p, v, e = self._writer._views
        v[:] = e[:] = np.nan
        p[_MH] = np.nan
        self._parts = tuple((view, view.shape, what) for view, what in _measurement_slots(p, v, e, hand))

    def fill(self, stamp_ns: int, q, dq, length, velocity, tension, hand=None) -> bytes:
        """CDR bytes of the measurement stamped ``stamp_ns`` (int ns): q, dq (7,) rad, rad/s;
        length, velocity, tension (15,) m, m/s, N; hand (3,) m if this writer has a hand, else
        None. Sizes are checked (ConversionError); NaN is allowed (measured data)."""
        if (hand is None) == self.hand:
            due = "a hand position (3,) is due" if self.hand else "this one has no hand entries"
            raise ConversionError(f"MeasurementWriter: {due}")
        values = (q, dq, length, velocity, tension, hand) if self.hand else (q, dq, length, velocity, tension)
        for (view, shape, what), vals in zip(self._parts, values):  # noqa: B905 - lengths match
            # the driver's and the sim's per-period path: a float64 array of the part's shape is
            # copied in as _put would; anything else goes through _put's checks
            if type(vals) is np.ndarray and vals.dtype is _F8 and vals.shape == shape:
                view[:] = vals
            else:
                _put(view, vals, what, False)
        w = self._writer
        _pack_stamp(w._buf, w._stamp_offset, stamp_ns)
        return bytes(w._buf)


#: Trailing bytes a serialized message may carry beyond its layout's size, exclusive.
_MAX_SLACK = 16


class CdrReader:
    """Decodes serialized messages of one fixed layout without building a message object.

    :meth:`read` returns ``(stamp_ns or None, [float blocks])`` (fresh float64 arrays) when the
    bytes have this layout (every byte but the stamp, the floats and the alignment padding
    equal to the layout's; Fast-CDR may append a few bytes of slack, which are ignored), and
    None otherwise: the caller then decodes the full message (see :class:`RawDecoder`).
    """

    def __init__(self, layout: FixedLayout) -> None:
        self.layout = layout
        mask = bytearray(b"\xff" * layout.size)
        if layout.stamp_offset is not None:
            mask[layout.stamp_offset : layout.stamp_offset + 8] = bytes(8)
        for off, n in layout.blocks:
            mask[off : off + 8 * n] = bytes(8 * n)
        for i in layout.padding.tolist():
            mask[i] = 0
        self._size = layout.size
        self._mask = int.from_bytes(mask, "little")
        self._const = int.from_bytes(layout.template, "little") & self._mask
        self._stamp_offset = layout.stamp_offset
        # The float blocks, copied out in one piece: from the first block's first float to the
        # last block's last (CDR aligns every float64 sequence to 8, so the blocks sit at whole
        # float64 steps from the first), then one view per block into that fresh copy.
        blocks = layout.blocks
        self._span_offset = blocks[0][0] if blocks else 0
        self._span = (blocks[-1][0] + 8 * blocks[-1][1] - blocks[0][0]) // 8 if blocks else 0
        self._slices = tuple(
            slice((off - self._span_offset) // 8, (off - self._span_offset) // 8 + n) for off, n in blocks
        )
        if any((off - self._span_offset) % 8 for off, _ in blocks):  # pragma: no cover - not CDR
            raise ConversionError(f"CdrReader({layout.typename}): float blocks not 8-aligned to each other")

    def read(self, data: bytes) -> tuple[int | None, list[np.ndarray]] | None:
        """(stamp ns, [blocks]) if ``data`` has this layout, else None.

        The blocks are writable float64 arrays of their own message (views into one copy of
        its floats; nothing refers to ``data`` afterwards).
        """
        size = self._size
        # rclpy's serialized messages end with alignment slack (8 bytes for a JointState with
        # an empty effort, padding of the DDS payload to 4 on top); 16 bytes or more of it is
        # not this layout (the full decoder then says what is wrong)
        if (
            not size <= len(data) < size + _MAX_SLACK
            or int.from_bytes(data[:size], "little") & self._mask != self._const
        ):
            return None
        stamp = None
        if self._stamp_offset is not None:
            sec, nsec = _STAMP.unpack_from(data, self._stamp_offset)
            stamp = sec * _NS + nsec
        if not self._slices:
            return stamp, []
        floats = np.frombuffer(data, np.float64, self._span, self._span_offset).copy()
        return stamp, [floats[s] for s in self._slices]


class RawDecoder:
    """Serialized message (bytes of a ``raw=True`` subscription) -> what a converter returns.

    ``decode(data)`` tries the fast layouts first (``fast(stamp_ns, blocks)`` builds the
    result) and otherwise deserializes the message with ``types`` and returns
    ``slow(msg)``: the full converter, with its checks and error messages. The two give the
    same result for the same message (tested), so a sender using another layout (other
    names, an empty velocity, ...) is decoded, or rejected, exactly as before.

    Build with :meth:`joints`, :meth:`muscles`, :meth:`point_stamped` or :meth:`tension_command`.
    """

    def __init__(self, typename: str, readers, fast, slow, types: TypeProvider | None = None) -> None:
        self.typename = typename
        self._readers = tuple(readers)
        self._fast = fast
        self._slow = slow
        self._types = types
        self.fast_hits = 0
        self.slow_hits = 0

    def decode(self, data: bytes) -> Any:
        """The converter's result for the message in ``data``; ConversionError if it is not valid."""
        for reader in self._readers:
            got = reader.read(data)
            if got is not None:
                out = self._fast(*got)
                if out is not None:
                    self.fast_hits += 1
                    return out
        self.slow_hits += 1
        return self._slow(deserialize(data, self.typename, self._types))

    @classmethod
    def _joint_state(cls, names: Sequence[str], order: Sequence[int], types) -> RawDecoder:
        # An empty velocity/effort decodes to NaN (joint_state_to_arrays): this one read-only
        # array on both paths, so the result does not depend on the sender's layout.
        nan = np.full(len(names), np.nan)
        nan.setflags(write=False)

        def fast(stamp, blocks):
            while len(blocks) < 3:
                blocks.append(nan)
            return (stamp, *blocks)

        def slow(msg):
            _, *arrays = joint_state_to_arrays(msg, names)
            for k in (1, 2):
                if len(getattr(msg, _JOINT_FIELDS[k])) == 0:
                    arrays[k] = nan
            return (time_to_ns(msg.header.stamp), *arrays)

        readers = [CdrReader(FixedLayout.joint_state(names, BASE_FRAME, k)) for k in order]
        return cls("sensor_msgs/msg/JointState", readers, fast, slow, types)

    @classmethod
    def joints(cls, types: TypeProvider | None = None) -> RawDecoder:
        """JOINT_STATES -> (stamp ns, q (7,), dq (7,), tau (7,)), as :func:`msg_to_joints`.

        The filled arrays are the caller's (writable); an empty dq or tau is one shared
        read-only all-NaN array."""
        return cls._joint_state(arm.JOINT_NAMES, (2, 3, 1), types)

    @classmethod
    def muscles(cls, types: TypeProvider | None = None) -> RawDecoder:
        """MUSCLE_STATES -> (stamp ns, length, velocity, tension), as :func:`msg_to_muscles`
        (an empty velocity or tension: the shared read-only NaN array, as in :meth:`joints`)."""
        return cls._joint_state(arm.MUSCLE_NAMES, (3, 2, 1), types)

    @classmethod
    def measurement(cls, types: TypeProvider | None = None) -> RawDecoder:
        """MEASUREMENT -> (stamp ns, q, dq, length, velocity, tension, hand (3,) or None), as
        :func:`msg_to_measurement` (the arrays are views into the caller's own copy)."""

        def fast(stamp, blocks):
            return (stamp, *_measurement_parts(*blocks))

        def slow(msg):
            _, *parts = msg_to_measurement(msg)
            return (time_to_ns(msg.header.stamp), *parts)

        readers = [
            CdrReader(FixedLayout.joint_state(names, BASE_FRAME, 3))
            for names in (MEASUREMENT_NAMES_HAND, MEASUREMENT_NAMES)
        ]
        return cls("sensor_msgs/msg/JointState", readers, fast, slow, types)

    @classmethod
    def point_stamped(cls, types: TypeProvider | None = None, *, frame_id: str | None = None) -> RawDecoder:
        """PointStamped -> (stamp ns, xyz (3,)), as :func:`point_stamped_to_numpy`.

        ``frame_id``: if given, a point in another frame is refused (ConversionError naming
        both frames): a position taken as if it were in that frame would be wrong by the
        transform between them."""

        def slow(msg):
            got = msg.header.frame_id
            if frame_id is not None and got != frame_id:
                raise ConversionError(
                    f"PointStamped in frame {got!r}, expected {frame_id!r} "
                    "(the arm's base frame: transform it there first, e.g. with tf2)"
                )
            return time_to_ns(msg.header.stamp), point_stamped_to_numpy(msg)[1]

        readers = [CdrReader(FixedLayout.point_stamped(BASE_FRAME))]
        return cls("geometry_msgs/msg/PointStamped", readers, lambda stamp, b: (stamp, b[0]), slow, types)

    @classmethod
    def tension_command(cls, types: TypeProvider | None = None) -> RawDecoder:
        """TENSION_COMMAND -> tension (15,) N, as :func:`msg_to_tension_command` (NaN rejected)."""

        def fast(stamp, blocks):
            t = blocks[0]
            return t if _is_finite(t) else None  # not finite: the full path raises with its message

        readers = [CdrReader(FixedLayout.float_array("muscles", arm.N_MUSCLES))]
        return cls("std_msgs/msg/Float64MultiArray", readers, fast, msg_to_tension_command, types)

    @classmethod
    def command(cls, types: TypeProvider | None = None) -> RawDecoder:
        """TENSION_COMMAND, plain or with a local term -> as :func:`msg_to_command`."""

        def fast(stamp, blocks):
            if len(blocks) == 1:
                t = blocks[0]
                return (t, None) if _is_finite(t) else None
            t, *rest = blocks
            local = command.LocalTerm(*rest)
            if not (_is_finite(t) and command.local_term_problem(*local) is None):
                return None  # the full path raises with its message
            return t, local

        readers = [
            CdrReader(FixedLayout.float_array("muscles", arm.N_MUSCLES)),
            CdrReader(FixedLayout.impedance_command()),
        ]
        return cls("std_msgs/msg/Float64MultiArray", readers, fast, msg_to_command, types)


def serialize(msg: Any) -> bytes:
    """CDR bytes of ``msg`` with its own provider (rclpy or rosbags)."""
    return provider_of(msg).serialize(msg, typename_of(msg))


def deserialize(data: bytes, typename: str, types: TypeProvider | None = None) -> Any:
    """A ``typename`` message from CDR bytes, as ``types``' classes (default plain)."""
    try:
        return (types or plain_types()).deserialize(data, typename)
    except ConversionError:
        raise
    except Exception as exc:  # the two libraries raise different things for bad bytes
        raise ConversionError(f"cannot decode {typename} from {len(data)} bytes: {exc}") from exc
