"""Cost of the whole in-process ``ltdm run`` loop per 1 ms control step, against bare mj_step.

The loop is ``ltdm_bringup.runner.run`` on a short DDILC experiment (sim plant, session,
controller, Hill muscles, MCAP recorder), exactly what ``ltdm run`` executes minus the CLI.
The baseline is ``substeps`` bare ``mujoco.mj_step`` calls of the same arm model (one
control period of physics), measured in the same process.

    .venv/bin/python -P bench/bench_loop.py [--duration 2.0] [--iterations 2] [--profile N]

``--profile N`` runs the loop once under cProfile and prints the top N cumulative costs.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import tempfile
import time
from pathlib import Path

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


def run_loop(record_dir: str | Path, duration: float = 2.0, iterations: int = 2, profile=None):
    """Run the loop once; return ``(seconds per control step, RunResult)``.

    ``profile`` is an optional ``cProfile.Profile`` enabled only around the run.
    """
    from ltdm_bringup.runner import run

    cfg = loop_config(record_dir, duration, iterations)
    log = Path(record_dir) / "bench_loop.mcap"
    if profile is not None:
        profile.enable()
    try:
        res = run(cfg, log_path=log)
    finally:
        if profile is not None:
            profile.disable()
    if res.steps <= 0:
        raise RuntimeError("the loop ran no control steps")
    return res.wall_time / res.steps, res


def profile_loop(record_dir: str | Path, top: int = 10, duration: float = 2.0, iterations: int = 2) -> str:
    """The top ``top`` cumulative costs of one loop run under cProfile, as pstats text."""
    prof = cProfile.Profile()
    run_loop(record_dir, duration, iterations, profile=prof)
    out = io.StringIO()
    pstats.Stats(prof, stream=out).sort_stats("cumulative").print_stats(top)
    return out.getvalue()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration", type=float, default=2.0, help="trial duration (s of sim time)")
    p.add_argument("--iterations", type=int, default=2, help="number of trials")
    p.add_argument("--profile", type=int, default=0, help="also print the top N cumulative costs")
    ns = p.parse_args()
    from ltdm_sim.plant import PlantConfig

    substeps = PlantConfig().substeps
    with tempfile.TemporaryDirectory() as tmp:
        base = bare_control_step(substeps)
        per_step, res = run_loop(tmp, ns.duration, ns.iterations)
        print(f"baseline: {substeps} bare mj_step (one 1 ms control period): {base * 1e6:8.1f} us")
        print(
            f"ltdm run loop: {res.steps} steps in {res.wall_time:.2f} s = {per_step * 1e6:8.1f} us/step "
            f"= {per_step / base:.2f} x baseline (target <= 3); "
            f"errors per iteration {[round(float(s.get('mean_mm', np.nan)), 2) for s in res.summaries]}"
        )
        if ns.profile:
            print(profile_loop(tmp, ns.profile, ns.duration, ns.iterations))


if __name__ == "__main__":
    main()
