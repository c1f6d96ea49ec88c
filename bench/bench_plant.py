"""Cost of one ArmPlant.step relative to bare mujoco.mj_step of the same model, measured in the same run.

Prints ratios (not absolute speeds): plant step (substeps physics steps plus the command/measurement
bookkeeping) over ``substeps`` bare ``mj_step`` calls, for the ideal plant and with the prototype effects.

    .venv/bin/python bench/bench_plant.py [n_periods]
"""

from __future__ import annotations

import sys
import time

import mujoco
import numpy as np
from ltdm_sim.effects import EffectsConfig
from ltdm_sim.plant import ArmPlant, PlantConfig

from ltdm_msgs_py import arm


def _best(fn, n: int, repeats: int = 5) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(n)
        best = min(best, time.perf_counter() - t0)
    return best / n


def main(n: int = 5000) -> None:
    rng = np.random.default_rng(0)
    cmds = arm.MIN_TENSION + rng.uniform(0.0, 30.0, (n, arm.N_MUSCLES))
    for substeps in (1, 2):
        for name, effects in (("ideal", EffectsConfig()), ("prototype", EffectsConfig.prototype())):
            plant = ArmPlant(PlantConfig(substeps=substeps, effects=effects))
            model, data = plant.model, mujoco.MjData(plant.model)
            data.qpos[:] = arm.JOINT_MID

            def bare(k, model=model, data=data, substeps=substeps):
                for i in range(k):
                    data.ctrl[:] = cmds[i]
                    mujoco.mj_step(model, data, nstep=substeps)

            def stepped(k, plant=plant):
                plant.reset()
                for i in range(k):
                    plant.step(cmds[i])

            t_bare, t_plant = _best(bare, n), _best(stepped, n)
            ratio = t_plant / t_bare
            print(f"substeps={substeps} {name:9s}: plant step / {substeps} bare mj_step = {ratio:5.2f}")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 5000)
