"""The experiment lifecycle as a step-driven state machine: measurement in, tension command out.

One :class:`ExperimentSession` serves both ways of running an experiment, so
they cannot drift apart:

* ``ltdm run`` (ROS-free, one process): ``f = session.on_measurement(m)``
  then ``m = plant.step(f)``, in a loop;
* ``controller_node``: the same call in the callback of each state message
  from the sim node or the driver node, publishing ``f``.

Phases (``session.phase``)::

    idle --start()--> returning --(at start posture)--> running (trial k)
    running --(last sample)--> returning (k+1) ... --> done
    running/returning --pause()--> paused --resume()--> returning (same k)
    any --stop()--> stopped

* **returning**: a minimum-jerk joint move from wherever the arm is to the
  trial's start posture, tracked by :class:`~ltdm_control.hold.PostureHold` (muscle-length
  feedback on the static baseline), then a hold until the arm
  is at rest within ``experiment.start_tolerance`` (or ``experiment.settle_time``
  has passed). ILC needs trials that start alike: on the sim's default path, 10
  DDILC trials in move mode end at 0.35 mm, as in reset mode (0.44 mm); with the
  nonlinear PID as the hold (it chattered) they went 19, 16, 11, 21, 8 mm.
  With ``experiment.return_mode = "reset"`` the session instead asks its
  owner to reset the plant (``session.wants_reset``; sim only); the owner
  calls ``session.reset_done()`` and the next measurement starts the trial.
* **running**: sample i of trial k: ``u = controller.step(i, m)``, tensions
  from the Hill model at the measured lengths and velocities, clipped to the
  cable limits; every sample is recorded. The sample is the measurement's stamp,
  ``i = round((m.t - t_start) / dt)``, not a count: when control periods are late
  (a real-time caller on a busy machine), the samples without a measurement are
  skipped, not the trajectory slowed down (see "Late periods" below). After the last sample the
  controller's learning update runs (``end_trial``), the iteration summary
  is emitted and recorded, and the learned state is saved if a state file is
  configured.
* **paused / idle / done / stopped**: the arm holds its posture (the hold controller
  tracks the posture at the moment of the change). A trial interrupted by a
  pause is abandoned without a learning update (ILC learns from whole
  trials only) and repeated after ``resume()``. The log records it as cut short, with
  the reason the owner gives (``pause(reason)``, ``stop(reason)``; the session's own:
  a lost trial's gap, see below).

Late periods: a measurement stamped ``g`` > 1 periods after the previous one (with a
quarter period of slack for a jittery clock) stands for ``g`` periods. The trial's
sample jumps ahead; the Hill model advances ``g`` steps (at most :data:`MAX_CATCH_UP`) and
the compensator's models as many periods, so that the software muscles and the force-loop
model keep the arm's time; the hold's path (between trials) is indexed by time too. The
muscles' catch-up steps go along the lengths the arm passed (linear between the two
measurements) with this period's excitation: no excitation was computed in time for the
skipped periods (the controller's ``step_across`` reconstructs its own records for them
after the fact), and the arm itself got no new command in them. The
skipped samples have no measurement: the controller steps across them
(``controller.step_across(i0, i, m)``; DDILC runs its feedback law through them on
interpolated outputs, which also fills its records for the learning update); their hand error is
left out of the trial's summary (``samples`` counts the measured ones) and they are not in
the log. A caller with exact stamps (``ltdm run``, the lock-step sim) never skips, and its
results are the same as with counted samples. A measurement stamped less than 0.75 periods
after the previous one still takes the next sample (so a repeated stamp is a new period,
as before).

A gap of more than :data:`MAX_CATCH_UP` periods inside a trial (the measurements stopped: a
stalled machine, a hub that fell silent) loses the trial: it is abandoned without a learning
update (its records would be mostly interpolated), a ``"warning"`` event says why, and the
arm returns to the start to repeat it.

Events (``on_event(kind, payload)``): ``"phase"`` with the new phase name,
``"iteration"`` with the summary dict, ``"trial_start"`` with k, ``"error"``
with the reason when the recorder fails (disk full ...): the session then
drops the recorder and stops (the arm holds its posture); ``session.error``
keeps the reason. A trial is not learned from when its recording fails before its
end is written (a recorder with a writer thread may report a failure of a trial's
last chunk only in the next trial: see ``ltdm_control.recording.Recorder``).
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any

import numpy as np
from ltdm_msgs_py.errors import LtdmError
from ltdm_msgs_py.params import Param, ParamSet

from ltdm_msgs_py import arm

from . import ControlError
from .controller import drain

#: The cable limits (N) of the tension command, (15,) each (float64, writable: the muscle
#: kernel takes them as they are).
_LIMITS = (np.array(arm.MIN_TENSION, dtype=float), np.array(arm.MAX_TENSION, dtype=float))

CONTROLLERS = ("ddilc", "cmc", "pid", "pilc")

#: Most control periods (1) one late measurement advances the Hill model and the compensator
#: by: a longer gap (the driver has long since held its pretension) counts as this many. A
#: trial whose measurements stop for longer is abandoned (no learning update) and repeated.
MAX_CATCH_UP = 50


def _takes_n_steps(end_trial: Callable[..., Any]) -> bool:
    """Whether a controller's ``end_trial`` takes ``n_steps`` (a trial cut short after them).

    Asked of the signature, not by calling and catching TypeError: a TypeError raised inside
    the call would otherwise run a full end (a learning update) of a cut-short trial.
    """
    try:
        params = inspect.signature(end_trial).parameters
    except (TypeError, ValueError):  # no signature to read (a builtin): call it plainly
        return False
    return "n_steps" in params or any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())


def periods_since(t: float, t0: float, inv_dt: float) -> int:
    """Whole control periods from stamp ``t0`` to stamp ``t`` (s), ``inv_dt`` periods per second:
    a quarter period of slack for a jittery clock (0.75 periods still count as one)."""
    return int((t - t0) * inv_dt + 0.25)


#: Experiment-level parameters, shared by ``ltdm run`` and ``controller_node``.
EXPERIMENT_PARAMS = ParamSet(
    (
        Param("experiment.controller", "string", "ddilc", "controller to run", choices=CONTROLLERS),
        Param("experiment.iterations", "int", 10, "number of trials (iterations k)", 1, 100000),
        Param(
            "experiment.return_mode",
            "string",
            "move",
            "between trials: 'move' (gentle joint move, hardware and sim) or 'reset' (sim plant reset)",
            choices=("move", "reset"),
        ),
        Param(
            "experiment.return_duration", "double", 2.0, "duration of the move back to start (s)", 0.1, 60.0
        ),
        Param("experiment.settle_time", "double", 6.0, "longest hold at the start posture (s)", 0.0, 60.0),
        Param(
            "experiment.start_tolerance",
            "double",
            0.0005,
            "joint error (rad) and speed (x10, rad/s) under which the start posture is reached",
            1e-4,
            0.5,
        ),
        Param(
            "experiment.state_file",
            "string",
            "",
            "learned state (npz): saved after every iteration, loaded at start if it exists ('' = none)",
        ),
    )
)


class _FilteredMeasurement:
    """A measurement with its muscle lengths replaced by the compensator's filtered ones."""

    __slots__ = ("_m", "muscle_length")

    def __init__(self, m: Any, muscle_length: np.ndarray) -> None:
        self._m = m
        self.muscle_length = muscle_length

    def __getattr__(self, name: str) -> Any:
        return getattr(self._m, name)


class ExperimentSession:
    """Trials of one controller on one trajectory, driven one measurement at a time.

    Args:
        controller: a :class:`ltdm_control.controller.Controller`.
        muscles: ``HillMuscles`` (``reset(l_mt, a0)``, ``step(u, l_mt, v_mt, limits=(lo, hi))``,
            the tensions clipped to the cable limits in the same call).
        trajectory: desired path (``t``, ``p`` (N, 3) m, ``q`` (N, 7) rad,
            ``y`` (N, 15) m, ``dt`` s).
        params: values of :data:`EXPERIMENT_PARAMS` (validated here).
        hold_controller: the controller that tracks the return move and holds
            the arm (a :class:`~ltdm_control.hold.PostureHold`); built by :func:`build_session`.
        compensator: optional ``ltdm_control.compensation.Compensator`` between
            the Hill model and the cables (length predictor, force-lag inverse);
            None or an inactive one: the plain path, bit for bit.
        spread_learning: run the learning update after a trial in pieces, one per control
            period (``Controller.end_trial_steps``), while the hold controller holds the arm
            where the trial ended; the phase stays "running" until it is done. For a
            real-time caller (the controller node): a 60 s trial's update takes tens of ms in
            one piece, longer than the driver waits for a command. The result is the same bit
            for bit; only the time the next trial starts moves (by ~15 periods).
        recorder: optional ``ltdm_control.recording.Recorder`` (or its interface: ``begin_iteration``,
            ``write_step``, ``end_iteration`` with the keywords ``complete``, ``reason`` and
            ``t_ns``, ``sync``).
        on_event: optional ``on_event(kind, payload)`` callback.
    """

    def __init__(
        self,
        controller: Any,
        muscles: Any,
        trajectory: Any,
        params: dict | None = None,
        *,
        hold_controller: Any,
        recorder: Any = None,
        on_event: Callable[[str, Any], None] | None = None,
        compensator: Any = None,
        spread_learning: bool = False,
    ) -> None:
        self.p = EXPERIMENT_PARAMS.validate(params or {})
        self.spread_learning = bool(spread_learning)
        #: (update pieces, the trial's summary) while a spread learning update runs, else None
        self._learning: tuple[Any, dict] | None = None
        self.controller = controller
        self.muscles = muscles
        self.traj = trajectory
        self.hold = hold_controller
        self.compensator = compensator if compensator is not None and compensator.active else None
        self._filter = self.compensator is not None and self.compensator.length_filter > 0
        self.recorder = recorder
        self.on_event = on_event
        self.dt = float(trajectory.dt)
        self.n = len(trajectory.t)
        self.q0 = np.asarray(trajectory.q[0], dtype=float)
        self._p_d = np.ascontiguousarray(trajectory.p, dtype=float)
        self._y_d = np.ascontiguousarray(trajectory.y, dtype=float)
        self.iterations = int(self.p["experiment.iterations"])
        self.k = int(getattr(controller, "iteration", 0))
        self.phase = "idle"
        self.wants_reset = False
        self.summaries: list[dict] = []
        self._i = 0
        self._hold_path: np.ndarray | None = None
        self._hold_i = 0
        self._hold_t0 = 0.0  # the stamp (s) of the hold path's first sample
        self._hold_here = False
        self._muscles_started = False
        self._ee = np.empty((self.n, 3))  # the measured hand position (m) per sample of the trial
        self._return_steps = 0
        self._t0 = 0.0
        self._inv_dt = 1.0 / self.dt
        self._t_last: float | None = None  # the stamp (s) of the previous measurement
        self._t_last_ns: int | None = None  # and its exact stamp (ns), if it has one
        self._l_mt_last = np.zeros(15)  # the lengths (15,) m the muscles last stepped at
        #: Control periods (1) the current measurement stands for (> 1 after late periods).
        self._periods = 1
        #: The trial's sample of the last measurement answered while running (-1 before any).
        self.sample = -1
        #: Samples of the current (or last) trial that had no measurement (late periods).
        self.skipped = 0
        #: Trials abandoned because their measurements stopped for over MAX_CATCH_UP periods.
        self.lost = 0
        #: The last command's tension (15,) N without the compensator's one-period lead (the
        #: force-lag inverse): what to keep applying if no new command comes in time.
        self.sustained = np.array(arm.MIN_TENSION, dtype=float)
        self._reset_seen = False
        #: Why the session stopped on its own (a recording failure), or None.
        self.error: str | None = None

    # ----- commands -------------------------------------------------------------------------------
    def _set_phase(self, phase: str) -> None:
        if phase != self.phase:
            self.phase = phase
            self._emit("phase", phase)

    def _emit(self, kind: str, payload: Any) -> None:
        if self.on_event is not None:
            self.on_event(kind, payload)

    @property
    def finished(self) -> bool:
        """True once every iteration ran or the session was stopped."""
        return self.phase in ("done", "stopped")

    def start(self) -> None:
        """Begin (or continue) the trials: go to the start posture first."""
        if self.phase in ("running", "returning"):
            return
        self.check_start()
        self._begin_return()

    def check_start(self) -> None:
        """Raise the ControlError :meth:`start` would raise (stopped, or every iteration done).

        For an owner that creates something for the run (a log file) before it starts it.
        """
        if self.phase == "stopped":
            raise ControlError("the experiment was stopped; make a new session")
        if self.k >= self.iterations and self.phase not in ("running", "returning"):
            raise ControlError(f"all {self.iterations} iterations done; raise experiment.iterations to go on")

    def pause(self, reason: str = "paused") -> None:
        """Hold the arm; an unfinished trial is abandoned without learning.

        ``reason``: why (short text), recorded with the abandoned trial (``Recorder.end_iteration``).
        """
        self._finish_learning()
        if self.phase in ("running", "returning"):
            self._abandon_trial(reason)
            self._hold_here = True
            self._set_phase("paused")

    def resume(self) -> None:
        """Continue after a pause: return to the start posture, then repeat trial k.

        If the iterations were lowered meanwhile to k or fewer, the experiment is done instead.
        """
        if self.phase == "paused":
            if self.k >= self.iterations:
                self._hold_here = True
                self._set_phase("done")
                return
            self._begin_return()

    def stop(self, reason: str = "stopped") -> None:
        """End the experiment (the arm keeps holding its posture).

        ``reason``: why (short text), recorded with a trial it cuts short (``Recorder.end_iteration``).
        """
        self._finish_learning()
        if not self.finished:
            self._abandon_trial(reason)
            self._hold_here = True  # hold where the arm is now, not at the end of an older path
            self._set_phase("stopped")

    def reset_learning(self) -> None:
        """Forget everything learned; the next trial is iteration 0 again."""
        self._finish_learning()
        if self.phase == "running":
            raise ControlError("cannot reset learning during a trial: pause first")
        self.controller.reset_learning()
        self.k = 0
        self.summaries.clear()
        if self.phase == "done":
            self._set_phase("idle")

    def set_iterations(self, n: int) -> None:
        """Change the number of iterations (checked against the spec)."""
        self._finish_learning()
        self.iterations = int(EXPERIMENT_PARAMS["experiment.iterations"].validate(n))
        if self.phase == "done" and self.k < self.iterations:
            self._set_phase("idle")
        elif self.phase == "returning" and self.k >= self.iterations:
            # On the way to a trial that is no longer wanted: done, holding here (as resume()).
            self.wants_reset = False
            self._reset_seen = False
            self._hold_here = True
            self._set_phase("done")

    def set_controller(self, controller: Any) -> None:
        """Swap the controller between trials (not while one runs)."""
        self._finish_learning()
        if self.phase == "running":
            raise ControlError("cannot change the controller during a trial: pause first")
        # As build_session does: the work of the next trial's start (DDILC's static start, tens
        # of ms on a 5 s path) now, not in that trial's first control period. It also checks a
        # loaded learned state against the trajectory (refused: the session keeps its controller).
        prepare = getattr(controller, "prepare", None)
        if prepare is not None:
            prepare(self.traj)
        self.controller = controller
        self.k = int(getattr(controller, "iteration", 0))

    # ----- internals ------------------------------------------------------------------------------
    def _abandon_trial(self, reason: str) -> None:
        """End a trial in progress unlearned, recorded as cut short for ``reason`` (text)."""
        if self.phase == "running":
            # Cut short, so no learning update; also at the last sample (its end was not recorded).
            n_run = min(self._i, self.n - 1)
            if _takes_n_steps(self.controller.end_trial):
                self.controller.end_trial(n_steps=n_run)
            else:  # a controller that learns nothing from a trial's length
                self.controller.end_trial()
            if self.recorder is not None:
                try:
                    self.recorder.end_iteration(
                        self.k, self._t_last, complete=False, reason=reason, t_ns=self._t_last_ns
                    )
                except ControlError as exc:
                    self._recording_failed(exc, stop=False)

    def reset_done(self) -> None:
        """The owner has reset the plant to the start posture (``return_mode = "reset"``).

        The next measurement (the reset state) starts the trial.
        """
        if self.wants_reset:
            self.wants_reset = False
            self._reset_seen = True
            if self._filter:
                self.compensator.restart_filter()

    def _begin_return(self) -> None:
        self._hold_path = None
        self._return_steps = 0
        if self.p["experiment.return_mode"] == "reset":
            self.wants_reset = True
        self._set_phase("returning")

    def _start_hold(self, m: Any, target: np.ndarray, duration: float) -> None:
        """Plan a min-jerk path from the measured posture to ``target`` for the hold controller."""
        from types import SimpleNamespace

        from .loop import min_jerk

        q = np.asarray(m.q, dtype=float)
        path = min_jerk(q, target, duration, self.dt) if duration > 0 else np.repeat(target[None], 2, axis=0)
        self._hold_path = path
        self._hold_i = 0
        traj = SimpleNamespace(t=np.arange(len(path)) * self.dt, q=path, dt=self.dt)
        self.hold.begin_trial(-1, traj)
        self._hold_t0 = float(m.t)

    def _hold_step(self, m: Any) -> np.ndarray:
        # The path's sample by the stamp: late periods skip samples, they do not slow the move.
        i = self._hold_i
        j = periods_since(float(m.t), self._hold_t0, self._inv_dt)
        if j > i:
            i = j
        self._hold_i = i + 1
        return self.hold.step(min(i, len(self._hold_path) - 1), m)

    def _tension(self, u: np.ndarray, m: Any, periods: int = 1) -> np.ndarray:
        """The command (15,) N for excitations ``u`` over ``periods`` control periods.

        The Hill model at the measured lengths or, with a compensator, at the lengths
        predicted over the command latency, then the command that makes the (modelled) motor
        force loop deliver its tension. After late periods the software muscles and the
        force-loop model catch up with the arm's time first, the muscles through the lengths
        the arm passed (linear between the previous period's and these).
        """
        comp = self.compensator
        v = m.muscle_velocity
        l_mt = m.muscle_length if comp is None else comp.lengths(m.muscle_length, v)
        if not self._muscles_started:
            self.muscles.reset(l_mt, u)
            if comp is not None:
                comp.reset(m.tension)
            self._muscles_started = True
        elif periods > 1:
            g = min(periods, MAX_CATCH_UP)
            l_prev = self._l_mt_last
            for s in range(1, g):
                self.muscles.step(u, l_prev + (s / g) * (l_mt - l_prev), v, limits=_LIMITS)
            if comp is not None:
                comp.hold(g - 1)
        self._l_mt_last[:] = l_mt  # a copy: a source may reuse its measurement's buffers
        f = self.sustained = self.muscles.step(u, l_mt, v, limits=_LIMITS)
        return f if comp is None else comp.command(f)

    def on_measurement(self, m: Any) -> np.ndarray:
        """Advance one control period: the tension command (15,) N for measurement ``m``.

        ``m`` has ``t`` (s), ``q``, ``qd`` (7,), ``muscle_length``,
        ``muscle_velocity``, ``tension`` (15,), ``ee_pos`` (3,).
        """
        t = float(m.t)
        prev = self._t_last
        self._t_last = t
        self._t_last_ns = getattr(m, "stamp_ns", None)
        periods = 1
        if prev is not None:  # more than one after late periods
            periods = min(max(periods_since(t, prev, self._inv_dt), 1), MAX_CATCH_UP)
        self._periods = periods
        if self._filter:
            m = _FilteredMeasurement(
                m, self.compensator.filter_lengths(m.muscle_length, m.muscle_velocity, periods)
            )
        if self._learning is not None:
            return self._learn_step(m)
        phase = self.phase
        if phase == "running":
            return self._run_step(m)
        if phase == "returning":
            return self._return_step(m)
        # idle, paused, done, stopped: hold the posture the arm had when it got here
        if self._hold_path is None or self._hold_here:
            self._hold_here = False
            self._start_hold(m, np.asarray(m.q, dtype=float), 0.0)
        return self._tension(self._hold_step(m), m, periods)

    def _return_step(self, m: Any) -> np.ndarray:
        if self.wants_reset:
            # Waiting for the owner to reset the plant (reset_done()); hold meanwhile.
            if self._hold_path is None:
                self._start_hold(m, np.asarray(m.q, dtype=float), 0.0)
            return self._tension(self._hold_step(m), m, self._periods)
        if self._reset_seen:
            self._reset_seen = False
            return self._begin_trial(m)
        if self._hold_path is None:
            self._start_hold(m, self.q0, float(self.p["experiment.return_duration"]))
        self._return_steps += 1
        tol = float(self.p["experiment.start_tolerance"])
        moved = self._hold_i >= len(self._hold_path)
        if moved:
            at_rest = np.all(np.abs(np.asarray(m.q) - self.q0) < tol) and np.all(np.abs(m.qd) < 10 * tol)
            settle = int(round(float(self.p["experiment.settle_time"]) / self.dt))
            if at_rest or self._hold_i >= len(self._hold_path) + settle:
                return self._begin_trial(m)
        return self._tension(self._hold_step(m), m, self._periods)

    def _begin_trial(self, m: Any) -> np.ndarray:
        # The Hill model is the controller's software: every trial starts it in
        # static equilibrium at the measured lengths with the trial's first
        # excitation, so that trials start alike (ILC needs repeated conditions).
        self._muscles_started = False
        self._i = 0
        self.sample = 0
        self.skipped = 0
        self._t0 = float(m.t)
        self.controller.begin_trial(self.k, self.traj)
        self._set_phase("running")
        rec = self.recorder
        if rec is not None and not self._record(rec.begin_iteration, self.k, self._t0, t_ns=self._t_last_ns):
            return self._tension(self._hold_step(m), m, self._periods)
        self._emit("trial_start", self.k)
        return self._run_step(m)

    def _run_step(self, m: Any) -> np.ndarray:
        i = self._i
        # The sample by the stamp (module docs, "Late periods"); the next one at the earliest.
        j = periods_since(float(m.t), self._t0, self._inv_dt)
        if j > i and i > 0:
            if j - i > MAX_CATCH_UP:
                return self._lose_trial(m, j - i)
            j = min(j, self.n - 1)
            if j > i:
                return self._late_run_step(m, j)
        self.sample = i
        u = self.controller.step(i, m)
        f = self._tension(u, m, self._periods)  # > 1 only at the trial's last sample (j capped)
        return self._record_sample(i, m, u, f)

    def _lose_trial(self, m: Any, gap: int) -> np.ndarray:
        """The measurements stopped for ``gap`` samples mid-trial: abandon it, go back, repeat it."""
        lost = f"no measurement for {gap} samples ({gap * self.dt * 1e3:.0f} ms)"
        why = f"trial {self.k} abandoned at sample {self._i}: {lost}; it is repeated, not learned from"
        self._abandon_trial(lost)
        self.lost += 1
        self._emit("warning", why)
        self._begin_return()
        return self._return_step(m)

    def _late_run_step(self, m: Any, j: int) -> np.ndarray:
        """Sample ``j`` after the samples ``_i .. j - 1`` went without a measurement."""
        i = self._i
        self._ee[i:j] = np.nan  # no hand position measured: out of the summary
        self.skipped += j - i
        self.sample = j
        u = self.controller.step_across(i - 1, j, m)
        f = self._tension(u, m, self._periods)  # the whole gap, also where j was capped at the end
        return self._record_sample(j, m, u, f)

    def _record_sample(self, i: int, m: Any, u: np.ndarray, f: np.ndarray) -> np.ndarray:
        """Record sample ``i`` (its hand position, the log's step) and move on; ``f`` back."""
        e = m.ee_pos
        p_d = self._p_d[i]
        self._ee[i] = e  # the hand's errors are computed at the trial's end
        rec = self.recorder
        if rec is not None:
            try:  # as _record does, inline: this is the per-step hot path
                rec.write_step(
                    m.t,
                    q=m.q,
                    dq=m.qd,
                    length=m.muscle_length,
                    velocity=m.muscle_velocity,
                    tension=m.tension,
                    length_desired=self._y_d[i],
                    command=f,
                    activation=u,
                    ee=e,
                    ee_desired=p_d,
                    t_ns=self._t_last_ns,
                )
            except ControlError as exc:
                self._recording_failed(exc)
                return f
        i += 1
        self._i = i
        if i == self.n:
            self._end_trial(m)
        return f

    def _end_trial(self, m: Any) -> None:
        d = self._p_d - self._ee
        err_mm = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]) * 1e3
        ok = np.isfinite(err_mm)
        if not ok.all():  # hand samples a sensor lost: left out, as `ltdm analyze` does
            err_mm = err_mm[ok] if ok.any() else np.full(1, np.nan)
        summary = {
            "k": self.k,
            "iteration": self.k,
            "mean_mm": float(err_mm.mean()),
            "rms_mm": float(np.sqrt(np.mean(err_mm**2))),
            "max_mm": float(err_mm.max()),
            "mean_pct": float(err_mm.mean() / (arm.ARM_LENGTH * 1e3) * 100.0),
            "samples": float(ok.sum()),
            "skipped": self.skipped,
        }
        # The trial's end goes to the log before the learning update: a trial whose end cannot
        # be recorded is abandoned, not learned from. With the recorder's writer thread the end
        # reaches the file a few ms later; waiting for it (sync) stalls the loop, so it is done
        # where the learned state outlives the run or the run ends: before a state file is
        # written, and after the last trial. Otherwise a failed write surfaces in the next
        # trial's first steps and stops the session there (the learned state, in memory only,
        # is then one trial ahead of the log).
        rec = self.recorder
        if rec is not None:
            if not self._record(rec.end_iteration, self.k, float(m.t), dict(summary), t_ns=self._t_last_ns):
                return
            last = self.k + 1 >= self.iterations
            if (self.p["experiment.state_file"] or last) and not self._record(rec.sync):
                return
        if self.spread_learning:
            self._learning = (self.controller.end_trial_steps(), summary)
            self._start_hold(m, np.asarray(m.q, dtype=float), 0.0)  # hold where the trial ended
            return
        self._trial_learned(summary, self.controller.end_trial())

    def _learn_step(self, m: Any) -> np.ndarray:
        """One piece of a spread learning update; the arm holds meanwhile."""
        f = self._tension(self._hold_step(m), m, self._periods)
        pieces, summary = self._learning
        try:
            next(pieces)
        except StopIteration as done:
            self._learning = None
            self._trial_learned(summary, done.value)
        except BaseException:
            # The update failed: the trial (recorded complete) is not learned, counted or saved.
            # The session stops here, the arm held: a stop after this must neither finish the
            # dead update (and count the trial as learned) nor abandon the trial a second time.
            self._learning = None
            self._hold_here = True
            self._set_phase("stopped")
            raise
        return f

    def _finish_learning(self) -> None:
        """Finish a spread learning update at once (before a command changes the session)."""
        if self._learning is None:
            return
        pieces, summary = self._learning
        self._learning = None
        self._trial_learned(summary, drain(pieces))

    def _trial_learned(self, summary: dict, stats: Any) -> None:
        """After the learning update of a complete trial: count it, save, and go on."""
        if isinstance(stats, dict):
            summary["stats"] = stats
        self.summaries.append(summary)
        state_file = self.p["experiment.state_file"]
        if state_file:
            try:
                self.controller.save(state_file)
            except (OSError, LtdmError) as exc:
                # Learned (and logged), but the state a restart would resume from is not on
                # disk: count the trial, then stop and say why (the trial is over: no abandon).
                self._emit("iteration", summary)
                self.k += 1
                self.error = f"cannot save the learned state to {state_file}, experiment stopped: {exc}"
                self._emit("error", self.error)
                self._hold_here = True
                self._set_phase("stopped")
                return
        self._emit("iteration", summary)
        self.k += 1
        if self.k >= self.iterations:
            self._hold_here = True
            self._set_phase("done")
        else:
            self._begin_return()

    def _record(self, write: Callable[..., Any], *args: Any, **kwargs: Any) -> bool:
        """``write(*args, **kwargs)`` on the recorder; False (and the session stopped) if it failed."""
        try:
            write(*args, **kwargs)
        except ControlError as exc:
            self._recording_failed(exc)
            return False
        return True

    def _recording_failed(self, exc: ControlError, stop: bool = True) -> None:
        """The log cannot be written: stop here (the arm holds its posture) and say why."""
        self.error = f"recording failed, experiment stopped: {exc}"
        self.recorder = None  # its owner closes it
        self._emit("error", self.error)
        if stop:
            self.stop("recording failed")  # (not in the log: the recorder is gone)

    @property
    def progress(self) -> float:
        """Fraction (0..1) of the current trial done."""
        return self._i / self.n if self.phase == "running" else 0.0


def drive(
    session: ExperimentSession,
    plant: Any,
    m: Any,
    *,
    until: Callable[[ExperimentSession], bool] | None = None,
    every: int = 0,
    on_every: Callable[[int], None] | None = None,
    compiled: bool = True,
) -> tuple[Any, int]:
    """The ROS-free loop: ``session`` on a sim ``plant`` until it finishes (or ``until(session)``).

    ``f = session.on_measurement(m)``, then ``m = plant.step(f)``; when the session asks for a
    reset (``return_mode = "reset"``), ``plant.reset(session.q0, keep_time=True)`` instead.

    With ``compiled`` (and no ``until``), the running steps of DDILC trials on the plain sim
    go in segments through :class:`ltdm_control.compiled_loop.CompiledLoop`: the same numbers,
    the same log and the same errors, about twice as fast; everything else, and every
    other case, takes the step-by-step way. A segment (up to 1000 steps, ~25 ms) runs
    without the GIL and does not see methods patched on instances: other threads must not
    change the session, controller or plant meanwhile (nothing in this suite does), and a
    signal's Python handler runs after the segment.

    Args:
        plant: ``step(tension (15,) N) -> measurement`` and ``reset(q0, keep_time=True)``
            (``ltdm_sim.plant.ArmPlant``).
        m: the current measurement.
        until: optional test before each period; True ends the loop there.
        every, on_every: ``on_every(steps)`` after every ``every`` control steps (progress).
        compiled: whether running DDILC steps may go in compiled segments.

    Returns:
        (the last measurement, the number of control steps run; resets are not steps).
    """
    if on_every is not None and every < 1:
        raise ControlError(f"drive: every must be >= 1 with on_every, got {every}")
    steps = 0
    on_measurement, step = session.on_measurement, plant.step
    loop = None
    if compiled and until is None:
        from .compiled_loop import MAX_SEGMENT, CompiledLoop

        loop = CompiledLoop.for_plant(plant)
    # A segment reads the plant's state itself: only while ``m`` is the plant's latest
    # measurement (not for the ``m`` passed in, nor after a callback that may touch the plant).
    fresh = False
    while not session.finished:
        if until is not None and until(session):
            break
        if fresh and loop is not None and session.phase == "running":
            limit = min(MAX_SEGMENT, every - steps % every) if on_every is not None else MAX_SEGMENT
            k, m_next = loop.run(session, _LIMITS, limit)
            if k:
                m = m_next
                steps += k
                if on_every is not None and steps % every == 0:
                    on_every(steps)
                    fresh = False
                continue
        f = on_measurement(m)
        if session.wants_reset:
            m = plant.reset(session.q0, keep_time=True)
            session.reset_done()
            fresh = True
            continue
        m = step(f)
        steps += 1
        fresh = True
        if on_every is not None and steps % every == 0:
            on_every(steps)
            fresh = False
    return m, steps
