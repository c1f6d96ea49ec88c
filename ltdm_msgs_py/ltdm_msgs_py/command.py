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
at every step. While the command is fresh, ``l == l0`` and ``T == T0`` exactly. A command
without the term (``K = None``) is a plain tension command.

On the topic (std_msgs/Float64MultiArray): a plain command is 15 values, one dim
("muscles", 15, 15); a command with the term is 45 values, two dims ("field", 3, 45) and
("muscles", 15, 15), rows in the order of :data:`FIELDS` (``ltdm_msgs_py.convert``).
"""

from __future__ import annotations

import numpy as np

from . import arm

#: The rows of a command with the local term: tension (N), stiffness (N/m), length (m).
FIELDS = ("tension", "stiffness", "length")
#: The dims' labels of such a command (``MultiArrayLayout``): rows, then muscles.
FIELD_LABEL = "field"
#: Largest stiffness (N/m) a command may carry: above a tendon's (the Hill model's ~10^5).
MAX_STIFFNESS = 1.0e6
#: Largest local correction ``|K (l - l0)|`` (N) a receiver applies: a bound on what a wrong
#: reference length can do; beyond it the controller's next command must come.
LOCAL_LIMIT = 100.0
#: Reference lengths (m) outside (0, MAX_LENGTH] are refused (the arm's cables are < 1 m).
MAX_LENGTH = 5.0


def local_term_problem(stiffness, length) -> str | None:
    """Why ``stiffness`` (15,) N/m and ``length`` (15,) m are no valid local term, or None."""
    n = arm.N_MUSCLES
    k = np.asarray(stiffness, dtype=float)
    l0 = np.asarray(length, dtype=float)
    if k.shape == l0.shape == (n,) and 0.0 <= k.min() and k.max() <= MAX_STIFFNESS:
        if 0.0 < l0.min() and l0.max() <= MAX_LENGTH:  # NaN fails every comparison
            return None
    if k.shape != (n,) or l0.shape != (n,):
        return f"local term: stiffness and length must have {n} values each, got {k.shape} and {l0.shape}"
    bad = ~np.isfinite(k) | (k < 0) | (k > MAX_STIFFNESS)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        return f"local term: stiffness of {arm.MUSCLE_NAMES[i]} = {k[i]} is not in [0, {MAX_STIFFNESS:g}] N/m"
    bad = ~np.isfinite(l0) | (l0 <= 0) | (l0 > MAX_LENGTH)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        return f"local term: length of {arm.MUSCLE_NAMES[i]} = {l0[i]} is not in (0, {MAX_LENGTH:g}] m"
    return None


def local_tension(
    tension: np.ndarray, stiffness: np.ndarray, length: np.ndarray, now: np.ndarray
) -> np.ndarray:
    """The tensions (15,) N to apply now: the command's ``tension`` (15,) N corrected by its
    ``stiffness`` (15,) N/m for the lengths ``now`` (15,) m measured since ``length`` (15,) m.

    The correction is bounded by :data:`LOCAL_LIMIT`, the result by the cable limits. A
    non-finite measured length makes no correction for that muscle.
    """
    d = stiffness * (now - length)
    d = np.where(np.isfinite(d), d, 0.0)
    np.clip(d, -LOCAL_LIMIT, LOCAL_LIMIT, out=d)
    d += tension
    return np.clip(d, arm.MIN_TENSION, arm.MAX_TENSION, out=d)


__all__ = [
    "FIELDS",
    "FIELD_LABEL",
    "LOCAL_LIMIT",
    "MAX_LENGTH",
    "MAX_STIFFNESS",
    "local_tension",
    "local_term_problem",
]
