"""Stream protocol v1: byte layout, round trips and every validation the decoder makes."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from railrec.stream.protocol import (MAGIC, MAX_SAMPLES, Decoder, End, Frame, ProtocolError,
                                     decode, encode_end, encode_frame, encode_frames,
                                     encode_header)
from railrec.stream.source import StreamHeader

HDR = StreamHeader("site-a", ("s64l", "s64r"), 2000.0, 1_700_000_000_000_000_000, {"s64l": "N"})


def test_header_bytes_follow_the_spec():
    b = encode_header(HDR)
    assert b[:4] == b"RRS1"
    (n,) = struct.unpack("<I", b[4:8])
    assert n == len(b) - 8
    d = json.loads(b[8:].decode())
    assert d == {"station": "site-a", "channels": ["s64l", "s64r"], "fs": 2000.0,
                 "t0_ns": 1_700_000_000_000_000_000, "units": {"s64l": "N"}}


def test_frame_bytes_are_sample_major_float32_little_endian():
    vals = np.array([[1.0, 2.0, 3.0], [10.0, 20.0, 30.0]])  # (channels, n)
    b = encode_frame(7, vals)
    n, idx = struct.unpack("<IQ", b[:12])
    assert (n, idx) == (3, 7)
    assert struct.unpack("<6f", b[12:]) == (1.0, 10.0, 2.0, 20.0, 3.0, 30.0)
    assert encode_end(9) == struct.pack("<IQ", 0, 9)


def test_round_trip_in_one_piece_and_byte_by_byte():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(2, 100)).astype(np.float32)
    data = encode_header(HDR) + encode_frame(0, a[:, :60]) + encode_frame(60, a[:, 60:]) + encode_end(100)
    whole = decode(data)
    dec = Decoder()
    trickled = [ev for i in range(len(data)) for ev in dec.feed(data[i:i + 1])]
    for events in (whole, trickled):
        assert events[0] == HDR
        frames = [e for e in events if isinstance(e, Frame)]
        assert [f.index for f in frames] == [0, 60]
        np.testing.assert_array_equal(np.concatenate([f.values for f in frames], axis=1), a)
        assert events[-1] == End(100)


def test_encode_frames_splits_at_the_limit():
    a = np.zeros((2, MAX_SAMPLES + 5), np.float32)
    frames = list(encode_frames(10, a))
    assert [struct.unpack("<IQ", f[:12]) for f in frames] == [(MAX_SAMPLES, 10), (5, 10 + MAX_SAMPLES)]
    with pytest.raises(ValueError, match="n=65537"):
        encode_frame(0, np.zeros((1, MAX_SAMPLES + 1)))


def test_gap_is_allowed_and_smaller_index_is_an_error():
    one = np.ones((2, 4))
    events = decode(encode_header(HDR) + encode_frame(0, one) + encode_frame(100, one))
    assert [e.index for e in events if isinstance(e, Frame)] == [0, 100]
    with pytest.raises(ProtocolError, match=r"frame 2 .*index 3 goes back \(expected >= 4\)"):
        decode(encode_header(HDR) + encode_frame(0, one) + encode_frame(3, one))
    with pytest.raises(ProtocolError, match="index 5 goes back"):
        decode(encode_header(HDR) + encode_frame(5, one), min_index=9)


def _hdr_bytes(obj) -> bytes:
    p = obj if isinstance(obj, bytes) else json.dumps(obj).encode()
    return MAGIC + struct.pack("<I", len(p)) + p


GOOD = {"station": "a", "channels": ["x"], "fs": 10, "t0_ns": 0}


@pytest.mark.parametrize("data, match", [
    (b"RRS2" + bytes(8), r"bad magic b'RRS2'"),
    (b"XX", r"bad magic b'XX'"),
    (MAGIC + struct.pack("<I", 0), "header length 0"),
    (MAGIC + struct.pack("<I", 1 << 30), "header length 1073741824"),
    (_hdr_bytes(b"{not json"), "not valid JSON"),
    (_hdr_bytes(b"\xff\xfe"), "not UTF-8"),
    (_hdr_bytes([1, 2]), "must be an object"),
    (_hdr_bytes({**GOOD, "extra": 1}), r"unknown key\(s\) \['extra'\]"),
    (_hdr_bytes({k: v for k, v in GOOD.items() if k != "fs"}), r"lacks key\(s\) \['fs'\]"),
    (_hdr_bytes({**GOOD, "channels": []}), "non-empty list"),
    (_hdr_bytes({**GOOD, "channels": ["x", "x"]}), r"repeat \['x'\]"),
    (_hdr_bytes({**GOOD, "fs": 0}), "fs=0 must be"),
    (_hdr_bytes({**GOOD, "fs": "2k"}), "fs='2k' must be"),
    (_hdr_bytes({**GOOD, "t0_ns": 1.5}), "t0_ns=1.5 must be an integer"),
    (_hdr_bytes({**GOOD, "units": {"y": "N"}}), r"not in the header: \['y'\]"),
    (_hdr_bytes(GOOD) + struct.pack("<IQ", MAX_SAMPLES + 1, 0), "n=65537 samples per channel"),
    (_hdr_bytes(GOOD) + encode_end(0) + b"x", "after the end-of-stream frame"),
])
def test_malformed_input_is_a_one_line_error(data, match):
    with pytest.raises(ProtocolError, match=match) as ei:
        decode(data)
    assert "\n" not in str(ei.value)


def test_truncated_stream_is_reported_by_decode():
    b = encode_header(HDR) + encode_frame(0, np.ones((2, 3)))
    with pytest.raises(ProtocolError, match="ends inside a frame"):
        decode(b[:-1])
    with pytest.raises(ProtocolError, match="ends inside a header"):
        decode(b[:10])


def test_failed_decoder_refuses_more_data():
    dec = Decoder()
    with pytest.raises(ProtocolError):
        dec.feed(b"NOPE")
    with pytest.raises(ProtocolError, match="already failed"):
        dec.feed(b"")


def test_events_before_a_violation_are_returned_and_the_error_follows():
    one = np.ones((2, 4))
    dec = Decoder()
    events = dec.feed(encode_header(HDR) + encode_frame(0, one) + struct.pack("<IQ", 70000, 4))
    assert [type(e).__name__ for e in events] == ["StreamHeader", "Frame"]
    assert "n=70000" in dec.failed
    with pytest.raises(ProtocolError, match="n=70000"):
        dec.feed(b"")


def test_on_header_hook_sets_the_first_acceptable_index():
    one = np.ones((2, 4))
    dec = Decoder(on_header=lambda h: 10)
    with pytest.raises(ProtocolError, match="index 8 goes back"):
        dec.feed(encode_header(HDR) + encode_frame(8, one))
        dec.feed(b"")
