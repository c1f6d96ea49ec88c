"""What the log reader and writer do with MCAP's CRCs.

1. A chunk whose bytes changed (one bit of a measured value, the chunk's size unchanged) is
   refused by ``read_log``: its CRC says so. Uncompressed (``compression=""``, a Recorder
   option) the CRC is the only check; a zstd chunk's decompressor would refuse most damage
   already. Read with ``strict=False`` (as ``LogStream`` and ``ltdm analyze`` do), the chunk is
   passed over on the CRC's word and the trial it is in cut short (tests/test_log_damage.py).
2. The footer's summary CRC is what the MCAP spec defines (CRC-32 of the summary section up
   to and including the footer's ``summary_offset_start``): neither ``logread`` nor the mcap
   library checks it, other MCAP tools do.
"""

import struct
import zlib

import numpy as np
import pytest
from ltdm_control.logread import read_log
from ltdm_control.recording import Recorder

from ltdm_control import ControlError
from ltdm_msgs_py import arm

MAGIC = b"\x89MCAP0\r\n"


def _record(path, compression):
    rng = np.random.default_rng(1)
    with Recorder(path, metadata={"controller": "ddilc", "model": "test"}, compression=compression,
                  chunk_size=64 * 1024) as rec:  # fmt: skip
        for k in range(2):
            rec.begin_iteration(k, 10.0 * k)
            for i in range(300):
                rec.write_step(
                    10.0 * k + i * arm.CONTROL_PERIOD,
                    q=rng.uniform(0, 1, 7), dq=rng.normal(size=7), length=rng.uniform(0.2, 0.4, 15),
                    velocity=rng.normal(size=15), tension=rng.uniform(2, 300, 15),
                    length_desired=rng.uniform(0.2, 0.4, 15), command=rng.uniform(2, 300, 15),
                    activation=rng.uniform(0, 1, 15), ee=rng.normal(size=3), ee_desired=rng.normal(size=3),
                )  # fmt: skip
            rec.end_iteration(k, 10.0 * k + 0.3)


def _records(data, pos, end):
    while pos < end:
        op, length = struct.unpack_from("<BQ", data, pos)
        yield op, pos + 9, length
        pos += 9 + length


def test_a_bit_flipped_in_an_uncompressed_chunk_is_refused(tmp_path):
    path = tmp_path / "plain.mcap"
    _record(path, "")
    data = bytearray(path.read_bytes())
    read_log(path)  # the file as written reads
    for op, body, _length in _records(data, 8, len(data)):
        if op == 0x06:
            (clen,) = struct.unpack_from("<I", data, body + 28)
            assert data[body + 32 : body + 32 + clen] == b""  # uncompressed
            p = body + 32 + clen
            (rlen,) = struct.unpack_from("<Q", data, p)
            msgs = [(b, n) for o, b, n in _records(data, p + 8, p + 8 + rlen) if o == 0x05 and n > 22 + 64]
            assert msgs
            for b, n in msgs[len(msgs) // 2 :]:
                d0 = b + 22  # the message's CDR data: a 4-byte encapsulation header, then 8-aligned doubles
                hits = [
                    o for o in range(d0 + 4, d0 + n - 8, 8)
                    if 0.2 < struct.unpack_from("<d", data, o)[0] < 300.0
                    and struct.unpack_from("<d", data, o)[0] != round(struct.unpack_from("<d", data, o)[0])
                ]  # fmt: skip
                if hits:
                    data[hits[len(hits) // 2]] ^= 0x01  # the last mantissa bit of a measured value
                    break
            else:
                raise AssertionError("no float64 measurement found in the chunk")
            break
    else:
        raise AssertionError("no chunk")
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(ControlError, match="CRC"):
        read_log(bad)
    log = read_log(bad, strict=False)
    (damage,) = log.damaged
    assert damage.kind == "chunk" and damage.lost and "fails its CRC check" in damage.reason
    assert [tr.complete for tr in log.trials] == [False, True]  # the flip is in the first chunk: trial 0


@pytest.mark.parametrize("compression", ["zstd", ""])
def test_the_footer_summary_crc_is_the_specs(tmp_path, compression):
    path = tmp_path / "run.mcap"
    _record(path, compression)
    data = path.read_bytes()
    assert data[-8:] == MAGIC
    footer = len(data) - 8 - (9 + 20)
    op, length, summary_start, offsets_start, crc = struct.unpack_from("<BQQQI", data, footer)
    assert (op, length) == (0x02, 20) and 0 < summary_start <= offsets_start < footer
    # spec: CRC-32 of all bytes from the start of the summary section up through and including
    # the end of the previous field (summary_offset_start) in the footer record
    assert crc == zlib.crc32(data[summary_start : footer + 1 + 8 + 8 + 8])
