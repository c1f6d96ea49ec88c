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
  corrected by a few Newton iterations so the path is tracked to ~1e-9 m.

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


def link_frames(q, dh: DHTable = DH) -> np.ndarray:
    """World poses (4x4) of the 7 link frames and the end effector, shape (8, 4, 4)."""
    q = _check_q(q)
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


def joint_limit_cost(q) -> float:
    """H(q) = 1/(2n) sum(((q - mid) / range)^2): 0 at mid-range, 1/(8n) per joint at a limit."""
    r = (np.asarray(q, dtype=float) - arm.JOINT_MID) / (arm.JOINT_UPPER - arm.JOINT_LOWER)
    return float(0.5 * np.mean(r * r))


def joint_limit_gradient(q) -> np.ndarray:
    """Gradient of :func:`joint_limit_cost` (1/rad), (7,)."""
    rng = arm.JOINT_UPPER - arm.JOINT_LOWER
    return (np.asarray(q, dtype=float) - arm.JOINT_MID) / (rng * rng) / arm.N_JOINTS


def dls_inverse(J: np.ndarray, sigma_min: float = 0.02, lam_max: float = 0.02) -> np.ndarray:
    """Damped least-squares inverse (7, 3) of J (3, 7); the Moore-Penrose inverse when well conditioned.

    lambda^2 = lam_max^2 (1 - (s / sigma_min)^2) when the smallest singular value s < sigma_min, else 0.
    """
    s = np.linalg.svd(J, compute_uv=False)[-1]
    lam2 = lam_max * lam_max * (1.0 - (s / sigma_min) ** 2) if s < sigma_min else 0.0
    return J.T @ np.linalg.inv(J @ J.T + lam2 * np.eye(J.shape[0]))


@dataclass(frozen=True)
class IKConfig:
    """Settings of the redundancy-resolved CLIK (see module docs)."""

    k_p: float = 50.0  #: position error gain (1/s)
    k_null: float = 2.0  #: null-space joint-limit gain (rad^2/s, times the cost gradient)
    sigma_min: float = 0.02  #: singular value below which damping starts (m/rad)
    lam_max: float = 0.02  #: largest damping (m/rad)
    refine: int = 3  #: Newton corrections per sample
    tol: float = 1e-4  #: largest accepted position error of a sample (m)
    margin: float = 0.0  #: joints must stay this far inside their ranges (rad)

    def __post_init__(self) -> None:
        if self.k_p < 0 or self.k_null < 0 or self.sigma_min <= 0 or self.lam_max < 0 or self.refine < 0:
            raise KinematicsError(f"bad IK settings {self}")
        if not self.tol > 0:
            raise KinematicsError("IK tol must be > 0")


def _null_step(q, J, Jp, cfg: IKConfig) -> np.ndarray:
    return (np.eye(arm.N_JOINTS) - Jp @ J) @ (-cfg.k_null * joint_limit_gradient(q))


def ik_point(p_target, q0=None, cfg: IKConfig | None = None, iterations: int = 200) -> np.ndarray:
    """Joint angles (7,) reaching ``p_target`` (3,) m from ``q0`` (default mid-range).

    Damped Newton steps with the joint-limit null-space term; clipped to the joint ranges.

    Raises:
        KinematicsError: if the target is not reached within ``cfg.tol``.
    """
    cfg = cfg or IKConfig()
    target = np.asarray(p_target, dtype=float)
    if target.shape != (3,) or not np.all(np.isfinite(target)):
        raise KinematicsError(f"IK target must be a finite (3,) point, got {p_target}")
    q = arm.JOINT_MID.copy() if q0 is None else _check_q(q0).copy()
    lo, hi = arm.JOINT_LOWER + cfg.margin, arm.JOINT_UPPER - cfg.margin
    for _ in range(iterations):
        J, x = _jacobian_and_fk(q)
        e = target - x
        Jp = dls_inverse(J, cfg.sigma_min, max(cfg.lam_max, 0.05))
        q = np.clip(q + Jp @ e + 0.1 * _null_step(q, J, Jp, cfg), lo, hi)
        if np.linalg.norm(e) < 1e-12:
            break
    err = float(np.linalg.norm(target - fk(q)))
    if err > cfg.tol:
        raise KinematicsError(
            f"IK: point {target.tolist()} is not reachable inside the joint ranges (error {err:.4g} m)"
        )
    return q


@dataclass(frozen=True)
class IKResult:
    """Joint path of a CLIK solve: q and qd (N, 7) (rad, rad/s), position error (N,) m; read-only."""

    q: np.ndarray
    qd: np.ndarray
    error: np.ndarray


def ik_path(p, dt: float, q0=None, cfg: IKConfig | None = None, pd=None) -> IKResult:
    """Redundancy-resolved CLIK of a sampled path (paper eq. 11 with feedback and damping).

    Args:
        p: desired end-effector positions (N, 3) m, one per period ``dt`` (s).
        q0: start posture (7,); default: :func:`ik_point` of p[0] from mid-range.
        cfg: :class:`IKConfig`.
        pd: desired velocities (N, 3) m/s; default: central differences of ``p``.
    Returns:
        :class:`IKResult`. It does not check the result: see :func:`check_path`.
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
    q = ik_point(p[0], q0, cfg) if q0 is None else _check_q(q0).copy()
    n = p.shape[0]
    Q = np.empty((n, arm.N_JOINTS))
    QD = np.empty((n, arm.N_JOINTS))
    err = np.empty(n)
    eye = np.eye(arm.N_JOINTS)
    for k in range(n):
        if k:
            # predict with the CLIK velocity of the previous sample, then correct
            q = q + dt * QD[k - 1]
        for _ in range(cfg.refine):
            J, x = _jacobian_and_fk(q)
            Jp = dls_inverse(J, cfg.sigma_min, cfg.lam_max)
            q = q + Jp @ (p[k] - x)
        J, x = _jacobian_and_fk(q)
        Jp = dls_inverse(J, cfg.sigma_min, cfg.lam_max)
        e = p[k] - x
        qd = Jp @ (pd[k] + cfg.k_p * e) + (eye - Jp @ J) @ (-cfg.k_null * joint_limit_gradient(q))
        Q[k], QD[k], err[k] = q, qd, np.linalg.norm(e)
    return IKResult(_ro(Q), _ro(QD), _ro(err))
