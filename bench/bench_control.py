"""Per-step cost of the controller path, as ratios to a bare mujoco.mj_step measured in the same run.

Usage: python bench/bench_control.py [steps]
Prints microseconds per call and the ratio to one mj_step of the arm model (0.5 ms physics step).
"""

from __future__ import annotations

import sys
import time

import mujoco
import numpy as np
from ltdm_control.ddilc import DdilcCore
from ltdm_control.muscle import HillMuscles, params_from_config
from ltdm_sim.plant import ArmPlant

from ltdm_msgs_py import arm


def per_call(fn, n):
    t0 = time.perf_counter()
    for i in range(n):
        fn(i)
    return (time.perf_counter() - t0) / n


def main(n: int = 5000) -> None:
    plant = ArmPlant()
    model, data = plant.model, mujoco.MjData(plant.model)
    t_mj = per_call(lambda i: mujoco.mj_step(model, data), n)

    rng = np.random.default_rng(0)
    y0 = plant.muscle_lengths_at(arm.JOINT_MID)
    yd = y0 + 1e-3 * np.sin(np.arange(n)[:, None] * 1e-3 * 6.0 + np.arange(15))
    ys = yd + 1e-4 * rng.normal(size=yd.shape)
    results = {"mujoco.mj_step": t_mj}
    for causality in ("lag", "fixed_point"):
        core = DdilcCore(15, arm.CONTROL_PERIOD, {"causality": causality})
        core.begin_trial(yd)
        results[f"DDILC step ({causality})"] = per_call(lambda i, c=core: c.step(i, ys[i]), n)
    muscles = HillMuscles(params_from_config(plant.muscle_lengths_at), arm.CONTROL_PERIOD)
    muscles.reset(y0)
    u = np.full(15, 0.1)
    v = np.zeros(15)
    results["Hill step"] = per_call(lambda i: muscles.step(u, ys[i], v), n)
    results["plant.step (2 substeps)"] = per_call(lambda i: plant.step(np.full(15, 10.0)), min(n, 2000))
    for name, t in results.items():
        print(f"{name:28s} {t * 1e6:8.1f} us   {t / t_mj:6.2f} x mj_step")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 5000)
