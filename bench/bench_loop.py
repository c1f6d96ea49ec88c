"""Cost of the whole in-process ``ltdm run`` loop per 1 ms control step, against bare mj_step.

The loop is ``ltdm_bringup.runner.run`` on a short DDILC experiment (sim plant, session,
controller, Hill muscles, MCAP recorder), exactly what ``ltdm run`` executes minus the CLI.
The baseline is ``substeps`` bare ``mujoco.mj_step`` calls of the same arm model (one
control period of physics), measured in the same process.

    .venv/bin/python -P bench/bench_loop.py [--duration 2.0] [--iterations 2] [--repeat N] [--profile N]

``--repeat N`` (for a shared, loaded machine) interleaves N rounds of baseline and loop and
prints each round's ratios and their medians, for two figures of the steady state, both
without the one-off set-up (model, trajectory, first compilation):

* *marginal*: the wall time from the first trial's end to the last's, per control step in
  between (trials 2..N of one run: a mean over its cycles);
* *trial cycle*: the median of the times between the ends of consecutive trials of one run,
  per control step of a cycle (the trial's steps, its start and end: muscle reset, learning
  update, recorder flush, plant reset); the run has ``iterations`` - 1 cycles.

Both come from the trial-end timestamps of one run (``iterations`` >= 2). Each round's line
says how many cycles its median is of; the last line gives the medians over the rounds.

Each figure is also printed as a *real-time factor*: simulated time over wall time, the
1 ms control period over the cost of a step (issue 8: at least 25x).

``--whole N`` also times a whole ``ltdm run`` of the shipped ``run.yaml`` (the paper's 60 s
trials) with N iterations, set-up included (trajectory, log, first compilation and imports
of a fresh process are not: the warm-up run has them), and prints its real-time factor.

``--no-record`` runs the ``--repeat`` rounds with ``record.enabled = false`` (the loop without
its MCAP log, for the recorder's share).

``--step-by-step`` runs the loop without its compiled segments (``ltdm run --step-by-step``:
every step through the Python session and plant), for what the segments buy.

``--profile N`` runs the loop once under cProfile and prints the top N cumulative costs.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from ltdm_msgs_py import arm


def loop_config(record_dir: str | Path, duration: float = 2.0, iterations: int = 2, **extra):
    """The short DDILC run config (``ltdm_bringup.runner.RunConfig``) of the loop benchmark."""
    from ltdm_bringup.runner import make_config

    values = {
        "experiment.controller": "ddilc",
        "trajectory.duration": float(duration),
        "experiment.iterations": int(iterations),
        "experiment.return_mode": "reset",
        "record.dir": str(record_dir),
        "record.overwrite": True,
    }
    values.update(extra)
    return make_config(values)


def bare_control_step(substeps: int, n: int = 4000, repeats: int = 3) -> float:
    """Seconds per control period of bare physics: ``substeps`` mj_step calls of the arm model (best)."""
    from ltdm_sim.model import load_model

    model = load_model(timestep=arm.CONTROL_PERIOD / substeps)
    data = mujoco.MjData(model)
    best = float("inf")
    for _ in range(repeats):
        mujoco.mj_resetData(model, data)
        data.qpos[:] = arm.JOINT_MID
        data.ctrl[:] = arm.MIN_TENSION
        t0 = time.perf_counter()
        for _ in range(n):
            mujoco.mj_step(model, data, nstep=substeps)
        best = min(best, time.perf_counter() - t0)
    return best / n


def run_loop(
    record_dir: str | Path,
    duration: float = 2.0,
    iterations: int = 2,
    profile=None,
    trial_ends=None,
    record: bool = True,
    compiled: bool = True,
):
    """Run the loop once; return ``(seconds per control step, RunResult)``.

    ``compiled=False``: every step the Python way (``ltdm run --step-by-step``).

    ``profile`` is an optional ``cProfile.Profile`` enabled only around the run;
    ``trial_ends`` an optional list that gets the ``time.perf_counter()`` of each trial's end.
    """
    from ltdm_bringup.runner import run

    cfg = loop_config(record_dir, duration, iterations, **({} if record else {"record.enabled": False}))
    log = Path(record_dir) / "bench_loop.mcap"
    on_iteration = None if trial_ends is None else (lambda summary: trial_ends.append(time.perf_counter()))
    if profile is not None:
        profile.enable()
    try:
        res = run(cfg, log_path=log, on_iteration=on_iteration, compiled=compiled)
    finally:
        if profile is not None:
            profile.disable()
    if res.steps <= 0:
        raise RuntimeError("the loop ran no control steps")
    return res.wall_time / res.steps, res


def steady_costs(
    record_dir: str | Path, duration: float, iterations: int, record: bool = True, compiled: bool = True
) -> dict[str, float]:
    """Seconds per control step of one run of ``iterations`` (>= 2) trials, from its trial ends.

    All from the one run (the perf_counter of each trial's end, ``on_iteration``):

    * ``marginal``: wall time from the first trial's end to the last's, over the control steps
      in between (trials 2..N with everything between trials: the set-up and the first trial,
      with the trajectory's IK and the first compilation, are left out);
    * ``cycle``: the median of the times between consecutive trial ends, per step of a cycle;
    * ``per_step``: the whole run's wall time per step, set-up included;

    and ``cycles`` (how many cycles the median is of), ``steps_per_cycle``, ``steps``. The
    steps after the first trial's end are taken as ``steps`` minus that trial's ``samples``
    (the run ends with its last trial).
    """
    if iterations < 2:
        raise ValueError("steady_costs needs at least 2 trials (1 cycle)")
    ends: list[float] = []
    per_step, res = run_loop(
        record_dir, duration, iterations, trial_ends=ends, record=record, compiled=compiled
    )
    if len(ends) != iterations or len(res.summaries) != iterations:
        raise RuntimeError(f"the loop ended {len(ends)} of {iterations} trials")
    after_first = res.steps - int(res.summaries[0]["samples"])
    per_cycle = after_first / (iterations - 1)
    if after_first <= 0:
        raise RuntimeError("no control steps after the first trial's end")
    cycles = [b - a for a, b in zip(ends, ends[1:], strict=False)]
    return {
        "marginal": (ends[-1] - ends[0]) / after_first,
        "cycle": statistics.median(cycles) / per_cycle,
        "per_step": per_step,
        "cycles": len(cycles),
        "steps_per_cycle": per_cycle,
        "steps": res.steps,
        "log": res.log_path,
    }


RUN_YAML = Path(__file__).resolve().parents[1] / "ltdm_bringup" / "ltdm_bringup" / "config" / "run.yaml"


def whole_run(record_dir: str | Path, iterations: int = 3):
    """A whole ``ltdm run`` of ``run.yaml`` (60 s trials), set-up included; ``(wall s, sim s, RunResult)``."""
    from ltdm_bringup.runner import load_yaml, make_config, run

    values = load_yaml(RUN_YAML)
    values.update(
        {
            "experiment.iterations": int(iterations),
            "record.dir": str(record_dir),
            "record.overwrite": True,
        }
    )
    t0 = time.perf_counter()
    res = run(make_config(values), log_path=Path(record_dir) / "whole.mcap")
    wall = time.perf_counter() - t0
    return wall, res.steps * arm.CONTROL_PERIOD, res


def profile_loop(record_dir: str | Path, top: int = 10, duration: float = 2.0, iterations: int = 2) -> str:
    """The top ``top`` cumulative costs of one loop run under cProfile, as pstats text."""
    prof = cProfile.Profile()
    run_loop(record_dir, duration, iterations, profile=prof)
    out = io.StringIO()
    pstats.Stats(prof, stream=out).sort_stats("cumulative").print_stats(top)
    return out.getvalue()


def repeated(
    record_dir: str | Path,
    substeps: int,
    rounds: int,
    duration: float,
    iterations: int,
    record: bool = True,
    compiled: bool = True,
    step_by_step: bool = False,
    out=print,
) -> dict[str, Any]:
    """``rounds`` interleaved rounds of baseline and loop; the per-round figures and their medians.

    A round: the baseline (``substeps`` bare mj_step), one run of ``iterations`` trials
    (:func:`steady_costs`), with ``step_by_step`` also one run without compiled segments, then
    the baseline again; the quieter (smaller) baseline of the round divides the round's figures.
    ``out`` gets one line per round and the medians (None: silent).

    Returns ``rounds``: a list of dicts (``base`` s, ``marginal`` / ``cycle`` / ``per_step`` s,
    ``slow_cycle`` s with ``step_by_step``, ``cycles``, ``steps``), and ``median``: per figure,
    the median over the rounds of its ratio to the round's baseline (``rtf``: of the trial
    cycle's real-time factor), and ``log``, the last round's log.
    """
    run_loop(Path(record_dir) / "warm", 1.0, 1)  # imports, caches, compilation: not part of a figure
    rows: list[dict[str, Any]] = []
    log = None
    for k in range(rounds):
        base = bare_control_step(substeps)
        r = steady_costs(Path(record_dir) / "loop", duration, iterations, record, compiled)
        log = r.pop("log")
        if step_by_step:
            slow = steady_costs(Path(record_dir) / "slow", duration, iterations, record, compiled=False)
            r["slow_cycle"] = slow["cycle"]
        r["base"] = min(base, bare_control_step(substeps))  # the quieter of the two
        rows.append(r)
        if out is not None:
            b = r["base"]
            slow = f"; step-by-step cycle {r['slow_cycle'] / b:5.2f} x" if step_by_step else ""
            out(
                f"round {k}: baseline {b * 1e6:6.1f} us; incl. set-up {r['per_step'] / b:5.2f} x; "
                f"marginal {r['marginal'] * 1e6:6.1f} us = {r['marginal'] / b:5.2f} x; trial cycle "
                f"{r['cycle'] * 1e6:6.1f} us = {r['cycle'] / b:5.2f} x (median of {r['cycles']} cycles) "
                f"= {arm.CONTROL_PERIOD / r['cycle']:5.1f} x real time{slow}"
            )
    keys = ["per_step", "marginal", "cycle"] + (["slow_cycle"] if step_by_step else [])
    med = {key: statistics.median(r[key] / r["base"] for r in rows) for key in keys}
    med["rtf"] = statistics.median(arm.CONTROL_PERIOD / r["cycle"] for r in rows)
    med["base"] = statistics.median(r["base"] for r in rows)
    med["log"] = log
    if out is not None:
        best_m = min(r["marginal"] / r["base"] for r in rows)
        best_c = min(r["cycle"] / r["base"] for r in rows)
        out(
            f"median of {rounds} rounds: marginal {med['marginal']:.2f} x, trial cycle {med['cycle']:.2f} x "
            f"baseline (target <= 3); best {best_m:.2f} x, {best_c:.2f} x; trial cycle {med['rtf']:.1f} x "
            f"real time (target >= 25), best {max(arm.CONTROL_PERIOD / r['cycle'] for r in rows):.1f} x"
        )
    return {"rounds": rows, "median": med}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration", type=float, default=2.0, help="trial duration (s of sim time)")
    p.add_argument("--iterations", type=int, default=2, help="number of trials")
    p.add_argument("--repeat", type=int, default=0, help="interleaved rounds of steady-state figures")
    p.add_argument("--profile", type=int, default=0, help="also print the top N cumulative costs")
    p.add_argument("--whole", type=int, default=0, help="also a whole run.yaml run of N 60 s trials")
    p.add_argument("--no-record", action="store_true", help="--repeat rounds without the MCAP recorder")
    p.add_argument(
        "--step-by-step",
        action="store_true",
        help="the loop without compiled segments (ltdm run --step-by-step)",
    )
    ns = p.parse_args()
    from ltdm_sim.plant import PlantConfig

    substeps = PlantConfig().substeps
    with tempfile.TemporaryDirectory() as tmp:
        if ns.repeat:
            repeated(
                tmp,
                substeps,
                ns.repeat,
                ns.duration,
                max(ns.iterations, 2),
                not ns.no_record,
                not ns.step_by_step,
            )
        else:
            base = bare_control_step(substeps)
            per_step, res = run_loop(tmp, ns.duration, ns.iterations, compiled=not ns.step_by_step)
            print(f"baseline: {substeps} bare mj_step (one 1 ms control period): {base * 1e6:8.1f} us")
            print(
                f"ltdm run loop: {res.steps} steps in {res.wall_time:.2f} s = {per_step * 1e6:8.1f} us/step "
                f"= {per_step / base:.2f} x baseline (target <= 3); "
                f"errors per iteration {[round(float(s.get('mean_mm', np.nan)), 2) for s in res.summaries]}"
            )
        if ns.whole:
            wall, sim, res = whole_run(tmp, ns.whole)
            print(
                f"whole run.yaml run, {ns.whole} x 60 s incl. set-up: {res.steps} steps, {sim:.0f} s sim "
                f"in {wall:.1f} s = {sim / wall:.1f} x real time (target >= 25)"
            )
        if ns.profile:
            print(profile_loop(tmp, ns.profile, ns.duration, ns.iterations))


if __name__ == "__main__":
    main()
