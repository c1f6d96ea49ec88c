"""Per-step cost of the controller path, as ratios to a bare mujoco.mj_step measured in the same run.

Usage: python bench/bench_control.py [steps] [repeats]

The baseline is *one* ``mujoco.mj_step`` of the arm model: 0.5 ms of physics, half of a 1 ms
control period (the plant takes 2 substeps per period; ``run_all.py``'s baseline is those 2).
Each figure is printed against both: the one 0.5 ms step, and the control period's 2.

Every figure is the best of ``repeats`` (default 5) timed runs of ``steps`` calls, after a
warm-up of its own (the first calls load the compiled kernels from numba's cache and fill the
caches: that one-off is not a per-step cost). Each timed run starts from a fresh set-up
(``begin_trial``, ``reset``), as a trial does.
"""

from __future__ import annotations

import sys
import time

import mujoco
import numpy as np
from ltdm_control.ddilc import DdilcCore
from ltdm_control.muscle import HillMuscles, params_from_config
from ltdm_sim.plant import ArmPlant, PlantConfig

from ltdm_msgs_py import arm

WARMUP = 200  # calls before the timed runs, on a set-up of their own


def best_per_call(fn, n: int, repeats: int, setup=None) -> float:
    """Seconds per call of ``fn(i)``, i < n: a warm-up, then the best of ``repeats`` timed runs.

    ``setup()`` (if given) runs before the warm-up and before each timed run, untimed.
    """
    if setup is not None:
        setup()
    for i in range(min(WARMUP, n)):
        fn(i)
    best = float("inf")
    for _ in range(repeats):
        if setup is not None:
            setup()
        t0 = time.perf_counter()
        for i in range(n):
            fn(i)
        best = min(best, time.perf_counter() - t0)
    return best / n


def ddilc_step(causality: str, yd: np.ndarray, ys: np.ndarray, n: int, repeats: int) -> float:
    """Seconds per ``DdilcCore.step``: a fresh core and ``begin_trial(yd)`` before each run."""
    core: list[DdilcCore] = []

    def fresh():
        core[:] = [DdilcCore(15, arm.CONTROL_PERIOD, {"causality": causality})]
        core[0].begin_trial(yd)

    return best_per_call(lambda i: core[0].step(i, ys[i]), n, repeats, fresh)


def main(n: int = 5000, repeats: int = 5) -> None:
    plant = ArmPlant()
    model, data = plant.model, mujoco.MjData(plant.model)
    substeps = PlantConfig().substeps

    def reset_data():
        mujoco.mj_resetData(model, data)
        data.qpos[:] = arm.JOINT_MID
        data.ctrl[:] = arm.MIN_TENSION

    t_mj = best_per_call(lambda i: mujoco.mj_step(model, data), n, repeats, reset_data)

    rng = np.random.default_rng(0)
    y0 = plant.muscle_lengths_at(arm.JOINT_MID)
    yd = y0 + 1e-3 * np.sin(np.arange(n)[:, None] * 1e-3 * 6.0 + np.arange(15))
    ys = yd + 1e-4 * rng.normal(size=yd.shape)
    results = {"mujoco.mj_step": t_mj}
    for causality in ("lag", "fixed_point"):
        results[f"DDILC step ({causality})"] = ddilc_step(causality, yd, ys, n, repeats)
    muscles = HillMuscles(params_from_config(plant.muscle_lengths_at), arm.CONTROL_PERIOD)
    u = np.full(15, 0.1)
    v = np.zeros(15)
    results["Hill step"] = best_per_call(
        lambda i: muscles.step(u, ys[i], v), n, repeats, lambda: muscles.reset(y0)
    )
    f = np.full(15, 10.0)
    results[f"plant.step ({substeps} substeps)"] = best_per_call(
        lambda i: plant.step(f), min(n, 2000), repeats, plant.reset
    )
    period = substeps * t_mj
    print(
        f"baseline: one mujoco.mj_step of the arm model (0.5 ms of physics) {t_mj * 1e6:.1f} us; "
        f"one 1 ms control period of physics = {substeps} of them = {period * 1e6:.1f} us "
        f"(best of {repeats} x {n} calls after a {WARMUP}-call warm-up, each figure)"
    )
    for name, t in results.items():
        print(
            f"{name:28s} {t * 1e6:8.1f} us   {t / t_mj:6.2f} x one 0.5 ms mj_step   "
            f"{t / period:6.2f} x one control period ({substeps} mj_step)"
        )


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:3]))
