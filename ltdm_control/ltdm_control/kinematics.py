"""Kinematics of the 7-DOF skeleton: D-H forward kinematics, Jacobian, redundancy-resolved IK.

The paper says "the kinematic of the skeletons refers to the method of D-H Matrix". The D-H
parameters are not tabulated there, so they are *derived* once at import from the arm table
(``arm.JOINTS``: each joint's offset and axis at zero angle) and stored read-only in
:data:`DH`. We use the modified (Craig) convention: link frame i sits on joint axis i, and

    T_{i-1,i}(q_i) = RotX(alpha_{i-1}) TransX(a_{i-1}) RotZ(theta0_i + q_i) TransZ(d_i),

with x_i along the common normal from axis i to axis i+1 (any perpendicular for the last
one, or where axes are collinear), plus a constant base transform (world -> frame 0, frame 0 =
frame 1 at q = 0) and tool transform (frame 7 -> hand tip, ``arm.END_EFFECTOR_OFFSET``). The
derivation handles skew, intersecting, parallel and collinear axes; at import it is checked
that the D-H chain reproduces the table's zero-angle frames (and a test checks it against
MuJoCo's end-effector site over random postures to 1e-9 m).

Inverse kinematics (paper eq. 11) ``qdot = J+ Pdot + (I - J+ J) K_q`` is used in its closed-loop
(CLIK) form: ``qdot = J# (Pdot_d + K_p (P_d - P(q))) + (I - J# J) (-k_0 grad H(q))`` with

* ``J#`` the damped least-squares inverse ``J^T (J J^T + lambda^2 I)^-1``, ``lambda`` raised
  smoothly only when the smallest singular value of J drops below ``sigma_min`` (Nakamura /
  Maciejewski), so it equals the Moore-Penrose ``J+`` away from singularities;
* ``H(q) = 1/(2n) sum ((q_i - mid_i) / (upper_i - lower_i))^2`` the joint-limit cost
  (Liegeois 1977), whose negative gradient in the null space keeps joints away from limits;
* position error feedback ``K_p`` so the IK of a path does not drift; each sample is further
  corrected by a few Newton iterations so the path is tracked to ~1e-9 m;
* the null-space term of a path faded where the hand's desired speed is below
  ``NULL_FADE`` of its peak (``k_0`` times a quintic smoothstep of
  ``x = min(1, |Pdot_d| / (NULL_FADE max |Pdot_d|))``, C2 so that the joint path's acceleration
  has no step): where the hand is to rest, so are the joints (the term alone moved the wrist at
  1.6 mrad/s at the end of a 60 s trial, 0.05 rad/s at a 0.5 s one).

Units: m, rad. Arrays: q (7,), positions (3,), J (3, 7).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ltdm_msgs_py import arm

from . import ControlError


class KinematicsError(ControlError):
    """Bad joint angles, an unreachable target, or an IK that leaves the joint ranges."""


def _ro(x) -> np.ndarray:
    arr = np.array(x, dtype=float)
    arr.setflags(write=False)
    return arr


def _rot_x(t: float) -> np.ndarray:
    c, s = math.cos(t), math.sin(t)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _trans(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


@dataclass(frozen=True)
class DHTable:
    """Modified D-H parameters of the chain (each (7,), read-only) and its base/tool transforms (4, 4)."""

    alpha: np.ndarray  #: alpha_{i-1} (rad)
    a: np.ndarray  #: a_{i-1} (m)
    theta0: np.ndarray  #: joint angle offset theta_i - q_i (rad)
    d: np.ndarray  #: d_i (m)
    base: np.ndarray  #: world -> frame 0
    tool: np.ndarray  #: frame 7 -> end effector


def _perp(v: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to unit v."""
    t = np.array([1.0, 0.0, 0.0]) if abs(v[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    w = t - (t @ v) * v
    return w / np.linalg.norm(w)


def derive_dh(joints=arm.JOINTS, ee_offset=arm.END_EFFECTOR_OFFSET, tol: float = 1e-12) -> DHTable:
    """Modified D-H parameters of a chain given as offsets/axes at zero angle (see module docs)."""
    n = len(joints)
    # Zero-angle world geometry: every body frame is parallel to the world frame at q = 0.
    p, z = [], []
    pos = np.zeros(3)
    for j in joints:
        pos = pos + np.asarray(j.offset, dtype=float)
        ax = np.asarray(j.axis, dtype=float)
        p.append(pos.copy())
        z.append(ax / np.linalg.norm(ax))
    ee = pos + np.asarray(ee_offset, dtype=float)
    # Frames (origin o_i, x_i, z_i) on each axis; q_i is where x_{i-1} meets axis i.
    o = [None] * n
    x = [None] * n
    meet = p[0].copy()  # where the previous normal meets axis 0 (frame 0 = frame 1)
    for i in range(n):
        zi, pi = z[i], p[i]
        foot = pi + ((meet - pi) @ zi) * zi  # projection of the meeting point on axis i
        if i == n - 1:
            xi = x[i - 1] - (x[i - 1] @ zi) * zi if i > 0 else np.zeros(3)
            xi = xi / np.linalg.norm(xi) if np.linalg.norm(xi) > 1e-9 else _perp(zi)
            o[i], x[i] = foot, xi
            break
        zn, pn = z[i + 1], p[i + 1]
        c = np.cross(zi, zn)
        if np.linalg.norm(c) > 1e-9:  # skew or intersecting: the common normal is unique
            w = pn - pi
            # closest points pi + s zi and pn + t zn
            b = zi @ zn
            denom = 1.0 - b * b
            s = ((w @ zi) - b * (w @ zn)) / denom
            t = (b * (w @ zi) - (w @ zn)) / denom
            oi = pi + s * zi
            on = pn + t * zn
            if np.linalg.norm(on - oi) > 1e-9:
                xi = (on - oi) / np.linalg.norm(on - oi)
            else:
                xi = c / np.linalg.norm(c)
            o[i], x[i] = oi, xi
            meet = on
        else:  # parallel or collinear: keep d_i = 0 (origin where the previous normal meets)
            oi = foot
            w = (pn - oi) - ((pn - oi) @ zi) * zi
            if np.linalg.norm(w) > 1e-9:
                xi = w / np.linalg.norm(w)
            else:  # collinear: any perpendicular, the previous x when possible
                xi = x[i - 1] - (x[i - 1] @ zi) * zi if i > 0 else _perp(zi)
                xi = xi / np.linalg.norm(xi) if np.linalg.norm(xi) > 1e-9 else _perp(zi)
            o[i], x[i] = oi, xi
            meet = oi + w  # the normal from oi along xi meets axis i+1 there (oi itself if collinear)
    frames = []
    for i in range(n):
        F = np.eye(4)
        F[:3, 0] = x[i]
        F[:3, 2] = z[i]
        F[:3, 1] = np.cross(z[i], x[i])
        F[:3, 3] = o[i]
        frames.append(F)
    alpha, a, theta0, d = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
    prev = frames[0]  # frame 0 coincides with frame 1 at q = 0
    for i in range(n):
        xp, zp, op = prev[:3, 0], prev[:3, 2], prev[:3, 3]
        alpha[i] = math.atan2(np.cross(zp, z[i]) @ xp, zp @ z[i])
        a[i] = (o[i] - op) @ xp
        theta0[i] = math.atan2(np.cross(xp, x[i]) @ z[i], xp @ x[i])
        d[i] = (o[i] - op) @ z[i]
        prev = frames[i]
    base = frames[0].copy()
    tool = np.linalg.inv(frames[-1]) @ _trans(*ee)
    table = DHTable(_ro(alpha), _ro(a), _ro(theta0), _ro(d), _ro(base), _ro(tool))
    # Check: the D-H chain at q = 0 reproduces every zero-angle frame.
    T = table.base.copy()
    for i in range(n):
        T = T @ _dh_matrix(alpha[i], a[i], theta0[i], d[i])
        if not np.allclose(T, frames[i], atol=1e-10):
            raise KinematicsError(f"D-H derivation failed at joint {joints[i].name}")
    if not np.allclose((T @ table.tool)[:3, 3], ee, atol=1e-10):
        raise KinematicsError("D-H derivation failed at the end effector")
    return table


def _dh_matrix(alpha: float, a: float, theta: float, d: float) -> np.ndarray:
    ca, sa, ct, st = math.cos(alpha), math.sin(alpha), math.cos(theta), math.sin(theta)
    return np.array(
        [
            [ct, -st, 0.0, a],
            [st * ca, ct * ca, -sa, -sa * d],
            [st * sa, ct * sa, ca, ca * d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


#: The LTDM-Arm's modified D-H table, derived from ``arm.JOINTS`` at import.
DH: DHTable = derive_dh()


def _check_q(q) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    if q.shape != (arm.N_JOINTS,):
        raise KinematicsError(f"joint angles: expected shape ({arm.N_JOINTS},), got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise KinematicsError(f"joint angles must be finite, got {q}")
    return q


class _Chain:
    """Precomputed constants and reused buffers of :func:`link_frames` for one D-H table.

    The same scalar arithmetic as :func:`_dh_matrix` and the same BLAS products of (4, 4)
    C-contiguous operands as the plain loop (bit-identical results), with the joint-independent
    entries of the D-H matrices filled once and the frames written into one buffer. The buffers
    belong to one caller (no sharing between threads): :func:`ik_path` and :func:`ik_point` use
    one :meth:`clone` for their whole loop, the public functions a new clone per call.
    """

    #: flat offsets in a (4, 4) D-H matrix of its q-dependent entries, in the order of :meth:`frames`
    _VARYING = (0, 1, 4, 5, 8, 9)

    def __init__(self, dh: DHTable) -> None:
        n = arm.N_JOINTS
        self.base, self.tool = dh.base, dh.tool
        self.theta0 = [float(t) for t in dh.theta0]
        self.ca = [math.cos(a) for a in dh.alpha]
        self.sa = [math.sin(a) for a in dh.alpha]
        self._idx = np.array([16 * i + o for i in range(n) for o in self._VARYING])
        self._buffers(np.stack([_dh_matrix(dh.alpha[i], dh.a[i], dh.theta0[i], dh.d[i]) for i in range(n)]))
        # Gather of the Jacobian's inputs from the frames, (3, 2, 3, 7) (component rows r = 0..2,
        # joint columns i = 0..6): [0] the joint axes z_i at components (r+1, r+2) % 3, [1] the
        # origins o_i and [2] the hand p at components (r+2, r+1) % 3.
        r1 = (np.arange(3) + 1) % 3
        r2 = (np.arange(3) + 2) % 3
        i = np.arange(n)[None, None, :]
        col = np.stack([r1, r2])[:, :, None]  # (2, 3, 1)
        row = np.stack([r2, r1])[:, :, None]
        self._gather = np.stack(
            [
                16 * i + 4 * col + 2,
                16 * i + 4 * row + 3,
                np.broadcast_to(16 * n + 4 * row + 3, (2, 3, n)),
            ]
        )

    def _buffers(self, M: np.ndarray) -> None:
        self.M = M  # (7, 4, 4) D-H matrices, their q-dependent entries rewritten per call
        self._M_flat = M.reshape(-1)
        self._Ms = list(M)
        self.F = np.empty((arm.N_JOINTS + 1, 4, 4))
        *self._Fs_links, self._F_tool = self.F
        self._F_flat = self.F.reshape(-1)

    def clone(self) -> _Chain:
        """A chain of the same table with buffers of its own."""
        new = object.__new__(_Chain)
        new.__dict__.update(self.__dict__)
        new._buffers(self.M.copy())
        return new

    def frames(self, q: np.ndarray) -> np.ndarray:
        """The frames of finite q (7,) into :attr:`F` (the buffer, overwritten by the next call)."""
        vals: list[float] = []
        for t0, ca, sa, qi in zip(self.theta0, self.ca, self.sa, q.tolist(), strict=True):
            th = t0 + qi
            ct, st = math.cos(th), math.sin(th)
            vals += (ct, -st, st * ca, ct * ca, st * sa, ct * sa)
        self._M_flat[self._idx] = vals
        # ndarray.dot of two C-contiguous (4, 4) float64 arrays makes the cblas_dgemm call of
        # `@` (row-major, no transposes, the same dimensions and leading dimensions), for less.
        T = self.base
        for Mi, Fi in zip(self._Ms, self._Fs_links, strict=True):
            T = T.dot(Mi, Fi)
        T.dot(self.tool, self._F_tool)
        return self.F

    def jacobian_and_fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:func:`_jacobian_and_fk` of q (7,) float; raises KinematicsError if q is not finite."""
        if not math.isfinite(q.dot(q)):  # |q|^2 finite <=> all finite (else the exact check)
            _check_q(q)
        F = self.frames(q)
        G = self._F_flat[self._gather]
        # z x (p - o_i) by components: the differences, products and differences of the plain loop
        # (J[r] = z[r+1] d[r+2] - z[r+2] d[r+1]), each as one array operation
        zd = G[0] * (G[2] - G[1])
        return zd[0] - zd[1], F[-1, :3, 3].copy()


#: The chain of :data:`DH`: a template only, each user works on a :meth:`_Chain.clone`.
_DH_CHAIN = _Chain(DH)


def link_frames(q, dh: DHTable = DH) -> np.ndarray:
    """World poses (4x4) of the 7 link frames and the end effector, shape (8, 4, 4)."""
    q = _check_q(q)
    if dh is DH:
        return _DH_CHAIN.clone().frames(q)
    out = np.empty((arm.N_JOINTS + 1, 4, 4))
    T = dh.base
    for i in range(arm.N_JOINTS):
        T = T @ _dh_matrix(dh.alpha[i], dh.a[i], dh.theta0[i] + q[i], dh.d[i])
        out[i] = T
    out[-1] = T @ dh.tool
    return out


def fk_pose(q, dh: DHTable = DH) -> np.ndarray:
    """End-effector pose (4, 4) in the base frame at joint angles q (7,) rad."""
    return link_frames(q, dh)[-1]


def fk(q, dh: DHTable = DH) -> np.ndarray:
    """End-effector position (m), (3,), at joint angles q (7,) rad."""
    return link_frames(q, dh)[-1, :3, 3].copy()


def fk_batch(Q, dh: DHTable = DH) -> np.ndarray:
    """End-effector positions (N, 3) m at many postures Q (N, 7) rad (vectorised :func:`fk`)."""
    Q = np.asarray(Q, dtype=float)
    if Q.ndim != 2 or Q.shape[1] != arm.N_JOINTS:
        raise KinematicsError(f"joint angles: expected shape (N, {arm.N_JOINTS}), got {Q.shape}")
    if not np.all(np.isfinite(Q)):
        raise KinematicsError("joint angles must be finite")
    n = Q.shape[0]
    T = np.broadcast_to(dh.base, (n, 4, 4))
    for i in range(arm.N_JOINTS):
        th = dh.theta0[i] + Q[:, i]
        ct, st = np.cos(th), np.sin(th)
        ca, sa = math.cos(dh.alpha[i]), math.sin(dh.alpha[i])
        M = np.zeros((n, 4, 4))
        M[:, 0, 0], M[:, 0, 1], M[:, 0, 3] = ct, -st, dh.a[i]
        M[:, 1, 0], M[:, 1, 1], M[:, 1, 2], M[:, 1, 3] = st * ca, ct * ca, -sa, -sa * dh.d[i]
        M[:, 2, 0], M[:, 2, 1], M[:, 2, 2], M[:, 2, 3] = st * sa, ct * sa, ca, ca * dh.d[i]
        M[:, 3, 3] = 1.0
        T = T @ M
    return (T @ dh.tool)[:, :3, 3]


def jacobian(q, dh: DHTable = DH) -> np.ndarray:
    """Geometric position Jacobian dP/dq (m/rad), (3, 7): column i is z_i x (P - o_i)."""
    return _jacobian_and_fk(q, dh)[0]


def _jacobian_and_fk(q, dh: DHTable = DH) -> tuple[np.ndarray, np.ndarray]:
    """:func:`jacobian` (3, 7) and :func:`fk` (3,) of one posture, from one :func:`link_frames`."""
    if dh is DH:
        return _DH_CHAIN.clone().jacobian_and_fk(_check_q(q))
    F = link_frames(q, dh)
    p = F[-1, :3, 3]
    z = F[:-1, :3, 2].T  # (3, 7) joint axes
    d = (p - F[:-1, :3, 3]).T  # (3, 7) from each joint origin to the hand
    # z x d by components: the products and differences of np.cross, without its overhead.
    J = np.empty((3, arm.N_JOINTS))
    J[0] = z[1] * d[2] - z[2] * d[1]
    J[1] = z[2] * d[0] - z[0] * d[2]
    J[2] = z[0] * d[1] - z[1] * d[0]
    return J, p.copy()


def _reach() -> tuple[np.ndarray, float]:
    """The first joint's origin (3,) m and a bound (m) on the hand's distance from it.

    Each link is rigid, so the distance is at most the sum of the distances between
    successive joint origins and from the last to the hand (at any posture, with no limits).
    """
    F = link_frames(np.zeros(arm.N_JOINTS))
    points = np.vstack([F[:-1, :3, 3], F[-1, :3, 3]])
    return _ro(points[0]), float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


#: Where reaching is measured from (the shoulder, m) and how far the hand can be from it (m):
#: a target farther is out of reach whatever the joint ranges.
SHOULDER, REACH = _reach()


def joint_limit_cost(q) -> float:
    """H(q) = 1/(2n) sum(((q - mid) / range)^2): 0 at mid-range, 1/(8n) per joint at a limit."""
    r = (np.asarray(q, dtype=float) - arm.JOINT_MID) / (arm.JOINT_UPPER - arm.JOINT_LOWER)
    return float(0.5 * np.mean(r * r))


_JOINT_RANGE = _ro(arm.JOINT_UPPER - arm.JOINT_LOWER)


def joint_limit_gradient(q) -> np.ndarray:
    """Gradient of :func:`joint_limit_cost` (1/rad), (7,)."""
    rng = arm.JOINT_UPPER - arm.JOINT_LOWER
    return (np.asarray(q, dtype=float) - arm.JOINT_MID) / (rng * rng) / arm.N_JOINTS


def dls_inverse(J: np.ndarray, sigma_min: float = 0.02, lam_max: float = 0.02) -> np.ndarray:
    """Damped least-squares inverse (7, 3) of J (3, 7); the Moore-Penrose inverse when well conditioned.

    lambda^2 = lam_max^2 (1 - (s / sigma_min)^2) when the smallest singular value s < sigma_min, else 0.
    """
    if (
        _FAST_LINALG
        and type(J) is np.ndarray
        and J.dtype == _F8
        and J.shape == (3, arm.N_JOINTS)
        and J.flags.c_contiguous
    ):
        return _dls(J, sigma_min, lam_max)
    return _dls_inverse(J, sigma_min, lam_max)


def _dls_inverse(J: np.ndarray, sigma_min: float, lam_max: float) -> np.ndarray:
    s = np.linalg.svd(J, compute_uv=False)[-1]
    lam2 = lam_max * lam_max * (1.0 - (s / sigma_min) ** 2) if s < sigma_min else 0.0
    return J.T @ np.linalg.inv(J @ J.T + lam2 * np.eye(J.shape[0]))


class _LinalgFlag(ArithmeticError):
    """A floating-point flag raised in :func:`_dls_inverse_fast` (the plain code then decides)."""


def _raise_flag(err, flag):
    raise _LinalgFlag(err)


# np.linalg.svd(J, compute_uv=False) and np.linalg.inv(A) of float64 arrays are these gufuncs run
# under an errstate that turns their "invalid" flag into LinAlgError and ignores the others; the
# fast path calls them directly, both under one errstate, and leaves anything flagged to the plain
# code (same numbers, numpy's own error). Checked at import; without them everything runs plain.
_F8 = np.dtype(np.float64)
_ERRSTATE = dict(call=_raise_flag, invalid="call", over="ignore", divide="ignore", under="ignore")
_EYE3 = _ro(np.eye(3))
try:
    from numpy.linalg import _umath_linalg

    _svd_values = _umath_linalg.svd
    _inv = _umath_linalg.inv
except (ImportError, AttributeError):  # pragma: no cover - another numpy layout
    _FAST_LINALG = False
else:
    _FAST_LINALG = True


def _dls_inverse_fast(J: np.ndarray, sigma_min: float, lam_max: float) -> np.ndarray:
    """:func:`_dls_inverse` of a float64 (3, 7) J, bit for bit (raises _LinalgFlag on any FP flag)."""
    with np.errstate(**_ERRSTATE):
        s = _svd_values(J, signature="d->d")[-1]
        lam2 = lam_max * lam_max * (1.0 - (s / sigma_min) ** 2) if s < sigma_min else 0.0
        A = J.dot(J.T)  # the cblas_dsyrk call of matmul (a matrix times its transpose)
        A += lam2 * _EYE3 if lam2 else 0.0  # + 0 I: the same sums (and zero signs) as the plain code
        return J.T.dot(_inv(A, signature="d->d"))  # cblas_dgemm, J.T transposed, as matmul


def _dls(J: np.ndarray, sigma_min: float, lam_max: float) -> np.ndarray:
    """:func:`dls_inverse` of a float64 (3, 7) J."""
    try:
        return _dls_inverse_fast(J, sigma_min, lam_max)
    except _LinalgFlag:  # the plain code gives the same result or raises numpy's error
        return _dls_inverse(J, sigma_min, lam_max)


def _check_fast_linalg() -> bool:
    rng = np.random.default_rng(0)
    for _ in range(20):
        J = rng.standard_normal((3, arm.N_JOINTS))
        for sigma_min in (0.02, 10.0):
            try:
                same = np.array_equal(_dls_inverse_fast(J, sigma_min, 0.5), _dls_inverse(J, sigma_min, 0.5))
            except Exception:  # any failure: run plain
                return False
            if not same:
                return False
    return True


_FAST_LINALG = _FAST_LINALG and _check_fast_linalg()


@dataclass(frozen=True)
class IKConfig:
    """Settings of the redundancy-resolved CLIK (see module docs)."""

    k_p: float = 50.0  #: position error gain (1/s)
    k_null: float = 2.0  #: null-space joint-limit gain (rad^2/s, times the cost gradient)
    sigma_min: float = 0.02  #: singular value below which damping starts (m/rad)
    lam_max: float = 0.02  #: largest damping (m/rad)
    refine: int = 3  #: Newton corrections per sample (more, up to ``MAX_REFINE``, until converged)
    tol: float = 1e-4  #: largest accepted position error of a sample (m)
    margin: float = 0.0  #: joints must stay this far inside their ranges (rad)

    def __post_init__(self) -> None:
        for name in ("k_p", "k_null", "lam_max", "margin"):  # `not >= 0`: NaN is refused too
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise KinematicsError(f"IK setting {name} must be finite and >= 0, got {getattr(self, name)}")
        if not (math.isfinite(self.sigma_min) and self.sigma_min > 0):
            raise KinematicsError(f"IK setting sigma_min must be finite and > 0, got {self.sigma_min}")
        if isinstance(self.refine, bool) or not isinstance(self.refine, int) or self.refine < 0:
            raise KinematicsError(f"IK setting refine must be an integer >= 0, got {self.refine!r}")
        if not (math.isfinite(self.tol) and self.tol > 0):
            raise KinematicsError(f"IK tol must be finite and > 0, got {self.tol}")
        if not np.all(arm.JOINT_LOWER + self.margin < arm.JOINT_UPPER - self.margin):
            raise KinematicsError(f"IK margin {self.margin} rad leaves no room in some joint range")


#: Below this fraction of the path's peak hand speed the null-space term fades (module docs).
NULL_FADE = 0.1

#: Newton corrections a CLIK sample may take at most (``IKConfig.refine`` first, then more
#: while its error exceeds ``CONVERGED`` times ``IKConfig.tol``).
MAX_REFINE = 50
CONVERGED = 1e-3


def _null_step(q, J, Jp, cfg: IKConfig) -> np.ndarray:
    return (np.eye(arm.N_JOINTS) - Jp @ J) @ (-cfg.k_null * joint_limit_gradient(q))


#: Further start postures :func:`ik_point` tries when the first start fails (fixed seed).
IK_RESTARTS = 8


def ik_point(p_target, q0=None, cfg: IKConfig | None = None, iterations: int = 200) -> np.ndarray:
    """Joint angles (7,) reaching ``p_target`` (3,) m from ``q0`` (default mid-range).

    Damped Newton steps with the joint-limit null-space term, clipped to the joint ranges
    (``cfg.margin`` inside them). Clipping can hold a joint on its stop while the null-space term
    keeps pushing it there, and leave the point off; then the closest iterate is refined by
    Newton steps on the joints that are free to move (a joint on a stop that the step would push
    further is held), without the null-space term. If that start still ends in a local minimum,
    :data:`IK_RESTARTS` start postures drawn uniformly in the ranges (a fixed seed: the same
    answer every call) are tried in turn; the first that reaches the point is returned.

    Raises:
        KinematicsError: if no start reaches the target within ``cfg.tol`` (m) inside the ranges.
    """
    cfg = cfg or IKConfig()
    target = np.asarray(p_target, dtype=float)
    if target.shape != (3,) or not np.all(np.isfinite(target)):
        raise KinematicsError(f"IK target must be a finite (3,) point, got {p_target}")
    q = arm.JOINT_MID.copy() if q0 is None else _check_q(q0).copy()
    lo, hi = arm.JOINT_LOWER + cfg.margin, arm.JOINT_UPPER - cfg.margin
    q, err = _ik_from(target, np.clip(q, lo, hi), lo, hi, cfg, iterations)
    best = err
    if err > cfg.tol:
        starts = np.random.default_rng(0).uniform(lo, hi, (IK_RESTARTS, arm.N_JOINTS))
        for start in starts:
            q, err = _ik_from(target, start, lo, hi, cfg, iterations)
            best = min(best, err)
            if err <= cfg.tol:
                break
    if err > cfg.tol:
        raise KinematicsError(
            f"IK: point {target.tolist()} is not reachable inside the joint ranges "
            f"(error {best:.4g} m at best, from {1 + IK_RESTARTS} start postures)"
        )
    return q


def _ik_from(target, q, lo, hi, cfg: IKConfig, iterations: int) -> tuple[np.ndarray, float]:
    """One start of :func:`ik_point`: (q (7,) rad, position error m)."""
    jacobian_and_fk = _DH_CHAIN.clone().jacobian_and_fk
    best_q, best_err = q, math.inf
    for _ in range(iterations):
        J, x = jacobian_and_fk(q)
        e = target - x
        norm_e = float(np.linalg.norm(e))
        if norm_e < best_err:
            best_q, best_err = q, norm_e
        Jp = dls_inverse(J, cfg.sigma_min, max(cfg.lam_max, 0.05))
        q = np.clip(q + Jp @ e + 0.1 * _null_step(q, J, Jp, cfg), lo, hi)
        if norm_e < 1e-12:
            break
    err = float(np.linalg.norm(target - fk(q)))
    if err > cfg.tol:
        q = _clamped_newton(target, best_q, lo, hi, iterations)
        err = float(np.linalg.norm(target - fk(q)))
    return q, err


def _clamped_newton(
    target: np.ndarray, q: np.ndarray, lo: np.ndarray, hi: np.ndarray, iterations: int
) -> np.ndarray:
    """Least-squares Newton steps towards ``target`` (3,) m from ``q`` (7,) within [lo, hi] rad.

    A joint on a bound whose step points out of the range is held and the step is solved again
    on the others (an active set, up to 7 passes per step).
    """
    jacobian_and_fk = _DH_CHAIN.clone().jacobian_and_fk
    for _ in range(iterations):
        J, x = jacobian_and_fk(q)
        e = target - x
        if float(np.linalg.norm(e)) < 1e-12:
            break
        free = np.ones(arm.N_JOINTS, dtype=bool)
        step = np.zeros(arm.N_JOINTS)
        for _pass in range(arm.N_JOINTS):
            step[:] = 0.0
            step[free] = np.linalg.lstsq(J[:, free], e, rcond=None)[0]
            held = free & (((q <= lo) & (step < 0)) | ((q >= hi) & (step > 0)))
            if not held.any():
                break
            free &= ~held
            if not free.any():
                return q
        q = np.clip(q + step, lo, hi)
    return q


@dataclass(frozen=True)
class IKResult:
    """Joint path of a CLIK solve: q and qd (N, 7) (rad, rad/s), position error (N,) m; read-only."""

    q: np.ndarray
    qd: np.ndarray
    error: np.ndarray


def ik_path(
    p, dt: float, q0=None, cfg: IKConfig | None = None, pd=None, peak_speed: float | None = None
) -> IKResult:
    """Redundancy-resolved CLIK of a sampled path (paper eq. 11 with feedback and damping).

    Args:
        p: desired end-effector positions (N, 3) m, one per period ``dt`` (s).
        q0: start posture (7,); default: :func:`ik_point` of p[0] from mid-range.
        cfg: :class:`IKConfig`.
        pd: desired velocities (N, 3) m/s; default: central differences of ``p``.
        peak_speed: the whole path's peak hand speed (m/s) that the null-space fade is relative
            to (``NULL_FADE``); default the peak of ``pd`` (give it for a prefix of a path).
    Returns:
        :class:`IKResult`. It does not check the result (``trajectory.build`` does: ranges and ``cfg.tol``).
    """
    cfg = cfg or IKConfig()
    p = np.asarray(p, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 2:
        raise KinematicsError(f"path: expected (N >= 2, 3) positions, got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise KinematicsError("path positions must be finite")
    if not dt > 0:
        raise KinematicsError(f"dt must be > 0 s, got {dt}")
    pd = np.gradient(p, dt, axis=0) if pd is None else np.asarray(pd, dtype=float)
    if pd.shape != p.shape or not np.all(np.isfinite(pd)):
        raise KinematicsError(
            f"path velocities: expected finite (N, 3) = {p.shape} m/s, got shape {pd.shape}"
        )
    q = ik_point(p[0], q0, cfg) if q0 is None else _check_q(q0).copy()
    n = p.shape[0]
    speed = np.sqrt(np.einsum("ij,ij->i", pd, pd))
    peak = float(speed.max()) if peak_speed is None else float(peak_speed)
    if not (math.isfinite(peak) and peak >= 0):
        raise KinematicsError(f"peak_speed must be finite and >= 0 m/s, got {peak_speed}")
    x = np.minimum(speed / (NULL_FADE * peak), 1.0) if peak > 0 else np.zeros(n)
    fade = x * x * x * (10.0 + x * (6.0 * x - 15.0))  # smooth (C2) in x: no kink in the path's qdd
    Q = np.empty((n, arm.N_JOINTS))
    QD = np.empty((n, arm.N_JOINTS))
    err = np.empty(n)
    eye = np.eye(arm.N_JOINTS)
    # The plain loop with its per-call overhead taken out, bit for bit: one chain's buffers for
    # every Jacobian, dls_inverse without its checks, ndarray.dot for `@` (the same cblas calls
    # for these C-contiguous float64 operands), joint_limit_gradient's constants hoisted, and
    # |e| as sqrt(e . e), which is what np.linalg.norm computes for a vector.
    jacobian_and_fk = _DH_CHAIN.clone().jacobian_and_fk
    refine, sigma_min, lam_max, k_p, neg_k_null = cfg.refine, cfg.sigma_min, cfg.lam_max, cfg.k_p, -cfg.k_null
    rng2 = _JOINT_RANGE * _JOINT_RANGE
    conv2 = (cfg.tol * CONVERGED) ** 2
    mid, n_joints = arm.JOINT_MID, arm.N_JOINTS
    dls = _dls if _FAST_LINALG else _dls_inverse
    for k in range(n):
        if k:
            # predict with the CLIK velocity of the previous sample, then correct
            q = q + dt * QD[k - 1]
        pk = p[k]
        for _ in range(refine):
            J, x = jacobian_and_fk(q)
            Jp = dls(J, sigma_min, lam_max)
            q = q + Jp.dot(pk - x)
        J, x = jacobian_and_fk(q)
        Jp = dls(J, sigma_min, lam_max)
        e = pk - x
        # A coarse dt (a long prediction step) can leave more than `refine` corrections to go:
        # go on while they converge (each at least halves the error), so that only a point out of
        # reach fails the check; there the corrections stall at once and cost one more each.
        more, e2 = MAX_REFINE - refine, e.dot(e)
        while more > 0 and e2 > conv2:
            q_next = q + Jp.dot(e)
            J_next, x = jacobian_and_fk(q_next)
            e_next = pk - x
            e2_next = e_next.dot(e_next)
            if e2_next < e2:  # better: taken
                q, J, e = q_next, J_next, e_next
                Jp = dls(J, sigma_min, lam_max)
            if not e2_next < 0.25 * e2:  # stalled
                break
            e2 = e2_next
            more -= 1
        grad = (q - mid) / rng2 / n_joints  # joint_limit_gradient(q)
        qd = Jp.dot(pd[k] + k_p * e) + (eye - Jp.dot(J)).dot((neg_k_null * fade[k]) * grad)
        Q[k], QD[k], err[k] = q, qd, math.sqrt(e.dot(e))
    return IKResult(_ro(Q), _ro(QD), _ro(err))
