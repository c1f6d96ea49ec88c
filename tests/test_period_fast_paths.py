"""The per-period fast paths of the nodes give what the checked paths give, bit for bit.

``convert.CdrWriter.fill`` copies a float64 array of the block's shape in without ``_put``'s
call (every other value still takes ``_put``'s checks and errors); the sim node tells
``SimCore`` that a local term decoded by ``RawDecoder.command`` is valid (the decoder refuses
any other), so the core does not check it a second time.
"""

from __future__ import annotations

import numpy as np
import pytest
from ltdm_msgs_py.errors import ConversionError

from ltdm_msgs_py import arm, command, convert

N = arm.N_MUSCLES
LO, HI = np.asarray(arm.MIN_TENSION, float), np.asarray(arm.MAX_TENSION, float)


def _writers():
    return [
        (convert.CdrWriter.joint_state(arm.JOINT_NAMES, 2), (7, 7)),
        (convert.CdrWriter.joint_state(arm.MUSCLE_NAMES, 3), (N, N, N)),
        (convert.CdrWriter.joint_state(arm.MUSCLE_NAMES, ("effort",)), (N,)),
        (convert.CdrWriter.point_stamped(), (3,)),
        (convert.CdrWriter.tension_command(), (N,)),
        (convert.CdrWriter.impedance_command(), (N, N, N, N)),
    ]


def test_fill_of_arrays_equals_fill_of_the_same_values_as_lists():
    rng = np.random.default_rng(3)
    for w, sizes in _writers():
        stamped = w.layout.stamp_offset is not None
        for k in range(20):
            blocks = [LO + rng.uniform(0, 50, n) if n == N else rng.normal(size=n) for n in sizes]
            if not w.finite and k % 4 == 1:  # states may carry NaN and inf
                blocks[0][0], blocks[-1][-1] = np.nan, -np.inf
            stamp = (int(rng.integers(0, 2**40)),) if stamped else ()
            fast = w.fill(*stamp, *blocks)
            slow = w.fill(*stamp, *[b.tolist() for b in blocks])  # _put's path
            assert fast == slow
            strided = w.fill(*stamp, *[np.repeat(b, 2)[::2] for b in blocks])  # not contiguous
            assert strided == fast


# Huge finite values overflow the x.x finiteness test on purpose (they then take the exact one).
@pytest.mark.filterwarnings("ignore:overflow encountered in dot:RuntimeWarning")
def test_fill_rejects_as_before_and_leaves_nothing_behind():
    w = convert.CdrWriter.impedance_command()
    ok = (LO + 1.0, np.full(N, 10.0), np.full(N, 0.3), LO + 1.0)
    good = w.fill(*ok)
    bad = np.array(LO + 1.0)
    bad[4] = np.nan
    for blocks, match in [
        ((bad, *ok[1:]), "tension command tension: value 4 is nan"),
        ((ok[0], np.full(N, np.inf), *ok[2:]), "value 0 is inf"),
        ((ok[0], np.ones(N - 1), *ok[2:]), f"expected {N} values, got {N - 1}"),
        ((ok[0], np.ones((1, N)), *ok[2:]), "expected a 1-D array"),
    ]:
        with pytest.raises(ConversionError, match=match):
            w.fill(*blocks)
        assert w.fill(*ok) == good
    huge = np.full(N, 1e200)  # x.x overflows: the exact test says finite
    assert convert.CdrWriter.tension_command().fill(huge) == convert.CdrWriter.tension_command().fill(
        huge.tolist()
    )
    ints = np.arange(N)  # another dtype: _put converts it
    assert convert.CdrWriter.tension_command().fill(ints) == convert.CdrWriter.tension_command().fill(
        ints.astype(float)
    )


def test_a_decoded_local_term_is_valid_so_the_sim_need_not_check_it_again():
    pytest.importorskip("mujoco")
    from ltdm_sim.sim_node import SIM_PARAMS, SimCore

    dec = convert.RawDecoder.command()
    w = convert.CdrWriter.impedance_command()
    a, b = SimCore(SIM_PARAMS.validate({})), SimCore(SIM_PARAMS.validate({}))
    rng = np.random.default_rng(5)
    for k in range(30):
        l0 = np.array(a.measurement.muscle_length)
        t = LO + rng.uniform(0, 30, N)
        if k == 7:
            t[2] = HI[2] + 1.0  # out of range: refused by both, the same reason
        data = w.fill(t, rng.uniform(0, 1e4, N), l0, LO + rng.uniform(0, 5, N))
        tension, local = dec.decode(data)
        assert command.local_term_problem(*local) is None
        ma = a.on_command(tension, local)
        mb = b.on_command(tension, local, local_checked=True)
        assert (ma is None) == (mb is None)
        assert a.last_reject_reason == b.last_reject_reason and a.rejected == b.rejected
        if ma is not None:
            for f in ("q", "qd", "muscle_length", "muscle_velocity", "tension", "ee_pos"):
                assert getattr(ma, f).tobytes() == getattr(mb, f).tobytes()
            assert ma.t == mb.t
    # a local term that is not valid never comes out of the decoder
    for bad in (np.full(N, -1.0), np.full(N, command.MAX_STIFFNESS * 2)):
        raw = bytearray(w.fill(LO + 1.0, np.zeros(N), np.full(N, 0.3), LO + 1.0))
        off = w.layout.blocks[1][0]
        raw[off : off + 8 * N] = bad.tobytes()
        with pytest.raises(ConversionError, match="stiffness"):
            dec.decode(bytes(raw))
