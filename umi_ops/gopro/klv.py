"""GPMF KLV (key, length, value) decoding and encoding.

GPMF is GoPro's telemetry format: a tree of 32-bit aligned, big-endian KLV records. Every
record starts with an 8-byte header:

    key          4 bytes   FourCC, 7-bit ASCII (``DEVC``, ``STRM``, ``ACCL``, ...)
    type         1 byte    value type character (``s`` int16, ``f`` float32, ...); 0 = nested
    struct size  1 byte    bytes per sample (e.g. 6 for three int16 axes)
    repeat       2 bytes   number of samples (big endian)

followed by ``struct_size * repeat`` bytes of value, padded with (ignored) bytes to the next
multiple of 4. A record of type 0 holds further KLV records. Modifier records (``SCAL``,
``SIUN``, ``TYPE``, ``ORIN`` ...) apply to the data record that follows them in the same nest.

This module knows the byte layout only; the meaning of the streams (scaling, axis order,
timing) lives in :mod:`umi_ops.gopro.reader`. Besides a single payload (one ``gpmd`` sample
of an MP4 track), :func:`parse_klv` accepts ``.raw``/``.gpmf`` files, which are payloads laid
end to end (several ``DEVC`` records at top level).
"""

from __future__ import annotations

import re
import struct
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = [
    "KLV",
    "NUMERIC_TYPES",
    "STRUCTURAL_KEYS",
    "KLVError",
    "decode_complex",
    "decode_numeric",
    "decode_strings",
    "decode_value",
    "encode_klv",
    "encode_nested",
    "encode_numeric",
    "encode_string",
    "iter_klv",
    "parse_klv",
    "parse_type_string",
]

HEADER_SIZE = 8
NEST_TYPE = "\x00"

#: Numeric GPMF types and their big-endian numpy dtypes. ``q`` (Q15.16) and ``Q`` (Q31.32)
#: are fixed point and are converted to float64 by :func:`decode_numeric`. ``h``/``H`` are not
#: in GoPro's published type table; they are accepted as 16-bit aliases of ``s``/``S``.
NUMERIC_TYPES: dict[str, str] = {
    "b": ">i1",
    "B": ">u1",
    "s": ">i2",
    "S": ">u2",
    "h": ">i2",
    "H": ">u2",
    "l": ">i4",
    "L": ">u4",
    "j": ">i8",
    "J": ">u8",
    "f": ">f4",
    "d": ">f8",
    "q": ">i4",
    "Q": ">i8",
}
_FIXED_POINT_SHIFT = {"q": 16, "Q": 32}
STRING_TYPES = ("c", "u", "U", "F")
OPAQUE_TYPES = ("G", "?", "#")

#: Keys that carry structure or metadata inside a ``STRM`` rather than sample data.
STRUCTURAL_KEYS = frozenset(
    {
        "DEVC", "DVID", "DVNM", "STRM", "STNM", "RMRK", "SCAL", "SIUN", "UNIT", "TYPE", "TSMP",
        "TIMO", "EMPT", "TICK", "TOCK", "STMP", "STPS", "TMPC", "ORIN", "ORIO", "MTRX", "QUAN",
        "VERS", "FREE", "PFRM",
    }
)  # fmt: skip

_FOURCC_RE = re.compile(rb"^[A-Za-z0-9 _]{4}$")


class KLVError(ValueError):
    """A GPMF buffer does not follow the KLV layout (bad key, length past the end, ...)."""


@dataclass(frozen=True)
class KLV:
    """One decoded GPMF record.

    ``value`` holds the packed (unpadded) ``struct_size * repeat`` bytes; for nested records
    (``type_char == "\\x00"``) ``children`` holds the parsed records inside instead.
    ``offset`` is the byte offset of the header within the buffer that was parsed.
    """

    key: str
    type_char: str
    struct_size: int
    repeat: int
    value: bytes = b""
    children: tuple[KLV, ...] = ()
    offset: int = 0

    @property
    def nested(self) -> bool:
        return self.type_char == NEST_TYPE

    def find(self, key: str) -> KLV | None:
        """First direct child with ``key`` (None if absent)."""
        for c in self.children:
            if c.key == key:
                return c
        return None

    def find_all(self, key: str) -> list[KLV]:
        """All direct children with ``key``, in file order."""
        return [c for c in self.children if c.key == key]

    def walk(self) -> Iterator[KLV]:
        """This record and every record below it, depth first."""
        yield self
        for c in self.children:
            yield from c.walk()


def _pad4(n: int) -> int:
    return (n + 3) & ~3


def iter_klv(
    data: bytes | memoryview, start: int = 0, end: int | None = None, *, base: int = 0
) -> Iterator[KLV]:
    """Yield the KLV records of ``data[start:end]`` (one nest level, children parsed).

    Trailing zero bytes (a null key) end the level, as padding at the end of a payload does.
    Raises :class:`KLVError` naming the byte offset when a key is not a valid FourCC, a type is
    unknown, or a length runs past ``end``. ``base`` is added to reported offsets.
    """
    buf = memoryview(data)
    stop = len(buf) if end is None else end
    pos = start
    while pos < stop:
        if stop - pos < HEADER_SIZE:
            if any(buf[pos:stop]):
                raise KLVError(f"truncated KLV header at byte {base + pos}")
            return
        raw_key = bytes(buf[pos : pos + 4])
        if raw_key == b"\x00\x00\x00\x00":
            return
        if not _FOURCC_RE.match(raw_key):
            raise KLVError(f"invalid FourCC {raw_key!r} at byte {base + pos}")
        type_byte = buf[pos + 4]
        size = buf[pos + 5]
        repeat = (buf[pos + 6] << 8) | buf[pos + 7]
        type_char = chr(type_byte)
        if type_byte != 0 and type_char not in NUMERIC_TYPES and type_char not in STRING_TYPES + OPAQUE_TYPES:
            raise KLVError(f"unknown GPMF type {type_char!r} for {raw_key.decode()} at byte {base + pos}")
        n = size * repeat
        body = pos + HEADER_SIZE
        if body + n > stop:
            raise KLVError(
                f"{raw_key.decode()} at byte {base + pos} declares {n} bytes but only "
                f"{stop - body} remain (truncated or corrupted)"
            )
        key = raw_key.decode("ascii")
        if type_byte == 0:
            children = tuple(iter_klv(buf, body, body + n, base=base))
            yield KLV(key, NEST_TYPE, size, repeat, b"", children, base + pos)
        else:
            yield KLV(key, type_char, size, repeat, bytes(buf[body : body + n]), (), base + pos)
        pos = body + _pad4(n)


def parse_klv(data: bytes | memoryview, *, base: int = 0) -> list[KLV]:
    """Parse a whole GPMF buffer (a payload, or a ``.raw``/``.gpmf`` file) into records."""
    return list(iter_klv(data, base=base))


def decode_numeric(klv: KLV) -> npt.NDArray[np.float64] | npt.NDArray[np.integer]:
    """Samples of a numeric record as an array of shape (repeat, elements).

    ``elements = struct_size / sizeof(type)``. Integers keep an integer dtype (native byte
    order); ``f``/``d`` give float32/float64; ``q``/``Q`` fixed point give float64.
    """
    if klv.type_char not in NUMERIC_TYPES:
        raise KLVError(f"{klv.key} has non-numeric type {klv.type_char!r}")
    dt = np.dtype(NUMERIC_TYPES[klv.type_char])
    if klv.struct_size % dt.itemsize:
        raise KLVError(
            f"{klv.key}: struct size {klv.struct_size} is not a multiple of {dt.itemsize} "
            f"for type {klv.type_char!r}"
        )
    elements = klv.struct_size // dt.itemsize
    arr = np.frombuffer(klv.value, dtype=dt).reshape(klv.repeat, elements)
    if klv.type_char in _FIXED_POINT_SHIFT:
        return arr.astype(np.float64) / float(1 << _FIXED_POINT_SHIFT[klv.type_char])
    return arr.astype(dt.newbyteorder("="))


def _text(raw: bytes, type_char: str) -> str:
    text = raw.split(b"\x00", 1)[0]
    # GoPro writes the unit symbols as single Latin-1 bytes (0xB0 deg, 0xB2 squared, 0xB5 micro).
    return text.decode("utf-8", errors="replace") if type_char == "u" else text.decode("latin-1")


def decode_strings(klv: KLV) -> list[str]:
    """Strings of a ``c``/``u``/``U``/``F`` record.

    With struct size 1 the whole value is one string (``STNM 'c' 1 13``); otherwise every
    sample is one fixed-width string (``SIUN 'c' 4 3`` gives three units, ``F`` FourCCs 4).
    Trailing NULs are stripped.
    """
    if klv.type_char not in STRING_TYPES:
        raise KLVError(f"{klv.key} has non-string type {klv.type_char!r}")
    if klv.struct_size <= 1:
        return [_text(klv.value, klv.type_char)]
    w = klv.struct_size
    return [_text(klv.value[i * w : (i + 1) * w], klv.type_char) for i in range(klv.repeat)]


_TYPE_TOKEN = re.compile(r"(.)(?:\[(\d+)\])?")


def parse_type_string(type_string: str) -> np.dtype:
    """Structured numpy dtype of a ``TYPE`` string (e.g. ``"fssL"`` or ``"f[8]L"``).

    Fields are named ``f0, f1, ...``; ``x[n]`` gives a field of n elements (``c[n]`` a
    fixed-width byte string). Fixed-point fields keep their raw integer type.
    """
    fields: list[tuple[str, str] | tuple[str, str, tuple[int, ...]]] = []
    for i, m in enumerate(_TYPE_TOKEN.finditer(type_string)):
        t, count = m.group(1), m.group(2)
        n = int(count) if count else 1
        if t in NUMERIC_TYPES:
            fields.append((f"f{i}", NUMERIC_TYPES[t]) if n == 1 else (f"f{i}", NUMERIC_TYPES[t], (n,)))
        elif t in ("c", "u"):
            fields.append((f"f{i}", f"S{n}"))
        elif t == "F":
            fields.append((f"f{i}", "S4") if n == 1 else (f"f{i}", "S4", (n,)))
        elif t == "U":
            fields.append((f"f{i}", "S16"))
        elif t == "G":
            fields.append((f"f{i}", "V16") if n == 1 else (f"f{i}", "V16", (n,)))
        else:
            raise KLVError(f"unsupported element {t!r} in TYPE {type_string!r}")
    return np.dtype(fields)  # type: ignore[call-overload]


def decode_complex(klv: KLV, type_string: str) -> np.ndarray:
    """Samples of a ``?`` record described by a preceding ``TYPE`` string (structured array)."""
    dt = parse_type_string(type_string)
    if dt.itemsize != klv.struct_size:
        raise KLVError(
            f"{klv.key}: TYPE {type_string!r} is {dt.itemsize} bytes but struct size is {klv.struct_size}"
        )
    return np.frombuffer(klv.value, dtype=dt, count=klv.repeat)


def decode_value(klv: KLV, type_string: str | None = None) -> object:
    """Decode any record: numeric array, list of strings, structured array, list of GUID bytes,
    or the child records of a nest. Complex (``?``) records need the stream's ``TYPE``; without
    it the raw bytes come back."""
    if klv.nested:
        return list(klv.children)
    if klv.type_char in NUMERIC_TYPES:
        return decode_numeric(klv)
    if klv.type_char in STRING_TYPES:
        return decode_strings(klv)
    if klv.type_char == "G":
        return [klv.value[i * 16 : (i + 1) * 16] for i in range(len(klv.value) // 16)]
    if klv.type_char == "?" and type_string:
        return decode_complex(klv, type_string)
    return klv.value


# --------------------------------------------------------------------------- encoding


def _check_key(key: str) -> bytes:
    raw = key.encode("ascii")
    if not _FOURCC_RE.match(raw):
        raise KLVError(f"invalid FourCC {key!r}")
    return raw


def encode_klv(key: str, type_char: str, struct_size: int, repeat: int, value: bytes) -> bytes:
    """One record from already packed big-endian bytes (header + value + padding)."""
    if not 0 <= struct_size <= 255:
        raise KLVError(f"{key}: struct size must be 0..255, got {struct_size}")
    if not 0 <= repeat <= 0xFFFF:
        raise KLVError(f"{key}: repeat must be 0..65535, got {repeat}")
    if len(value) != struct_size * repeat:
        raise KLVError(f"{key}: value is {len(value)} bytes, expected {struct_size}*{repeat}")
    header = _check_key(key) + struct.pack(">BBH", ord(type_char), struct_size, repeat)
    return header + value + b"\x00" * (_pad4(len(value)) - len(value))


def encode_nested(key: str, children: Iterable[bytes]) -> bytes:
    """A nest (type 0) around already encoded child records (each a multiple of 4 bytes)."""
    body = b"".join(children)
    if len(body) % 4:
        raise KLVError(f"{key}: nested body must be 32-bit aligned")
    # GoPro writes nests as struct size 1 x byte count while that fits in 16 bits.
    if len(body) <= 0xFFFF:
        return encode_klv(key, NEST_TYPE, 1, len(body), body)
    if len(body) // 4 > 0xFFFF:
        raise KLVError(f"{key}: nested body of {len(body)} bytes is too large for one KLV")
    return encode_klv(key, NEST_TYPE, 4, len(body) // 4, body)


def encode_string(key: str, text: str | Sequence[str], type_char: str = "c") -> bytes:
    """A ``c`` (Latin-1) or ``u`` (UTF-8) string record.

    One string is stored as ``struct size = len, repeat 1``; a list of strings as fixed-width
    samples padded with NULs to the longest (``SIUN 'c' 5 2``).
    """
    enc = "utf-8" if type_char == "u" else "latin-1"
    if isinstance(text, str):
        raw = text.encode(enc)
        return encode_klv(key, type_char, len(raw), 1, raw)
    items = [t.encode(enc) for t in text]
    w = max((len(t) for t in items), default=0)
    return encode_klv(key, type_char, w, len(items), b"".join(t.ljust(w, b"\x00") for t in items))


def encode_numeric(key: str, type_char: str, values: npt.ArrayLike) -> bytes:
    """A numeric record from an array of shape (repeat,) or (repeat, elements).

    Integer types must be in range (no silent wrap-around); ``q``/``Q`` take real values and
    are rounded to the fixed-point grid.
    """
    if type_char not in NUMERIC_TYPES:
        raise KLVError(f"{key}: {type_char!r} is not a numeric GPMF type")
    arr = np.asarray(values)
    if arr.ndim == 0:
        arr = arr.reshape(1, 1)
    elif arr.ndim == 1:
        arr = arr.reshape(-1, 1)
    elif arr.ndim != 2:
        raise KLVError(f"{key}: values must be 1-D or 2-D, got shape {arr.shape}")
    dt = np.dtype(NUMERIC_TYPES[type_char])
    if type_char in _FIXED_POINT_SHIFT:
        arr = np.round(arr.astype(np.float64) * float(1 << _FIXED_POINT_SHIFT[type_char]))
    if dt.kind in "iu":
        info = np.iinfo(dt)
        if arr.size and (arr.min() < info.min or arr.max() > info.max):
            raise KLVError(f"{key}: values out of range for type {type_char!r}")
        if arr.dtype.kind == "f" and not np.array_equal(arr, np.round(arr)):
            raise KLVError(f"{key}: non-integer values for integer type {type_char!r}")
    packed = arr.astype(dt).tobytes()
    return encode_klv(key, type_char, dt.itemsize * arr.shape[1], arr.shape[0], packed)
