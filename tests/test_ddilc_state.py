"""DDILC's learned state (twelfth session's review): what a gap of late periods does to Phi's
next update and to the saturation count.

* Across a gap (``step_across``) the next Phi update pairs the measured output increment with
  the input increment the plant saw, u(i) - u(i0) (it took the last virtual step's, ~1/g of
  it), and the virtual steps' saturations are not counted as applied commands'.
"""

import numpy as np
import pytest
from ltdm_control.ddilc import DdilcCore
from test_ddilc import DT, ToyPlant, _desired

from ltdm_control import kernels

#: Xi moves at this eta (at the default it is inert): the restore of Xi is then visible.
MOVING = {"kp": 40.0, "kd": 0.0, "u_floor": 0.0, "absorb_feedback": False, "eta": 1e9}


def _core(backend, params=None):
    if backend == "numba":
        pytest.importorskip("numba")
    return DdilcCore(3, DT, {**MOVING, **(params or {})}, backend=backend)


# --- items 3 and 4: a gap of late periods -----------------------------------------------------------


def _gap_trial(backend, g=40, gap_at=6):
    """A trial with a gap of ``g`` periods at ``gap_at`` (the plant holds u(i0) meanwhile);
    returns (core, i0, i, saturated steps before the gap) and leaves the trial open after i."""
    core = _core(backend, {"kp": 400.0, "kd": 2.0, "u_floor": 0.25, "eta": 1e-3})
    plant, yd = ToyPlant(DT), _desired()
    y = plant.reset()
    core.begin_trial(yd)
    u = None
    for i in range(gap_at):
        u = core.step(i, y)
        y = plant.step(u)
    sat = core.saturated
    i0, i = gap_at - 1, gap_at - 1 + g
    for _ in range(g - 1):
        y = plant.step(u)
    core.step_across(i0, i, y)
    return core, i0, i, sat


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_after_a_gap_phi_sees_the_increment_the_plant_saw(backend):
    core, i0, i, _ = _gap_trial(backend)
    du, dub = core.u_log[i] - core.u_log[i0], core.ub_log[i] - core.ub_log[i0]
    if backend == "numba":
        kept, kept_b = core._k_st[kernels.DS_DU], core._k_st[kernels.DS_DUB]
    else:
        kept, kept_b = core._du, core._dub
    assert np.linalg.norm(du) > 0.1  # a real jump: the last virtual step's was ~1/40 of it
    np.testing.assert_array_equal(kept, du)
    np.testing.assert_array_equal(kept_b, dub)


def test_after_a_gap_both_backends_make_the_same_phi_update():
    pytest.importorskip("numba")
    a, i0, i, _ = _gap_trial("numpy")
    b, _, _, _ = _gap_trial("numba")
    y = a.yd[i + 1] - 1e-4
    a.step(i + 1, y)
    b.step(i + 1, y)
    np.testing.assert_allclose(a.phi, b.phi, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_saturations_across_a_gap_are_not_counted_as_applied_commands(backend):
    core, i0, i, sat = _gap_trial(backend)
    assert core.virtual_steps == i - i0 - 1
    assert core.virtual_saturated > 30  # the virtual steps saturate here (counted before)
    assert core.saturated - sat in (0, 1)  # the one applied command of the gap: u(i)
    stats = core.end_trial(n_steps=i + 1)
    assert stats["virtual_steps"] == i - i0 - 1
    assert stats["saturated_fraction"] == core.saturated / (i + 1 - core.virtual_steps)
