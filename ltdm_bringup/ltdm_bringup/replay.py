"""Open-loop replay: drive the sim with the activations recorded in iteration k of a log.

The paper's section 5.2 robustness test: the learned activation of one
iteration is played back with no feedback at all, under a chosen payload.
The trajectory is rebuilt from the parameters stored in the log's metadata,
so the replay runs the same path; the replay is recorded like any run.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from ltdm_msgs_py.errors import ParameterError

from ltdm_msgs_py import arm

from . import BringupError


class OpenLoopReplay:
    """A controller that returns recorded excitations (N, 15) sample by sample (no feedback)."""

    name = "replay"

    def __init__(self, activation: np.ndarray) -> None:
        u = np.asarray(activation, dtype=float)
        if u.ndim != 2 or u.shape[1] != arm.N_MUSCLES or not np.all(np.isfinite(u)):
            raise BringupError(f"replay: expected finite activations of shape (N, 15), got {u.shape}")
        self.u = np.clip(u, 0.0, 1.0)
        self.u.setflags(write=False)
        self.iteration = 0

    def begin_trial(self, k: int, trajectory: Any) -> None:
        if len(trajectory.t) != len(self.u):
            raise BringupError(
                f"replay: the log's iteration has {len(self.u)} samples, the trajectory {len(trajectory.t)}"
            )

    def step(self, i: int, measurement: Any) -> np.ndarray:
        return self.u[i]

    def end_trial(self, n_steps: int | None = None) -> dict:
        if n_steps is None:
            self.iteration += 1
        return {}

    def reset_learning(self) -> None:
        self.iteration = 0

    def save(self, path) -> None:  # nothing learned
        pass


def replay(
    log: Path,
    iteration: int,
    *,
    payload: float | None = None,
    load_fraction: float | None = None,
    out: str | None = None,
    overrides: dict[str, Any] | None = None,
    on_iteration=None,
    loaded: Any = None,
    needs_log: str = "",
):
    """Replay iteration ``iteration`` of ``log`` open loop; returns the runner's RunResult.

    ``loaded``: the log already read by ``read_log`` (several replays of one log read it once),
    e.g. ``read_log(log, only={iteration}, strict=False)`` to hold just that trial. ``needs_log``: the
    caller's options that need the replay's log (e.g. "--out"): refused, before the replay
    runs, if the configuration turns recording off.
    """
    from ltdm_control.logread import read_log

    from .runner import Progress, make_config, run

    # not strict: a log damaged elsewhere still replays an iteration it has whole (a trial the
    # damage touched is cut short, "log damaged: ...", so it is no complete iteration here)
    lg = loaded if loaded is not None else read_log(log, only={iteration}, strict=False)
    trials = {t.k: t for t in lg.complete_trials()}
    if iteration not in trials:
        have = ", ".join(str(k) for k, done in lg.iterations if done) or "none"
        cut = [t.reason for t in lg.trials if t.k == iteration and t.reason]
        why = f": it was cut short ({cut[-1]})" if cut else ""
        raise BringupError(f"{log}: no complete iteration {iteration}{why} (complete: {have})")
    exp = lg.experiment
    # controller_node logs before 2026-12 kept the same values under "parameters", and no sim_params
    key = "control_params" if "control_params" in exp else "parameters"
    try:
        control = json.loads(exp.get(key, "{}"))
        sim = json.loads(exp.get("sim_params", "{}"))
    except json.JSONDecodeError as exc:
        raise BringupError(f"{log}: unreadable experiment metadata: {exc}") from None
    if not control:
        if not exp:
            raise BringupError(f"{log}: no ltdm_experiment metadata; cannot rebuild its trajectory")
        raise BringupError(
            f"{log}: its ltdm_experiment metadata has no control_params (keys: {', '.join(sorted(exp))}); "
            "cannot rebuild its trajectory"
        )
    values = dict(control)
    values.update({f"sim.{k}": v for k, v in sim.items()})
    if not sim and "control_period" in exp:
        # a controller node's log: the control period it ran at (the sim's then), with the sim
        # node's default substeps (the node does not know the sim's: --set sim.substeps=N)
        try:
            values["sim.period"] = float(exp["control_period"])
        except ValueError:
            raise BringupError(f"{log}: unreadable control_period {exp['control_period']!r}") from None
    values.update(overrides or {})
    values["experiment.iterations"] = 1
    values["experiment.return_mode"] = "reset"
    values["experiment.state_file"] = ""
    if load_fraction is not None:
        if not 0.0 <= load_fraction <= 2.0:
            raise BringupError(
                f"--load-fraction {load_fraction}: expected 0..2 (of the {arm.RATED_LOAD} kg rated load)"
            )
        payload = load_fraction * arm.RATED_LOAD
    if payload is not None:
        values["sim.payload"] = payload
    cfg = make_config(values)
    if needs_log and not cfg.record["record.enabled"]:
        raise BringupError(
            f"{needs_log} with record.enabled=false: nothing would be written there "
            "(the plots are drawn from the log)"
        )
    traj = _checked_trajectory(log, cfg, trials[iteration], overrides)
    u = np.asarray(trials[iteration].activation, dtype=float)
    missing = ~np.all(np.isfinite(u), axis=1)
    if missing.any():
        first = int(np.flatnonzero(missing)[0])
        raise BringupError(
            f"{log}: iteration {iteration} has no activation for {int(missing.sum())} of its "
            f"{len(u)} samples (the first at sample {first}; a bag that lost or thinned "
            "/ltdm/activation): there is nothing to replay there"
        )
    ctrl = OpenLoopReplay(u)
    return run(
        cfg,
        controller=ctrl,
        log_path=Path(out) if out else None,  # else a dated name, taken as run() takes one
        log_suffix=f"-replay{iteration}-{cfg.sim['payload']:.3f}kg",
        on_iteration=on_iteration,
        progress=Progress(),
        extra_metadata={"replay_of": str(log), "replay_iteration": str(iteration), "controller": "replay"},
        trajectory=traj,
    )


def _checked_trajectory(log, cfg, trial, overrides=None):
    """The trajectory of the log's parameters, if it is the one the trial recorded.

    It is rebuilt from the parameters (a path file is read again, relative to the current
    folder): a path file changed or moved since the run would give another desired path, and
    the replay's errors would be measured against it. BringupError then, naming the user's
    ``overrides`` of ``trajectory.*`` (a --config or --set) where there are any.
    """
    from ltdm_control.build import build_trajectory, control_model
    from ltdm_sim.sim_node import plant_config_from_params

    from ltdm_control import ControlError

    try:
        model = control_model(dt=plant_config_from_params(cfg.sim).dt)
        traj = build_trajectory(cfg.control, model)
    except (ControlError, ParameterError) as exc:
        raise BringupError(f"{log}: cannot rebuild its trajectory: {exc}") from None
    recorded = np.asarray(trial.ee_desired, dtype=float)
    p = np.asarray(traj.p, dtype=float)
    ok = np.isfinite(recorded).all(axis=1)
    if recorded.shape != p.shape or not np.allclose(recorded[ok], p[ok], rtol=0.0, atol=1e-9):
        detail = (
            f"{len(p)} samples against {len(recorded)} recorded"
            if recorded.shape != p.shape
            else f"up to {np.abs(recorded[ok] - p[ok]).max() * 1e3:.3f} mm off"
        )
        name = cfg.control.get("trajectory.file") or "the sine's parameters"
        changed = sorted(k for k in overrides or {} if k.startswith("trajectory."))
        why = (
            f"the override{'s' if len(changed) > 1 else ''} of {', '.join(changed)} (--config, --set) "
            f"change{'' if len(changed) > 1 else 's'} it: a replay drives the log's own path, "
            "leave the trajectory as it was"
            if changed
            else "has the path file changed or moved since the run?"
        )
        raise BringupError(
            f"{log}: the desired path rebuilt from {name} is not the one iteration {trial.k} "
            f"recorded ({detail}): {why}"
        )
    return traj
