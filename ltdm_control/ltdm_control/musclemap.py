"""Joint-to-muscle map L(q) (paper eq. 12-14): muscle lengths and moment arms from joint angles.

The paper writes ``l_mt = L(q) q`` (eq. 12) and ``dl = -L(q) dq`` (eq. 13), with ``L`` a (15, 7)
"Jacobian" between joint and muscle space. Read literally, eq. 12 and eq. 13 disagree (sign, and
an affine offset is missing from eq. 12). We keep the content: muscle lengths are a function of
the joint angles, ``l(q)`` (15,) m, and the map of velocities is its Jacobian
``R(q) = dl/dq`` (15, 7) m/rad, so ``l_dot = R(q) q_dot``. The paper's ``L(q)`` is ``-R(q)`` by
eq. 13; the joint torques of cable tensions ``f`` (15,) N are ``tau = -R(q).T f``, from virtual
work (a pulling cable shortens its muscle: power ``-f . l_dot``), as MuJoCo's tendon actuators
give them. That is eq. 14 without its null-space term (which does not change the torques of
given tensions) but with the other sign: with ``L = -R``, eq. 14's ``tau = -L^T F`` would be
``+R^T f``, so eq. 13 and eq. 14 disagree in sign too.

Two sources:

* :class:`ModelMuscleMap` wraps a model object with ``muscle_lengths_at(q)`` (and optionally
  ``moment_arms_at(q)``), e.g. ``ltdm_sim.plant.ArmPlant`` (imported lazily by
  :meth:`ModelMuscleMap.from_sim`). The sign convention of the model's moment arms is checked
  against finite differences of its lengths at construction.
* :class:`TableMuscleMap` is the hardware's configured table: moment arms constant or
  polynomial in the joint angles, ``R[i, j](q) = sum_k C[i, j, k] (q_j - q_ref_j)^k``, and lengths
  its exact integral from reference lengths ``l_ref`` at ``q_ref``. The default is
  ``arm.nominal_moment_arm_matrix()`` with ``arm.MUSCLE_LENGTH_AT_ZERO`` at q = 0.
  :meth:`TableMuscleMap.fit` identifies such a table from any length model (least squares).
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from ltdm_msgs_py import arm

from . import ControlError


class MuscleMapError(ControlError):
    """A joint-to-muscle map that is inconsistent or is given bad joint angles."""


def _ro(x) -> np.ndarray:
    arr = np.array(x, dtype=float)
    arr.setflags(write=False)
    return arr


def _q(q) -> np.ndarray:
    arr = np.asarray(q, dtype=float)
    if arr.shape != (arm.N_JOINTS,):
        raise MuscleMapError(f"joint angles: expected shape ({arm.N_JOINTS},), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise MuscleMapError(f"joint angles must be finite, got {arr}")
    return arr


def _path(q, qd) -> tuple[np.ndarray, np.ndarray]:
    """A joint path q, qd as float arrays of shape (N, 7) (MuscleMapError otherwise)."""
    q = np.asarray(q, dtype=float)
    qd = np.asarray(qd, dtype=float)
    if q.ndim != 2 or q.shape[1] != arm.N_JOINTS or qd.shape != q.shape:
        raise MuscleMapError(
            f"path: expected q and qd of shape (N, {arm.N_JOINTS}), got {q.shape}, {qd.shape}"
        )
    return q, qd


class MuscleMap(ABC):
    """Muscle lengths ``l(q)`` (15,) m and moment-arm matrix ``R(q) = dl/dq`` (15, 7) m/rad."""

    @abstractmethod
    def lengths(self, q) -> np.ndarray:
        """Muscle-tendon lengths (m), (15,), at joint angles q (7,) rad."""

    @abstractmethod
    def moment_arms(self, q) -> np.ndarray:
        """dl/dq (m/rad), (15, 7), at joint angles q (7,) rad."""

    def torques(self, q, tension) -> np.ndarray:
        """Joint torques (N m), (7,), of cable tensions (N), (15,): ``-R(q).T @ f``."""
        return -self.moment_arms(q).T @ np.asarray(tension, dtype=float)

    def path(self, q, qd) -> tuple[np.ndarray, np.ndarray]:
        """Muscle lengths y (N, 15) m and velocities yd (N, 15) m/s along a joint path q, qd (N, 7)."""
        q, qd = _path(q, qd)
        y = np.empty((q.shape[0], arm.N_MUSCLES))
        yd = np.empty_like(y)
        for k in range(q.shape[0]):
            y[k], R = self._lengths_and_moment_arms(q[k])
            yd[k] = R @ qd[k]
        return y, yd

    def lengths_and_moment_arms(self, q) -> tuple[np.ndarray, np.ndarray]:
        """(:meth:`lengths` (15,) m, :meth:`moment_arms` (15, 7) m/rad) at joint angles q (7,) rad."""
        return self._lengths_and_moment_arms(q)

    def _lengths_and_moment_arms(self, q) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`lengths` and :meth:`moment_arms` at one posture (subclasses may share work)."""
        return self.lengths(q), self.moment_arms(q)


class TableMuscleMap(MuscleMap):
    """Configured moment-arm table, constant or polynomial in q.

    Args:
        coeffs: (15, 7) constant dl/dq (m/rad), or (15, 7, K) polynomial coefficients
            ``C[i, j, k]`` of ``(q_j - q_ref_j)^k`` (m/rad^(k+1)).
            Default ``arm.nominal_moment_arm_matrix()``.
        l_ref: muscle lengths (m) at ``q_ref``, (15,). Default ``arm.MUSCLE_LENGTH_AT_ZERO``.
        q_ref: reference posture (rad), (7,). Default zeros.
    """

    def __init__(self, coeffs=None, l_ref=None, q_ref=None):
        C = arm.nominal_moment_arm_matrix() if coeffs is None else np.asarray(coeffs, dtype=float)
        if C.ndim == 2:
            C = C[:, :, None]
        if C.ndim != 3 or C.shape[:2] != (arm.N_MUSCLES, arm.N_JOINTS) or C.shape[2] < 1:
            raise MuscleMapError(f"moment-arm table: expected (15, 7) or (15, 7, K), got {C.shape}")
        l_ref = arm.MUSCLE_LENGTH_AT_ZERO if l_ref is None else np.asarray(l_ref, dtype=float)
        q_ref = np.zeros(arm.N_JOINTS) if q_ref is None else np.asarray(q_ref, dtype=float)
        if l_ref.shape != (arm.N_MUSCLES,) or q_ref.shape != (arm.N_JOINTS,):
            raise MuscleMapError(
                f"moment-arm table: l_ref (15,) and q_ref (7,), got {l_ref.shape}, {q_ref.shape}"
            )
        for name, v in (("coeffs", C), ("l_ref", l_ref), ("q_ref", q_ref)):
            if not np.all(np.isfinite(v)):
                raise MuscleMapError(f"moment-arm table: {name} must be finite")
        if np.any(l_ref <= 0.0):
            raise MuscleMapError("moment-arm table: reference lengths must be > 0 m")
        self.coeffs = _ro(C)
        self.l_ref = _ro(l_ref)
        self.q_ref = _ro(q_ref)
        self._K = C.shape[2]
        self._int = _ro(C / np.arange(1, self._K + 1))  # integral coefficients of powers k+1

    def _powers(self, q):
        dq = _q(q) - self.q_ref
        return dq[:, None] ** np.arange(self._K + 1)  # (7, K+1)

    def lengths(self, q) -> np.ndarray:
        P = self._powers(q)
        return self.l_ref + np.einsum("ijk,jk->i", self._int, P[:, 1:])

    def moment_arms(self, q) -> np.ndarray:
        P = self._powers(q)
        return np.einsum("ijk,jk->ij", self.coeffs, P[:, :-1])

    def path(self, q, qd) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised :meth:`MuscleMap.path`."""
        q = np.asarray(q, dtype=float)
        qd = np.asarray(qd, dtype=float)
        if q.ndim != 2 or q.shape[1] != arm.N_JOINTS or qd.shape != q.shape:
            raise MuscleMapError(f"path: expected q and qd of shape (N, 7), got {q.shape}, {qd.shape}")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd))):
            raise MuscleMapError("path: joint angles and velocities must be finite")
        P = (q - self.q_ref)[:, :, None] ** np.arange(self._K + 1)  # (N, 7, K+1)
        y = self.l_ref + np.einsum("ijk,njk->ni", self._int, P[:, :, 1:])
        R = np.einsum("ijk,njk->nij", self.coeffs, P[:, :, :-1])
        return y, np.einsum("nij,nj->ni", R, qd)

    @classmethod
    def from_config(cls, cfg: dict) -> TableMuscleMap:
        """From a mapping with optional keys ``coeffs`` (15x7 or 15x7xK lists), ``l_ref``, ``q_ref``."""
        unknown = set(cfg) - {"coeffs", "l_ref", "q_ref"}
        if unknown:
            raise MuscleMapError(f"moment-arm table config: unknown keys {sorted(unknown)}")
        return cls(cfg.get("coeffs"), cfg.get("l_ref"), cfg.get("q_ref"))

    @classmethod
    def fit(
        cls, lengths_at, degree: int = 3, n_samples: int = 400, q_ref=None, seed: int = 0
    ) -> TableMuscleMap:
        """Least-squares table of polynomial degree ``degree`` (in the moment arm) fitted to ``lengths_at``.

        The lengths are modelled as separable in the joints (each muscle's length is a sum of
        per-joint polynomials), sampled uniformly inside the joint ranges.
        """
        if degree < 0 or n_samples < (degree + 1) * arm.N_JOINTS + 1:
            raise MuscleMapError("fit: need degree >= 0 and enough samples")
        q_ref = arm.JOINT_MID if q_ref is None else _q(q_ref)
        rng = np.random.default_rng(seed)
        Q = rng.uniform(arm.JOINT_LOWER, arm.JOINT_UPPER, size=(n_samples, arm.N_JOINTS))
        L = np.array([np.asarray(lengths_at(q), dtype=float) for q in Q])
        K = degree + 1
        dQ = Q - q_ref
        # columns: 1, then dq_j^(k+1) for every joint j and k = 0..degree
        A = np.concatenate([np.ones((n_samples, 1))] + [dQ ** (k + 1) for k in range(K)], axis=1)
        sol, *_ = np.linalg.lstsq(A, L, rcond=None)
        l_ref = sol[0]
        C = np.zeros((arm.N_MUSCLES, arm.N_JOINTS, K))
        for k in range(K):
            C[:, :, k] = sol[1 + k * arm.N_JOINTS : 1 + (k + 1) * arm.N_JOINTS].T * (k + 1)
        return cls(C, l_ref, q_ref)


class ModelMuscleMap(MuscleMap):
    """The map of a model object (``muscle_lengths_at(q)`` and optionally ``moment_arms_at(q)``).

    Args:
        model: e.g. an ``ltdm_sim.plant.ArmPlant``.
        fd_step: joint step (rad) of the central differences used when the model gives no
            moment arms, and of the sign check.
    Raises:
        MuscleMapError: if the model's lengths have the wrong shape, or its moment arms match
            neither +dl/dq nor -dl/dq of its lengths.
    """

    def __init__(self, model, fd_step: float = 1e-6):
        if not callable(getattr(model, "muscle_lengths_at", None)):
            raise MuscleMapError(f"{type(model).__name__} has no muscle_lengths_at(q)")
        self.model = model
        self.fd_step = float(fd_step)
        self._sign = 0.0
        q = arm.JOINT_MID.copy()
        l0 = np.asarray(model.muscle_lengths_at(q), dtype=float)
        if l0.shape != (arm.N_MUSCLES,) or not np.all(np.isfinite(l0)):
            raise MuscleMapError(f"model lengths: expected finite shape ({arm.N_MUSCLES},), got {l0.shape}")
        if callable(getattr(model, "moment_arms_at", None)):
            R_model = np.asarray(model.moment_arms_at(q), dtype=float)
            if R_model.shape == (arm.N_JOINTS, arm.N_MUSCLES):
                raise MuscleMapError("model moment_arms_at returns (7, 15); expected (15, 7)")
            if R_model.shape != (arm.N_MUSCLES, arm.N_JOINTS):
                raise MuscleMapError(f"model moment arms: expected (15, 7), got {R_model.shape}")
            R_fd = self._fd(q)
            tol = 1e-4 * max(1.0, float(np.abs(R_fd).max()))
            if np.allclose(R_model, R_fd, atol=tol):
                self._sign = 1.0
            elif np.allclose(-R_model, R_fd, atol=tol):
                self._sign = -1.0
            else:
                raise MuscleMapError("model moment arms agree with neither +dl/dq nor -dl/dq of its lengths")

    @classmethod
    def from_sim(cls, **plant_kwargs) -> ModelMuscleMap:
        """The map of ``ltdm_sim.plant.ArmPlant(**plant_kwargs)`` (ltdm_sim imported lazily)."""
        try:
            from ltdm_sim.plant import ArmPlant
        except ImportError as exc:
            raise MuscleMapError(f"ltdm_sim is not available: {exc}") from exc
        return cls(ArmPlant(**plant_kwargs))

    def _fd(self, q):
        h = self.fd_step
        R = np.empty((arm.N_MUSCLES, arm.N_JOINTS))
        for j in range(arm.N_JOINTS):
            e = np.zeros(arm.N_JOINTS)
            e[j] = h
            lp = np.asarray(self.model.muscle_lengths_at(q + e), dtype=float)
            lm = np.asarray(self.model.muscle_lengths_at(q - e), dtype=float)
            R[:, j] = (lp - lm) / (2.0 * h)
        return R

    def lengths(self, q) -> np.ndarray:
        return np.array(self.model.muscle_lengths_at(_q(q)), dtype=float)

    def moment_arms(self, q) -> np.ndarray:
        q = _q(q)
        if self._sign:
            return self._sign * np.asarray(self.model.moment_arms_at(q), dtype=float)
        return self._fd(q)

    #: rows per call of the model's ``lengths_and_moment_arms_path`` in :meth:`path`
    PATH_CHUNK = 2048

    def path(self, q, qd) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`MuscleMap.path`, posing the model a chunk of rows per call when it can.

        With a model's ``lengths_and_moment_arms_path(Q, lengths, moment_arms)`` (e.g.
        ``ArmPlant``) the same poses are made in a loop of the model's and ``yd`` is one batched
        ``matmul`` per chunk: the same matrix-vector products as the plain loop, bit for bit.
        """
        bulk = getattr(self.model, "lengths_and_moment_arms_path", None)
        if bulk is None or not self._sign:
            return super().path(q, qd)
        q, qd = _path(q, qd)
        finite = np.isfinite(q)
        if not finite.all():
            _q(q[np.flatnonzero(~finite.all(axis=1))[0]])  # the plain loop's error at that row
        n = q.shape[0]
        y = np.empty((n, arm.N_MUSCLES))
        yd = np.empty_like(y)
        R = np.empty((min(n, self.PATH_CHUNK), arm.N_MUSCLES, arm.N_JOINTS))
        for a in range(0, n, self.PATH_CHUNK):
            b = min(n, a + self.PATH_CHUNK)
            Rc = R[: b - a]
            bulk(q[a:b], y[a:b], Rc)
            np.multiply(Rc, self._sign, out=Rc)  # self._sign * R of each row
            np.matmul(Rc, qd[a:b, :, None], out=yd[a:b, :, None])  # R @ qd[k] of each row
        return y, yd

    def _lengths_and_moment_arms(self, q) -> tuple[np.ndarray, np.ndarray]:
        both = getattr(self.model, "lengths_and_moment_arms_at", None)
        if both is None or not self._sign:
            return super()._lengths_and_moment_arms(q)
        length, R = both(_q(q))  # one pose of the model for both
        return np.array(length, dtype=float), self._sign * np.asarray(R, dtype=float)
