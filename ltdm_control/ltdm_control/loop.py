"""The closed loop of one trial, the return to the start posture, and a repeated experiment.

Per control period (the controller cannot tell a sim from the hardware):

    measurement m(i) -> controller.step(i, m) -> u (15,) in [0, 1]
      -> HillMuscles.step(u, m.muscle_length, m.muscle_velocity) -> tension (15,) N
      -> clip to [arm.MIN_TENSION, arm.MAX_TENSION] -> plant.step(tension) -> m(i + 1)

``plant`` is duck-typed: ``step(tension) -> measurement`` (and ``reset(q0)`` for
the sim's reset). The reported error is the end-effector distance
``|p_d(i) - ee_pos(i)|`` (m inside, mm in the summaries).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import numpy as np

from ltdm_msgs_py import arm

from . import ControlError
from .controller import Controller, check_trajectory

_LO = np.asarray(arm.MIN_TENSION)
_HI = np.asarray(arm.MAX_TENSION)


@dataclass
class TrialResult:
    """Per-step record of one trial (sample i = the measurement the controller saw at step i).

    Attributes:
        k: iteration index.
        t: time (s), (N,).
        ee_error: |p_d - ee_pos| (m), (N,).
        ee: measured end-effector position (m), (N, 3).
        q: joint angles (rad), (N, 7).
        y: measured muscle lengths (m), (N, 15).
        u: excitations (1), (N, 15).
        tension: commanded tensions after clipping (N), (N, 15).
        stats: the controller's end-of-trial statistics.
    """

    k: int
    t: np.ndarray
    ee_error: np.ndarray
    ee: np.ndarray
    q: np.ndarray
    y: np.ndarray
    u: np.ndarray
    tension: np.ndarray
    stats: dict = field(default_factory=dict)

    @property
    def mean_error_mm(self) -> float:
        """Mean end-effector error (mm)."""
        return float(self.ee_error.mean() * 1e3)

    @property
    def rms_error_mm(self) -> float:
        """RMS end-effector error (mm)."""
        return float(np.sqrt(np.mean(self.ee_error**2)) * 1e3)

    @property
    def max_error_mm(self) -> float:
        """Largest end-effector error (mm)."""
        return float(self.ee_error.max() * 1e3)

    def summary(self) -> dict[str, float]:
        """Iteration summary (mm): k, mean, rms, max error."""
        return {
            "k": self.k,
            "mean_mm": self.mean_error_mm,
            "rms_mm": self.rms_error_mm,
            "max_mm": self.max_error_mm,
        }


def run_trial(
    plant: Any,
    controller: Controller,
    muscles: Any,
    trajectory: Any,
    k: int,
    on_step: Callable[[int, Any, np.ndarray, np.ndarray], None] | None = None,
    *,
    measurement: Any = None,
) -> TrialResult:
    """Run trial ``k`` of ``trajectory`` in closed loop and return its record.

    Args:
        plant: ``step(tension (15,) N) -> measurement``.
        controller: any :class:`Controller`.
        muscles: ``reset(l_mt, a0)`` and ``step(u, l_mt, v_mt) -> tension``.
        trajectory: desired path (``t``, ``p`` (N, 3) m, ``q``, ``y``, ``dt``).
        on_step: optional ``on_step(i, measurement, u, tension)`` per step
            (recording, publishing); keep it cheap.
        measurement: the current measurement (the arm at the start posture);
            default ``plant.reset(trajectory.q[0])`` (sim only).

    The Hill model starts each trial in static equilibrium at the measured
    lengths with its activation equal to the first excitation.
    """
    n = check_trajectory(trajectory, ("p",))
    p_d = np.asarray(trajectory.p, dtype=float)
    m = measurement if measurement is not None else plant.reset(np.asarray(trajectory.q, dtype=float)[0])
    controller.begin_trial(k, trajectory)
    ee_err = np.empty(n)
    ee = np.empty((n, 3))
    qs = np.empty((n, arm.N_JOINTS))
    ys = np.empty((n, arm.N_MUSCLES))
    us = np.empty((n, arm.N_MUSCLES))
    fs = np.empty((n, arm.N_MUSCLES))
    t = np.empty(n)
    step_c = controller.step
    step_m = muscles.step
    step_p = plant.step
    clip = np.clip
    done = 0
    try:
        for i in range(n):
            u = step_c(i, m)
            if i == 0:
                muscles.reset(m.muscle_length, u)
            f = clip(step_m(u, m.muscle_length, m.muscle_velocity), _LO, _HI)
            t[i] = m.t
            e = m.ee_pos
            ee[i] = e
            d = p_d[i] - e
            ee_err[i] = np.sqrt(d @ d)
            qs[i] = m.q
            ys[i] = m.muscle_length
            us[i] = u
            fs[i] = f
            if on_step is not None:
                on_step(i, m, u, f)
            m = step_p(f)
            done = i + 1
    finally:
        if done < n:
            _close(controller, done)
    stats = controller.end_trial()
    res = TrialResult(k, t, ee_err, ee, qs, ys, us, fs, stats)
    res.last_measurement = m
    return res


def _close(controller: Controller, done: int) -> None:
    """End a trial cut short without a learning update (where the controller supports it)."""
    try:
        controller.end_trial(n_steps=done)
    except TypeError:
        controller.end_trial()


def min_jerk(q_from: np.ndarray, q_to: np.ndarray, duration: float, dt: float) -> np.ndarray:
    """Minimum-jerk joint path (N, 7) rad from q_from to q_to in ``duration`` s."""
    n = max(2, int(round(duration / dt)) + 1)
    s = np.linspace(0.0, 1.0, n)
    b = 10 * s**3 - 15 * s**4 + 6 * s**5
    return q_from + b[:, None] * (np.asarray(q_to) - q_from)


def return_to_start(
    plant: Any,
    q0: np.ndarray,
    *,
    mode: str = "reset",
    muscles: Any = None,
    measurement: Any = None,
    duration: float = 2.0,
    settle_time: float = 1.0,
    tol: float = 0.01,
    pid_params: dict | None = None,
    moment_arms=None,
    dt: float = arm.CONTROL_PERIOD,
) -> Any:
    """Bring the arm back to the start posture ``q0`` (rad, (7,)) between trials.

    Modes:
        ``"reset"``: ``plant.reset(q0)`` (the sim only).
        ``"move"``: a gentle move, for the hardware (and the sim): a
            minimum-jerk joint path from the current posture to q0 in
            ``duration`` s, tracked by the nonlinear PID baseline through the
            muscle model, then holding q0 until every joint is within ``tol``
            rad and 10 * tol rad/s of rest or ``settle_time`` s have passed.
            Needs ``muscles`` and the current ``measurement``.

    Returns:
        The measurement at the start posture.

    Raises:
        ControlError: unknown mode, or the move did not reach q0 within tol.
    """
    q0 = np.asarray(q0, dtype=float)
    if mode == "reset":
        return plant.reset(q0)
    if mode != "move":
        raise ControlError(f"return_to_start: mode must be 'reset' or 'move', got {mode!r}")
    if muscles is None or measurement is None:
        raise ControlError("return_to_start(mode='move') needs muscles and the current measurement")
    from .baselines import NonlinearPid

    path = min_jerk(np.asarray(measurement.q, dtype=float), q0, duration, dt)
    hold = int(round(settle_time / dt))
    q_path = np.vstack([path, np.repeat(q0[None], hold, axis=0)])
    traj = SimpleNamespace(t=np.arange(len(q_path)) * dt, q=q_path, dt=dt)
    pid = NonlinearPid(pid_params, muscles=muscles, moment_arms=moment_arms)
    pid.begin_trial(-1, traj)
    m = measurement
    for i in range(len(q_path)):
        u = pid.step(i, m)
        if i == 0:
            muscles.reset(m.muscle_length, u)
        m = plant.step(np.clip(muscles.step(u, m.muscle_length, m.muscle_velocity), _LO, _HI))
        if i >= len(path) and np.all(np.abs(m.q - q0) < tol) and np.all(np.abs(m.qd) < 10 * tol):
            return m
    if not np.all(np.abs(m.q - q0) < tol):
        raise ControlError(f"return_to_start: posture error {np.abs(m.q - q0).max():.4f} rad above {tol} rad")
    return m


def run_experiment(
    plant: Any,
    controller: Controller,
    muscles: Any,
    trajectory: Any,
    iterations: int,
    *,
    return_mode: str = "reset",
    on_trial: Callable[[TrialResult], None] | None = None,
    **return_kwargs,
) -> list[TrialResult]:
    """``iterations`` trials, each from the start posture, learning between trials.

    Returns the list of :class:`TrialResult` (one per iteration).
    """
    if iterations < 1:
        raise ControlError(f"iterations must be >= 1, got {iterations}")
    q0 = np.asarray(trajectory.q, dtype=float)[0]
    results = []
    m = None
    for k in range(iterations):
        if return_mode == "reset" or m is None:
            m = plant.reset(q0) if return_mode == "reset" or m is None else m
        else:
            m = return_to_start(plant, q0, mode=return_mode, measurement=m, muscles=muscles, **return_kwargs)
        r = run_trial(plant, controller, muscles, trajectory, k, measurement=m)
        m = r.last_measurement
        results.append(r)
        if on_trial is not None:
            on_trial(r)
    return results
