"""The arm table: one source of truth, immutable, self-consistent."""

import numpy as np
import pytest

from ltdm_msgs_py import arm


def test_numbers_from_the_paper():
    assert arm.N_JOINTS == 7 and arm.N_MUSCLES == 15
    assert arm.ARM_LENGTH == pytest.approx(0.982)
    np.testing.assert_allclose(arm.JOINT_LOWER, [0, 0, 0, 0, 0, -1, -1])
    np.testing.assert_allclose(arm.JOINT_UPPER, [0.4, 1.1, 1.1, 1.57, 1.57, 1, 1])
    groups = [m.group for m in arm.MUSCLES]
    assert [groups.count(g) for g in ("shoulder", "elbow", "forearm", "wrist")] == [7, 2, 2, 4]


def test_every_joint_has_an_antagonistic_pair_and_each_muscle_one_joint():
    for j in range(arm.N_JOINTS):
        idx = arm.muscles_of_joint(j)
        assert {arm.MUSCLES[i].side for i in idx} == {-1, 1}
    for i in range(arm.N_MUSCLES):
        assert arm.antagonists(i), arm.MUSCLES[i].name
        assert all(arm.MUSCLES[a].joint == arm.MUSCLES[i].joint for a in arm.antagonists(i))


def _constant_arrays():
    return {n: v for n, v in vars(arm).items() if isinstance(v, np.ndarray)}


def test_constants_are_read_only():
    for a in (arm.JOINT_LOWER, arm.JOINT_UPPER, arm.MAX_TENSION, arm.MUSCLE_SIDE):
        with pytest.raises(ValueError):
            a[0] = 1.0


def test_constants_cannot_be_made_writable_again():
    """An array owning its data takes ``setflags(write=True)``; the constants must refuse it,
    their bases too (a view of a writable private array would only move the door)."""
    arrays = _constant_arrays()
    assert {"JOINT_LOWER", "JOINT_UPPER", "MAX_TENSION", "MIN_TENSION", "MUSCLE_JOINT"} <= set(arrays)
    for name, a in arrays.items():
        before = a.copy()
        b = a
        while isinstance(b, np.ndarray):
            with pytest.raises(ValueError, match="WRITEABLE"):
                b.setflags(write=True)
            b = b.base
        assert a.flags.aligned and a.flags.c_contiguous, name
        np.testing.assert_array_equal(a, before)
    assert arm.MUSCLE_JOINT.dtype == np.int64 and arm.JOINT_LOWER.dtype == np.float64


def test_nominal_moment_arm_matrix_signs():
    R = arm.nominal_moment_arm_matrix()
    assert R.shape == (15, 7)
    for i, m in enumerate(arm.MUSCLES):
        assert np.count_nonzero(R[i]) == 1
        assert np.sign(R[i, m.joint]) == -m.side
