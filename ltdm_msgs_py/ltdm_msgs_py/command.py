"""The tension command's local stiffness term: what the controller sends, and the law the
driver and the sim apply with it, once here.

The controller's tensions come from a software Hill model at the *measured* muscle lengths.
Its tendon is a stiff spring (dF/dl ~ 10^4-10^5 N/m): with the tensions held constant
between two commands, that spring is missing from the loop for as long as the next command
takes. Over a lock-step sim that is one period; on a real-time path a late control period,
or DDS and the driver's cycle, make it several milliseconds, and the arm's fast cable mode
goes unstable (docs/ros.md, "Real time on the hub emulator"). So a command can carry the
model's local stiffness ``K`` (N/m) and the lengths ``l0`` (m) it was computed at; whoever
applies it at the actuator's rate, with the newest measured lengths ``l``, applies

    ``T = clip(T0 + clip(K (l - l0), -LOCAL_LIMIT, LOCAL_LIMIT), MIN_TENSION, MAX_TENSION)``

(:func:`local_tension`): the driver at every cycle with the hub's latest feedback, the sim
at every step. ``T0`` is the command's ``tension`` in the first cycle that sends it and its
``sustained`` tension in every later one (:func:`base_tension`): a command may hold a lead
meant for one cycle (``ltdm_control.compensation``'s force-lag inverse pushes the motor's
force loop for one period), and held for several it overshoots (offline, DDILC on the
prototype preset with 10 % late periods: 25, 7, 44, 37, 27, 89 mm with the lead held, 28,
9, 6, 3, 3 mm without). Applied in the cycle it was computed for (the lock-step sim, the
driver's in-process controller), ``l == l0`` and ``T == tension`` exactly; over the topics the
first cycle already corrects for what moved since the measurement. A command without the term
is a plain tension command, held as it is.

On the topic (std_msgs/Float64MultiArray): a plain command is 15 values, one dim
("muscles", 15, 15); a command with the term is 60 values, two dims ("field", 4, 60) and
("muscles", 15, 15), rows in the order of :data:`FIELDS` (``ltdm_msgs_py.convert``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from . import arm

#: The rows of a command with the local term: tension (N), stiffness (N/m), length (m) and
#: the sustained tension (N, from the second cycle on).
FIELDS = ("tension", "stiffness", "length", "sustained")
#: The dims' labels of such a command (``MultiArrayLayout``): rows, then muscles.
FIELD_LABEL = "field"
#: Largest stiffness (N/m) a command may carry: above a tendon's (the Hill model's ~10^5).
MAX_STIFFNESS = 1.0e6
#: Largest local correction ``|K (l - l0)|`` (N) a receiver applies: a bound on what a wrong
#: reference length can do; beyond it the controller's next command must come.
LOCAL_LIMIT = 100.0
#: Reference lengths (m) outside (0, MAX_LENGTH] are refused (the arm's cables are < 1 m).
MAX_LENGTH = 5.0


class LocalTerm(NamedTuple):
    """A command's local term: ``stiffness`` (15,) N/m, ``length`` (15,) m, ``sustained`` (15,) N."""

    stiffness: np.ndarray
    length: np.ndarray
    sustained: np.ndarray


def local_term_problem(stiffness, length, sustained) -> str | None:
    """Why ``stiffness`` (15,) N/m, ``length`` (15,) m and ``sustained`` (15,) N are no valid
    local term (the sustained tension within the cable limits), or None."""
    if (
        type(stiffness) is np.ndarray
        and type(length) is np.ndarray
        and type(sustained) is np.ndarray
        and stiffness.dtype is _F8
        and length.dtype is _F8
        and sustained.dtype is _F8
        and stiffness.shape == length.shape == sustained.shape == _SHAPE
    ):
        # The per-period case, as tension_problem's: the 45 values against their bounds in one
        # pass (min(x - lo, hi - x) >= 0 exactly when lo <= x <= hi; NaN fails; a length must be
        # > 0, i.e. >= the smallest positive float).
        x = np.concatenate((stiffness, length, sustained))
        if np.minimum(x - _LOCAL_LO, _LOCAL_HI - x).min() >= 0.0:
            return None
    n = arm.N_MUSCLES
    k = np.asarray(stiffness, dtype=float)
    l0 = np.asarray(length, dtype=float)
    t1 = np.asarray(sustained, dtype=float)
    if k.shape == l0.shape == t1.shape == (n,) and 0.0 <= k.min() and k.max() <= MAX_STIFFNESS:
        if 0.0 < l0.min() and l0.max() <= MAX_LENGTH:  # NaN fails every comparison
            if np.all(t1 >= arm.MIN_TENSION) and np.all(t1 <= arm.MAX_TENSION):
                return None
    if k.shape != (n,) or l0.shape != (n,) or t1.shape != (n,):
        return (
            f"local term: stiffness, length and sustained tension must have {n} values each, "
            f"got {k.shape}, {l0.shape} and {t1.shape}"
        )
    bad = ~np.isfinite(k) | (k < 0) | (k > MAX_STIFFNESS)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        return f"local term: stiffness of {arm.MUSCLE_NAMES[i]} = {k[i]} is not in [0, {MAX_STIFFNESS:g}] N/m"
    bad = ~np.isfinite(l0) | (l0 <= 0) | (l0 > MAX_LENGTH)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        return f"local term: length of {arm.MUSCLE_NAMES[i]} = {l0[i]} is not in (0, {MAX_LENGTH:g}] m"
    bad = ~np.isfinite(t1) | (t1 < arm.MIN_TENSION) | (t1 > arm.MAX_TENSION)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        lo, hi = arm.MIN_TENSION[i], arm.MAX_TENSION[i]
        name = arm.MUSCLE_NAMES[i]
        return f"local term: sustained tension of {name} = {t1[i]} is not in [{lo:g}, {hi:g}] N"
    return None


_F8 = np.dtype(np.float64)
_SHAPE = (arm.N_MUSCLES,)
#: local_term_problem's bounds of (stiffness, length, sustained tension), shape (45,)
_LOCAL_LO = np.concatenate(
    (
        np.zeros(arm.N_MUSCLES),
        np.full(arm.N_MUSCLES, np.nextafter(0.0, 1.0)),
        np.asarray(arm.MIN_TENSION, float),
    )
)
_LOCAL_HI = np.concatenate(
    (
        np.full(arm.N_MUSCLES, MAX_STIFFNESS),
        np.full(arm.N_MUSCLES, MAX_LENGTH),
        np.asarray(arm.MAX_TENSION, float),
    )
)
_LOCAL_LO.setflags(write=False)
_LOCAL_HI.setflags(write=False)


def tension_problem(tension) -> str | None:
    """Why ``tension`` is no valid tension command (15 finite values (N) within
    [arm.MIN_TENSION, arm.MAX_TENSION]), or None.

    The one rule of the lower level, the driver's (``ltdm_driver.safety.validate_tensions``
    raises with these texts) and the sim's: a command outside it is refused whole and the
    previous one is held, never clipped into range.
    """
    t = tension
    if type(t) is np.ndarray and t.dtype is _F8 and t.shape == _SHAPE:
        # The per-period case (a float64 (15,) array): the smaller margin to either bound is
        # >= 0 exactly when every value is within its bounds (IEEE: x - y >= 0 <=> x >= y; NaN
        # and inf fail). No shared scratch: the driver checks from more than one thread.
        if np.minimum(t - arm.MIN_TENSION, arm.MAX_TENSION - t).min() >= 0.0:
            return None
    try:
        t = np.asarray(tension, dtype=float)
    except (TypeError, ValueError) as exc:
        return f"tension command is not numeric: {exc}"
    if t.shape != (arm.N_MUSCLES,):
        return f"tension command: expected {arm.N_MUSCLES} values, got shape {t.shape}"
    if np.all(t >= arm.MIN_TENSION) and np.all(t <= arm.MAX_TENSION):  # NaN fails both
        return None
    bad = ~np.isfinite(t)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        return f"tension command: {arm.MUSCLE_NAMES[i]} = {t[i]} is not finite"
    i = int(np.flatnonzero((t < arm.MIN_TENSION) | (t > arm.MAX_TENSION))[0])
    return (
        f"tension command: {arm.MUSCLE_NAMES[i]} = {t[i]:g} N outside "
        f"[{arm.MIN_TENSION[i]:g}, {arm.MAX_TENSION[i]:g}] N"
    )


def base_tension(tension: np.ndarray, local: LocalTerm | None, first: bool) -> np.ndarray:
    """``T0`` of :func:`local_tension`: the command's ``tension`` in its ``first`` cycle, its
    ``sustained`` tension after (the plain ``tension`` without a local term)."""
    return tension if first or local is None else local.sustained


def apply(tension: np.ndarray, local: LocalTerm | None, first: bool, now: np.ndarray | None) -> np.ndarray:
    """The tensions (15,) N to send: :func:`local_tension` of the command at the measured lengths
    ``now`` (15,) m (None: none measured yet, no correction), or the plain ``tension``."""
    if local is None:
        return tension
    t0 = base_tension(tension, local, first)
    if now is None:
        return t0
    return local_tension(t0, local.stiffness, local.length, now)


def local_tension(
    tension: np.ndarray, stiffness: np.ndarray, length: np.ndarray, now: np.ndarray
) -> np.ndarray:
    """The tensions (15,) N to apply now: the command's ``tension`` (15,) N corrected by its
    ``stiffness`` (15,) N/m for the lengths ``now`` (15,) m measured since ``length`` (15,) m.

    The correction is bounded by :data:`LOCAL_LIMIT`, the result by the cable limits. A
    non-finite measured length makes no correction for that muscle.
    """
    d = np.subtract(now, length)
    d *= stiffness
    if not math.isfinite(d.sum()):  # rare: a length not measured (or inf - inf)
        d[~np.isfinite(d)] = 0.0
    np.minimum(d, LOCAL_LIMIT, out=d)
    np.maximum(d, -LOCAL_LIMIT, out=d)
    d += tension
    np.minimum(d, arm.MAX_TENSION, out=d)
    return np.maximum(d, arm.MIN_TENSION, out=d)


__all__ = [
    "FIELDS",
    "LocalTerm",
    "apply",
    "base_tension",
    "FIELD_LABEL",
    "LOCAL_LIMIT",
    "MAX_LENGTH",
    "MAX_STIFFNESS",
    "local_tension",
    "local_term_problem",
    "tension_problem",
]
