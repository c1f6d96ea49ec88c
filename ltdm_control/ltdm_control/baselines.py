"""Baseline controllers with the common Controller interface (paper section 5.1, 2).

* :class:`NonlinearPid`: joint-space PID with Han's nonlinear error term
  ``fal(e, alpha, delta)`` (a gain that rises for small errors and saturates
  the growth for large ones), a clamped integrator, the antagonistic
  distribution of the torque onto cables (pretension plus one-sided pull,
  :class:`~ltdm_control.controller.TorqueDistributor`) and the muscle model's
  inverse (tension -> excitation). No model of the arm.
* :class:`Cmc`: computed muscle control (Thelen and Anderson 2003): PD-corrected
  desired joint accelerations taken a look-ahead T ahead, MuJoCo inverse
  dynamics (``mj_inverse`` on a scratch MjData of the configured model),
  static optimisation of activations under bounds (``lsq_linear`` with an
  activation-squared penalty) through the muscle forces at the measured
  lengths (tension linear in activation between ``a = 0`` and ``a = 1``) and
  the moment arms. Runs every ``period`` (10 ms as in OpenSim's CMC) and holds.
* :class:`PTypeIlc`: Arimoto's P-type ILC on the muscle lengths,
  ``u_{k+1}(t) = Q[u_k(t) + Gamma e_k(t + d)]``, with an optional fixed
  low-gain feedback ``-k_fb e`` (dy/du < 0, hence the sign).

The muscle model is passed as ``muscles`` (an ``ltdm_control.muscle.HillMuscles``
or anything with ``activation_for_tension(tension, l_mt)`` and
``equilibrium_tension(a, l_mt)``). ``moment_arms`` is a callable q (7,) ->
R (15, 7) (e.g. the plant's ``moment_arms_at``); default the nominal table.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
from ltdm_msgs_py.params import ParameterError

from ltdm_msgs_py import arm

from . import ControlError
from .controller import Controller, TorqueDistributor, check_q_cutoff, check_trajectory, drain, fill_gap
from .controller_params import CMC_PARAMS, PID_PARAMS, PILC_PARAMS, section
from .ddilc import (
    FINGERPRINT_KEYS,
    FingerprintCache,
    describe_fingerprint,
    feedforward_update,
    feedforward_update_steps,
    same_trajectory,
)

_NOMINAL_R = arm.nominal_moment_arm_matrix()


def _validated(pset, prefix: str, params: dict | None) -> dict:
    raw = {(k if k.startswith(prefix + ".") else f"{prefix}.{k}"): v for k, v in (params or {}).items()}
    try:
        return section(pset.validate(raw), prefix)
    except ParameterError as exc:
        raise ControlError(f"{prefix} parameters: {exc}") from exc


def fal(e: np.ndarray, alpha: float, delta: float) -> np.ndarray:
    """Han's nonlinear gain function, element-wise.

    ``|e|^alpha sign(e)`` outside ``|e| <= delta``, linear ``e / delta^(1-alpha)``
    inside (continuous at delta). alpha in (0, 1]: small errors get a higher
    gain than a linear term, large ones a lower one.
    """
    e = np.asarray(e, dtype=float)
    a = np.abs(e)
    return np.where(a > delta, np.sign(e) * a**alpha, e / delta ** (1.0 - alpha))


def _moment_arms(fn, q: np.ndarray) -> np.ndarray:
    """R (15, 7) m/rad at the measured ``q`` (7,) rad, taken at ``q`` within the joint ranges.

    An arm driven into a stop overshoots it (up to ~0.08 rad at the wrist under full tensions);
    past the stops the model's tendons wrap the other way and their moment arms flip sign
    (ltdm_sim.model, "Muscles"), which would turn the baseline's distribution around. At a stop
    the arm's geometry is the stop's.
    """
    if fn is None:
        return _NOMINAL_R
    return np.asarray(fn(np.clip(q, arm.JOINT_LOWER, arm.JOINT_UPPER)), dtype=float)


class NonlinearPid(Controller):
    """Joint-space nonlinear PID with antagonistic distribution (see module docs).

    ``tau = kp fal(e) + ki int(fal(e)) + kd de/dt`` (7,) N m, e = q_d - q (rad),
    de/dt = qd_d - qd (rad/s); the gain kp applies at the knee |e| = delta
    (fal is scaled by delta^(1-alpha) so kp is in N m/rad there).
    """

    name = "pid"

    def __init__(self, params: dict | None = None, *, muscles, moment_arms=None) -> None:
        super().__init__()
        self.p = _validated(PID_PARAMS, "pid", params)
        self.muscles = muscles
        self.moment_arms = moment_arms
        self.dist = TorqueDistributor(self.p["baseline_tension"])
        self._scale = self.p["delta"] ** (1.0 - self.p["alpha"])

    def begin_trial(self, k: int, trajectory: Any) -> None:
        check_trajectory(trajectory, ("q",))
        self.dt = float(trajectory.dt)
        self.qd = np.asarray(trajectory.q, dtype=float)
        self.qd_dot = np.gradient(self.qd, self.dt, axis=0)
        self.integ = np.zeros(arm.N_JOINTS)
        self.k = k

    def torque(self, i: int, q: np.ndarray, qdot: np.ndarray) -> np.ndarray:
        """The PID joint torque (7,) N m at sample i."""
        p = self.p
        e = self.qd[i] - q
        fe = fal(e, p["alpha"], p["delta"]) * self._scale
        dt = self.dt * self._periods  # the time since the previous step (> dt after late periods)
        self.integ = np.clip(self.integ + p["ki"] * fe * dt, -p["i_limit"], p["i_limit"])
        tau = p["kp"] * fe + self.integ + p["kd"] * (self.qd_dot[i] - qdot)
        return np.clip(tau, -p["tau_limit"], p["tau_limit"])

    _periods = 1

    def step_across(self, i0: int, i: int, measurement: Any) -> np.ndarray:
        """:meth:`step` at sample ``i``; the integrator integrates the ``i - i0`` periods since ``i0``."""
        self._periods = max(i - i0, 1)
        try:
            return self.step(i, measurement)
        finally:
            self._periods = 1

    def step(self, i: int, measurement: Any) -> np.ndarray:
        q = np.asarray(measurement.q)
        tau = self.torque(i, q, np.asarray(measurement.qd))
        f = self.dist.tensions(tau, _moment_arms(self.moment_arms, q))
        u = self.muscles.activation_for_tension(f, np.asarray(measurement.muscle_length))
        return np.clip(u, self.p["u_floor"], 1.0)

    def end_trial(self, n_steps: int | None = None) -> dict[str, Any]:
        """Close trial ``k``; ``n_steps`` given: a trial cut short after them, which does not
        count (the next trial is ``k`` again), as for the learning controllers."""
        k = self.iteration
        if n_steps is None:
            self.iteration += 1
        return {"iteration": k, "integrator_norm": float(np.linalg.norm(self.integ))}


class Cmc(Controller):
    """Computed muscle control (see module docs).

    Args:
        params: ``cmc.*`` values.
        muscles: the muscle model (force per activation at a length).
        model: the MuJoCo model used for inverse dynamics (the sim's, or a
            configured model of the hardware).
        moment_arms: callable q -> R (15, 7) m/rad.
    """

    name = "cmc"

    def __init__(self, params: dict | None = None, *, muscles, model, moment_arms=None) -> None:
        super().__init__()
        import mujoco

        self.p = _validated(CMC_PARAMS, "cmc", params)
        self.muscles = muscles
        self.model = model
        self.data = mujoco.MjData(model)
        self.moment_arms = moment_arms
        self._mj_inverse = mujoco.mj_inverse

    def begin_trial(self, k: int, trajectory: Any) -> None:
        n = check_trajectory(trajectory, ("q",))
        self.dt = float(trajectory.dt)
        self.qd = np.asarray(trajectory.q, dtype=float)
        self.qd_dot = np.gradient(self.qd, self.dt, axis=0)
        self.qd_ddot = np.gradient(self.qd_dot, self.dt, axis=0)
        self.n = n
        self.ahead = int(round(self.p["lookahead"] / self.dt))
        self.every = max(1, int(round(self.p["period"] / self.dt)))
        self.u = None
        self.k = k
        self.residual = 0.0

    def desired_acceleration(self, i: int, q: np.ndarray, qdot: np.ndarray) -> np.ndarray:
        """PD-corrected desired joint accelerations (7,) rad/s^2, the desired state T ahead."""
        j = min(i + self.ahead, self.n - 1)
        p = self.p
        return self.qd_ddot[j] + p["kv"] * (self.qd_dot[j] - qdot) + p["kp"] * (self.qd[j] - q)

    def inverse_dynamics(self, q: np.ndarray, qdot: np.ndarray, qacc: np.ndarray) -> np.ndarray:
        """Joint torques (7,) N m the muscles must make for qacc at (q, qdot)."""
        d = self.data
        d.qpos[: arm.N_JOINTS] = q
        d.qvel[: arm.N_JOINTS] = qdot
        d.qacc[:] = 0.0
        d.qacc[: arm.N_JOINTS] = qacc
        self._mj_inverse(self.model, d)
        return d.qfrc_inverse[: arm.N_JOINTS].copy()

    def static_optimisation(self, tau: np.ndarray, q: np.ndarray, length: np.ndarray) -> np.ndarray:
        """Activations (15,) in [u_floor, 1] whose tensions best make ``tau`` (7,) N m.

        min |-R^T (f0 + diag(f1 - f0) a) - tau|^2 + w |a|^2 (torques in N m);
        f0, f1 the muscle model's tension at a = 0, 1 at the measured lengths.
        """
        from scipy.optimize import lsq_linear

        R = _moment_arms(self.moment_arms, q)
        f0 = np.asarray(self.muscles.equilibrium_tension(np.zeros(arm.N_MUSCLES), length), dtype=float)
        f1 = np.asarray(self.muscles.equilibrium_tension(np.ones(arm.N_MUSCLES), length), dtype=float)
        A = -R.T * (f1 - f0)  # (7, 15)
        b = tau + R.T @ f0
        w = np.sqrt(self.p["weight"]) * np.max(np.abs(A))
        A_aug = np.vstack([A, w * np.eye(arm.N_MUSCLES)])
        b_aug = np.concatenate([b, np.zeros(arm.N_MUSCLES)])
        res = lsq_linear(A_aug, b_aug, bounds=(self.p["u_floor"], 1.0), method="bvls")
        self.residual = float(np.linalg.norm(A @ res.x - b))
        return res.x

    def step_across(self, i0: int, i: int, measurement: Any) -> np.ndarray:
        """:meth:`step` at sample ``i``; if the samples skipped since ``i0`` held a recompute, now."""
        if i // self.every != i0 // self.every:
            self.u = None
        return self.step(i, measurement)

    def step(self, i: int, measurement: Any) -> np.ndarray:
        if self.u is None or i % self.every == 0:
            q = np.asarray(measurement.q)
            qdot = np.asarray(measurement.qd)
            tau = self.inverse_dynamics(q, qdot, self.desired_acceleration(i, q, qdot))
            self.u = self.static_optimisation(tau, q, np.asarray(measurement.muscle_length))
        return self.u

    def end_trial(self, n_steps: int | None = None) -> dict[str, Any]:
        """Close trial ``k``; ``n_steps`` given: cut short, not counted (see NonlinearPid)."""
        k = self.iteration
        if n_steps is None:
            self.iteration += 1
        return {"iteration": k, "last_residual_Nm": self.residual}


class PTypeIlc(Controller):
    """Arimoto's P-type ILC on the 15 muscle lengths (see module docs).

    Args:
        params: ``pilc.*`` values.
        baseline: optional callable trajectory -> u0 (N, 15) (static start).

    Its learned u_ff belongs to one trajectory, as DDILC's u_f: a saved state carries the
    trajectory's fingerprint (``ddilc.trajectory_fingerprint``), and a loaded one is checked
    against the trajectory of the next :meth:`prepare` or :meth:`begin_trial` (ControlError on
    another; an older state without it is refused if its length differs).
    """

    name = "pilc"

    def __init__(self, params: dict | None = None, *, baseline=None) -> None:
        super().__init__()
        self.p = _validated(PILC_PARAMS, "pilc", params)
        self.baseline = baseline
        self.u_ff: np.ndarray | None = None
        self._fp: dict[str, np.ndarray] | None = None  # the trajectory u_ff was learned on
        self._fingerprint = FingerprintCache()
        self._unchecked = False  # a loaded u_ff not yet checked against a trajectory

    def _check_loaded(self, trajectory: Any) -> None:
        if not self._unchecked:
            return
        fp = self._fingerprint(trajectory)
        fresh = "; to start afresh reset the learning, or choose another experiment.state_file"
        if self._fp is None and self.u_ff is not None and len(self.u_ff) != int(fp["trajectory_samples"]):
            raise ControlError(
                f"pilc: the loaded u_ff has {len(self.u_ff)} samples and no record of its trajectory, "
                f"and this trajectory has {describe_fingerprint(fp)}: it was learned on another{fresh}"
            )
        if self._fp is not None and not same_trajectory(self._fp, fp):
            raise ControlError(
                f"pilc: the loaded state was learned on another trajectory "
                f"({describe_fingerprint(self._fp)}) than this one ({describe_fingerprint(fp)}){fresh}"
            )
        self._unchecked = False

    def prepare(self, trajectory: Any) -> None:
        """Check a loaded state against ``trajectory`` and hash it, before the trial's first period."""
        check_trajectory(trajectory, ("y",))
        check_q_cutoff(self.p["q_cutoff"], float(trajectory.dt))  # not after a whole trial
        self._check_loaded(trajectory)
        self._fingerprint(trajectory)

    def begin_trial(self, k: int, trajectory: Any) -> None:
        n = check_trajectory(trajectory, ("y",))
        self._check_loaded(trajectory)
        self._fp = self._fingerprint(trajectory)
        self.dt = float(trajectory.dt)
        self.yd = np.asarray(trajectory.y, dtype=float)
        if self.u_ff is None or self.u_ff.shape[0] != n:
            if self.p["baseline"] == "static" and self.baseline is not None:
                self.u_ff = np.clip(
                    np.asarray(self.baseline(trajectory), dtype=float), self.p["u_floor"], 1.0
                )
            else:
                self.u_ff = np.full((n, arm.N_MUSCLES), self.p["u_floor"])
        self.e_log = np.zeros((n, arm.N_MUSCLES))
        self.n = n
        self.k = k

    def step(self, i: int, measurement: Any) -> np.ndarray:
        e = self.yd[i] - np.asarray(measurement.muscle_length)
        self.e_log[i] = e
        return np.clip(self.u_ff[i] - self.p["k_fb"] * e, self.p["u_floor"], 1.0)

    def step_across(self, i0: int, i: int, measurement: Any) -> np.ndarray:
        """:meth:`step`; the error record across the samples without a measurement linear."""
        u = self.step(i, measurement)
        fill_gap((self.e_log,), i0, i)
        return u

    def end_trial(self, n_steps: int | None = None) -> dict[str, Any]:
        return drain(self.end_trial_steps(n_steps, pieces=False))

    def end_trial_steps(self, n_steps: int | None = None, *, pieces: bool = True) -> Iterator[None]:
        """:meth:`end_trial` as a generator: with ``pieces``, one piece per muscle (the same numbers)."""
        n = self.n if n_steps is None else int(n_steps)
        err = np.abs(self.e_log[:n])
        stats = {
            "iteration": self.iteration,
            "y_error_mean_mm": float(err.mean() * 1e3) if n else float("nan"),
        }
        if n == self.n:
            p = self.p
            args = (self.u_ff, self.e_log, p["gamma"], p["lead"])
            kw = dict(q_cutoff=p["q_cutoff"], q_order=p["q_order"], dt=self.dt, lower=p["u_floor"])
            if pieces:
                self.u_ff = yield from feedforward_update_steps(*args, **kw)
            else:
                self.u_ff = feedforward_update(*args, **kw)
            self.iteration += 1
        return stats

    def state_dict(self) -> dict[str, np.ndarray]:
        u = self.u_ff if self.u_ff is not None else np.zeros((0, arm.N_MUSCLES))
        state = {"u_f": np.array(u), "iteration": np.array(self.iteration, dtype=np.int64)}
        if self.u_ff is not None and self._fp is not None:
            state.update({k: np.array(v) for k, v in self._fp.items()})
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        present = [k for k in FINGERPRINT_KEYS if k in state]
        if present and len(present) != len(FINGERPRINT_KEYS):
            raise ControlError(
                f"pilc: state has {', '.join(present)} but not all of {', '.join(FINGERPRINT_KEYS)}"
            )
        super().load_state_dict(state)
        u = np.asarray(state.get("u_f", np.zeros((0, arm.N_MUSCLES))), dtype=float)
        if u.ndim != 2 or u.shape[1] != arm.N_MUSCLES:
            raise ControlError(f"pilc state u_f must be (N, 15), got {u.shape}")
        self.u_ff = u.copy() if u.shape[0] else None
        self._fp = {k: np.asarray(state[k]) for k in FINGERPRINT_KEYS} if present else None
        self._unchecked = self.u_ff is not None

    def reset_learning(self) -> None:
        super().reset_learning()
        self.u_ff = None
        self._fp = None
        self._unchecked = False
