"""DDILC review (ninth session): defects a reviewer confirmed, each held by a test here.

The two backends refuse the same steps; a non-finite measurement or state is refused, never
learned; impossible reset bounds are refused at construction; ``causality="fixed_point"`` is a
negative feedback on the measured error; the normalised Xi step is opt-in.
"""

import numpy as np
import pytest
from ltdm_control.ddilc import DdilcCore

from ltdm_control import ControlError

M, N, DT = 15, 60, 1e-3


def _core(backend, params=None):
    if backend == "numba":
        pytest.importorskip("numba")
    return DdilcCore(M, DT, {"q_cutoff": 0.0, "lead": 1, **(params or {})}, backend=backend)


def _yd(n=N):
    return np.full((n, M), 0.3) + 1e-5 * np.arange(n)[:, None]


# --- item 5: the same checks in both backends ----------------------------------------------------


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_both_backends_refuse_the_same_steps(backend):
    core = _core(backend)
    with pytest.raises(ControlError, match="begin_trial"):
        core.step(0, np.full(M, 0.3))
    yd = _yd()
    core.begin_trial(yd)
    with pytest.raises(ControlError, match="outside"):
        core.step(-1, yd[0])  # numpy used to wrap to the last sample
    with pytest.raises(ControlError, match="outside"):
        core.step(N, yd[0])
    with pytest.raises(ControlError, match="shape"):
        core.step(0, np.array([0.3]))  # numpy used to broadcast it to all 15 outputs
    with pytest.raises(ControlError, match="shape"):
        core.step(0, yd[:2])
    assert core.step(0, list(yd[0])).shape == (M,)  # a list is fine in both
