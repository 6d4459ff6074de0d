"""GPMF KLV decoding and encoding."""

from __future__ import annotations

import numpy as np
import pytest

from umi_ops.gopro.klv import (
    KLVError,
    decode_complex,
    decode_numeric,
    decode_strings,
    decode_value,
    encode_klv,
    encode_nested,
    encode_numeric,
    encode_string,
    parse_klv,
    parse_type_string,
)


def test_header_layout_and_padding() -> None:
    b = encode_numeric("DEMO", "b", np.array([5], dtype=np.int8))
    assert b == b"DEMO" + bytes([ord("b"), 1, 0, 1]) + b"\x05\x00\x00\x00"
    b15 = encode_numeric("DMO2", "b", np.arange(15, dtype=np.int8))
    assert len(b15) == 8 + 16  # 15 bytes padded to 16
    (k,) = parse_klv(b15)
    assert (k.key, k.type_char, k.struct_size, k.repeat) == ("DMO2", "b", 1, 15)
    assert decode_numeric(k).ravel().tolist() == list(range(15))


def test_repeat_is_big_endian_16_bit() -> None:
    b = encode_numeric("ACCL", "s", np.zeros((300, 3), dtype=np.int16))
    assert b[6:8] == (300).to_bytes(2, "big")
    assert b[5] == 6  # struct size: three int16 axes
    (k,) = parse_klv(b)
    assert decode_numeric(k).shape == (300, 3)


_NP = {
    "b": np.int8,
    "B": np.uint8,
    "s": np.int16,
    "S": np.uint16,
    "h": np.int16,
    "H": np.uint16,
    "l": np.int32,
    "L": np.uint32,
    "j": np.int64,
    "J": np.uint64,
    "f": np.float32,
    "d": np.float64,
}


@pytest.mark.parametrize(
    ("type_char", "values"),
    [
        ("b", [[-128, 0, 127]]),
        ("B", [[0, 200, 255]]),
        ("s", [[-32768, 1, 32767], [4, 5, 6]]),
        ("S", [[65535, 0, 7]]),
        ("h", [[-2, 3, 4]]),
        ("H", [[2, 3, 65000]]),
        ("l", [[-(2**31), 0, 2**31 - 1]]),
        ("L", [[2**32 - 1, 1, 2]]),
        ("j", [[-(2**63), 5, 2**63 - 1]]),
        ("J", [[2**64 - 1, 0, 9]]),
        ("f", [[1.5, -2.25, 3.0]]),
        ("d", [[1e-300, -2.5, np.pi]]),
    ],
)
def test_numeric_round_trip(type_char: str, values: list[list[float]]) -> None:
    src = np.array(values, dtype=_NP[type_char])
    (k,) = parse_klv(encode_numeric("TEST", type_char, src))
    assert k.struct_size == 3 * src.itemsize
    out = decode_numeric(k)
    assert out.dtype == src.dtype.newbyteorder("=")
    assert out.tolist() == src.tolist()


def test_fixed_point_types() -> None:
    (q,) = parse_klv(encode_numeric("QNUM", "q", np.array([1.5, -2.25, 32767.5])))
    assert decode_numeric(q).ravel().tolist() == [1.5, -2.25, 32767.5]
    (qq,) = parse_klv(encode_numeric("QNUM", "Q", np.array([0.125, -7.0])))
    assert decode_numeric(qq).ravel().tolist() == [0.125, -7.0]


def test_integer_range_is_checked() -> None:
    with pytest.raises(KLVError, match="out of range"):
        encode_numeric("ACCL", "s", np.array([40000]))
    with pytest.raises(KLVError, match="non-integer"):
        encode_numeric("ACCL", "s", np.array([1.5]))


def test_strings_latin1_units_and_lists() -> None:
    (k,) = parse_klv(encode_string("SIUN", "m/s²"))
    assert k.struct_size == 4 and decode_strings(k) == ["m/s²"]
    (u,) = parse_klv(encode_string("UNIT", ["deg", "deg", "m", "m/s", "m/s"]))
    assert (u.struct_size, u.repeat) == (3, 5)
    assert decode_strings(u) == ["deg", "deg", "m", "m/s", "m/s"]
    # HERO5 style: struct size 1, repeat = length
    (n,) = parse_klv(encode_klv("STNM", "c", 1, 9, b"Gyroscope"))
    assert decode_strings(n) == ["Gyroscope"]
    (utf,) = parse_klv(encode_string("NAME", "µT ü", type_char="u"))
    assert decode_strings(utf) == ["µT ü"]


def test_fourcc_date_and_guid() -> None:
    (f,) = parse_klv(encode_klv("TYPE", "F", 4, 2, b"SNOWURBA"))
    assert decode_strings(f) == ["SNOW", "URBA"]
    (d,) = parse_klv(encode_klv("GPSU", "U", 16, 1, b"170417173103.000"))
    assert decode_strings(d) == ["170417173103.000"]
    guid = bytes(range(16))
    (g,) = parse_klv(encode_klv("GUID", "G", 16, 1, guid))
    assert decode_value(g) == [guid]


def test_complex_type() -> None:
    tstr = "Ff"
    dt = parse_type_string(tstr)
    assert dt.itemsize == 8
    raw = b"SNOW" + np.array([0.25], ">f4").tobytes() + b"URBA" + np.array([0.5], ">f4").tobytes()
    (k,) = parse_klv(encode_klv("SCEN", "?", 8, 2, raw))
    arr = decode_complex(k, tstr)
    assert arr["f0"].tolist() == [b"SNOW", b"URBA"]
    assert arr["f1"].tolist() == [0.25, 0.5]
    assert parse_type_string("f[8]L").itemsize == 36
    with pytest.raises(KLVError, match="struct size"):
        decode_complex(k, "fff")


def test_nesting_and_several_devices() -> None:
    strm = encode_nested(
        "STRM",
        [
            encode_numeric("TSMP", "L", np.array([3], np.uint32)),
            encode_string("SIUN", "rad/s"),
            encode_numeric("SCAL", "s", np.array([939, 939, 939], np.int16)),
            encode_numeric("GYRO", "s", np.array([[1, 2, 3], [4, 5, 6], [7, 8, 9]], np.int16)),
        ],
    )
    devc = encode_nested(
        "DEVC", [encode_numeric("DVID", "L", np.array([1], np.uint32)), encode_string("DVNM", "Camera"), strm]
    )
    klvs = parse_klv(devc + devc + b"\x00" * 8)  # payloads laid end to end, trailing padding
    assert [k.key for k in klvs] == ["DEVC", "DEVC"]
    s = klvs[1].find("STRM")
    assert s is not None and s.nested
    assert decode_numeric(s.find("SCAL")).ravel().tolist() == [939, 939, 939]  # per-channel SCAL
    assert decode_numeric(s.find("GYRO"))[2].tolist() == [7, 8, 9]
    assert [k.key for k in klvs[0].walk()] == ["DEVC", "DVID", "DVNM", "STRM", "TSMP", "SIUN", "SCAL", "GYRO"]


def test_large_nest_uses_4_byte_units() -> None:
    child = encode_numeric("BIGD", "L", np.zeros(20_000, np.uint32))
    b = encode_nested("DEVC", [child])
    assert b[5] == 4 and int.from_bytes(b[6:8], "big") * 4 == len(child)
    (k,) = parse_klv(b)
    assert k.children[0].repeat == 20_000


def test_corrupted_buffers_raise() -> None:
    good = encode_nested("DEVC", [encode_string("DVNM", "Camera")])
    with pytest.raises(KLVError, match="invalid FourCC"):
        parse_klv(b"\x01\x02\x03\x04" + good[4:])
    with pytest.raises(KLVError, match="truncated"):
        parse_klv(good[:-4])
    with pytest.raises(KLVError, match="unknown GPMF type"):
        parse_klv(b"DEVC" + b"x\x01\x00\x04" + b"abcd")
    with pytest.raises(KLVError, match="truncated KLV header"):
        parse_klv(good + b"DEV")
