"""``ltdm run``'s fast path: a running DDILC trial on the sim, many steps per compiled call.

:func:`ltdm_control.session.drive` runs ``f = session.on_measurement(m)``, ``m = plant.step(f)``
once per 1 ms period. With DDILC, the compiled kernels and the plain plant (no hardware-like
effects), a running trial's steps are all alike; :class:`CompiledLoop` runs a segment of them
in one call of :func:`ltdm_control.kernels.trial_segment`, which calls MuJoCo's C step
functions itself (``ltdm_sim.plant.PlantKernelView``) and releases the GIL (the recorder's
writer thread runs meanwhile). Each step is the Python loop's, on the same numbers in the same
order: the logs, the learned state and the trajectories are the same bit for bit
(``tests/test_compiled_loop.py``).

What stays with the Python loop: the trial's first step (the muscles' static start) and its
last (the learning update), returns, holds, the other controllers, the compensator, the
effects, and any step whose recorder cannot take it (closed, its writer thread failed, or the
step that closes a log chunk: that one writes the file, and may fail, inside ``write_step``).
Errors are the Python loop's too, raised at the same step with the same message and with
everything before that step recorded and counted.

This module reaches into the session's private state: it is the session's other half, kept
apart so that ``session.py`` stays the one readable statement of the lifecycle.

One difference remains, on a path that the arm's model does not take: a MuJoCo *fatal* error
(``mju_error``, e.g. an arena too small for the model) inside a segment goes to MuJoCo's
default handler, which ends the process, where the bindings would raise ``mujoco.FatalError``.
The arm has no contacts: its constraints are at most its joint and tendon limits, far
within the arena MuJoCo sizes for the model.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from . import kernels

#: Longest segment (control steps) between returns to Python (signals, progress callbacks).
MAX_SEGMENT = 1000
_NO_ROWS = (np.empty((0, sum(kernels.ROW_WIDTHS))), np.empty(0), 0)


class CompiledLoop:
    """Runs segments of running DDILC trials of one plant (see the module's text).

    Use :meth:`for_plant`, which gives None when the plant cannot be stepped from compiled code.
    """

    def __init__(self, plant: Any, view: Any) -> None:
        self.plant = plant
        self.view = view
        self._u = np.empty(view.ten_length.shape[0])
        self._out = np.empty(view.ten_length.shape[0])
        self._prog = np.zeros(kernels.SEG_SIZE, dtype=np.int64)

    @classmethod
    def for_plant(cls, plant: Any) -> CompiledLoop | None:
        """A loop for ``plant`` (an ``ltdm_sim.plant.ArmPlant``), or None when it cannot have one.

        None without numba, for anything but an ``ArmPlant`` itself (a subclass may step or
        measure otherwise), and when its view is refused (effects on, an unknown MuJoCo layout).
        """
        if not kernels.AVAILABLE:
            return None
        try:
            from ltdm_sim.plant import ArmPlant

            from ltdm_sim import SimError
        except ImportError:
            return None
        if type(plant) is not ArmPlant:  # a subclass may step or measure otherwise
            return None
        try:
            return cls(plant, plant.kernel_view())
        except (SimError, OSError, AttributeError):  # effects on; MuJoCo's C API not as expected
            return None

    def run(self, session: Any, limits: tuple, limit: int = MAX_SEGMENT) -> tuple[int, Any]:
        """Run up to ``limit`` steps of ``session``'s running trial on the plant.

        Args:
            session: an ``ExperimentSession`` (phase "running" for anything to happen).
            limits: the session's command limits ``(lo, hi)``, each (15,) N.
            limit: most steps to run (>= 1).

        Returns:
            (steps run, the measurement after them); (0, None) when the next step has to go
            the Python way (``session.on_measurement``).

        Raises:
            what the Python loop raises at that step (``MuscleError``, ``ControlError``,
            ``SimError``), once the steps before it are recorded and counted.
        """
        from .ddilc import DdilcController
        from .muscle import HillMuscles
        from .session import ExperimentSession

        ctl, mus, rec = session.controller, session.muscles, session.recorder
        i0 = session._i
        if (
            type(session) is not ExperimentSession
            or session.phase != "running"
            or not session._muscles_started
            or session.compensator is not None
            or type(ctl) is not DdilcController
            or type(mus) is not HillMuscles
            or not 0 < i0 < session.n - 1
        ):
            return 0, None
        core = ctl.core
        ctl_args = core.kernel_args() if core is not None else None
        mus_args = mus.kernel_args(limits)
        if ctl_args is None or mus_args is None:
            return 0, None
        i1 = min(session.n - 1, i0 + limit)
        rows = _NO_ROWS
        if rec is not None:
            from .recording import Recorder

            free = rec.step_rows() if type(rec) is Recorder else None
            if free is None or free[3] < 1:  # the step that closes the chunk goes through write_step
                return 0, None
            rows = free[:3]
            i1 = min(i1, i0 + free[3])
        v, plant = self.view, self.plant
        steps0 = v.steps
        args = (
            (v.functions, v.pointers, v.qpos, v.qvel, v.ten_length, v.ten_velocity, v.ee_pos, v.ctrl,
             v.motor_tension, v.max_tension, v.bad_state, steps0, v.dt, v.substeps),
            ctl_args + (self._u,),
            mus_args + (self._out,),
            (session._y_d, session._p_d, session._ee),
            rows,
        )  # fmt: skip
        prog = self._prog
        prog[:] = 0
        singular = None
        try:
            kernels.trial_segment(i0, i1, *args, prog)
        except np.linalg.LinAlgError as exc:
            singular = exc
        finally:
            # Also on KeyboardInterrupt, which lands right after the call: what ran is counted.
            status = int(prog[kernels.SEG_STATUS])
            inside = singular is not None or status in (kernels.SEG_BAD_U, kernels.SEG_BAD_LENGTHS)
            m = self._account(session, core, mus, rec, steps0, inside)
        if singular is not None:
            raise core.singular_error(singular) from singular
        if status in (kernels.SEG_BAD_U, kernels.SEG_BAD_LENGTHS):
            raise mus.kernel_error(status, self._u.copy(), v.ten_length.copy(), v.ten_velocity.copy())
        if status == kernels.SEG_BAD_COMMAND:
            plant.step(self._out.copy())  # raises the plant's own error for this command
        if status == kernels.SEG_DIVERGED:
            raise plant.diverged_error()
        return int(prog[kernels.SEG_DONE]), m

    def _account(self, session: Any, core: Any, mus: Any, rec: Any, steps0: int, inside: bool) -> Any:
        """Count what a segment did where the Python loop counts it; the measurement now.

        ``inside``: the segment stopped inside a step's controller or muscles (the Python loop
        had taken that step's measurement, ``session._t_last``, but counted nothing else).
        """
        prog = self._prog
        done = int(prog[kernels.SEG_DONE])
        core.phi_resets += int(prog[kernels.SEG_RESETS])
        core.saturated += int(prog[kernels.SEG_SAT])
        mus.iterations += int(prog[kernels.SEG_ITERS])
        m = self.plant.advance(int(prog[kernels.SEG_PERIODS]))
        if done or inside:
            session._t_last = (steps0 + done - (0 if inside else 1)) * self.view.dt
        if done:
            session._i += done
            if rec is not None:
                rec.steps_written(done)  # never the step that closes a chunk: no file write here
        return m
