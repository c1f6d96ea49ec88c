"""Defects a review of ltdm_msgs_py found (convert, params, arm), each pinned by a test."""

import numpy as np
import pytest
from ltdm_msgs_py.errors import ConversionError
from ltdm_msgs_py.msgtypes import plain_types

from ltdm_msgs_py import convert

# ---------------------------------------------------------------- FixedLayout.encode


def test_fixed_layout_without_float_blocks_encodes_the_stamp():
    """A Clock, or a JointState with no names, has no float block: encode packs the stamp only."""
    t = -1_500_000_001
    clock = convert.FixedLayout.clock()
    assert (
        clock.encode(t)
        == convert.CdrWriter.clock().fill(t)
        == plain_types().serialize(convert.clock_msg(t, plain_types(), ns=True))
    )
    empty = convert.FixedLayout.joint_state(())
    got = empty.encode(t)
    assert len(got) == empty.size
    assert got == plain_types().serialize(convert.joint_state_msg(t, (), (), types=plain_types(), ns=True))
    stamps, blocks = empty.decode(np.frombuffer(got, np.uint8)[None, :])
    assert stamps.tolist() == [t] and blocks == []


@pytest.mark.parametrize("stamp_ns", [-(2**31) * 10**9 - 1, 2**31 * 10**9, 2**63])
def test_fixed_layout_refuses_a_stamp_beyond_int32_seconds(stamp_ns):
    """As CdrWriter.fill and the message writers do: a ConversionError, not a struct.error."""
    for layout, blocks in (
        (convert.FixedLayout.point_stamped(), (np.zeros(3),)),
        (convert.FixedLayout.clock(), ()),
    ):
        with pytest.raises(ConversionError, match="does not fit builtin_interfaces/Time"):
            layout.encode(stamp_ns, *blocks)
    edge = (2**31) * 10**9 - 1  # the last stamp that fits
    assert convert.FixedLayout.clock().encode(edge) == convert.CdrWriter.clock().fill(edge)
