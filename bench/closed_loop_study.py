"""Exploratory study (not a test): DDILC vs baselines on the arm sim, a short sine trial.

Usage: python bench/closed_loop_study.py [seconds] [iterations] [controller ...] [key=value ...]
Prints the mean end-effector error (mm) per iteration for each controller.
"""

from __future__ import annotations

import sys
import time
from types import SimpleNamespace

import numpy as np
from ltdm_control.baselines import Cmc, NonlinearPid, PTypeIlc
from ltdm_control.controller import StaticBaseline
from ltdm_control.ddilc import DdilcController
from ltdm_control.loop import run_experiment
from ltdm_control.muscle import HillMuscles, params_from_config
from ltdm_sim.plant import ArmPlant, PlantConfig

from ltdm_msgs_py import arm


def sine_trajectory(plant, seconds=3.0, dt=arm.CONTROL_PERIOD, amp=0.15, period=None):
    """A joint-space sine around mid-range (a stand-in for trajectory.py's hand path)."""
    n = int(round(seconds / dt))
    t = np.arange(n) * dt
    period = period or seconds / 2.0
    span = (arm.JOINT_UPPER - arm.JOINT_LOWER) * amp
    phase = np.linspace(0.0, np.pi, arm.N_JOINTS)
    s = 0.5 * (1.0 - np.cos(np.pi * np.clip(t / 0.5, 0, 1)))  # smooth start from rest
    q = (
        arm.JOINT_MID
        + s[:, None] * span * np.sin(2 * np.pi * t[:, None] / period + phase)
        - s[:, None] * span * np.sin(phase)
    )
    y = np.array([plant.muscle_lengths_at(qi) for qi in q])
    p = np.array([plant.ee_pos_at(qi) for qi in q])
    return SimpleNamespace(t=t, q=q, y=y, p=p, yd=np.gradient(y, dt, axis=0), dt=dt)


def make(name, plant, muscles, params):
    base = StaticBaseline(muscles, plant.holding_torque_at, plant.moment_arms_at)
    if name == "ddilc":
        return DdilcController(params, baseline=base)
    if name == "pid":
        return NonlinearPid(params, muscles=muscles, moment_arms=plant.moment_arms_at)
    if name == "cmc":
        return Cmc(params, muscles=muscles, model=plant.model, moment_arms=plant.moment_arms_at)
    if name == "pilc":
        return PTypeIlc(params, baseline=base)
    raise SystemExit(f"unknown controller {name}")


def main(argv):
    seconds = float(argv[0]) if argv else 3.0
    iters = int(argv[1]) if len(argv) > 1 else 5
    names = [a for a in argv[2:] if "=" not in a] or ["ddilc", "pid", "cmc"]
    params = {}
    for a in argv[2:]:
        if "=" in a:
            k, v = a.split("=", 1)
            params[k] = eval(v)  # exploratory script: trusted input
    plant = ArmPlant(PlantConfig())
    traj = sine_trajectory(plant, seconds)
    mp = params_from_config(plant.muscle_lengths_at)
    for name in names:
        muscles = HillMuscles(mp, traj.dt)
        ctl = make(name, plant, muscles, {k: v for k, v in params.items() if k.startswith(name + ".")})
        t0 = time.perf_counter()
        res = run_experiment(plant, ctl, muscles, traj, iters if name in ("ddilc", "pilc") else 1)
        el = time.perf_counter() - t0
        print(name, [round(r.mean_error_mm, 2) for r in res], f"{el:.1f}s", res[-1].stats)


if __name__ == "__main__":
    main(sys.argv[1:])
