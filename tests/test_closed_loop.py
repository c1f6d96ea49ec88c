"""The closed loop on the arm sim: DDILC learns a short sine trial and beats PID and CMC."""

import numpy as np
import pytest
from conftest import sine_trajectory

from ltdm_msgs_py import arm

pytest.importorskip("mujoco")
from ltdm_control.baselines import Cmc, NonlinearPid  # noqa: E402
from ltdm_control.controller import StaticBaseline  # noqa: E402
from ltdm_control.ddilc import DdilcController  # noqa: E402
from ltdm_control.loop import run_experiment  # noqa: E402
from ltdm_control.muscle import HillMuscles, params_from_config  # noqa: E402
from ltdm_sim.plant import ArmPlant, PlantConfig  # noqa: E402

DT = arm.CONTROL_PERIOD


@pytest.fixture(scope="module")
def setup():
    plant = ArmPlant(PlantConfig(dt=DT))
    mp = params_from_config(plant.muscle_lengths_at)
    return plant, mp, sine_trajectory(plant, 3.0)


def test_ddilc_falls_across_iterations_and_beats_pid_and_cmc(setup):
    plant, mp, traj = setup
    muscles = HillMuscles(mp, DT)
    base = StaticBaseline(muscles, plant.holding_torque_at, plant.moment_arms_at)
    ddilc = DdilcController(baseline=base)
    res = run_experiment(plant, ddilc, muscles, traj, 5)
    errs = [r.mean_error_mm for r in res]
    print("DDILC mean end-effector error per iteration (mm):", [round(e, 2) for e in errs])
    assert all(b < a for a, b in zip(errs, errs[1:], strict=False)), errs
    assert errs[-1] < 0.3 * errs[0], errs
    pid = NonlinearPid(muscles=muscles, moment_arms=plant.moment_arms_at)
    e_pid = run_experiment(plant, pid, muscles, traj, 1)[0].mean_error_mm
    cmc = Cmc(muscles=muscles, model=plant.model, moment_arms=plant.moment_arms_at)
    e_cmc = run_experiment(plant, cmc, muscles, traj, 1)[0].mean_error_mm
    print(f"PID {e_pid:.2f} mm, CMC {e_cmc:.2f} mm, DDILC after 5 iterations {errs[-1]:.2f} mm")
    assert errs[-1] < e_pid and errs[-1] < e_cmc
    # the record is complete and within the cable and excitation limits
    r = res[-1]
    assert r.u.shape == (len(traj.t), 15) and r.tension.shape == (len(traj.t), 15)
    assert r.u.min() >= 0 and r.u.max() <= 1
    assert np.all(r.tension >= arm.MIN_TENSION) and np.all(r.tension <= arm.MAX_TENSION)
    assert r.stats["learned"] and np.isfinite(r.ee_error).all()


def test_on_the_papers_sine_path_ddilc_learns_past_pid_and_cmc():
    """The paper's 3-D sine hand path (shortened to 3 s), through IK and the model's muscle map."""
    from ltdm_control.build import build_session, build_trajectory, control_model
    from ltdm_control.session import drive

    model = control_model()
    traj = build_trajectory({"trajectory.duration": 3.0}, model)

    def run(controller, iterations, extra=None):
        s = build_session(
            {"experiment.controller": controller, "experiment.iterations": iterations,
             "experiment.return_mode": "reset", **(extra or {})},
            model=model,
            trajectory=traj,
        )  # fmt: skip
        plant = ArmPlant(PlantConfig(dt=DT))
        s.start()
        drive(s, plant, plant.reset(traj.q[0]))
        return [r["mean_mm"] for r in s.summaries]

    ddilc = run("ddilc", 5)
    # The learning rule itself (eq. 25), without the feedback's absorption: it learns alone
    # (a tests review: zeroing its term passed, the absorption doing all the learning), and
    # with beta = 0 the trials repeat exactly, so the fall is the rule's.
    alone = run("ddilc", 4, {"ddilc.absorb_feedback": False})
    none = run("ddilc", 3, {"ddilc.absorb_feedback": False, "ddilc.beta": 0.0, "ddilc.q_cutoff": 0.0})
    print(f"paper path, 3 s: eq. 25 alone {[round(e, 2) for e in alone]} mm, beta = 0 {none} mm")
    assert all(b < a for a, b in zip(alone, alone[1:], strict=False)) and alone[-1] < 0.7 * alone[0], alone
    assert none == pytest.approx([alone[0]] * 3, rel=1e-9), none
    pid, cmc = run("pid", 1)[0], run("cmc", 1)[0]
    print(f"paper path, 3 s: DDILC {[round(e, 2) for e in ddilc]} mm, PID {pid:.2f} mm, CMC {cmc:.2f} mm")
    assert all(b < a for a, b in zip(ddilc, ddilc[1:], strict=False)), ddilc
    assert ddilc[-1] < pid and ddilc[-1] < cmc
