"""The MuJoCo model of the LTDM-Arm matches the arm table: kinematics, tendons, actuators, statics."""

import math

import mujoco
import numpy as np
import pytest
from ltdm_sim.plant import ArmPlant, PlantConfig
from scipy.optimize import lsq_linear

from ltdm_msgs_py import arm
from ltdm_sim import SimError
from ltdm_sim import model as mdl


@pytest.fixture(scope="module")
def model():
    return mdl.load_model()


@pytest.fixture(scope="module")
def plant():
    return ArmPlant()


def _rot(axis, angle):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def _table_fk(q):
    """Forward kinematics straight from arm.JOINTS (Rodrigues), independent of MuJoCo."""
    R, p = np.eye(3), np.zeros(3)
    for j, qj in zip(arm.JOINTS, q, strict=True):
        p = p + R @ np.asarray(j.offset)
        R = R @ _rot(j.axis, qj)
    return p + R @ np.asarray(arm.END_EFFECTOR_OFFSET)


def _postures(n=40):
    """Postures along a joint-space sine path within +-0.3 rad of mid-range (clipped to the limits)."""
    t = np.linspace(0.0, 1.0, n)[:, None]
    phase = np.arange(arm.N_JOINTS) * 0.9
    q = arm.JOINT_MID + 0.3 * np.sin(2 * np.pi * (t + phase / (2 * np.pi)) * np.array([1, 2, 1, 2, 1, 3, 2]))
    return np.clip(q, arm.JOINT_LOWER, arm.JOINT_UPPER)


def test_checked_in_xml_equals_the_generator():
    with open(mdl.MODEL_PATH, encoding="utf-8") as fh:
        assert fh.read() == mdl.build_mjcf(), "regenerate with: python -m ltdm_sim.model"


def test_bad_timestep_is_rejected():
    for bad in (0.0, -1e-3, float("nan")):
        with pytest.raises(SimError, match="timestep"):
            mdl.build_mjcf(bad)


def test_joints_follow_the_table(model):
    assert model.njnt == arm.N_JOINTS and model.nq == arm.N_JOINTS
    for i, j in enumerate(arm.JOINTS):
        assert mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, i) == j.name
        assert model.jnt_type[i] == mujoco.mjtJoint.mjJNT_HINGE
        assert model.jnt_limited[i]
        np.testing.assert_allclose(model.jnt_range[i], [j.lower, j.upper])
        np.testing.assert_allclose(model.jnt_axis[i], j.axis)
        np.testing.assert_allclose(model.body_pos[model.jnt_bodyid[i]], j.offset)
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    np.testing.assert_allclose(model.opt.gravity, [0, 0, -arm.GRAVITY])
    assert (model.dof_damping > 0).all() and (model.dof_frictionloss > 0).all()


def test_masses_are_those_stated():
    m = mdl.load_model()
    mass = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b): m.body_mass[b] for b in range(m.nbody)}
    assert mass["upper_arm"] == pytest.approx(mdl.UPPER_ARM_MASS)
    assert mass["forearm"] == pytest.approx(mdl.FOREARM_MASS)
    assert mass["hand"] == pytest.approx(mdl.HAND_MASS)
    assert mass[mdl.PAYLOAD_BODY] == 0.0
    mdl.set_payload_mass(m, 0.5)
    bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, mdl.PAYLOAD_BODY)
    assert m.body_mass[bid] == 0.5 and m.body_subtreemass[0] == pytest.approx(sum(mass.values()) + 0.5)
    with pytest.raises(SimError, match="payload"):
        mdl.set_payload_mass(m, -0.1)


def test_end_effector_at_zero_and_fk_matches_the_table(plant):
    np.testing.assert_allclose(plant.ee_pos_at(np.zeros(7)), [0.0, 0.0, -arm.ARM_LENGTH], atol=1e-12)
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.uniform(arm.JOINT_LOWER, arm.JOINT_UPPER)
        np.testing.assert_allclose(plant.ee_pos_at(q), _table_fk(q), atol=1e-12)


def test_muscle_length_at_zero_matches_the_table(plant):
    np.testing.assert_allclose(plant.muscle_lengths_at(np.zeros(7)), arm.MUSCLE_LENGTH_AT_ZERO, atol=2e-9)


def test_tendons_and_actuators_follow_the_table(model):
    assert model.ntendon == arm.N_MUSCLES and model.nu == arm.N_MUSCLES
    for i, m in enumerate(arm.MUSCLES):
        assert mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_TENDON, i) == m.name
        assert model.actuator_trntype[i] == mujoco.mjtTrn.mjTRN_TENDON
        assert model.actuator_trnid[i, 0] == i
        assert model.actuator_gear[i, 0] == -1.0
        np.testing.assert_allclose(model.actuator_ctrlrange[i], [0.0, m.max_tension * mdl.CTRL_HEADROOM])


def test_moment_arms_have_the_tables_sign_and_size_over_the_whole_range(plant):
    rng = np.random.default_rng(7)
    for j in range(arm.N_JOINTS):
        for qj in np.linspace(arm.JOINT_LOWER[j], arm.JOINT_UPPER[j], 15):
            q = rng.uniform(arm.JOINT_LOWER, arm.JOINT_UPPER)
            q[j] = qj
            R = plant.moment_arms_at(q)
            for i in arm.muscles_of_joint(j):
                m = arm.MUSCLES[i]
                # Sign: side +1 means the length falls as the joint angle rises.
                assert -m.side * R[i, j] > 0.0, (m.name, qj)
                assert 0.8 * m.moment_arm < abs(R[i, j]) < 1.2 * m.moment_arm, (m.name, qj, R[i, j])
                # Each muscle spans its own joint only.
                np.testing.assert_allclose(np.delete(R[i], j), 0.0, atol=1e-12)
    # At mid-range the moment arms are the nominal ones.
    nominal = arm.nominal_moment_arm_matrix()
    np.testing.assert_allclose(plant.moment_arms_at(arm.JOINT_MID), nominal, atol=1e-6)
    # Not a pulley of constant radius: the moment arm depends on the posture.
    q_lo, q_hi = np.array(arm.JOINT_LOWER), np.array(arm.JOINT_UPPER)
    assert np.abs(plant.moment_arms_at(q_lo) - plant.moment_arms_at(q_hi)).max() > 1e-3


def test_moment_arms_are_the_derivative_of_the_lengths(plant):
    q = np.array([0.1, 0.3, 0.9, 1.2, 0.4, -0.5, 0.6])
    R = plant.moment_arms_at(q)
    h = 1e-6
    for j in range(arm.N_JOINTS):
        dq = np.zeros(7)
        dq[j] = h
        fd = (plant.muscle_lengths_at(q + dq) - plant.muscle_lengths_at(q - dq)) / (2 * h)
        np.testing.assert_allclose(fd, R[:, j], atol=1e-7)


def test_rated_load_can_be_held_along_a_sine_path_within_tension_limits():
    """Statics: gravity with the full 2.5 kg at the hand is balanced by tensions in [PRETENSION, max]."""
    plant = ArmPlant(PlantConfig(payload=arm.RATED_LOAD))
    worst_residual, worst_use = 0.0, 0.0
    for q in _postures():
        tau = plant.holding_torque_at(q)  # what the muscles must make (N m)
        A = -plant.moment_arms_at(q).T  # joint torque = A @ f
        sol = lsq_linear(A, tau, bounds=(arm.MIN_TENSION, arm.MAX_TENSION))
        worst_residual = max(worst_residual, np.abs(A @ sol.x - tau).max())
        worst_use = max(worst_use, (sol.x / arm.MAX_TENSION).max())
    assert worst_residual < 1e-6, f"rated load not holdable: torque residual {worst_residual:.3g} N m"
    assert worst_use > 0.2  # the load is really there: the muscles work for it


def test_rated_load_can_be_held_in_every_posture_of_the_papers_sine_task():
    """The same statics along the IK solution of the paper's default 60 s sine hand path."""
    from ltdm_control.build import build_trajectory, control_model

    model = control_model()
    traj = build_trajectory({"trajectory.duration": 60.0}, model)
    plant = ArmPlant(PlantConfig(payload=arm.RATED_LOAD))
    worst = 0.0
    for q in traj.q[::500]:
        tau = plant.holding_torque_at(q)
        A = -plant.moment_arms_at(q).T
        sol = lsq_linear(A, tau, bounds=(arm.MIN_TENSION, arm.MAX_TENSION))
        worst = max(worst, np.abs(A @ sol.x - tau).max())
    assert worst < 1e-6, f"the rated load cannot be held somewhere on the task: residual {worst:.3g} N m"
