"""The controller of the moves back to the start posture and of the holds between trials.

Between trials on the hardware (``experiment.return_mode = "move"``), and whenever the
experiment is idle, paused or done, the arm must go to a posture and stay there, still: ILC
assumes every trial starts alike (paper, Assumption 1), and a hold that wanders or oscillates
starts every trial from another state. :class:`PostureHold` holds in muscle space, as the
paper's controller works:

    u = u_static(q_ref) + kp (l - l_ref) + kd (l_dot - l_dot_ref) + clamp(ki int(l - l_ref) dt)

(15,) excitations, clipped to [u_floor, 1]. ``l_ref``, ``l_dot_ref`` are the muscle lengths (m)
and velocities (m/s) of the joint path ``q_ref`` (the controller's muscle map), ``u_static`` the
static co-contraction baseline that holds gravity there (as
:class:`~ltdm_control.controller.StaticBaseline` solves it for DDILC's start), ``l``, ``l_dot``
the measured lengths and velocities. More excitation shortens a muscle, so a muscle longer than
its reference gets more. The gains default to DDILC's initial feedback (``ddilc.kp`` 150 1/m,
``ddilc.kd`` 6 s/m), which these muscles are known to be stable with; the integrator takes out
what the static model misses (friction, the fiber's dynamics, model error). 15 lengths fix the
7 joint angles, so a hold on the lengths is a hold on the posture.

Why not the nonlinear PID baseline (what the session used before): its gains are joint torques,
the same for every joint (``pid.kp`` 4000 N m/rad at the knee of ``fal``). On the light wrist and
forearm roll joints that is a natural frequency of ~100 Hz and more, far above what the muscles'
activation and fiber dynamics follow at 1 kHz: the hold chattered at ~84 Hz with the wrist cables
swinging +-25 N around 250 N, and every trial started with joints moving at 1-3 rad/s. A
computed-torque joint PD (the same bandwidth for every joint) was tried too: stable only up to
~4 Hz, where joint friction leaves the light joints hunting by mrad. From 0.08 rad away on
every joint, after a 1 s move, this hold is within 0.3 mrad at 3 s and within 0.03 mrad and
still (3e-5 rad/s) at 5 s.

The integral is over the time the measurements stand for, not per measurement: after late
periods (the session indexes the path by the measurement's stamp, so samples are skipped) one
measurement integrates the periods since the previous one, from the sample indices and, where
they stop counting (past the path's end, where the index is held at the last sample), from the
measurements' stamps ``t`` (s); at least one period, at most :data:`~ltdm_control.session.MAX_CATCH_UP`
(a longer gap counts as that many, as the session's catch-up of the Hill model does).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ltdm_msgs_py import arm

from .baselines import _validated
from .controller import Controller, TorqueDistributor, check_trajectory
from .controller_params import HOLD_PARAMS
from .musclemap import ModelMuscleMap
from .session import MAX_CATCH_UP, periods_since

#: Samples between the postures where :class:`PostureHold` solves the static baseline
#: (linear in between); each solve is made the first time a step needs it.
STATIC_EVERY = 50


class PostureHold(Controller):
    """Muscle-space hold and tracking of a joint path (module docs).

    Cheap to start and to step, for a 1 kHz callback: :meth:`begin_trial` only differentiates
    the path; each step maps its sample to muscle space (one model call) and the static
    baseline is solved every :data:`STATIC_EVERY` samples, when first needed.

    Args:
        params: ``hold.*`` values (:data:`~ltdm_control.controller_params.HOLD_PARAMS`).
        muscles: the muscle model (``activation_for_tension(tension (15,) N, l_mt (15,) m)``).
        model: the controller's arm model: ``muscle_lengths_at(q)`` (15,) m, ``moment_arms_at(q)``
            (15, 7) m/rad and ``holding_torque_at(q)`` (7,) N m (``ltdm_control.build.control_model``).
    """

    name = "hold"

    def __init__(self, params: dict | None = None, *, muscles: Any, model: Any) -> None:
        super().__init__()
        self.p = _validated(HOLD_PARAMS, "hold", params)
        self.map = ModelMuscleMap(model)
        self.muscles = muscles
        self.holding_torque = model.holding_torque_at
        self.dist = TorqueDistributor(self.p["baseline_tension"])
        self.integ = np.zeros(arm.N_MUSCLES)  # ki * int(l - l_ref) dt, excitation (1)
        self._i_prev: int | None = None  # the sample and stamp (s) of the previous step
        self._t_prev: float | None = None

    def begin_trial(self, k: int, trajectory: Any) -> None:
        """Start tracking ``trajectory.q`` (N, 7) rad at ``trajectory.dt`` s; the integrator restarts."""
        check_trajectory(trajectory, ("q",))
        self.dt = float(trajectory.dt)
        self.q_ref = np.asarray(trajectory.q, dtype=float)
        n = len(self.q_ref)
        self.qd_ref = np.gradient(self.q_ref, self.dt, axis=0) if n > 1 else np.zeros_like(self.q_ref)
        self._static: dict[int, np.ndarray] = {}
        self.integ = np.zeros(arm.N_MUSCLES)
        self._i_prev = None
        self._t_prev = None
        self.k = k

    def _static_at(self, i: int) -> np.ndarray:
        """The static baseline (15,) at knot sample i (solved once)."""
        u = self._static.get(i)
        if u is None:
            q = self.q_ref[i]
            f = self.dist.tensions(self.holding_torque(q), self.map.moment_arms(q))
            u = self._static[i] = self.muscles.activation_for_tension(f, self.map.lengths(q))
        return u

    def static_baseline(self, i: int) -> np.ndarray:
        """u_static (15,) at sample i: linear between the knots every STATIC_EVERY samples."""
        last = len(self.q_ref) - 1
        i0 = min((i // STATIC_EVERY) * STATIC_EVERY, last)
        i1 = min(i0 + STATIC_EVERY, last)
        u0 = self._static_at(i0)
        if i1 == i0 or i == i0:
            return u0
        w = (i - i0) / (i1 - i0)
        return (1.0 - w) * u0 + w * self._static_at(i1)

    def periods_since_last_step(self, i: int, measurement: Any) -> int:
        """Control periods (1 to MAX_CATCH_UP) that the step at sample ``i`` stands for.

        ``i`` minus the previous step's sample, or, when the measurements carry stamps ``t``
        (s) that say more (the caller holds ``i`` at the path's last sample), the whole periods
        between the stamps (a quarter period of slack, as the session counts them). 1 at the
        first step of a trial and whenever neither advanced. Remembers ``i`` and the stamp.
        """
        t = getattr(measurement, "t", None)
        t = float(t) if t is not None and math.isfinite(float(t)) else None
        n = 1
        if self._i_prev is not None:
            n = i - self._i_prev
            if t is not None and self._t_prev is not None:
                n = max(n, periods_since(t, self._t_prev, 1.0 / self.dt))
            n = min(max(n, 1), MAX_CATCH_UP)
        self._i_prev = i
        self._t_prev = t
        return n

    def step(self, i: int, measurement: Any) -> np.ndarray:
        """Excitations (15,) in [u_floor, 1] at sample i of the path (the last one after its end).

        The integrator adds ``ki e dt`` for every period since the previous step
        (:meth:`periods_since_last_step`), so late measurements do not slow it down.
        """
        p = self.p
        periods = self.periods_since_last_step(i, measurement)
        i = min(i, len(self.q_ref) - 1)
        l_ref, R = self.map.lengths_and_moment_arms(self.q_ref[i])
        e = np.asarray(measurement.muscle_length, dtype=float) - l_ref
        lim = p["i_limit"]
        self.integ = np.clip(self.integ + p["ki"] * (periods * self.dt) * e, -lim, lim)
        e_dot = np.asarray(measurement.muscle_velocity, dtype=float) - R @ self.qd_ref[i]
        u = np.clip(self.static_baseline(i), p["u_floor"], 1.0) + p["kp"] * e + p["kd"] * e_dot + self.integ
        return np.clip(u, p["u_floor"], 1.0)

    def end_trial(self) -> dict[str, Any]:
        return {"integrator_norm": float(np.linalg.norm(self.integ))}
