"""The telemetry codec: CRC against its catalogue value and a bitwise implementation,
round trips of every message, size limits, every refusal reason, and the document."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from tpods_vision.telemetry import protocol as P
from tpods_vision.telemetry.synthetic import module_payloads

DOC = Path(__file__).resolve().parents[1] / "docs" / "telemetry.md"


def crc16_bitwise(data: bytes) -> int:
    """CRC-16/CCITT-FALSE, bit by bit from its definition (poly 0x1021, init 0xFFFF)."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


def test_crc_catalogue_check_value_and_bitwise():
    # check value of CRC-16/CCITT-FALSE in the CRC catalogue (reveng): 0x29B1
    assert P.crc16(b"123456789") == 0x29B1
    rng = np.random.default_rng(1)
    for n in (0, 1, 2, 7, 64, 1471):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert P.crc16(data) == crc16_bitwise(data)


def all_payloads():
    out = []
    for k in (0, 1, 5, 50):
        out += module_payloads(2, k, 0.1 * k)
    out.append(P.State(0, False, (float("nan"),) * 7, (float("nan"),) * 7))
    out.append(P.Truth(1, tuple(float(v) for v in range(7)), (1.0, 2.0, 3.0), (4.0, 5.0, 6.0)))
    out.append(P.Control("coast", "sdr", (0.0, 0.0, 0.0), 0.15))
    out.append(P.Gyro(-0.012345678901234567))
    return out


@pytest.mark.parametrize("i", range(len(all_payloads())))
def test_round_trip(i):
    p = all_payloads()[i]
    data = P.encode(p, module=7, seq=123456, t_capture=12.5, t_send=1.7e9, flags=1)
    assert len(data) < 1472
    m = P.decode(data)
    assert m.header == P.Header(1, p.TYPE, 7, 1, 123456, 12.5, 1.7e9)
    # bit-exact round trip (NaN compared as bytes)
    assert P.encode(m.payload, 7, 123456, 12.5, 1.7e9, 1) == data
    if not isinstance(p, (P.Detections, P.Thrust)):   # float32 fields on the wire
        assert repr(m.payload) == repr(p)


def test_header_layout_is_the_documented_one():
    data = P.encode(P.Link(1, 2, 3, 4), module=9, seq=0x01020304, t_capture=1.0, t_send=2.0)
    assert data[:2] == b"TP" and data[2] == 1 and data[3] == int(P.MsgType.LINK)
    assert data[4] == 9 and data[5] == 0
    assert int.from_bytes(data[6:8], "little") == len(data) - 30
    assert data[8:12] == bytes([4, 3, 2, 1])
    assert np.frombuffer(data[12:28], "<f8").tolist() == [1.0, 2.0]
    assert int.from_bytes(data[-2:], "little") == crc16_bitwise(data[:-2])


def test_largest_messages_fit_one_datagram():
    corners = tuple(float(v) for v in range(8))
    big = P.Detections("m0/+x", tuple(P.TagDetection(i, corners) for i in range(P.MAX_TAGS)))
    assert len(P.encode(big, 0, 0, 0.0, 0.0)) <= 1471
    with pytest.raises(ValueError, match="at most"):
        P.encode(P.Detections("c", big.tags + big.tags[:1]), 0, 0, 0.0, 0.0)
    cand = P.Candidate((0.0,) * 3, (0.0,) * 9, 0.0)
    assert len(P.encode(P.Measurement(0, "single", 1, 0.0, (cand,) * 8), 0, 0, 0, 0)) < 1472
    th = P.Thrust((0.0,) * 8, (0.0,) * 8, (0.0,) * 8, (0.0,) * 8, 255)
    assert len(P.encode(th, 0, 0, 0.0, 0.0)) < 1472
    assert P.MAX_TAGS >= 40


def _reason(data: bytes) -> str:
    with pytest.raises(P.DecodeError) as e:
        P.decode(data)
    return e.value.reason


def test_every_refusal_reason():
    good = P.encode(P.Link(1, 2, 3, 4), module=3, seq=5, t_capture=0.0, t_send=0.0)
    assert _reason(b"") == "magic"
    assert _reason(b"XY" + good[2:]) == "magic"
    assert _reason(good[:2] + bytes([2]) + good[3:]) == "version"
    assert _reason(good[:20]) == "short"
    assert _reason(good[:-1]) == "length"
    assert _reason(good + b"\0") == "length"
    bad = bytearray(good)
    bad[29] ^= 0x40
    assert _reason(bytes(bad)) == "crc"
    # unknown type with a valid CRC
    t = bytearray(good[:-2])
    t[3] = 99
    assert _reason(bytes(t) + P.CRC.pack(P.crc16(bytes(t)))) == "type"
    # valid CRC, payload inconsistent (detections claiming 5 tags in an empty body)
    body = P.Detections.FMT.pack(b"c", 5, 0)
    h = P.HEADER.pack(P.MAGIC, 1, int(P.MsgType.DETECTIONS), 0, 0, len(body), 0, 0.0, 0.0)
    assert _reason(h + body + P.CRC.pack(P.crc16(h + body))) == "payload"
    assert P.claimed_module(bytes(bad)) == 3
    assert P.claimed_module(good[:2] + bytes([2]) + good[3:]) is None


def test_random_bytes_never_raise_anything_but_decode_error():
    rng = np.random.default_rng(7)
    good = P.encode(module_payloads(0, 0, 0.0)[0], 0, 0, 0.0, 0.0)
    for _ in range(3000):
        n = int(rng.integers(0, 200))
        data = bytearray(rng.integers(0, 256, n, dtype=np.uint8).tobytes())
        if rng.random() < 0.5:       # a valid header prefix with garbage after it
            data = bytearray(good[:int(rng.integers(0, len(good)))]) + data
        try:
            P.decode(bytes(data))
        except P.DecodeError as e:
            assert e.reason in P.REASONS


def test_document_states_every_struct_format():
    text = DOC.read_text()
    fmts = [P.HEADER.format, P.State.FMT.format, P.Truth.FMT.format, P.Detections.FMT.format,
            P.Detections.TAG.format, P.Measurement.FMT.format, P.Measurement.CAND.format,
            P.Control.FMT.format, P.Thrust.HEAD.format, P.Link.FMT.format,
            P.Gyro.FMT.format]
    for f in fmts:
        assert f"`{f}`" in text, f
    for t in P.MsgType:
        assert re.search(rf"\|\s*{int(t)}\s*\|\s*`?{t.name}`?", text), t.name
