"""b-CAP packets and VARIANTs: round trips, and strict rejection of malformed packets."""
import struct

import pytest
from hypothesis import given, settings, strategies as st

from drivers.denso import bcap
from drivers.denso.poses import format_pose, parse_pose, p_to_pose, pose_to_p
from drivers.errors import ProtocolError
from drivers.types import Pose

scalars = st.one_of(st.none(), st.booleans(), st.integers(-2**31, 2**31 - 1),
                    st.floats(allow_nan=False, allow_infinity=False), st.text(max_size=20))
values = st.one_of(scalars, st.lists(st.floats(allow_nan=False), min_size=1, max_size=8),
                   st.lists(st.integers(-1000, 1000), min_size=1, max_size=8),
                   st.lists(st.text(max_size=5), min_size=1, max_size=4),
                   st.lists(scalars, min_size=2, max_size=5), st.binary(min_size=1, max_size=16))


@settings(max_examples=150, deadline=None)
@given(serial=st.integers(1, 0xFFFF), code=st.integers(-2**31, 2**31 - 1),
       args=st.lists(values, max_size=5))
def test_packet_round_trip(serial, code, args):
    p = bcap.decode_packet(bcap.encode_packet(bcap.Packet(serial, code, args)))
    assert p.serial == serial and p.code == code
    assert p.args == args


def test_known_layout():
    # SOH, length, serial, reserved, id, argc, then u32 len + VARIANT(I4 7), EOT
    b = bcap.encode_packet(bcap.Packet(1, 64, [7]))
    assert b[0] == 0x01 and b[-1] == 0x04
    assert struct.unpack_from("<I", b, 1)[0] == len(b) == 16 + 4 + 10
    assert struct.unpack_from("<HHiH", b, 5) == (1, 0, 64, 1)
    assert struct.unpack_from("<IHIi", b, 15) == (10, bcap.VT_I4, 1, 7)
    s = bcap.encode_variant("Arm")
    assert s == struct.pack("<HII", bcap.VT_BSTR, 1, 6) + "Arm".encode("utf-16le")


def good():
    return bytearray(bcap.encode_packet(bcap.Packet(5, 0, [1.5, "x"])))


@pytest.mark.parametrize("mutate, needle", [
    (lambda b: b[:10], "shorter"),
    (lambda b: bytes([0x02]) + b[1:], "SOH"),
    (lambda b: b[:-1] + b"\x05", "EOT"),
    (lambda b: b[:1] + struct.pack("<I", len(b) + 3) + b[5:], "length field"),
    (lambda b: b[:15] + struct.pack("<I", 99) + b[19:], "declares"),
    (lambda b: b[:15] + struct.pack("<I", 12) + b[19:], "truncated"),     # 14-byte R8 said 12
    (lambda b: b[:19] + struct.pack("<H", 0x77) + b[21:], "VARIANT"),     # unknown vt
    (lambda b: b[:13] + struct.pack("<H", 1) + b[15:], "after"),          # argc 1, 2 present
    (lambda b: b[:13] + struct.pack("<H", 3) + b[15:], "missing"),        # argc 3, 2 present
])
def test_malformed_packets_raise_protocol_error(mutate, needle):
    bad = bytes(mutate(good()))
    if len(bad) >= 5 and bad[0] == 1 and "length field" not in needle:
        bad = bad[:1] + struct.pack("<I", len(bad)) + bad[5:]  # keep the outer length right
    with pytest.raises(ProtocolError, match=needle):
        bcap.decode_packet(bad)


def test_bstr_must_be_utf16():
    bad = struct.pack("<HII", bcap.VT_BSTR, 1, 3) + b"abc"
    with pytest.raises(bcap.VariantError):
        bcap.decode_variant(bad)


def test_huge_array_count_rejected_without_allocating():
    bad = struct.pack("<HI", bcap.VT_R8 | bcap.VT_ARRAY, 2**31) + b"\x00" * 8
    with pytest.raises(bcap.VariantError):
        bcap.decode_variant(bad)


def test_pose_strings_round_trip():
    assert parse_pose("@P P(1.0, 2.0, 3.0, 4, 5, 6, -1)") == ("P", [1, 2, 3, 4, 5, 6, -1])
    assert parse_pose([[1.0, 2.0], "J", "@E"]) == ("J", [1.0, 2.0])
    kind, vals = parse_pose(format_pose("J", [10.0, 20.0, 30.0, 0.0, 0.0, 0.0]))
    assert kind == "J" and vals[:3] == [10, 20, 30]
    with pytest.raises(ValueError):
        parse_pose("P(1, 2, x)")
    p = Pose.from_xyz_rpy(0.3, -0.1, 0.5, 0.2, -0.4, 1.0)
    back = p_to_pose(pose_to_p(p))
    assert back.distance_to(p) < 1e-9 and back.angle_to(p) < 1e-9


def test_hresult_mapping():
    e = bcap.hresult_error(bcap.E_BUF_FULL, "slvMove", "arm")
    assert e.kind == "device_fault" and e.code == "0x83201483"
    assert bcap.hresult_error(bcap.E_INVALIDARG, "x", None).kind == "invalid_command"
