"""Thelen (2003) Hill-type muscle model of the 15 motor-cable muscles (paper section 2.1, eq. 1-10).

The controller turns activations into cable-tension commands with this model, fed with the
*measured* muscle-tendon lengths (the measured velocities are checked but not used: the fiber
velocity comes from the implicit length step below). Everything is vectorised over the 15 muscles;
all arrays have shape (15,) unless stated otherwise. Units: lengths m, velocities m/s, forces N,
time s. The curve functions work on normalised quantities (fiber length / l_opt, fiber
velocity / v_max, tendon strain, force / F0) and broadcast like numpy ufuncs.

How the paper's equations are read (the seed text has typos; our reading is written down here):

* Activation dynamics (eq. 1-2): ``da/dt = (u - a) / tau(u, a)`` with
  ``tau = t_act (0.5 + 1.5 a)`` when ``u >= a`` and ``tau = t_deact / (0.5 + 1.5 a)`` otherwise,
  t_act = 10 ms, t_deact = 40 ms. ``a`` is kept in ``[a_min, 1]`` (a_min = 0.01, as OpenSim's
  MuscleFirstOrderActivationDynamicModel). One step uses the exponential solution with tau
  taken at the step's (predicted) midpoint: second order, stable and monotone for any dt.
* Active force-length (eq. 8): Thelen's Gaussian ``f_l = exp(-(l - 1)^2 / gamma)``, gamma = 0.45
  (as OpenSim's Thelen2003Muscle). The seed prints ``exp(-2 (l - 1)^2 / gamma)``; that is the same
  curve with gamma halved (set ``gamma = 0.225`` in the config to get it).
* Passive force-length (eq. 7): ``f_pe = (exp(k_pe (l - 1) / eps0_M) - 1) / (exp(k_pe) - 1)`` for
  ``l > 1`` and 0 below (the passive element is slack below optimal length, as in OpenSim);
  k_pe = 4, eps0_M = 0.6, so ``f_pe(1 + eps0_M) = 1``.
* Force-velocity (eq. 9 is garbled in the seed): we use Thelen 2003's published relation (his eq. 6-7,
  as in OpenSim's Thelen2003Muscle), Af = 0.25, Flen = 1.4, v_max = 10 l_opt/s scaled by
  ``(0.25 + 0.75 a)``. With ``v`` the fiber velocity over ``v_max (0.25 + 0.75 a)``:
  concentric (``v <= 0``) ``f_v = (1 + v) / (1 - v / Af)``, eccentric (``v > 0``)
  ``f_v = (1 + c Flen v) / (1 + c v)`` with ``c = (2 + 2 / Af) / (Flen - 1)``. Beyond
  ``v = -1`` and beyond ``f_v = 0.95 Flen`` both :func:`f_v` and its inverse :func:`f_v_inv`
  continue linearly (C1), so each is the exact inverse of the other on the whole real line.
* Tendon force-strain (eq. 10): ``f_t = F_toe / (exp(k_toe) - 1) * (exp(k_toe eps / eps_toe) - 1)``
  for ``0 < eps <= eps_toe`` (the seed misplaces the "-1" inside the exponents),
  ``f_t = k_lin (eps - eps_toe) + F_toe`` above, 0 for a slack tendon (eps <= 0); k_toe = 3,
  F_toe = 0.33. The seed's "eps_toe = 0.609 eps_t" and "k_lin = 1.712 eps0" mean
  ``eps_toe = 0.609 eps0`` and ``k_lin = 1.712 / eps0`` (eps0 = 0.04, the strain at F0). We use
  the exact values that make the slope continuous at eps_toe and ``f_t(eps0) = 1``:
  ``eps_toe = c eps0 / (1 - F_toe + c)``, ``c = F_toe k_toe e^k_toe / (e^k_toe - 1)``
  (= 0.6086 eps0) and ``k_lin = (1 - F_toe) / (eps0 - eps_toe)`` (= 1.7115 / eps0).
* Pennation: the paper's "alpha = 1" must mean alpha = 0 (cos alpha = 1). We support a per-muscle
  pennation at optimal length, alpha0, with a fiber of constant thickness
  ``h = l_opt sin(alpha0)`` (OpenSim's MuscleFixedWidthPennationModel); default alpha0 = 0.

The singularity of the classical formulation. Eq. 5 gets the fiber velocity from
``f_v^-1((F_t / cos(alpha) - f_pe) / (a f_l))``, which divides by ``a f_l`` and, integrated
explicitly, is stiff: at a = 0.01 its eigenvalue is about -1e4 /s, unstable at a 1 ms step. We
instead write the force balance with the *forward* curve plus a small fiber damping (Millard et
al. 2013, beta = 0.1):

    f_t(eps(l_m)) / cos(alpha) = a f_l(l_m) f_v(v_m) + f_pe(l_m) + beta v_m / v_max

"Small" next to F0, not next to what a weakly activated fiber makes: the damping takes the
unloaded shortening speed to 0.72 of Thelen's ``v_max (0.25 + 0.75 a)`` at a = 1, 0.51 at
a = 0.1 and 0.18 at a = 0.01, and at a = 0.1 and half that speed the fiber's force is 3 % of
Thelen's ``a f_v`` (the damping's -0.016 F0 all but cancels the active 0.017 F0). The arm's
trials run at mean activations of about 0.06-0.1, so there the fiber's velocity dependence is
mostly the damping's (measured by a review, nineteenth session; Millard et al. use the same
beta). A smaller beta narrows the well-posed step below (dt up to beta / (2.6 v_max)).

We integrate the fiber length with backward Euler (``v_m = (l_m' - l_m) / dt``). Each
iteration of the solve linearises the tendon and the passive element at the current iterate
(the tendon strain taken at the *new* measured ``l_mt``), freezes ``f_l`` there, and solves
``a f_l f_v(v) + K v = F`` for the fiber velocity *exactly*: on each branch of Thelen's curve
that is a linear or quadratic equation (:meth:`HillMuscles._solve_fv`). Solving the steep,
strongly curved ``f_v`` exactly (rather than by Newton, which 2-cycles on it) is what makes the
step robust; the remaining nonlinearity is mild. The iteration is warm-started from the last
fiber velocity, safeguarded by a bisection bracket of the full residual (the linearisation can
2-cycle at the tendon's slack/toe kinks), and stops when the normalised velocity changes by
less than ``solve_tol`` = 1e-3 (one iteration for smooth inputs, 2-3 after abrupt changes, at
most ``newton_iters`` = 4; the tension is then within ~1e-5 F0 of the converged solve). Nothing
divides by ``a f_l``; with beta > 0 the residual is strictly monotone in ``l_m'`` (for dt up to
about beta / (2.6 v_max), 4 ms here), so the step is well defined for every activation,
including a ~ 0 and a slack tendon (then the fiber simply shortens; the tension is 0). The fiber is kept
above ``min_fiber * l_opt`` (and below a pennation of 84 deg).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from ltdm_msgs_py import arm

from . import ControlError, kernels

#: The inputs the compiled step takes as they are: float64 (15,) arrays, C-contiguous, aligned,
#: writable (``flags.carray``); anything else is converted first (one compilation for all runs).
_KERNEL_SHAPE = (arm.N_MUSCLES,)
_F8 = np.dtype(np.float64)


class MuscleError(ControlError):
    """Bad muscle parameters or inputs of the Hill-type model."""


def _ro(values, shape=None) -> np.ndarray:
    arr = np.array(values, dtype=float)
    if shape is not None:
        arr = np.broadcast_to(arr, shape).copy()
    arr.setflags(write=False)
    return arr


# --------------------------------------------------------------------------------------------
# Curves (pure functions on normalised quantities)
# --------------------------------------------------------------------------------------------

_EXP_CAP = 60.0  # cap of exponent arguments: finite results for absurd inputs


def f_l(lm, gamma: float = 0.45):
    """Active force-length multiplier (Gaussian), lm = fiber length / l_opt; f_l(1) = 1."""
    x = np.asarray(lm, dtype=float) - 1.0
    return np.exp(-(x * x) / gamma)


def df_l(lm, gamma: float = 0.45):
    """Derivative of :func:`f_l` with respect to lm."""
    x = np.asarray(lm, dtype=float) - 1.0
    return -2.0 * x / gamma * np.exp(-(x * x) / gamma)


def f_pe(lm, k_pe: float = 4.0, eps0_m: float = 0.6):
    """Passive force-length multiplier, 0 for lm <= 1, f_pe(1 + eps0_m) = 1."""
    x = np.maximum(np.asarray(lm, dtype=float) - 1.0, 0.0)
    return np.expm1(np.minimum(k_pe * x / eps0_m, _EXP_CAP)) / math.expm1(k_pe)


def df_pe(lm, k_pe: float = 4.0, eps0_m: float = 0.6):
    """Derivative of :func:`f_pe` with respect to lm (0 for lm <= 1)."""
    x = np.asarray(lm, dtype=float) - 1.0
    g = k_pe / eps0_m
    return np.where(x > 0.0, g * np.exp(np.minimum(g * np.maximum(x, 0.0), _EXP_CAP)), 0.0) / math.expm1(k_pe)


def _fv_consts(af: float, flen: float, threshold: float):
    c = (2.0 + 2.0 / af) / (flen - 1.0)
    f_hi = threshold * flen
    v_hi = (f_hi - 1.0) / (c * (flen - f_hi))
    dv_hi = (flen - 1.0) / (c * (flen - f_hi) ** 2)  # dv/dfv at f_hi
    dv_lo = 1.0 + 1.0 / af  # dv/dfv at fv = 0 (v = -1)
    return c, f_hi, v_hi, dv_hi, dv_lo


def _fv_kernel(v, af, c, flen, v_hi):
    """(f_v, df_v/dv): Thelen's curve on [-1, v_hi], continued linearly (C1) outside."""
    vc = np.minimum(np.maximum(v, -1.0), v_hi)
    vneg = np.minimum(vc, 0.0)
    vpos = np.maximum(vc, 0.0)
    den_c = 1.0 - vneg / af
    den_e = 1.0 + c * vpos
    # Each branch is exactly 1 at v = 0, so their sum minus 1 is the piecewise curve.
    base = (1.0 + vneg) / den_c + (1.0 + c * flen * vpos) / den_e - 1.0
    slope = np.where(vc <= 0.0, (1.0 + 1.0 / af) / (den_c * den_c), c * (flen - 1.0) / (den_e * den_e))
    return base + slope * (v - vc), slope


def f_v(vn, af: float = 0.25, flen: float = 1.4, threshold: float = 0.95):
    """Thelen 2003 force-velocity multiplier.

    Args:
        vn: fiber velocity / (v_max (0.25 + 0.75 a)), positive when lengthening.
        af, flen: Thelen's shape factor and eccentric force limit.
        threshold: above ``threshold * flen`` (and below ``vn = -1``) the curve continues linearly.
    Returns:
        f_v, same shape as vn; f_v(0) = 1, f_v(-1) = 0. It does *not* tend to ``flen`` for fast
        lengthening: past ``threshold * flen`` (1.33 at vn = 0.189 with the defaults) it goes on
        along its tangent, unbounded (slope 0.306; f_v(1) = 1.58, f_v(10) = 4.33), as the linear
        extrapolation of OpenSim's Thelen2003Muscle; below vn = -1 it goes negative the same way.
    """
    c, _f_hi, v_hi, _dv_hi, _dv_lo = _fv_consts(af, flen, threshold)
    return _fv_kernel(np.asarray(vn, dtype=float), af, c, flen, v_hi)[0]


def df_v(vn, af: float = 0.25, flen: float = 1.4, threshold: float = 0.95):
    """Derivative of :func:`f_v` with respect to vn (> 0 everywhere)."""
    c, _f_hi, v_hi, _dv_hi, _dv_lo = _fv_consts(af, flen, threshold)
    return _fv_kernel(np.asarray(vn, dtype=float), af, c, flen, v_hi)[1]


def f_v_inv(fv, af: float = 0.25, flen: float = 1.4, threshold: float = 0.95):
    """Inverse of :func:`f_v`: normalised fiber velocity giving the multiplier ``fv``.

    Thelen 2003 eq. 6-7 (the form OpenSim's Thelen2003Muscle integrates), extrapolated linearly
    below fv = 0 and above ``threshold * flen`` so it is finite for every input.
    """
    f = np.asarray(fv, dtype=float)
    c, f_hi, v_hi, dv_hi, dv_lo = _fv_consts(af, flen, threshold)
    fc = np.clip(f, 0.0, 1.0)
    conc = (fc - 1.0) / (1.0 + fc / af)
    fe = np.clip(f, 1.0, f_hi)
    ecc = (fe - 1.0) / (c * (flen - fe))
    out = np.where(f <= 1.0, conc, ecc)
    out = np.where(f < 0.0, -1.0 + dv_lo * f, out)
    return np.where(f > f_hi, v_hi + dv_hi * (f - f_hi), out)


def tendon_constants(eps0=0.04, k_toe: float = 3.0, f_toe: float = 0.33):
    """(eps_toe, k_lin) that make f_t C1 at eps_toe with f_t(eps0) = 1 (0.6086 eps0, 1.7115 / eps0)."""
    eps0 = np.asarray(eps0, dtype=float)
    c = f_toe * k_toe * math.exp(k_toe) / math.expm1(k_toe)
    eps_toe = c * eps0 / (1.0 - f_toe + c)
    k_lin = (1.0 - f_toe) / (eps0 - eps_toe)
    return eps_toe, k_lin


def f_t(strain, eps0=0.04, k_toe: float = 3.0, f_toe: float = 0.33):
    """Tendon force / F0 at tendon ``strain`` (exponential toe, then linear; 0 when slack)."""
    e = np.asarray(strain, dtype=float)
    eps_toe, k_lin = tendon_constants(eps0, k_toe, f_toe)
    return _f_t(e, eps_toe, k_lin, k_toe, f_toe)


def _f_t(e: np.ndarray, eps_toe, k_lin, k_toe: float, f_toe: float) -> np.ndarray:
    """:func:`f_t` of the strain array ``e`` with its :func:`tendon_constants` already computed."""
    toe = f_toe / math.expm1(k_toe) * np.expm1(k_toe * np.clip(e, 0.0, eps_toe) / eps_toe)
    return np.where(e > eps_toe, k_lin * (e - eps_toe) + f_toe, toe)


def df_t(strain, eps0=0.04, k_toe: float = 3.0, f_toe: float = 0.33):
    """Derivative of :func:`f_t` with respect to strain (0 when slack)."""
    e = np.asarray(strain, dtype=float)
    eps_toe, k_lin = tendon_constants(eps0, k_toe, f_toe)
    toe = f_toe / math.expm1(k_toe) * (k_toe / eps_toe) * np.exp(k_toe * np.clip(e, 0.0, eps_toe) / eps_toe)
    return np.where(e > eps_toe, k_lin, np.where(e > 0.0, toe, 0.0))


def f_t_inv(force, eps0=0.04, k_toe: float = 3.0, f_toe: float = 0.33):
    """Tendon strain at normalised tendon force ``force`` (>= 0); inverse of :func:`f_t`."""
    f = np.maximum(np.asarray(force, dtype=float), 0.0)
    eps_toe, k_lin = tendon_constants(eps0, k_toe, f_toe)
    toe = eps_toe / k_toe * np.log1p(np.minimum(f, f_toe) * math.expm1(k_toe) / f_toe)
    return np.where(f > f_toe, eps_toe + (f - f_toe) / k_lin, toe)


def activation_step(u, a, dt: float, t_act: float = 0.010, t_deact: float = 0.040, a_min: float = 0.01):
    """One step of eq. 1-2: activation after ``dt`` s at excitation ``u`` from activation ``a``.

    Exponential solution with the time constant taken at the step's midpoint (predicted with the
    start value): second order, stable and monotone for any dt, never overshoots ``u``.
    """
    u = np.minimum(np.maximum(u, a_min), 1.0)
    rising = u >= a
    scale = 0.5 + 1.5 * a
    tau = np.where(rising, t_act * scale, t_deact / scale)
    scale = 0.5 + 1.5 * (u + (a - u) * np.exp(-0.5 * dt / tau))  # at the midpoint of the step
    tau = np.where(rising, t_act * scale, t_deact / scale)
    return u + (a - u) * np.exp(-dt / tau)


# --------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CurveConstants:
    """Constants shared by all muscles (dimensionless unless stated)."""

    t_act: float = 0.010  #: activation time constant (s)
    t_deact: float = 0.040  #: deactivation time constant (s)
    a_min: float = 0.01  #: smallest activation
    gamma: float = 0.45  #: active force-length width
    k_pe: float = 4.0  #: passive exponential shape factor
    eps0_m: float = 0.6  #: passive fiber strain at F0
    af: float = 0.25  #: force-velocity shape factor
    flen: float = 1.4  #: eccentric force limit / F0
    vmax: float = 10.0  #: maximum shortening velocity (l_opt/s) at full activation
    fv_threshold: float = 0.95  #: fraction of flen above which f_v is linear
    k_toe: float = 3.0  #: tendon toe exponential shape factor
    f_toe: float = 0.33  #: tendon force / F0 at the end of the toe region
    damping: float = 0.1  #: fiber damping, force / F0 per (velocity / v_max)
    min_fiber: float = 0.2  #: smallest fiber length / l_opt
    newton_iters: int = 4  #: most iterations of the implicit fiber solve per step
    solve_tol: float = 1e-3  #: the solve stops when the normalised fiber velocity changes less

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
                raise MuscleError(f"muscle constant {f.name} must be a finite number, got {value!r}")
        iters = self.newton_iters
        if not (isinstance(iters, numbers.Integral) or float(iters).is_integer()) or iters < 1:
            raise MuscleError(f"newton_iters must be a whole number >= 1, got {iters!r}")
        object.__setattr__(self, "newton_iters", int(iters))
        positive = ("t_act", "t_deact", "gamma", "k_pe", "eps0_m", "af", "vmax", "k_toe", "solve_tol")
        for name in positive:
            if not getattr(self, name) > 0.0:
                raise MuscleError(f"muscle constant {name} must be > 0, got {getattr(self, name)}")
        if not 0.0 < self.a_min < 1.0:
            raise MuscleError(f"a_min must be in (0, 1), got {self.a_min}")
        if not self.flen > 1.0:
            raise MuscleError(f"flen must be > 1, got {self.flen}")
        if not 1.0 / self.flen < self.fv_threshold < 1.0:
            raise MuscleError(f"fv_threshold must be in (1/flen, 1), got {self.fv_threshold}")
        if not 0.0 < self.f_toe < 1.0:
            raise MuscleError(f"f_toe must be in (0, 1), got {self.f_toe}")
        if not self.damping > 0.0:
            raise MuscleError(f"damping must be > 0, got {self.damping}")
        if not 0.0 < self.min_fiber < 1.0:
            raise MuscleError(f"min_fiber (a fraction of l_opt) must be in (0, 1), got {self.min_fiber}")


@dataclass(frozen=True)
class MuscleParams:
    """Per-muscle parameters, each of shape (15,) (read-only), plus the shared curve constants.

    Attributes:
        f0: maximum isometric force F0 (N).
        l_opt: optimal fiber length (m).
        l_slack: tendon slack length (m).
        eps0: tendon strain at F0.
        pennation: pennation angle at optimal fiber length (rad), in [0, 1.2].
        curves: the shared :class:`CurveConstants`.
    """

    f0: np.ndarray
    l_opt: np.ndarray
    l_slack: np.ndarray
    eps0: np.ndarray = field(default_factory=lambda: _ro(0.04, (arm.N_MUSCLES,)))
    pennation: np.ndarray = field(default_factory=lambda: _ro(0.0, (arm.N_MUSCLES,)))
    curves: CurveConstants = field(default_factory=CurveConstants)

    def __post_init__(self) -> None:
        n = arm.N_MUSCLES
        for f in fields(self):
            if f.name == "curves":
                continue
            value = np.asarray(getattr(self, f.name), dtype=float)
            if value.ndim == 0:
                value = np.full(n, float(value))
            if value.shape != (n,):
                raise MuscleError(f"muscle parameter {f.name}: expected shape ({n},), got {value.shape}")
            if not np.all(np.isfinite(value)):
                raise MuscleError(f"muscle parameter {f.name} has non-finite values")
            object.__setattr__(self, f.name, _ro(value))
        for name in ("f0", "l_opt", "l_slack", "eps0"):
            bad = np.flatnonzero(getattr(self, name) <= 0.0)
            if bad.size:
                i = int(bad[0])
                raise MuscleError(
                    f"{name} of muscle {arm.MUSCLE_NAMES[i]} must be > 0, got {getattr(self, name)[i]}"
                )
        bad = np.flatnonzero((self.pennation < 0.0) | (self.pennation > 1.2))
        if bad.size:
            i = int(bad[0])
            raise MuscleError(
                f"pennation of {arm.MUSCLE_NAMES[i]} must be in [0, 1.2] rad, got {self.pennation[i]}"
            )

    def with_curves(self, **changes) -> MuscleParams:
        """A copy with some :class:`CurveConstants` changed."""
        return replace(self, curves=replace(self.curves, **changes))

    def fiber_along_tendon(self, lm) -> np.ndarray:
        """Fiber length projected on the tendon / l_opt at normalised fiber length ``lm``."""
        h = np.sin(self.pennation)
        return np.sqrt(np.maximum(np.asarray(lm, dtype=float) ** 2 - h * h, 0.0))


#: Default config file of the muscle model.
CONFIG_PATH = Path(__file__).with_name("config") / "muscles.yaml"


def params_for_lengths(
    l_mt_min,
    l_mt_max,
    f0=None,
    *,
    fiber_range: tuple[float, float] = (0.7, 1.3),
    reference_force: float = 0.5,
    eps0=0.04,
    pennation=0.0,
    curves: CurveConstants | None = None,
) -> MuscleParams:
    """Parameters that keep each fiber on the useful part of its force-length curve.

    The muscle-tendon excursion ``l_mt_max - l_mt_min`` is given to the fiber, which spans
    ``fiber_range`` (times l_opt, along the tendon) over it while the tendon carries
    ``reference_force`` * F0; the tendon slack length takes the rest of the length.

    Args:
        l_mt_min, l_mt_max: shortest and longest muscle-tendon length over the joint range (m), (15,).
        f0: maximum isometric force (N), (15,) or scalar; default ``arm.MAX_TENSION``.
        fiber_range: normalised fiber lengths at l_mt_min and l_mt_max.
        reference_force: tendon force / F0 at which ``fiber_range`` holds.
        eps0: tendon strain at F0; pennation: pennation at l_opt (rad).
        curves: shared curve constants (default :class:`CurveConstants`).
    Raises:
        MuscleError: if the lengths are not finite, not increasing, or too short for a tendon.
    """
    n = arm.N_MUSCLES
    lo = np.broadcast_to(np.asarray(l_mt_min, dtype=float), (n,))
    hi = np.broadcast_to(np.asarray(l_mt_max, dtype=float), (n,))
    curves = curves or CurveConstants()
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise MuscleError("params_for_lengths: muscle lengths must be finite")
    r_lo, r_hi = fiber_range
    if not 0.0 < r_lo < r_hi:
        raise MuscleError(f"params_for_lengths: bad fiber_range {fiber_range}")
    if not 0.0 <= reference_force <= 1.0:  # also catches NaN
        raise MuscleError(
            f"params_for_lengths: reference_force (tendon force / F0) must be in [0, 1], "
            f"got {reference_force}"
        )
    bad = np.flatnonzero(hi - lo <= 1e-6)
    if bad.size:
        i = int(bad[0])
        raise MuscleError(
            f"params_for_lengths: muscle {arm.MUSCLE_NAMES[i]} has no excursion ({lo[i]}..{hi[i]} m)"
        )
    pen = np.broadcast_to(np.asarray(pennation, dtype=float), (n,))
    h = np.sin(pen)
    if np.any(h >= r_lo):
        raise MuscleError("params_for_lengths: pennation too large for the fiber range")
    along_lo = np.sqrt(r_lo**2 - h * h)
    along_hi = np.sqrt(r_hi**2 - h * h)
    l_opt = (hi - lo) / (along_hi - along_lo)
    strain = f_t_inv(reference_force, eps0, curves.k_toe, curves.f_toe)
    l_slack = (lo - l_opt * along_lo) / (1.0 + strain)
    bad = np.flatnonzero(l_slack <= 0.05 * l_opt)
    if bad.size:
        i = int(bad[0])
        raise MuscleError(
            f"params_for_lengths: muscle {arm.MUSCLE_NAMES[i]} is too short ({lo[i]:.4f} m) for its excursion"
        )
    return MuscleParams(
        f0=arm.MAX_TENSION if f0 is None else f0,
        l_opt=l_opt,
        l_slack=l_slack,
        eps0=eps0,
        pennation=pen,
        curves=curves,
    )


def length_range(lengths_at, n_samples: int = 200, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Shortest and longest muscle lengths (m), each (15,), of ``lengths_at(q) -> (15,)``.

    Samples the corners and centre of the joint box, every joint swept alone from mid-range,
    and ``n_samples`` uniform random postures inside the joint ranges.
    """
    rng = np.random.default_rng(seed)
    lo, hi, mid = arm.JOINT_LOWER, arm.JOINT_UPPER, arm.JOINT_MID
    qs = [lo, hi, mid]
    for j in range(arm.N_JOINTS):
        for x in np.linspace(lo[j], hi[j], 9):
            q = mid.copy()
            q[j] = x
            qs.append(q)
    qs.extend(rng.uniform(lo, hi, size=(n_samples, arm.N_JOINTS)))
    ls = np.array([np.asarray(lengths_at(np.asarray(q, dtype=float)), dtype=float) for q in qs])
    return ls.min(axis=0), ls.max(axis=0)


def load_config(path: str | Path | None = None) -> dict:
    """The muscle config (YAML) as a dict; default :data:`CONFIG_PATH`."""
    import yaml

    p = Path(path) if path is not None else CONFIG_PATH
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except OSError as exc:
        raise MuscleError(f"cannot read muscle config {p}: {exc}") from exc
    if not isinstance(data, dict):
        raise MuscleError(f"muscle config {p}: expected a mapping at the top level")
    return data


def _per_muscle(value, name: str):
    """A scalar, a list of 15, or a {muscle_name: value} mapping (others default) -> (15,) or scalar."""
    if isinstance(value, dict):
        unknown = set(value) - set(arm.MUSCLE_NAMES) - {"default"}
        if unknown:
            raise MuscleError(f"muscle config {name}: unknown muscles {sorted(unknown)}")
        if "default" not in value:
            raise MuscleError(f"muscle config {name}: a per-muscle mapping needs a 'default'")
        listed = [value.get(m, value["default"]) for m in arm.MUSCLE_NAMES]
        _check_finite(listed, name)
        return np.array(listed, dtype=float)
    _check_finite(value if isinstance(value, (list, tuple)) else [value], name)
    return value


def _check_finite(values, name: str) -> None:
    if not all(_is_real(v) and math.isfinite(v) for v in values):
        raise MuscleError(f"muscle config {name}: expected finite numbers, got {values!r}")


#: The top-level keys of the muscle config (:func:`params_from_config`).
CONFIG_KEYS = (
    "f0", "eps0", "pennation", "l_opt", "l_slack",
    "fiber_range", "reference_force", "range_samples", "curves",
)  # fmt: skip


def _unknown_keys(given, known, where: str) -> None:
    """MuscleError naming the keys of ``given`` that are not in ``known`` (and the known ones)."""
    unknown = [k for k in given if k not in known]
    if unknown:
        raise MuscleError(
            f"{where}: unknown keys {sorted(map(str, unknown))} (a typo?); the known keys are {list(known)}"
        )


def params_from_config(lengths_at=None, config: dict | str | Path | None = None) -> MuscleParams:
    """Muscle parameters from the config, consistent with a length model.

    Args:
        lengths_at: callable ``q (7,) -> l_mt (15,)`` m (e.g. ``ltdm_sim``'s
            ``ArmPlant.muscle_lengths_at`` or a :class:`ltdm_control.musclemap.MuscleMap`'s
            ``lengths``); its range over the joint box sets l_opt and l_slack unless the config
            gives them both explicitly (keys ``l_opt``, ``l_slack``; ``fiber_range``,
            ``reference_force`` and ``range_samples`` are then unused).
        config: a dict, a YAML path, or None for :data:`CONFIG_PATH`.
    Raises:
        MuscleError: a key that is not one of :data:`CONFIG_KEYS` (or not a
            :class:`CurveConstants` field under ``curves``), only one of ``l_opt`` and
            ``l_slack``, or a value out of its range.
    """
    cfg = config if isinstance(config, dict) else load_config(config)
    _unknown_keys(cfg, CONFIG_KEYS, "muscle config")
    curves_cfg = cfg.get("curves") or {}
    if not isinstance(curves_cfg, dict):
        raise MuscleError(f"muscle config curves: expected a mapping, got {curves_cfg!r}")
    _unknown_keys(curves_cfg, [f.name for f in fields(CurveConstants)], "muscle config curves")
    curves = CurveConstants(**curves_cfg)
    f0 = cfg.get("f0")
    f0 = arm.MAX_TENSION if f0 is None else _per_muscle(f0, "f0")
    eps0 = _per_muscle(cfg.get("eps0", 0.04), "eps0")
    pen = _per_muscle(cfg.get("pennation", 0.0), "pennation")
    l_opt, l_slack = cfg.get("l_opt"), cfg.get("l_slack")
    if (l_opt is None) != (l_slack is None):
        given, missing = ("l_opt", "l_slack") if l_slack is None else ("l_slack", "l_opt")
        raise MuscleError(
            f"muscle config: {given} is given but {missing} is not; give both, or neither to derive "
            "them from the length model"
        )
    if l_opt is not None:
        return MuscleParams(
            f0=f0,
            l_opt=_per_muscle(l_opt, "l_opt"),
            l_slack=_per_muscle(l_slack, "l_slack"),
            eps0=eps0,
            pennation=pen,
            curves=curves,
        )
    if lengths_at is None:
        raise MuscleError("params_from_config: give a length model (lengths_at) or l_opt and l_slack")
    fiber_range = cfg.get("fiber_range", (0.7, 1.3))
    if (
        not isinstance(fiber_range, (list, tuple))
        or len(fiber_range) != 2
        or not all(_is_real(x) for x in fiber_range)
    ):
        raise MuscleError(f"muscle config fiber_range: expected two numbers [lo, hi], got {fiber_range!r}")
    reference_force = cfg.get("reference_force", 0.5)
    if not _is_real(reference_force):
        raise MuscleError(f"muscle config reference_force: expected a number, got {reference_force!r}")
    samples = cfg.get("range_samples", 200)
    if not _is_real(samples) or not float(samples).is_integer() or samples < 0:
        raise MuscleError(f"muscle config range_samples: expected a whole number >= 0, got {samples!r}")
    lo, hi = length_range(lengths_at, int(samples))
    return params_for_lengths(
        lo,
        hi,
        f0,
        fiber_range=tuple(fiber_range),
        reference_force=float(reference_force),
        eps0=eps0,
        pennation=pen,
        curves=curves,
    )


def _is_real(x) -> bool:
    """``x`` is a real number (not a bool)."""
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


# --------------------------------------------------------------------------------------------
# The model
# --------------------------------------------------------------------------------------------


_WARM_LIMITS = (np.array(arm.MIN_TENSION, dtype=float), np.array(arm.MAX_TENSION, dtype=float))
_NO_COMMAND = np.zeros(0)  # HillMuscles.stiffness without a command: the kernel's "no test"


class HillMuscles:
    """The 15 Thelen muscles, stepped at a fixed period.

    State per muscle: activation ``a`` and fiber length ``l_m`` (m). Inputs each step:
    excitation ``u`` (15,) in [0, 1] and measured muscle-tendon length ``l_mt`` (15,) m (and
    velocity ``v_mt`` (15,) m/s, checked to be finite but not used: both backends take the
    fiber velocity from the backward-Euler length step, ``(l_m' - l_m) / dt``). Output: tendon
    tension (15,) N (not clipped to the motors' range: the command layer does that, through
    ``step(..., limits=(lo, hi))``).

    Args:
        params: :class:`MuscleParams`.
        dt: step (s), > 0: the control period. Any is taken; the backward-Euler step is
            first order: on a smooth 1-1.5 Hz excitation and length swing (F up to 460 N),
            against a 0.5 ms step, the tension is within 0.3 N at 1 ms, 2.8 N at 5 ms and
            29 N at 50 ms; above ~4 ms the step's residual is no longer provably monotone (see
            the module docs), and the bisection bracket keeps the solve bounded.
        backend: ``"auto"`` (default: the compiled kernel of :mod:`ltdm_control.kernels` when
            numba is available, else numpy), ``"numba"`` (the kernel, or MuscleError) or
            ``"numpy"`` (the reference implementation). Both give the same results to rounding;
            :attr:`backend` says which one runs.
    """

    def __init__(self, params: MuscleParams, dt: float = arm.CONTROL_PERIOD, *, backend: str = "auto"):
        if not (isinstance(params, MuscleParams)):
            raise MuscleError(f"HillMuscles: params must be MuscleParams, got {type(params).__name__}")
        if not (math.isfinite(dt) and dt > 0.0):
            raise MuscleError(f"HillMuscles: dt must be a positive number of seconds, got {dt}")
        self.params = params
        self.dt = float(dt)
        c = params.curves
        self._c = c
        self._f0 = params.f0
        self._lopt = params.l_opt
        self._ls = params.l_slack
        self._eps0 = params.eps0
        self._h2 = np.sin(params.pennation) ** 2
        self._lopt_over_ls = params.l_opt / params.l_slack
        self._lm_min = np.maximum(c.min_fiber, np.sin(params.pennation) / math.sin(math.acos(0.1)))
        self._a = np.full(arm.N_MUSCLES, c.a_min)
        self._lm = np.ones(arm.N_MUSCLES)  # normalised fiber length
        self._tension = np.zeros(arm.N_MUSCLES)
        self._damp = c.damping / (self.dt * c.vmax)
        # Precomputed constants of the fast step.
        self._eps_toe, self._k_lin = tendon_constants(params.eps0, c.k_toe, c.f_toe)
        self._toe_a = c.f_toe / math.expm1(c.k_toe)
        self._toe_k = c.k_toe / self._eps_toe
        self._fv_c, self._fv_fhi, self._fv_vhi, self._fv_dvhi, self._fv_dvlo = _fv_consts(
            c.af, c.flen, c.fv_threshold
        )
        self._pe_g = c.k_pe / c.eps0_m
        self._pe_e = math.expm1(c.k_pe)
        self._pennate = bool(np.any(self._h2 > 0.0))
        self._iters = int(c.newton_iters)
        self._vn_prev = np.zeros(arm.N_MUSCLES)
        self._vscale_prev = np.ones(arm.N_MUSCLES)
        #: Total iterations of the fiber solve so far (diagnostics).
        self.iterations = 0
        self._initialised = False
        self._kernel_ready = False  # compiled backend and initialised: step() goes to the kernel
        try:
            compiled = kernels.use_compiled(backend, "HillMuscles")
        except ValueError as exc:
            raise MuscleError(str(exc)) from None
        #: The implementation that runs: "numba" (compiled kernel) or "numpy" (reference).
        self.backend = "numba" if compiled else "numpy"
        if compiled:
            self._setup_kernel()

    def _setup_kernel(self) -> None:
        """Constant tables and work array of :func:`ltdm_control.kernels.muscle_step`."""
        c, K = self._c, kernels
        n = arm.N_MUSCLES
        table = np.empty((9, n))
        table[K.MP_LOPT] = self._lopt
        table[K.MP_LS] = self._ls
        table[K.MP_EPS_TOE] = self._eps_toe
        table[K.MP_TOE_K] = self._toe_k
        table[K.MP_K_LIN] = self._k_lin
        table[K.MP_H2] = self._h2
        table[K.MP_LOPT_LS] = self._lopt_over_ls
        table[K.MP_LM_MIN] = self._lm_min
        table[K.MP_F0] = self._f0
        scalars = np.empty(20)
        for index, value in (
            (K.MS_DT, self.dt), (K.MS_T_ACT, c.t_act), (K.MS_T_DEACT, c.t_deact), (K.MS_A_MIN, c.a_min),
            (K.MS_VMAX, c.vmax), (K.MS_GAMMA, c.gamma), (K.MS_TOL, c.solve_tol), (K.MS_PE_G, self._pe_g),
            (K.MS_PE_E, self._pe_e), (K.MS_DAMP, self._damp), (K.MS_TOE_A, self._toe_a), (K.MS_AF, c.af),
            (K.MS_FV_C, self._fv_c), (K.MS_FLEN, c.flen), (K.MS_FV_VHI, self._fv_vhi),
            (K.MS_FV_FHI, self._fv_fhi), (K.MS_FV_DVHI, self._fv_dvhi), (K.MS_FV_DVLO, self._fv_dvlo),
            (K.MS_ITERS, float(self._iters)), (K.MS_CAP, _EXP_CAP),
        ):  # fmt: skip
            scalars[index] = value
        self._k_table = table
        self._k_scalars = scalars
        self._k_work = np.zeros((8, n))
        self._k_unbounded = (np.full(n, -np.inf), np.full(n, np.inf))  # the bounds of limits=None
        self._k_limits: tuple | None = None  # the last limits pair found kernel-ready as it is
        # The kernel updates the state in place: own private, writable, contiguous copies.
        self._vn_prev = np.array(self._vn_prev, dtype=float)
        self._vscale_prev = np.array(self._vscale_prev, dtype=float)

    # -- properties ----------------------------------------------------------------------------
    @property
    def activation(self) -> np.ndarray:
        """Current activations, (15,), read-only copy."""
        return _ro(self._a)

    @property
    def fiber_length(self) -> np.ndarray:
        """Current fiber lengths (m), (15,), read-only copy."""
        return _ro(self._lm * self._lopt)

    @property
    def normalized_fiber_length(self) -> np.ndarray:
        """Current fiber lengths / l_opt, (15,), read-only copy."""
        return _ro(self._lm)

    @property
    def tension(self) -> np.ndarray:
        """Tendon tension of the last step (N), (15,), read-only copy."""
        return _ro(self._tension)

    # -- input checks --------------------------------------------------------------------------
    @staticmethod
    def _vec(x, name: str) -> np.ndarray:
        arr = np.asarray(x, dtype=float)
        if arr.shape != (arm.N_MUSCLES,):
            if arr.ndim == 0:
                return np.full(arm.N_MUSCLES, float(arr))
            raise MuscleError(f"{name}: expected shape ({arm.N_MUSCLES},), got {arr.shape}")
        return arr

    def _check_lmt(self, l_mt) -> np.ndarray:
        l_mt = self._vec(l_mt, "l_mt")
        if not np.all(np.isfinite(l_mt)) or l_mt.min() <= 0.0:
            raise MuscleError(f"l_mt must be finite positive lengths (m), got {l_mt}")
        return l_mt

    # -- curve evaluation ----------------------------------------------------------------------
    def _along(self, lm):
        """Fiber length projected on the tendon / l_opt at normalised fiber length ``lm`` (>= 1e-6)."""
        return np.sqrt(np.maximum(lm * lm - self._h2, 1e-12))

    def _strain(self, lm, l_mt, along=None):
        """Tendon strain at normalised fiber length ``lm`` and muscle-tendon length ``l_mt`` (m).

        ``along``: :meth:`_along` of ``lm`` when the caller has it already.
        """
        s = self._along(lm) if along is None else along
        return (l_mt - self._lopt * s) / self._ls - 1.0

    def _tendon_force(self, strain):
        """Tendon force / F0 at ``strain`` (:func:`f_t` with this model's constants)."""
        return _f_t(strain, self._eps_toe, self._k_lin, self._c.k_toe, self._c.f_toe)

    def _static_residual(self, lm, a, l_mt):
        """Force balance at v = 0 (tendon force / cos - fiber force), / F0."""
        c = self._c
        s = self._along(lm)
        ft = self._tendon_force(self._strain(lm, l_mt, s))
        return ft * lm / s - a * f_l(lm, c.gamma) - f_pe(lm, c.k_pe, c.eps0_m)

    def _solve_static(self, a, l_mt) -> np.ndarray:
        """Normalised fiber length in static equilibrium (vectorised bisection, at most 80 halvings)."""
        lo = self._lm_min.copy()
        hi = np.sqrt((l_mt / self._lopt) ** 2 + self._h2) + 1e-9  # tendon slack there
        r_lo = self._static_residual(lo, a, l_mt)
        slack = r_lo <= 0.0  # even the shortest fiber leaves the tendon slack
        for _ in range(80):
            mid = 0.5 * (lo + hi)
            r = self._static_residual(mid, a, l_mt)
            pos = r > 0.0
            lo_next = np.where(pos, mid, lo)
            hi_next = np.where(pos, hi, mid)
            # Once the brackets are adjacent floats nothing changes any more (each step depends on
            # (lo, hi) only): stop there, with the numbers all 80 steps would give (~55 steps).
            if (lo_next == lo).all() and (hi_next == hi).all():
                break
            lo, hi = lo_next, hi_next
        lm = 0.5 * (lo + hi)
        return np.where(slack, self._lm_min, lm)

    # -- public API ----------------------------------------------------------------------------
    def reset(self, l_mt, a0=None) -> np.ndarray:
        """Set activation ``a0`` (default a_min; scalar or (15,)) and put each fiber in static equilibrium.

        Returns:
            The equilibrium tension (N), (15,).
        """
        l_mt = self._check_lmt(l_mt)
        a = self._c.a_min if a0 is None else a0
        a = self._vec(a, "a0")
        if not np.all(np.isfinite(a)) or a.min() < 0.0 or a.max() > 1.0:
            raise MuscleError(f"a0 must be in [0, 1], got {a}")
        self._a = np.clip(a, self._c.a_min, 1.0)
        self._lm = self._solve_static(self._a, l_mt)
        self._vn_prev = np.zeros(arm.N_MUSCLES)
        self._tension = self._f0 * self._tendon_force(self._strain(self._lm, l_mt))
        self._initialised = True
        self._kernel_ready = self.backend == "numba"
        return self.tension

    def step(self, u, l_mt, v_mt, limits=None) -> np.ndarray:
        """Advance one period with excitation ``u`` at the measured ``l_mt`` (m).

        The model is driven by ``l_mt`` alone: the fiber velocity is the backward-Euler
        difference of the fiber length, solved with the tendon at the new ``l_mt``. ``v_mt``
        (m/s) is checked to be finite (shape (15,) or scalar) and otherwise unused, by both
        backends; it stays in the signature for the callers that pass the measurement.

        Args:
            limits: optional ``(lo, hi)``, each (15,) N: the returned tension is clipped to them,
                ``np.minimum(np.maximum(tension, lo), hi)``, in the same call (the command layer's
                cable limits; the model's own state is not clipped).

        Returns:
            Tendon tension (N), (15,) (a new array).
        Raises:
            MuscleError: wrong shapes, u outside [0, 1], non-finite or non-positive lengths.
        """
        if self._kernel_ready:
            return self._step_kernel(u, l_mt, v_mt, limits)
        u = self._vec(u, "u")
        l_mt = self._vec(l_mt, "l_mt")
        v_mt = self._vec(v_mt, "v_mt")
        if not (u.min() >= 0.0 and u.max() <= 1.0):  # also catches NaN
            raise MuscleError(f"excitation u must be in [0, 1], got {u}")
        if not (l_mt.min() > 0.0 and math.isfinite(l_mt.sum() + v_mt.sum())):
            raise MuscleError(
                f"l_mt must be finite positive lengths (m) and v_mt finite (m/s), got {l_mt}, {v_mt}"
            )
        if not self._initialised:
            self.reset(l_mt)
        if self.backend == "numba":
            return self._step_kernel(u, l_mt, v_mt, limits)
        c = self._c
        dt = self.dt
        # Activation (eq. 1-2): exponential step with tau at the (predicted) midpoint of the step.
        a = activation_step(u, self._a, dt, c.t_act, c.t_deact, c.a_min)
        self._a = a
        lm0 = self._lm
        h2 = self._h2
        pennate = self._pennate
        lopt, ls, eps_toe, toe_k, toe_a, k_lin = (
            self._lopt, self._ls, self._eps_toe, self._toe_k, self._toe_a, self._k_lin
        )  # fmt: skip
        vscale = 1.0 / (dt * c.vmax * (0.25 + 0.75 * a))
        damp, lm_min, gamma, tol = self._damp, self._lm_min, c.gamma, c.solve_tol
        pe_g, pe_e = self._pe_g, self._pe_e
        # Warm start: linearise at the last step's fiber-length change (vn = dlm * vscale, so
        # dlm_prev = vn_prev / vscale_prev, at this step's scale).
        vn = self._vn_prev * (vscale / self._vscale_prev)
        lm = np.maximum(lm0 + vn / vscale, lm_min)
        lo_b = np.full_like(vn, -np.inf)  # bracket of the root in vn
        hi_b = np.full_like(vn, np.inf)
        for it in range(self._iters):
            # Linearise tendon and passive fiber at the iterate (tendon strain at the *new* l_mt),
            # freeze f_l there, and solve a f_l f_v(vn) + Kv vn = F for vn exactly.
            if pennate:
                s = np.sqrt(np.maximum(lm * lm - h2, 1e-12))
                inv_cos = lm / s
            else:
                s = lm
            strain = (l_mt - lopt * s) / ls - 1.0
            ex = np.exp(toe_k * np.minimum(np.maximum(strain, 0.0), eps_toe))
            ft = toe_a * (ex - 1.0) + k_lin * np.maximum(strain - eps_toe, 0.0)
            dft = np.where(strain > eps_toe, k_lin, (toe_a * toe_k) * ex * (strain > 0.0))
            if pennate:
                kt = dft * self._lopt_over_ls * inv_cos * inv_cos + ft * h2 / (s * s * s)
                ft = ft * inv_cos
            else:
                kt = dft * self._lopt_over_ls
            x = lm - 1.0
            A = a * np.exp(-(x * x) / gamma)
            epe = np.exp(np.minimum(pe_g * np.maximum(x, 0.0), _EXP_CAP))
            kp = kt + (pe_g / pe_e) * epe * (x > 0.0)  # stiffness (F0 per l_opt) resisting lengthening
            Kv = (kp + damp) / vscale
            fpe = (epe - 1.0) / pe_e
            F = ft - fpe + kp * vn / vscale
            vn_new = self._solve_fv(A, Kv, F)
            if it:
                # Safeguard: the full residual falls with vn; keep a bracket of its root and
                # bisect when an update leaves it (the linearisation can 2-cycle at the tendon's
                # slack/toe kinks).
                fv = _fv_kernel(vn, c.af, self._fv_c, c.flen, self._fv_vhi)[0]
                pos = ft - A * fv - fpe - damp * vn / vscale > 0.0
                lo_b = np.where(pos, vn, lo_b)
                hi_b = np.where(pos, hi_b, vn)
                out = ((vn_new < lo_b) | (vn_new > hi_b)) & np.isfinite(lo_b + hi_b)
                vn_new = np.where(out, 0.5 * (lo_b + hi_b), vn_new)
            done = np.abs(vn_new - vn).max() <= tol
            vn = vn_new
            lm = np.maximum(lm0 + vn / vscale, lm_min)
            self.iterations += 1
            if done:
                break
        self._vn_prev = (lm - lm0) * vscale
        self._vscale_prev = vscale
        self._lm = lm
        s = np.sqrt(np.maximum(lm * lm - h2, 1e-12)) if pennate else lm
        strain = (l_mt - lopt * s) / ls - 1.0
        ex = np.exp(toe_k * np.minimum(np.maximum(strain, 0.0), eps_toe))
        self._tension = self._f0 * (toe_a * (ex - 1.0) + k_lin * np.maximum(strain - eps_toe, 0.0))
        if limits is None:
            return self._tension.copy()
        lo, hi = limits
        return np.minimum(np.maximum(self._tension, lo), hi)

    @staticmethod
    def _kvec(x, name: str) -> np.ndarray:
        """``x`` as a float64 (15,) array the kernel takes without a new compilation."""
        if type(x) is not np.ndarray or x.dtype != np.float64 or x.shape != _KERNEL_SHAPE:
            x = HillMuscles._vec(x, name)
        if not x.flags.carray:
            x = np.array(x, dtype=float)
        return x

    def _kernel_limits(self, limits) -> tuple[np.ndarray, np.ndarray]:
        """``limits`` as the kernel's (lo, hi) arrays.

        A tuple of arrays the kernel takes as they are is remembered, so that passing the same
        tuple again (the session's constant limits) skips these checks; their values are read at
        every call all the same.
        """
        lo, hi = limits
        lo, hi = self._kvec(lo, "limits"), self._kvec(hi, "limits")
        if type(limits) is tuple and lo is limits[0] and hi is limits[1]:
            self._k_limits = limits
        return lo, hi

    def _step_kernel(self, u, l_mt, v_mt, limits) -> np.ndarray:
        """:meth:`step` by the compiled kernel (same checks, same results to rounding)."""
        if limits is None:
            lo, hi = self._k_unbounded
        elif limits is self._k_limits:
            lo, hi = limits
        else:
            lo, hi = self._kernel_limits(limits)
        # The usual inputs (the session's: fresh float64 (15,) arrays) pass in one expression;
        # the kernel checks their values itself.
        if not (
            type(u) is np.ndarray
            and type(l_mt) is np.ndarray
            and type(v_mt) is np.ndarray
            and u.shape == l_mt.shape == v_mt.shape == _KERNEL_SHAPE
            and u.dtype is _F8
            and l_mt.dtype is _F8
            and v_mt.dtype is _F8
            and u.flags.carray
            and l_mt.flags.carray
            and v_mt.flags.carray
        ):
            kv = self._kvec
            u, l_mt, v_mt = kv(u, "u"), kv(l_mt, "l_mt"), kv(v_mt, "v_mt")
        out = np.empty(arm.N_MUSCLES)
        # The state arrays are private and writable (reset() assigns fresh ones): updated in place.
        n = kernels.muscle_step(
            u, l_mt, v_mt, self._a, self._lm, self._vn_prev, self._vscale_prev, self._tension,
            self._k_table, self._k_scalars, self._k_work, self._pennate, lo, hi, out,
        )  # fmt: skip
        if n < 0:
            raise self.kernel_error(n, u, l_mt, v_mt)
        self.iterations += n
        return out

    @staticmethod
    def kernel_error(n: int, u, l_mt, v_mt) -> MuscleError:
        """The error for the kernel's refusal ``n`` (-1: u outside [0, 1]; -2: bad lengths)."""
        if n == -1:
            return MuscleError(f"excitation u must be in [0, 1], got {u}")
        return MuscleError(
            f"l_mt must be finite positive lengths (m) and v_mt finite (m/s), got {l_mt}, {v_mt}"
        )

    def kernel_args(self, limits) -> tuple | None:
        """:func:`~ltdm_control.kernels.muscle_step`'s arguments after ``v_mt`` and before ``out``.

        The live state arrays (updated in place by the kernel) and the bounds of ``limits``
        (``(lo, hi)``, each (15,) N), for a compiled loop that steps the muscles itself; it adds
        the kernel's iterations to :attr:`iterations`. None when :meth:`step` would not use the
        kernel (numpy backend, or not yet reset).
        """
        if not self._kernel_ready:
            return None
        lo, hi = limits if limits is self._k_limits else self._kernel_limits(limits)
        return (
            self._a, self._lm, self._vn_prev, self._vscale_prev, self._tension, self._k_table,
            self._k_scalars, self._k_work, self._pennate, lo, hi,
        )  # fmt: skip

    def _solve_fv(self, A, Kv, F):
        """The root vn of ``A f_v(vn) + Kv vn = F`` (A > 0, Kv > 0: increasing in vn), in closed form.

        On each branch of Thelen's curve the equation is linear or quadratic in vn; the branch
        is found from the sign of the left side minus F at the breakpoints -1, 0 and v_hi.
        """
        af, c, flen, v_hi = self._c.af, self._fv_c, self._c.flen, self._fv_vhi
        f_hi, dv_hi, dv_lo = self._fv_fhi, self._fv_dvhi, self._fv_dvlo
        # concentric, -1 < v <= 0: Kv v^2 - (af (A + Kv) + F) v - af (A - F) = 0
        b = -(af * (A + Kv) + F)
        g = -af * (A - F)
        q = -0.5 * (b - np.sqrt(np.maximum(b * b - 4.0 * Kv * g, 0.0)))  # b < 0 here: no cancellation
        v_conc = g / q
        # eccentric, 0 < v <= v_hi: Kv c v^2 + (A c flen + Kv - F c) v + (A - F) = 0
        b = A * c * flen + Kv - F * c
        g = A - F
        disc = np.sqrt(np.maximum(b * b - 4.0 * Kv * c * g, 0.0))
        q = -0.5 * (b + np.where(b >= 0.0, disc, -disc))
        # g = A - F < 0 here: one root of each sign. The positive one is g / q when b >= 0
        # (q < 0) and q / (Kv c) when b < 0 (q > 0), each without cancellation.
        safe_q = np.where(q != 0.0, q, 1.0)
        v_ecc = np.where(b >= 0.0, np.where(q != 0.0, g / safe_q, 0.0), q / (Kv * c))
        # linear continuations
        v_low = (F - A / dv_lo) / (A / dv_lo + Kv)
        v_high = (F - A * f_hi + A * v_hi / dv_hi) / (A / dv_hi + Kv)
        return np.where(
            F < -Kv,
            v_low,
            np.where(F <= A, np.minimum(np.maximum(v_conc, -1.0), 0.0),
                     np.where(F <= A * f_hi + Kv * v_hi, np.minimum(np.maximum(v_ecc, 0.0), v_hi), v_high)),
        )  # fmt: skip

    def warm_up(self) -> None:
        """Load the compiled kernel now (~15 ms from numba's cache), on a scratch copy: the state
        is not touched. For a real-time caller, whose first step would otherwise pay it."""
        if self.backend != "numba":
            return
        scratch = HillMuscles(self.params, self.dt, backend="numba")
        l_mt = self._ls + self._lopt
        scratch.reset(l_mt, 0.1)
        scratch.step(np.full(arm.N_MUSCLES, 0.1), l_mt, np.zeros(arm.N_MUSCLES), limits=_WARM_LIMITS)
        scratch.stiffness(l_mt)  # its kernel too

    def stiffness(self, l_mt, command=None, limits=None) -> np.ndarray:
        """The tendon's stiffness dF/dl_mt (15,) N/m at ``l_mt`` (15,) m and the fiber length of
        the last step: the model's tension change per metre over times too short for the fiber
        to move (the local term of ``ltdm_msgs_py.command``). 0 for a slack tendon, and, given
        the ``command`` (15,) N sent and its ``limits`` (lo, hi) (15,) N each, 0 where it sits on
        a limit (it cannot follow there)."""
        l_mt = self._check_lmt(l_mt)
        if self._kernel_ready:
            out = np.empty(arm.N_MUSCLES)
            if command is None:
                f, lo, hi = _NO_COMMAND, _NO_COMMAND, _NO_COMMAND
            else:
                f = np.ascontiguousarray(command, dtype=float)
                lo, hi = (np.ascontiguousarray(x, dtype=float) for x in limits)
            kernels.tendon_stiffness(self._lm, l_mt, self._k_table, self._k_scalars, f, lo, hi, out)
            return out
        e = self._strain(self._lm, l_mt)
        # df_t with this model's constants: the toe's a k exp(k e), then the linear slope
        toe = (self._toe_a * self._toe_k) * np.exp(self._toe_k * np.clip(e, 0.0, self._eps_toe))
        df = np.where(e > self._eps_toe, self._k_lin, np.where(e > 0.0, toe, 0.0))
        k = df * (self._f0 / self._ls)
        if command is not None:
            f = np.asarray(command, dtype=float)
            k[(f <= limits[0] + 1e-9) | (f >= limits[1] - 1e-9)] = 0.0
        return k

    def force_balance_residual(self, l_mt, lm_prev=None) -> np.ndarray:
        """Residual of the implicit step's force balance at the current state (/ F0), (15,).

        ``lm_prev`` is the fiber length (m) before the last step. For diagnostics and tests: ~0
        when the Newton iterations converged. Without ``lm_prev`` (None) the fiber velocity is
        taken as 0, so this is the *static* residual at the current fiber length (with the last
        step's activation), not the residual of the last step.
        """
        c = self._c
        l_mt = self._check_lmt(l_mt)
        lm = self._lm
        lm0 = lm if lm_prev is None else np.asarray(lm_prev, dtype=float) / self._lopt
        s = np.sqrt(np.maximum(lm * lm - self._h2, 1e-12))
        vscale = 1.0 / (self.dt * c.vmax * (0.25 + 0.75 * self._a))
        ft = self._tendon_force(self._strain(lm, l_mt))
        fv = f_v((lm - lm0) * vscale, c.af, c.flen, c.fv_threshold)
        fiber = self._a * f_l(lm, c.gamma) * fv + f_pe(lm, c.k_pe, c.eps0_m) + self._damp * (lm - lm0)
        resid = ft * lm / s - fiber
        # A fiber held at its minimum length may carry more than the tendon (it would shorten further).
        return np.where((lm <= self._lm_min + 1e-12) & (resid < 0.0), 0.0, resid)

    def equilibrium_tension(self, a, l_mt) -> np.ndarray:
        """Static tendon tension (N), (15,), at activation ``a`` and length ``l_mt`` (m), v = 0.

        ``a`` is a scalar or (15,). Does not change the state.
        """
        l_mt = self._check_lmt(l_mt)
        a = self._vec(a, "a")
        if not np.all(np.isfinite(a)) or a.min() < 0.0 or a.max() > 1.0:
            raise MuscleError(f"activation must be in [0, 1], got {a}")
        lm = self._solve_static(a, l_mt)
        return self._f0 * self._tendon_force(self._strain(lm, l_mt))

    def activation_for_tension(self, tension, l_mt) -> np.ndarray:
        """Static inverse of :meth:`equilibrium_tension`: activation (15,) giving ``tension`` (N) at ``l_mt``.

        Tensions the passive fiber alone exceeds give 0; tensions above the fiber's strength at
        that length give 1 (the result is clipped to [0, 1]). Does not change the state.
        """
        l_mt = self._check_lmt(l_mt)
        F = self._vec(tension, "tension")
        if not np.all(np.isfinite(F)) or F.min() < 0.0:
            raise MuscleError(f"tension must be finite and >= 0 N, got {F}")
        c = self._c
        strain = f_t_inv(F / self._f0, self._eps0, c.k_toe, c.f_toe)
        along = (l_mt - self._ls * (1.0 + strain)) / self._lopt
        lm = np.maximum(np.sqrt(np.maximum(along, 0.0) ** 2 + self._h2), self._lm_min)
        s = np.sqrt(np.maximum(lm * lm - self._h2, 1e-12))
        need = F / self._f0 * lm / s - f_pe(lm, c.k_pe, c.eps0_m)
        a = need / f_l(lm, c.gamma)
        return np.clip(a, 0.0, 1.0)
