"""D-H kinematics, Jacobian and redundancy-resolved IK (ltdm_control.kinematics), and the
joint-to-muscle map L(q) (ltdm_control.musclemap), against the MuJoCo model of ltdm_sim."""

from dataclasses import dataclass

import mujoco
import numpy as np
import pytest
from ltdm_control.musclemap import ModelMuscleMap, MuscleMapError, TableMuscleMap
from scipy.spatial.transform import Rotation

from ltdm_control import ControlError
from ltdm_control import kinematics as K
from ltdm_control import trajectory as T
from ltdm_msgs_py import arm


@pytest.fixture(scope="module")
def plant():
    from ltdm_sim.plant import ArmPlant

    return ArmPlant()


@pytest.fixture(scope="module")
def postures():
    rng = np.random.default_rng(11)
    wide = rng.uniform(arm.JOINT_LOWER - 1.0, arm.JOINT_UPPER + 1.0, size=(150, arm.N_JOINTS))
    return np.vstack([np.zeros(arm.N_JOINTS), arm.JOINT_MID, wide])


def _poe_fk(joints, ee, q):
    """Independent FK: product of rotations about the table's axes at the table's offsets."""
    R = np.eye(3)
    p = np.zeros(3)
    for j, qi in zip(joints, q, strict=True):
        p = p + R @ np.asarray(j.offset, dtype=float)
        R = (
            R
            @ Rotation.from_rotvec(np.asarray(j.axis, dtype=float) / np.linalg.norm(j.axis) * qi).as_matrix()
        )
    return p + R @ np.asarray(ee, dtype=float)


def test_fk_matches_mujoco_end_effector(plant, postures):
    for q in postures:
        np.testing.assert_allclose(K.fk(q), plant.ee_pos_at(q), atol=1e-9, rtol=0)
    np.testing.assert_allclose(K.fk_batch(postures), [K.fk(q) for q in postures], atol=1e-13)
    assert K.fk(np.zeros(arm.N_JOINTS)) == pytest.approx([0.0, 0.0, -arm.ARM_LENGTH], abs=1e-12)


def test_dh_table_is_read_only_and_standard_form():
    for name in ("alpha", "a", "theta0", "d", "base", "tool"):
        assert not getattr(K.DH, name).flags.writeable
    # the arm's axes meet pairwise: all a_{i-1} = 0; the segment lengths are the d offsets
    np.testing.assert_allclose(K.DH.a, 0.0, atol=1e-12)
    assert sorted(np.abs(K.DH.d[K.DH.d != 0]).round(6)) == [arm.FOREARM_LENGTH, arm.UPPER_ARM_LENGTH]


@dataclass(frozen=True)
class _J:
    name: str
    offset: tuple
    axis: tuple


@pytest.mark.parametrize(
    "joints",
    [
        # parallel axes with offsets (planar 3R), then a skew axis
        (_J("a", (0, 0, 0), (0, 0, 1)), _J("b", (0.3, 0, 0), (0, 0, 1)), _J("c", (0.2, 0.1, 0), (0, 0, 1)),
         _J("d", (0.1, 0.0, 0.2), (1, 1, 0))),
        # skew axes everywhere, a collinear pair and a non-unit axis
        (_J("a", (0, 0, 0), (0, 1, 0)), _J("b", (0.1, 0.05, 0.2), (1, 0, 1)), _J("c", (0, 0, 0.3), (1, 0, 1)),
         _J("d", (0.05, -0.1, 0.1), (0, 2, 1))),
    ],
    ids=["parallel", "skew-collinear"],
)  # fmt: skip
def test_dh_derivation_on_other_chains(joints):
    ee = (0.05, 0.02, -0.1)
    dh = K.derive_dh(joints, ee)
    rng = np.random.default_rng(5)
    for q in rng.uniform(-2, 2, size=(30, len(joints))):
        T_ = dh.base
        for i, qi in enumerate(q):
            T_ = T_ @ K._dh_matrix(dh.alpha[i], dh.a[i], dh.theta0[i] + qi, dh.d[i])
        np.testing.assert_allclose((T_ @ dh.tool)[:3, 3], _poe_fk(joints, ee, q), atol=1e-12)


def test_fk_matches_independent_product_of_rotations(postures):
    for q in postures[:40]:
        np.testing.assert_allclose(K.fk(q), _poe_fk(arm.JOINTS, arm.END_EFFECTOR_OFFSET, q), atol=1e-12)


def test_jacobian_matches_finite_differences(postures):
    h = 1e-6
    for q in postures[:40]:
        J = K.jacobian(q)
        fd = np.empty((3, arm.N_JOINTS))
        for j in range(arm.N_JOINTS):
            e = np.zeros(arm.N_JOINTS)
            e[j] = h
            fd[:, j] = (K.fk(q + e) - K.fk(q - e)) / (2 * h)
        np.testing.assert_allclose(J, fd, atol=1e-8)


def test_dls_inverse():
    J = K.jacobian(arm.JOINT_MID)
    np.testing.assert_allclose(K.dls_inverse(J), np.linalg.pinv(J), atol=1e-12)
    # the arm straight down is singular (no velocity along z); damping keeps the inverse bounded
    Js = K.jacobian(np.zeros(arm.N_JOINTS))
    assert np.linalg.svd(Js, compute_uv=False)[-1] < 1e-12
    assert np.linalg.norm(K.dls_inverse(Js, 0.02, 0.02), 2) <= 1.0 / (2 * 0.02) + 1e-9


def test_ik_tracks_sine_path_inside_ranges():
    path = T.default_sine()
    dt = 2e-3
    t = np.arange(0, 3.0 + dt / 2, dt)
    s = T.quintic(t / 3.0)
    p = path.positions(s)
    res = K.ik_path(p, dt, pd=path.velocities(s, T.quintic_rate(t / 3.0) / 3.0))
    assert res.error.max() < 1e-4  # 0.1 mm
    fk_err = max(np.linalg.norm(K.fk(q) - pk) for q, pk in zip(res.q[::10], p[::10], strict=True))
    assert fk_err < 1e-4
    assert np.all(res.q > arm.JOINT_LOWER) and np.all(res.q < arm.JOINT_UPPER)
    # qd is the CLIK joint velocity: it agrees with the derivative of the joint path
    np.testing.assert_allclose(res.qd[5:-5], np.gradient(res.q, dt, axis=0)[5:-5], rtol=1e-2, atol=1e-3)
    assert not res.q.flags.writeable


def test_null_space_term_keeps_joints_nearer_mid_range():
    path = T.default_sine()
    dt = 5e-3
    t = np.arange(0, 3.0 + dt / 2, dt)
    s = T.quintic(t / 3.0)
    p = path.positions(s)
    q0 = K.ik_point(p[0])
    with_null = K.ik_path(p, dt, q0, K.IKConfig(k_null=20.0))
    without = K.ik_path(p, dt, q0, K.IKConfig(k_null=0.0))
    cost = [np.mean([K.joint_limit_cost(q) for q in r.q]) for r in (with_null, without)]
    assert cost[0] < 0.8 * cost[1]
    assert with_null.error.max() < 1e-4 and without.error.max() < 1e-4  # both still on the path
    g = K.joint_limit_gradient(arm.JOINT_MID + 0.1)
    fd = (
        K.joint_limit_cost(arm.JOINT_MID + 0.1 + 1e-6) - K.joint_limit_cost(arm.JOINT_MID + 0.1 - 1e-6)
    ) / 2e-6
    assert g.sum() == pytest.approx(fd, rel=1e-6)


def test_ik_errors():
    with pytest.raises(K.KinematicsError, match="not reachable"):
        K.ik_point([2.0, 0.0, 0.0])  # beyond the arm's length
    with pytest.raises(K.KinematicsError, match="shape"):
        K.fk(np.zeros(6))
    with pytest.raises(K.KinematicsError, match="finite"):
        K.jacobian(np.full(7, np.nan))
    with pytest.raises(K.KinematicsError):
        K.ik_path(np.zeros((1, 3)), 1e-3)
    p = K.fk_batch(np.tile(arm.JOINT_MID, (4, 1)))
    with pytest.raises(K.KinematicsError, match="path velocities"):
        K.ik_path(p, 1e-3, pd=np.zeros((3, 3)))
    with pytest.raises(K.KinematicsError, match="path velocities"):
        K.ik_path(p, 1e-3, pd=np.full((4, 3), np.nan))
    for bad in ({"margin": -0.1}, {"margin": np.nan}, {"k_p": np.nan}, {"tol": np.inf}, {"margin": 2.0}):
        with pytest.raises(K.KinematicsError, match="IK"):
            K.IKConfig(**bad)
    assert issubclass(K.KinematicsError, ControlError)


def test_ik_reaches_the_hand_position_of_any_posture_inside_the_ranges():
    """A point reachable inside the ranges is never called unreachable.

    The first posture got within tolerance at the 4th step, then the null-space term pushed
    wrist_deviation onto its stop and the clipped result was 1.3 mm off; the last is a target
    where the start from mid-range ends in a local minimum 0.74 m away.
    """
    known = [[0.04, 0.8, 0.12, 1.37, 0.65, 0.56, -0.89], [0.032, 1.082, 0.979, 0.567, 0.739, -0.591, 0.973]]
    rng = np.random.default_rng(2)
    postures = np.vstack([known, rng.uniform(arm.JOINT_LOWER, arm.JOINT_UPPER, (150, 7))])
    for q_true in postures:
        target = K.fk(q_true)
        q = K.ik_point(target)
        assert np.linalg.norm(K.fk(q) - target) <= K.IKConfig().tol, q_true
        assert np.all(q >= arm.JOINT_LOWER) and np.all(q <= arm.JOINT_UPPER)
    with pytest.raises(K.KinematicsError, match="from 9 start postures"):
        K.ik_point([0.0, 0.0, -1.2])  # 1.2 m below the shoulder: past the 0.98 m arm


# --- joint-to-muscle map ------------------------------------------------------------------------


def _mujoco_lengths(model, data, q):
    data.qpos[:] = q
    mujoco.mj_forward(model, data)
    return data.ten_length.copy()


def test_model_map_matches_mujoco_tendon_lengths(plant, postures):
    from ltdm_sim.model import load_model

    model = load_model()
    data = mujoco.MjData(model)
    mm = ModelMuscleMap(plant)
    inside = np.clip(postures, arm.JOINT_LOWER, arm.JOINT_UPPER)
    for q in inside[:40]:
        np.testing.assert_allclose(mm.lengths(q), _mujoco_lengths(model, data, q), atol=1e-12)
        R = mm.moment_arms(q)
        for j in range(arm.N_JOINTS):
            e = np.zeros(arm.N_JOINTS)
            e[j] = 1e-6
            fd = (_mujoco_lengths(model, data, q + e) - _mujoco_lengths(model, data, q - e)) / 2e-6
            np.testing.assert_allclose(R[:, j], fd, atol=1e-7)
    f = np.linspace(5, 50, arm.N_MUSCLES)
    np.testing.assert_allclose(mm.torques(arm.JOINT_MID, f), -mm.moment_arms(arm.JOINT_MID).T @ f)


def test_model_map_sign_check():
    class Flipped:
        def __init__(self, plant):
            self.p = plant

        def muscle_lengths_at(self, q):
            return self.p.muscle_lengths_at(q)

        def moment_arms_at(self, q):
            return -self.p.moment_arms_at(q)

    class Wrong(Flipped):
        def moment_arms_at(self, q):
            return np.ones((arm.N_MUSCLES, arm.N_JOINTS))

    from ltdm_sim.plant import ArmPlant

    p = ArmPlant()
    flipped = ModelMuscleMap(Flipped(p))
    np.testing.assert_allclose(flipped.moment_arms(arm.JOINT_MID), p.moment_arms_at(arm.JOINT_MID))
    with pytest.raises(MuscleMapError, match="neither"):
        ModelMuscleMap(Wrong(p))
    with pytest.raises(MuscleMapError, match="muscle_lengths_at"):
        ModelMuscleMap(object())


def test_table_map_against_mujoco(plant, postures):
    inside = np.clip(postures, arm.JOINT_LOWER, arm.JOINT_UPPER)
    table = TableMuscleMap()  # nominal moment arms, the sim's lengths at q = 0
    np.testing.assert_allclose(table.lengths(np.zeros(7)), plant.muscle_lengths_at(np.zeros(7)), atol=1e-8)
    np.testing.assert_array_equal(table.moment_arms(arm.JOINT_MID), arm.nominal_moment_arm_matrix())
    err = max(np.abs(table.lengths(q) - plant.muscle_lengths_at(q)).max() for q in inside)
    assert err < 5e-3  # constant moment arms: a few mm over the ranges
    fitted = TableMuscleMap.fit(plant.muscle_lengths_at, degree=3)
    err_fit = max(np.abs(fitted.lengths(q) - plant.muscle_lengths_at(q)).max() for q in inside)
    assert err_fit < 1e-5 and err_fit < err / 100
    mm = ModelMuscleMap(plant)
    for q in inside[:20]:
        np.testing.assert_allclose(fitted.moment_arms(q), mm.moment_arms(q), atol=1e-4)
        # the table's moment arms are the exact derivative of its lengths
        e = np.zeros(7)
        e[3] = 1e-6
        fd = (fitted.lengths(q + e) - fitted.lengths(q - e)) / 2e-6
        np.testing.assert_allclose(fitted.moment_arms(q)[:, 3], fd, atol=1e-8)
    Q = inside[:30]
    Qd = np.random.default_rng(2).normal(size=Q.shape)
    y, yd = fitted.path(Q, Qd)  # vectorised path = the per-sample map
    np.testing.assert_allclose(y, [fitted.lengths(q) for q in Q], atol=1e-14)
    np.testing.assert_allclose(
        yd, [fitted.moment_arms(q) @ v for q, v in zip(Q, Qd, strict=True)], atol=1e-14
    )
    with pytest.raises(MuscleMapError, match="expected"):
        TableMuscleMap(np.zeros((15, 6)))
    with pytest.raises(MuscleMapError, match="unknown"):
        TableMuscleMap.from_config({"coef": []})


def test_the_fast_paths_of_the_trajectory_build_are_the_plain_code_bit_for_bit():
    """The D-H chain with reused buffers, the direct linalg calls of dls_inverse and the chunked
    muscle path give exactly the plain code's numbers (the plain code: a D-H table that is not
    ``K.DH`` itself, ``K._dls_inverse``, ``MuscleMap.path``)."""
    import dataclasses

    from ltdm_control.musclemap import MuscleMap
    from ltdm_sim.plant import ArmPlant

    plain_dh = dataclasses.replace(K.DH)  # equal values, another object: the plain loop
    rng = np.random.default_rng(7)
    Q = rng.uniform(arm.JOINT_LOWER, arm.JOINT_UPPER, (300, arm.N_JOINTS))
    for q in Q:
        assert np.array_equal(K.link_frames(q), K.link_frames(q, plain_dh))
        J, p = K._jacobian_and_fk(q)
        Jp, pp = K._jacobian_and_fk(q, plain_dh)
        assert np.array_equal(J, Jp) and np.array_equal(p, pp)
        for sigma_min in (0.02, 10.0):  # undamped and damped
            assert np.array_equal(K.dls_inverse(J, sigma_min, 0.05), K._dls_inverse(J, sigma_min, 0.05))
    mm = ModelMuscleMap(ArmPlant())
    mm.PATH_CHUNK = 64  # several chunks and a short last one
    QD = rng.normal(0.0, 0.5, Q.shape)
    y, yd = mm.path(Q, QD)
    y0, yd0 = MuscleMap.path(mm, Q, QD)
    assert np.array_equal(y, y0) and np.array_equal(yd, yd0)
