"""Repeated trials of one controller on a sim plant, every step kept in memory (tests, studies).

A thin layer over the experiment lifecycle that ``ltdm run`` and ``controller_node`` share
(:class:`ltdm_control.session.ExperimentSession`, driven by
:func:`ltdm_control.session.drive`): the same start of each trial, the same Hill model
between controller and cables, the same tension limits and error. Only the recorder differs:
instead of an MCAP file, each trial's steps are kept as arrays (:class:`TrialResult`).

``plant`` is duck-typed as ``drive`` needs it: ``step(tension) -> measurement`` and
``reset(q0, keep_time=True)``. The reported error is the end-effector distance
``|p_d(i) - ee_pos(i)|`` (m inside, mm in the summaries).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import ControlError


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
        tension: commanded tensions after clipping to the cable limits (N), (N, 15).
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


class _MemoryRecorder:
    """The recorder interface of :class:`ExperimentSession`, keeping each trial's steps as arrays."""

    _FIELDS = ("q", "length", "activation", "command", "ee", "ee_desired")

    def __init__(self) -> None:
        self.trials: list[dict[str, np.ndarray]] = []
        self._rows: dict[str, list] | None = None

    def begin_iteration(self, k: int, t: float, *, t_ns: int | None = None) -> None:
        self._rows = {"t": [], **{f: [] for f in self._FIELDS}}

    def write_step(self, t: float, **values: np.ndarray) -> None:
        rows = self._rows
        rows["t"].append(t)
        for f in self._FIELDS:
            rows[f].append(values[f])

    def end_iteration(
        self,
        k: int,
        t: float,
        summary: Any = None,
        *,
        complete: bool = True,
        reason: str = "",
        t_ns: int | None = None,
    ) -> None:
        """Keep a completed trial's rows; a cut-short one (``reason``: why) is dropped."""
        if complete and summary is not None:  # a completed trial (an abandoned one has no summary)
            self.trials.append({f: np.array(v) for f, v in self._rows.items()})
        self._rows = None

    def sync(self) -> None:
        """Nothing to wait for: the rows are in memory."""


def run_experiment(
    plant: Any,
    controller: Any,
    muscles: Any,
    trajectory: Any,
    iterations: int,
    *,
    return_mode: str = "reset",
    on_trial: Callable[[TrialResult], None] | None = None,
    hold_controller: Any = None,
    params: dict[str, Any] | None = None,
) -> list[TrialResult]:
    """``iterations`` trials of ``controller``, each from the start posture, learning between trials.

    Args:
        plant: the sim (``ltdm_sim.plant.ArmPlant``), started at ``trajectory.q[0]``.
        controller: any ``ltdm_control.controller.Controller``.
        muscles: the Hill model between controller and cables (``HillMuscles``).
        trajectory: desired path (``t``, ``p`` (N, 3) m, ``q`` (N, 7) rad, ``y`` (N, 15) m, ``dt`` s).
        return_mode: between trials, ``"reset"`` (the sim resets) or ``"move"`` (a gentle
            move back, tracked by ``hold_controller``).
        on_trial: ``on_trial(result)`` after each trial.
        hold_controller: the controller of the return moves and holds (default:
            :class:`~ltdm_control.hold.PostureHold` on ``plant``'s muscle lengths and moment arms).
        params: further ``experiment.*`` values (``ltdm_control.session.EXPERIMENT_PARAMS``).

    Returns:
        One :class:`TrialResult` per iteration.
    """
    from .hold import PostureHold
    from .session import ExperimentSession, drive

    if iterations < 1:
        raise ControlError(f"iterations must be >= 1, got {iterations}")
    hold = hold_controller or PostureHold(muscles=muscles, model=plant)
    rec = _MemoryRecorder()
    results: list[TrialResult] = []
    p_d = np.asarray(trajectory.p, dtype=float)

    def on_event(kind: str, payload: Any) -> None:
        if kind != "iteration":
            return
        tr = rec.trials[-1]
        d = tr["ee_desired"] - tr["ee"]
        res = TrialResult(
            payload["k"],
            tr["t"],
            np.sqrt(np.einsum("ij,ij->i", d, d)),
            tr["ee"],
            tr["q"],
            tr["length"],
            tr["activation"],
            tr["command"],
            payload.get("stats", {}),
        )
        results.append(res)
        if on_trial is not None:
            on_trial(res)

    values = {
        **(params or {}),
        "experiment.iterations": int(iterations),
        "experiment.return_mode": return_mode,
    }
    session = ExperimentSession(
        controller, muscles, trajectory, values, hold_controller=hold, recorder=rec, on_event=on_event
    )
    if len(p_d) != session.n:
        raise ControlError(f"trajectory: {len(p_d)} hand positions for {session.n} samples")
    session.start()
    drive(session, plant, plant.reset(session.q0))
    return results


def min_jerk(q_from: np.ndarray, q_to: np.ndarray, duration: float, dt: float) -> np.ndarray:
    """Minimum-jerk joint path (N, 7) rad from q_from to q_to in ``duration`` s."""
    n = max(2, int(round(duration / dt)) + 1)
    s = np.linspace(0.0, 1.0, n)
    b = 10 * s**3 - 15 * s**4 + 6 * s**5
    return q_from + b[:, None] * (np.asarray(q_to) - q_from)
