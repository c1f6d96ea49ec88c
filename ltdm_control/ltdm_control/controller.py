"""The common interface of every controller of the arm, and shared helpers.

A controller turns measurements into muscle excitations ``u`` in [0, 1],
shape (15,). The experiment lifecycle is the same for all of them:

* ``begin_trial(k, trajectory)``: trial (iteration) ``k`` of a repeated task
  starts; ``trajectory`` holds the desired path (duck-typed: attributes ``t``
  (N,) s, ``p`` (N, 3) m, ``q`` (N, 7) rad, ``y`` (N, 15) m desired muscle
  lengths, ``yd`` (N, 15) m/s, ``dt`` s).
* ``step(i, measurement) -> u``: sample ``i`` (0..N-1); ``measurement`` is
  duck-typed with ``q``, ``qd`` (7,), ``muscle_length``, ``muscle_velocity``,
  ``tension`` (15,), ``ee_pos`` (3,). Called at the control rate; cheap.
* ``step_across(i0, i, measurement) -> u``: sample ``i`` when the samples
  strictly between ``i0`` (the previous step) and ``i`` had no measurement
  (late control periods of a real-time caller). By default just ``step(i, m)``;
  controllers with per-sample records or increments override it.
* ``end_trial() -> dict``: per-trial statistics; learning controllers update
  their learned state here (the iteration-axis update of ILC).
* ``state_dict()`` / ``load_state_dict()`` and ``save(path)`` / ``load(path)``
  (``.npz``): the learned state (feed-forward, estimates, iteration count).
* ``reset_learning()``: forget everything learned.

The helpers below are shared by DDILC and the baselines: the antagonistic
distribution of joint torques onto cable tensions, a static (gravity-holding)
activation baseline along a joint path, and a zero-phase low-pass filter.
"""

from __future__ import annotations

import abc
import functools
import os
import zipfile
import zlib
from collections.abc import Iterator
from typing import Any

import numpy as np

from ltdm_msgs_py import arm

from . import ControlError

N_MUSCLES = arm.N_MUSCLES
N_JOINTS = arm.N_JOINTS


class Controller(abc.ABC):
    """Measurements in, excitations out (see the module docs for the lifecycle).

    Subclasses set ``name`` and implement ``begin_trial``, ``step``,
    ``end_trial`` and, if they learn, ``state_dict``/``load_state_dict``/
    ``reset_learning``.
    """

    name: str = "controller"

    def __init__(self) -> None:
        self.iteration = 0
        self._trial_open = False

    @abc.abstractmethod
    def begin_trial(self, k: int, trajectory: Any) -> None:
        """Prepare trial ``k`` on ``trajectory``."""

    @abc.abstractmethod
    def step(self, i: int, measurement: Any) -> np.ndarray:
        """Excitations (15,) in [0, 1] for sample ``i``."""

    def step_across(self, i0: int, i: int, measurement: Any) -> np.ndarray:
        """:meth:`step` at sample ``i`` after samples ``i0 < s < i`` had no measurement."""
        return self.step(i, measurement)

    @abc.abstractmethod
    def end_trial(self) -> dict[str, Any]:
        """Close the trial: learning update and per-trial statistics.

        The session calls ``end_trial(n_steps=n)`` for a trial cut short after ``n`` samples
        (a pause, a stop, a lost trial) where the method takes ``n_steps``: such a trial must
        change no learned state and not count (``iteration`` stays, the trial is repeated).
        Every controller of :data:`~ltdm_control.session.CONTROLLERS` takes it.
        """

    def end_trial_steps(self) -> Iterator[None]:
        """:meth:`end_trial` in pieces: a generator whose ``return`` value is its statistics.

        A learning controller's update of a 60 s trial takes tens of ms, longer than a
        hardware driver waits for the next command (``command_timeout_s``). The controller
        node's session runs one piece per control period while it holds the arm
        (``ExperimentSession(spread_learning=True)``); drained at once it is exactly
        :meth:`end_trial`. This default does the whole update in one piece.
        """
        return self.end_trial()
        yield  # pragma: no cover - makes this a generator

    def state_dict(self) -> dict[str, np.ndarray]:
        """The learned state as named arrays (copies)."""
        return {"iteration": np.array(self.iteration, dtype=np.int64)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a learned state made by :meth:`state_dict`."""
        if "iteration" not in state:
            raise ControlError(f"{self.name}: state has no 'iteration' entry")
        self.iteration = int(np.asarray(state["iteration"]))

    def reset_learning(self) -> None:
        """Forget the learned state."""
        self.iteration = 0

    def save(self, path: str | os.PathLike) -> None:
        """Write :meth:`state_dict` to ``path`` (numpy ``.npz`` format, at exactly that path).

        Written to a temporary file next to it, then renamed over it: a crash mid-write leaves
        the previous state, never half a file.
        """
        state = self.state_dict()
        state["controller"] = np.array(self.name)
        path = os.fspath(path)
        tmp = f"{path}.tmp"
        with open(tmp, "wb") as fh:  # a file object: numpy would append ".npz" to a bare name
            np.savez(fh, **state)
        os.replace(tmp, path)

    def load(self, path: str | os.PathLike) -> None:
        """Read a state written by :meth:`save` (checks the controller kind)."""
        state = read_state(path, who=self.name)
        if "controller" not in state:
            raise ControlError(
                f"{path}: not a learned state of {self.name!r} (the archive has no 'controller' entry)"
            )
        kind = str(state.pop("controller"))
        if kind != self.name:
            raise ControlError(f"{path}: state of controller {kind!r}, not {self.name!r}")
        self.load_state_dict(state)


def check_state_target(path: str | os.PathLike) -> None:
    """Refuse, before a run, a learned-state path :meth:`Controller.save` could not write.

    ``save`` writes a temporary file next to ``path``, then renames it over it: the folder must
    exist and be writable, and ``path`` must not be a folder.

    Raises:
        ControlError: naming ``experiment.state_file``, the path and what is wrong.
    """
    p = os.fspath(path)
    what = f"experiment.state_file {p}"
    if os.path.isdir(p):
        raise ControlError(f"{what} is a folder: give a file path")
    folder = os.path.dirname(p) or "."
    if not os.path.exists(folder):
        raise ControlError(f"{what}: the folder {folder} does not exist")
    if not os.path.isdir(folder):
        raise ControlError(f"{what}: {folder} is not a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ControlError(f"{what}: the folder {folder} is not writable")


#: The first bytes of a zip archive (an ``.npz`` file) with at least one member.
_ZIP_MAGIC = b"PK\x03\x04"


def read_state(
    path: str | os.PathLike, who: str = "", keys: tuple[str, ...] | None = None
) -> dict[str, np.ndarray]:
    """The named arrays of a learned-state file written by :meth:`Controller.save` (only
    those of ``keys`` that it holds, where given: a look at its ``controller`` need not read
    a per-sample estimate of a hundred megabytes).

    Raises:
        ControlError: naming the file and what is wrong with it (missing, a folder, empty,
            truncated, not an ``.npz`` archive, an entry numpy cannot read without pickle).
    """
    path = os.fspath(path)
    head = f"{who}: " if who else ""
    what = f"{head}cannot read learned state {path}"
    try:
        with open(path, "rb") as fh:
            magic = fh.read(len(_ZIP_MAGIC))
    except OSError as exc:
        raise ControlError(f"{what}: {exc.strerror or exc}") from None
    if not magic:
        raise ControlError(f"{what}: the file is empty (not an .npz archive)")
    if magic != _ZIP_MAGIC:
        raise ControlError(f"{what}: not an .npz archive (another kind of file)")
    try:
        with np.load(path, allow_pickle=False) as f:
            return {k: f[k] for k in f.files if keys is None or k in keys}
    except (zipfile.BadZipFile, EOFError, zlib.error) as exc:
        why = "" if str(exc) in ("", "File is not a zip file") else f": {exc}"
        raise ControlError(f"{what}: not a complete .npz archive (truncated or damaged{why})") from None
    except (OSError, ValueError) as exc:
        raise ControlError(f"{what}: {exc}") from None


def check_trajectory(trajectory: Any, need: tuple[str, ...] = ("y",)) -> int:
    """Check the arrays a controller needs and return the sample count N."""
    try:
        n = len(trajectory.t)
        dt = float(trajectory.dt)
    except (AttributeError, TypeError) as exc:
        raise ControlError(f"trajectory lacks t/dt: {exc}") from exc
    if n < 2 or not dt > 0:
        raise ControlError(f"trajectory needs >= 2 samples and dt > 0, got N={n}, dt={dt}")
    widths = {"y": N_MUSCLES, "yd": N_MUSCLES, "q": N_JOINTS, "p": 3}
    for name in need:
        a = np.asarray(getattr(trajectory, name, None))
        if a.shape != (n, widths[name]):
            raise ControlError(f"trajectory.{name}: expected shape ({n}, {widths[name]}), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ControlError(f"trajectory.{name} holds non-finite values")
    return n


def fill_gap(records: tuple[np.ndarray, ...], i0: int, i1: int) -> None:
    """Rows ``i0 < i < i1`` of each record (N, m), in place: linear between rows ``i0`` and ``i1``.

    For per-sample logs across samples that had no measurement (``Controller.step_across``).
    """
    if i1 - i0 < 2 or i0 < 0:
        return
    w = (np.arange(1, i1 - i0) / (i1 - i0))[:, None]
    for r in records:
        r[i0 + 1 : i1] = (1.0 - w) * r[i0] + w * r[i1]


def drain(pieces: Iterator[None]) -> Any:
    """Run a generator of pieces (``Controller.end_trial_steps``) to its end; its return value."""
    while True:
        try:
            next(pieces)
        except StopIteration as done:
            return done.value


@functools.lru_cache(maxsize=32)
def _butter_sos(order: int, wn: float) -> np.ndarray:
    """Butterworth low-pass of ``order`` at ``wn`` (of Nyquist), as second-order sections (read-only)."""
    from scipy.signal import butter

    sos = butter(order, wn, output="sos")
    sos.setflags(write=False)
    return sos


def zero_phase_lowpass(x: np.ndarray, cutoff: float, dt: float, order: int = 2) -> np.ndarray:
    """Zero-phase Butterworth low-pass along axis 0 (the Q-filter of ILC).

    Args:
        x: signal, shape (N,) or (N, m).
        cutoff: -3 dB frequency (Hz) of each pass; <= 0 returns a copy.
        dt: sample period (s).
        order: Butterworth order of each (forward and backward) pass.

    Returns:
        The filtered signal, same shape (forward-backward, so no phase lag;
        edges padded by reflection).
    """
    from scipy.signal import sosfiltfilt

    x = np.asarray(x, dtype=float)
    if cutoff <= 0:
        return x.copy()
    check_q_cutoff(cutoff, dt)
    nyq = 0.5 / dt
    sos = _butter_sos(int(order), float(cutoff / nyq)).copy()  # scipy wants it writable
    padlen = min(x.shape[0] - 1, 3 * (2 * order + 1) * 10)
    return sosfiltfilt(sos, x, axis=0, padlen=padlen)


def check_q_cutoff(cutoff: float, dt: float) -> None:
    """ControlError unless a Q-filter cut-off ``cutoff`` (Hz; <= 0: none) is below the Nyquist
    frequency of the sample period ``dt`` (s). Learning controllers check it when they are
    prepared for a trajectory, not first in the update after a whole trial."""
    nyq = 0.5 / dt
    if cutoff > 0 and cutoff >= nyq:
        raise ControlError(
            f"Q-filter cut-off {cutoff:g} Hz is not below the Nyquist frequency {nyq:g} Hz "
            f"of the {dt * 1e3:g} ms control period"
        )


class TorqueDistributor:
    """Joint torques -> cable tensions by one-sided pull on top of a pretension.

    Each cable can only pull. For every joint j, all its muscles carry the
    pretension ``f_pre``; the torque still needed, ``tau_j`` minus the net
    torque of the pretensions, is produced by the muscles whose pull has
    the sign of that torque only (agonists for positive, antagonists for
    negative), with the least-squares split ``extra_i = need_j a_i / sum a^2``
    over that group (``a_i`` the torque per newton of muscle i, N m/N).

    The torque of tensions f (15,) N is ``-R.T @ f`` with ``R = dl/dq``
    (15, 7) m/rad, the convention of ``ltdm_msgs_py.arm``.
    """

    def __init__(self, pretension: np.ndarray | float = arm.PRETENSION) -> None:
        self.joint = np.asarray(arm.MUSCLE_JOINT)
        self.f_pre = np.broadcast_to(np.asarray(pretension, dtype=float), (N_MUSCLES,)).copy()
        if np.any(self.f_pre < arm.MIN_TENSION) or np.any(self.f_pre > arm.MAX_TENSION):
            raise ControlError("pretension outside [MIN_TENSION, MAX_TENSION]")
        self._rows = np.arange(N_MUSCLES)

    def tensions(self, tau: np.ndarray, R: np.ndarray | None = None) -> np.ndarray:
        """Tensions (15,) N, clipped to the cable limits, for joint torques tau (7,) N m.

        ``R`` (15, 7) is the moment-arm matrix at the current posture
        (default: the nominal one).
        """
        if R is None:
            R = _NOMINAL_R
        a = -R[self._rows, self.joint]
        pre_torque = np.bincount(self.joint, a * self.f_pre, minlength=N_JOINTS)
        need = np.asarray(tau, dtype=float) - pre_torque
        need_m = need[self.joint]
        sel = (a * need_m) > 0.0
        denom = np.bincount(self.joint, np.where(sel, a * a, 0.0), minlength=N_JOINTS)
        denom_m = denom[self.joint]
        extra = np.where(sel, need_m * a / np.where(denom_m > 0, denom_m, 1.0), 0.0)
        return np.clip(self.f_pre + extra, arm.MIN_TENSION, arm.MAX_TENSION)


_NOMINAL_R = arm.nominal_moment_arm_matrix()
_NOMINAL_R.setflags(write=False)


def gravity_torques(model: Any, q: np.ndarray, data: Any = None) -> np.ndarray:
    """Joint torques (7,) N m that hold the posture(s) ``q`` still against gravity.

    Uses MuJoCo inverse dynamics (``mj_inverse`` with zero velocity and
    acceleration) on a scratch ``MjData`` of ``model``; q is (7,) or (N, 7)
    and the result has the same shape. Only the first 7 dofs are set (the
    arm's joints come first in the model, as ltdm_sim builds it).
    """
    import mujoco

    q = np.asarray(q, dtype=float)
    single = q.ndim == 1
    qs = np.atleast_2d(q)
    if qs.shape[1] != N_JOINTS:
        raise ControlError(f"gravity_torques: q must have {N_JOINTS} columns, got {qs.shape}")
    d = data if data is not None else mujoco.MjData(model)
    out = np.empty_like(qs)
    for n, qn in enumerate(qs):
        d.qpos[:N_JOINTS] = qn
        d.qvel[:] = 0.0
        d.qacc[:] = 0.0
        mujoco.mj_inverse(model, d)
        out[n] = d.qfrc_inverse[:N_JOINTS]
    return out[0] if single else out


class StaticBaseline:
    """Static co-contraction baseline: activations (N, 15) that hold gravity along a path.

    For samples of the desired joint path (every ``every``-th, linearly
    interpolated in between), the holding torque (gravity and payload) is
    distributed onto the cables on top of the pretension ``pretension`` N by
    :class:`TorqueDistributor`, and the muscle model's static inverse turns
    the tensions into activations at the desired muscle lengths. The
    pretension sets the co-contraction level that the muscle-length outputs
    cannot observe (see ``ltdm_control.ddilc``).

    Args:
        muscles: has ``activation_for_tension(tension (15,) N, l_mt (15,) m)``.
        holding_torque: callable q (7,) -> tau (7,) N m (e.g. the plant's
            ``holding_torque_at``, or ``lambda q: gravity_torques(model, q)``).
        moment_arms: callable q (7,) -> R (15, 7) m/rad, or None (nominal).
        pretension: N, scalar or (15,). u_floor: smallest activation.
        every: sub-sampling of the path.
    """

    def __init__(self, muscles, holding_torque, moment_arms=None, *, pretension=8.0, u_floor=0.02, every=10):
        self.muscles = muscles
        self.holding_torque = holding_torque
        self.moment_arms = moment_arms
        self.dist = TorqueDistributor(pretension)
        self.u_floor = float(u_floor)
        self.every = max(1, int(every))

    def __call__(self, trajectory: Any) -> np.ndarray:
        n = check_trajectory(trajectory, ("q", "y"))
        q = np.asarray(trajectory.q, dtype=float)
        y = np.asarray(trajectory.y, dtype=float)
        idx = np.unique(np.r_[np.arange(0, n, self.every), n - 1])
        us = np.empty((idx.size, N_MUSCLES))
        for j, i in enumerate(idx):
            R = _NOMINAL_R if self.moment_arms is None else self.moment_arms(q[i])
            f = self.dist.tensions(self.holding_torque(q[i]), R)
            us[j] = self.muscles.activation_for_tension(f, y[i])
        out = np.empty((n, N_MUSCLES))
        for c in range(N_MUSCLES):
            out[:, c] = np.interp(np.arange(n), idx, us[:, c])
        return np.clip(out, self.u_floor, 1.0)
