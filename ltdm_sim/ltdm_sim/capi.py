"""MuJoCo's C API for compiled control loops: function addresses and raw views of ``mjData``.

A compiled loop (``ltdm_control.compiled_loop``) runs the plant's period itself, calling
``mj_step2``, ``mj_step`` and ``mj_step1`` by address on the same ``mjModel``/``mjData`` the
Python bindings hold. This module finds those addresses, in the very library the bindings
loaded (so the C functions act on the same global state: error and warning handlers), and
makes numpy views of the ``mjData`` fields the bindings do not expose as arrays (the warning
counters).

The warning counter's offset in ``mjData`` is computed from the struct's layout as MuJoCo's
header ``mjdata.h`` declares it, then *checked* against the bindings (a probe value written
through ``MjData.warning`` has to show up in the view). When the check fails (another MuJoCo
version with another layout), :func:`warning_counter` raises and compiled loops are not used.

No numba here: addresses and arrays only.
"""

from __future__ import annotations

import ctypes
import glob
import os
from functools import lru_cache

import mujoco
import numpy as np

from . import SimError

#: The C functions a compiled period calls, in the order of :func:`step_functions`.
STEP_FUNCTIONS = ("mj_step", "mj_step1", "mj_step2")


@lru_cache(maxsize=1)
def _library() -> ctypes.CDLL:
    # The bindings link the libmujoco.so.* shipped in the package directory (their rpath);
    # dlopen of that same file returns the already loaded library, not a second copy.
    here = os.path.dirname(mujoco.__file__)
    found = sorted(glob.glob(os.path.join(here, f"libmujoco.so.{mujoco.__version__}")))
    found = found or sorted(glob.glob(os.path.join(here, "libmujoco.so*")))
    if not found:
        raise SimError(f"MuJoCo's C library is not in {here}")
    try:  # RTLD_NOLOAD: only the copy the bindings loaded, never a second one
        return ctypes.CDLL(found[0], mode=os.RTLD_NOLOAD | os.RTLD_LAZY)
    except OSError as exc:
        raise SimError(f"MuJoCo's C library {found[0]} is not the one the bindings loaded ({exc})") from None


def step_functions() -> np.ndarray:
    """Addresses of ``mj_step``, ``mj_step1``, ``mj_step2`` (``void f(const mjModel*, mjData*)``).

    Returns:
        int64 array (3,), read-only.

    Raises:
        SimError: the library or a symbol cannot be found.
    """
    lib = _library()
    try:
        addr = [ctypes.cast(getattr(lib, name), ctypes.c_void_p).value for name in STEP_FUNCTIONS]
    except AttributeError as exc:
        raise SimError(f"MuJoCo's C library lacks a step function: {exc}") from None
    out = np.array(addr, dtype=np.int64)
    out.flags.writeable = False
    return out


class _SolverStat(ctypes.Structure):
    _fields_ = [("num", ctypes.c_double * 3), ("count", ctypes.c_int * 4)]


class _WarningStat(ctypes.Structure):
    _fields_ = [("lastinfo", ctypes.c_int), ("number", ctypes.c_int)]


class _DataHead(ctypes.Structure):
    # mjData up to its warning statistics, as mjdata.h (MuJoCo 3.3 - 4.0) declares it.
    _fields_ = [
        ("narena", ctypes.c_int64),
        ("nbuffer", ctypes.c_int64),
        ("nplugin", ctypes.c_int),
        ("pstack", ctypes.c_size_t),
        ("pbase", ctypes.c_size_t),
        ("parena", ctypes.c_size_t),
        ("threadpool", ctypes.c_size_t),
        ("threadlock", ctypes.c_bool),
        ("maxuse_stack", ctypes.c_int64),
        ("maxuse_arena", ctypes.c_int64),
        ("maxuse_con", ctypes.c_int),
        ("maxuse_efc", ctypes.c_int),
        ("solver", _SolverStat * (mujoco.mjNISLAND * mujoco.mjNSOLVER)),
        ("solver_niter", ctypes.c_int * mujoco.mjNISLAND),
        ("solver_nnz", ctypes.c_int * mujoco.mjNISLAND),
        ("solver_fwdinv", ctypes.c_double * 2),
        ("warning", _WarningStat),  # the first of mjNWARNING
    ]


#: The warnings after which MuJoCo has reset the state (bad position, bad velocity) or found
#: a bad acceleration: a diverged simulation, whichever of them fired.
DIVERGENCE_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQACC,
)


def warning_counter(data: mujoco.MjData, which: mujoco.mjtWarning) -> np.ndarray:
    """A live int32 view (1,) of ``data.warning[which].number`` (see :func:`warning_counters`)."""
    return warning_counters(data, (which,))


def warning_counters(data: mujoco.MjData, which) -> np.ndarray:
    """A live int32 view (n,) of ``data.warning[w].number`` for the consecutive warnings ``which``.

    The view points into ``data`` (strided: one counter per ``mjWarningStat``): keep ``data``
    alive as long as the view is used.

    Raises:
        SimError: ``which`` is not consecutive, or the computed offsets do not hold the counters
            (each checked with a probe value).
    """
    ws = [int(w) for w in which]
    if not ws or ws != list(range(ws[0], ws[0] + len(ws))):
        raise SimError(f"warning_counters: {ws} are not consecutive warnings")
    step = ctypes.sizeof(_WarningStat)
    offset = _DataHead.warning.offset + ws[0] * step + _WarningStat.number.offset
    span = (ctypes.c_char * (step * (len(ws) - 1) + 4)).from_address(data._address + offset)
    view = np.ndarray((len(ws),), dtype=np.int32, buffer=span, strides=(step,))
    for i, w in enumerate(ws):
        stat = data.warning[w]
        saved = stat.number
        try:
            for probe in (0x5EED, -0x5EED):
                stat.number = probe
                if int(view[i]) != probe:
                    raise SimError(
                        f"mjData's layout in MuJoCo {mujoco.__version__} is not the one expected "
                        "(warning counter not found at its computed offset)"
                    )
        finally:
            stat.number = saved
    view.flags.writeable = False
    return view
