"""How much of a loop step is numeric work, and how much the Python around it.

    .venv/bin/python -P bench/bench_floor.py [--steps 1500] [--repeat 5]

Runs a DDILC session into its first trial, then times variants of the running step on the
same state, each the best of ``--repeat`` runs of ``--steps`` steps:

* *numeric floor*: the two compiled kernels (``kernels.ddilc_step``, ``kernels.muscle_step``)
  called directly, MuJoCo's three calls, the plant's measurement copies and one row copy of
  the step's values (what the recorder does), with no checks and no session;
* the floor with, in turn, ``ArmPlant.step``, ``DdilcController.step`` and ``HillMuscles.step``
  in place of the raw calls, and all three;
* the session and plant step by step (``ltdm run --step-by-step``, no recorder);
* the compiled segment (``ltdm_control.compiled_loop``, what ``ltdm run`` runs; no recorder),
  on a second session brought to the same state.

Printed beside the bare ``mj_step`` baseline. The floor reaches into private attributes of
the controller and the muscles (the kernels' arguments): it measures, it does not control,
and its commands are not the session's (the learning state drifts over the repeats).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import mujoco
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_loop  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=1500, help="steps per timed run (within one 2 s trial)")
    p.add_argument("--repeat", type=int, default=5, help="runs per variant (best is kept)")
    ns = p.parse_args()

    from ltdm_control.build import build_session, control_model
    from ltdm_control.compiled_loop import CompiledLoop
    from ltdm_control.session import _LIMITS as LIMITS
    from ltdm_control.session import drive
    from ltdm_sim.plant import ArmPlant, PlantConfig

    from ltdm_control import kernels

    with tempfile.TemporaryDirectory() as tmp:
        cfg = bench_loop.loop_config(tmp, 2.0, 3)
    model = control_model()

    def running():
        plant = ArmPlant(PlantConfig())
        session = build_session(cfg.control, model=model, recorder=None)
        session.start()
        m, _ = drive(
            session, plant, plant.reset(np.asarray(session.q0)), until=lambda s: s.phase == "running"
        )
        return session, plant, session.on_measurement(m)

    session, plant, f = running()
    m = plant.step(f)  # sample 0 (the muscles' start) done: the session runs sample 1 next
    ctl, mus = session.controller.core, session.muscles
    M, D = plant.model, plant.data
    limits = (np.zeros(15), np.array(plant._max, dtype=float))
    n = min(ns.steps, session.n - 2)

    def variant(use_plant: bool, use_ctl: bool, use_mus: bool) -> float:
        mm = m
        u, out, row = np.empty(15), np.empty(15), np.empty(110)
        t0 = time.perf_counter()
        for i in range(1, n):
            if use_ctl:
                u = session.controller.step(i, mm)
            else:
                kernels.ddilc_step(
                    i, mm.muscle_length, ctl._k_yd, ctl.u_f, ctl.phi, ctl.phi_init, ctl.xi, ctl.xi_lo,
                    ctl.xi_hi, ctl._hist, ctl._reg, ctl._k_st, ctl._k_logs, ctl._k_prm, ctl._fixed,
                    ctl._total, u,
                )  # fmt: skip
            if use_mus:
                out = mus.step(u, mm.muscle_length, mm.muscle_velocity, limits=limits)
            else:
                kernels.muscle_step(
                    u, mm.muscle_length, mm.muscle_velocity, mus._a, mus._lm, mus._vn_prev,
                    mus._vscale_prev, mus._tension, mus._k_table, mus._k_scalars, mus._k_work,
                    mus._pennate, limits[0], limits[1], out,
                )  # fmt: skip
            np.concatenate(
                (mm.q, mm.qd, mm.muscle_length, mm.muscle_velocity, mm.tension, u, out, u, mm.ee_pos,
                 mm.ee_pos),
                out=row,
            )  # fmt: skip
            if use_plant:
                mm = plant.step(out)
            else:
                D.ctrl[:] = out
                mujoco.mj_step2(M, D)
                mujoco.mj_step(M, D, plant.substeps - 1)
                mujoco.mj_step1(M, D)
                mm = plant._measure()
        return (time.perf_counter() - t0) / (n - 1)

    def session_loop() -> float:
        mm = m
        t0 = time.perf_counter()
        k = 0
        while session.phase == "running" and k < n - 1:
            mm = plant.step(session.on_measurement(mm))
            k += 1
        return (time.perf_counter() - t0) / max(k, 1)

    def segment() -> float:
        s2, p2, f2 = running()
        p2.step(f2)
        loop = CompiledLoop.for_plant(p2)
        t0 = time.perf_counter()
        k, _ = loop.run(s2, LIMITS, n - 1)
        return (time.perf_counter() - t0) / k

    base = bench_loop.bare_control_step(plant.substeps)
    print(f"baseline: {plant.substeps} bare mj_step (one 1 ms control period): {base * 1e6:.1f} us")
    rows = [
        ("numeric floor (kernels, MuJoCo, measurement copies, row copy)", (False, False, False)),
        ("  with ArmPlant.step", (True, False, False)),
        ("  with DdilcController.step", (False, True, False)),
        ("  with HillMuscles.step", (False, False, True)),
        ("  with all three", (True, True, True)),
    ]
    for label, flags in rows:
        t = min(variant(*flags) for _ in range(ns.repeat))
        print(f"{label:64s} {t * 1e6:6.1f} us = {t / base:4.2f} x = {1e-3 / t:5.1f} x real time")
    t = session_loop()
    label = "session + plant step by step (--step-by-step, no recorder)"
    print(f"{label:64s} {t * 1e6:6.1f} us = {t / base:4.2f} x = {1e-3 / t:5.1f} x real time")
    segment()  # compilation, if the cache is cold
    t = min(segment() for _ in range(ns.repeat))
    label = "compiled segment, as ltdm run runs it (no recorder)"
    print(f"{label:64s} {t * 1e6:6.1f} us = {t / base:4.2f} x = {1e-3 / t:5.1f} x real time")


if __name__ == "__main__":
    main()
