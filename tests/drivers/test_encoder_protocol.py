"""The encoder line protocol: round trips and a damaged stream parsed with the damage counted."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.config import load_device
from drivers.encoder_protocol import SEQ_MOD, EncoderCalibration, FrameParser, checksum, format_frame

counts_st = st.tuples(*[st.integers(0, 4095)] * 4)


@settings(max_examples=300, deadline=None)
@given(st.integers(0, SEQ_MOD - 1), st.integers(0, SEQ_MOD - 1), counts_st)
def test_frame_round_trip(seq, t_us, counts):
    line = format_frame(seq, t_us, counts)
    assert line.startswith(b"$QE,") and line.endswith(b"\r\n")
    [frame] = FrameParser().feed(line)
    assert (frame.seq, frame.t_us, frame.counts) == (seq, t_us, counts)


@settings(max_examples=100, deadline=None)
@given(st.lists(counts_st, min_size=5, max_size=40), st.lists(st.integers(1, 60), min_size=1, max_size=20))
def test_any_chunking_gives_the_same_frames(frames, cuts):
    stream = b"".join(format_frame(i, 5000 * i, c) for i, c in enumerate(frames))
    parser, out, pos, k = FrameParser(), [], 0, 0
    while pos < len(stream):
        n = cuts[k % len(cuts)]
        out += parser.feed(stream[pos : pos + n])
        pos, k = pos + n, k + 1
    assert [f.counts for f in out] == list(frames)
    assert parser.stats.bad_frames == 0 and parser.stats.seq_gaps == 0


def test_damaged_stream_counts_every_kind_of_damage():
    good = [format_frame(i, 5000 * i, (i, 2 * i, 3 * i, 4 * i)) for i in range(20)]
    bad_sum = bytearray(good[3])
    bad_sum[-4:-2] = b"00" if bad_sum[-4:-2] != b"00" else b"01"
    stream = (
        b"\x00\xffnoise"  # garbage before anything
        + good[0]
        + good[1][:15]  # a line cut short by the next '$'
        + good[2]
        + bytes(bad_sum)  # bad checksum
        + b"$QE,not,a,frame*00\r\n"  # malformed (and wrong checksum: counted once)
        + good[4]
        + good[5]  # merged lines
        + b"$"
        + b"9" * 200  # overlong junk
        + b"\r\n"
        + good[9]  # frames 6..8 never arrive: a gap of 3
    )
    p = FrameParser()
    frames = p.feed(stream)
    assert [f.seq for f in frames] == [0, 2, 4, 5, 9]
    s = p.stats
    assert s.frames == 5
    assert s.malformed >= 1 and s.bad_checksum >= 1 and s.overlong == 1
    assert s.bad_frames == s.bad_checksum + s.malformed + s.overlong >= 4
    assert s.garbage_bytes >= 7
    assert s.seq_gaps == 3 and s.frames_missed == 1 + 1 + 3  # 1 (cut), 3 (bad), 6..8


def test_checksum_is_xor_between_dollar_and_star():
    line = format_frame(7, 123, (1, 2, 3, 4))
    payload = line[1 : line.index(b"*")]
    assert int(line[line.index(b"*") + 1 : line.index(b"*") + 3], 16) == checksum(payload)


def test_default_calibration_reads_q_c_at_home_and_inverts():
    cal = load_device().encoders.calibration
    home = np.radians([-45.0, 11.9, -101.9, 0.0])
    assert np.allclose(cal.angles(cal.counts(home)), home, atol=1e-12)
    rng = np.random.default_rng(0)
    for _ in range(200):
        a = home + rng.uniform(-math.pi + 0.01, math.pi - 0.01, 4)
        assert np.abs(cal.angles(cal.counts(a)) - a).max() <= math.pi / 4096 + 1e-12  # half a count


def test_calibration_rejects_bad_values():
    import pytest

    with pytest.raises(ValueError):
        EncoderCalibration((1, 1, 2, 1), (0, 0, 0, 0), (0.0, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError):
        EncoderCalibration((1, 1, 1, 1), (0, 0, 0, 5000), (0.0, 0.0, 0.0, 0.0))
