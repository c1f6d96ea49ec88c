"""Build an experiment from one flat dict of parameter values.

One declarative spec, :data:`CONTROL_PARAMS`, lists every parameter of the
controller side (experiment, trajectory, muscle model, every controller's
gains). ``controller_node`` declares exactly these as ROS parameters and
``ltdm run`` validates YAML files and ``--set`` overrides against them, so
both accept and reject the same values with the same reasons.

The controller's *model* of the arm (gravity, moment arms, muscle lengths,
forward kinematics) is an ``ltdm_sim`` model with no payload: the
controller does not know the disturbance load, on the sim or the hardware.
"""

from __future__ import annotations

from typing import Any

from ltdm_msgs_py.errors import ParameterError
from ltdm_msgs_py.params import Param, ParamSet

from ltdm_msgs_py import arm

from . import ControlError
from .compensation import COMPENSATION_PARAMS
from .controller_params import ALL_PARAMS, section
from .session import CONTROLLERS, EXPERIMENT_PARAMS, ExperimentSession

TRAJECTORY_PARAMS = ParamSet(
    (
        Param(
            "trajectory.kind",
            "string",
            "sine",
            "desired hand path: the paper's 3-D sine, or a CSV/YAML file of t,x,y,z",
            choices=("sine", "file"),
        ),
        Param(
            "trajectory.file",
            "string",
            "",
            "path file for trajectory.kind = file (CSV t,x,y,z in s, m; its times count with "
            "trajectory.timing = linear)",
        ),
        Param(
            "trajectory.timing",
            "string",
            "smooth",
            "smooth: rest-to-rest (quintic) over trajectory.duration, a file's times only space "
            "its points; linear: the path's own timing (a file's t column) stretched linearly to "
            "trajectory.duration (the file's time span keeps its times exactly), no ramps",
            choices=("smooth", "linear"),
        ),
        Param("trajectory.duration", "double", 60.0, "trial duration (s)", 0.5, 3600.0),
        Param("trajectory.period", "double", 0.2, "spatial period of the sine (m)", 0.01, 1.0),
        Param("trajectory.amplitude", "double", 0.15, "amplitude of the sine (m)", 0.0, 0.5),
        Param("trajectory.cycles", "double", 2.0, "number of sine periods along the path", 0.25, 10.0),
        Param(
            "trajectory.fraction",
            "double",
            1.0,
            "fraction of the path to run (a prefix), for shortened trials",
            0.01,
            1.0,
        ),
    )
)

#: Every controller-side parameter (experiment, trajectory, all controllers' gains,
#: actuator/latency compensation).
CONTROL_PARAMS = EXPERIMENT_PARAMS.merged(TRAJECTORY_PARAMS, ALL_PARAMS, COMPENSATION_PARAMS)


def validate(values: dict[str, Any]) -> dict[str, Any]:
    """Defaults of :data:`CONTROL_PARAMS` updated with ``values`` (ControlError on a bad one)."""
    try:
        return CONTROL_PARAMS.validate(values)
    except ParameterError as exc:
        raise ControlError(str(exc)) from exc


def control_model(**plant_kwargs: Any) -> Any:
    """The controller's model of the arm: an ``ltdm_sim`` plant used only for its model queries."""
    from ltdm_sim.plant import ArmPlant, PlantConfig

    return ArmPlant(PlantConfig(**plant_kwargs))


def build_muscles(model: Any, dt: float = arm.CONTROL_PERIOD) -> Any:
    """The Hill-type muscles, sized to the model's muscle-length range."""
    from .muscle import HillMuscles, params_from_config

    return HillMuscles(params_from_config(model.muscle_lengths_at), dt)


def build_compensator(values: dict[str, Any], dt: float = arm.CONTROL_PERIOD) -> Any:
    """The ``Compensator`` of the ``compensation.*`` values (inactive when all are 0)."""
    from .compensation import Compensator

    return Compensator.from_params(validate(values), dt)


def check_trajectory_source(v: dict[str, Any]) -> None:
    """``trajectory.kind`` and ``trajectory.file`` agree (ControlError otherwise): a file only
    with kind 'file', and kind 'file' only with a file (whether it reads is for the build)."""
    if v["trajectory.kind"] == "file":
        if not v["trajectory.file"]:
            raise ControlError("trajectory.kind is 'file' but trajectory.file is empty")
    elif v["trajectory.file"]:
        raise ControlError(
            f"trajectory.file is {v['trajectory.file']!r} but trajectory.kind is 'sine': "
            "set trajectory.kind=file to follow it (or clear trajectory.file)"
        )


def build_trajectory(values: dict[str, Any], model: Any) -> Any:
    """The desired path of a trial, converted to joint angles and muscle lengths.

    The muscle lengths come from the controller's model (``ModelMuscleMap``),
    so that on the sim they are the lengths the plant will measure.
    """
    from . import trajectory as tr
    from .musclemap import ModelMuscleMap

    v = validate(values)
    duration = v["trajectory.duration"]
    check_trajectory_source(v)
    if v["trajectory.kind"] == "file":
        path = tr.load_path(v["trajectory.file"])
    else:
        path = tr.default_sine(
            wavelength=v["trajectory.period"],
            amplitude=v["trajectory.amplitude"],
            cycles=v["trajectory.cycles"],
        )
    return tr.build(
        path,
        duration,
        float(getattr(model, "dt", 1e-3)),
        t_end=v["trajectory.fraction"] * duration,
        smooth=v["trajectory.timing"] == "smooth",
        musclemap=ModelMuscleMap(model),
    )


def build_controller(name: str, values: dict[str, Any], model: Any, muscles: Any) -> Any:
    """A controller by name (``ddilc``, ``cmc``, ``pid``, ``pilc``) with its gains from ``values``."""
    from .baselines import Cmc, NonlinearPid, PTypeIlc
    from .controller import StaticBaseline
    from .ddilc import DdilcController

    v = validate(values)
    if name not in CONTROLLERS:
        raise ControlError(f"unknown controller {name!r}; choose one of {', '.join(CONTROLLERS)}")
    gains = section(v, name)
    if name in ("ddilc", "pilc"):
        # The learning controllers start their feed-forward from the static
        # (gravity-holding) solution with the configured co-contraction.
        base = StaticBaseline(
            muscles,
            model.holding_torque_at,
            model.moment_arms_at,
            pretension=gains["baseline_tension"],
            u_floor=gains["u_floor"],
        )
        return DdilcController(gains, baseline=base) if name == "ddilc" else PTypeIlc(gains, baseline=base)
    if name == "pid":
        return NonlinearPid(gains, muscles=muscles, moment_arms=model.moment_arms_at)
    return Cmc(gains, muscles=muscles, model=model.model, moment_arms=model.moment_arms_at)


def build_session(
    values: dict[str, Any],
    *,
    model: Any = None,
    trajectory: Any = None,
    recorder: Any = None,
    on_event: Any = None,
    controller: Any = None,
    spread_learning: bool = False,
) -> ExperimentSession:
    """An :class:`ExperimentSession` from parameter values.

    Args:
        values: values of :data:`CONTROL_PARAMS` (missing ones take defaults).
        model: the controller's arm model (default :func:`control_model`).
        trajectory: a prebuilt trajectory (default from the ``trajectory.*`` values).
        recorder: optional recorder of every control step.
        on_event: optional ``on_event(kind, payload)``.
        controller: a prebuilt controller (default from ``experiment.controller``).
        spread_learning: see :class:`ExperimentSession` (the controller node's real-time mode).

    The work a trial's start would otherwise do in its first control period (the learning
    controllers' static start, the Q-filter's import) is done here, once.

    The learned state in ``experiment.state_file`` is loaded when the file exists.
    """
    import os

    from .hold import PostureHold

    v = validate(values)
    model = model if model is not None else control_model()
    # The muscles integrate at the model's period, as the trajectory, the session and the
    # compensator do (they stepped 1 ms per control period whatever sim.period was).
    dt = float(getattr(model, "dt", arm.CONTROL_PERIOD))
    muscles = build_muscles(model, dt)
    traj = trajectory if trajectory is not None else build_trajectory(v, model)
    ctrl = controller or build_controller(v["experiment.controller"], v, model, muscles)
    state_file = v["experiment.state_file"]
    if state_file and os.path.exists(state_file):
        ctrl.load(state_file)
    hold = PostureHold(section(v, "hold"), muscles=muscles, model=model)
    prepare = getattr(ctrl, "prepare", None)
    if prepare is not None:
        prepare(traj)
    warm_up = getattr(muscles, "warm_up", None)
    if warm_up is not None:
        warm_up()  # the first control period would load the muscle kernel otherwise (~15 ms)
    from . import loop  # noqa: F401 - the hold's path planner, imported by the first hold

    exp = {k: val for k, val in v.items() if k.startswith("experiment.")}
    comp = build_compensator(v, dt)
    return ExperimentSession(
        ctrl,
        muscles,
        traj,
        exp,
        hold_controller=hold,
        recorder=recorder,
        on_event=on_event,
        compensator=comp,
        spread_learning=spread_learning,
    )
