"""Values of object-dictionary entries: EDS text, user input, SDO bytes, DCF text.

* :func:`resolve_value` / :func:`parse_eds_value`: an EDS ``DefaultValue``/``LowLimit``/
  ``HighLimit``/``ParameterValue`` text to its Python value (``$NODEID`` arithmetic in
  either order, two's complement hex for signed types, REAL32 written in hex);
* :func:`to_python` / :func:`encode` / :func:`decode`: a user value checked against the
  data type and the EDS limits, its little-endian bytes, the bytes an upload returned;
* :func:`format_value` / :func:`parse_value` / :func:`values_equal` / :func:`normalize`:
  ``ParameterValue`` text of a DCF and the comparison of values at the device's precision.

User input (:func:`to_python`): integers in decimal or ``0x`` hex, floats, booleans
``true/false/1/0/on/off``, VISIBLE_STRING as is, OCTET_STRING as hex.
"""

from __future__ import annotations

import math
import re
import struct
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from marmctl.errors import SdoValidationError
from marmctl.od.tables import DataType

if TYPE_CHECKING:
    from marmctl.od.dictionary import ObjectEntry

__all__ = [
    "decode",
    "encode",
    "format_value",
    "limits_text",
    "normalize",
    "parse_eds_value",
    "parse_value",
    "real32_text",
    "resolve_value",
    "to_python",
    "values_equal",
]

_FLT_MAX = 3.4028234663852886e38
_TRUE = frozenset({"true", "1", "on", "yes"})
_FALSE = frozenset({"false", "0", "off", "no"})
_NODEID = re.compile(r"\$NODEID", re.IGNORECASE)
_BAD_STRING = re.compile(r"[;\r\n\x00-\x1f\x7f]")


def limits_text(low: Any, high: Any, show: Callable[[Any], str] = str) -> str:
    """``0.5..2.0``, ``>= 1``, ``<= 3`` or ``""`` without limits."""
    if low is not None and high is not None:
        return f"{show(low)}..{show(high)}"
    if low is not None:
        return f">= {show(low)}"
    if high is not None:
        return f"<= {show(high)}"
    return ""


def has_node_id(text: str | None) -> bool:
    """True when an EDS value uses ``$NODEID``."""
    return bool(text) and _NODEID.search(text or "") is not None


def resolve_value(text: str, node_id: int | None = None) -> int:
    """Convert an integer EDS value (``0x80``, ``-1``, ``$NODEID+0x180``,
    ``0x180+$NODEID``) to an int.

    :raises ValueError: the text is not an integer, or it uses ``$NODEID`` and no
        node id was given.
    """
    compact = text.replace(" ", "").replace("\t", "")
    try:
        if not _NODEID.search(compact):
            return int(compact, 0)
        if node_id is None:
            raise ValueError(f"{text.strip()!r} needs a node id ($NODEID)")
        total = 0
        for term in compact.split("+"):
            if not term:
                continue
            total += node_id if _NODEID.fullmatch(term) else int(term, 0)
        return total
    except ValueError as exc:
        if "invalid literal" not in str(exc):
            raise
        # int()'s own text names Python, not the file: say what the value should be
        raise ValueError(f"{text.strip()!r} is not an integer (decimal, 0x hex or "
                         "$NODEID arithmetic)") from None


def parse_eds_value(data_type: DataType, text: str, node_id: int | None) -> Any:
    """Convert an EDS DefaultValue/LowLimit/HighLimit text to its Python value.

    A REAL32/REAL64 written as an integer or in hex (``0x3F800000``) is read as the IEEE
    bit pattern when hex, as a number otherwise.

    :raises ValueError: the text is no value of the type (or needs a node id).
    """
    text = text.strip()
    if data_type in (DataType.VISIBLE_STRING, DataType.UNICODE_STRING):
        return text
    if data_type.bits is None:  # OCTET_STRING, DOMAIN, TIME_OF_DAY, TIME_DIFFERENCE
        return bytes.fromhex(text.removeprefix("0x").removeprefix("0X").replace(" ", ""))
    if data_type.is_float:
        if text.lower().startswith("0x"):
            fmt = "<f" if data_type is DataType.REAL32 else "<d"
            width = struct.calcsize(fmt)
            return float(struct.unpack(fmt, int(text, 16).to_bytes(width, "little"))[0])
        return float(text)
    value = resolve_value(text, node_id)
    bits = data_type.bits or 0
    if data_type.is_signed and value >= 1 << (bits - 1) and "-" not in text:
        value -= 1 << bits  # two's complement written in hex
    if data_type is DataType.BOOLEAN:
        return bool(value)
    return value


def _refuse(entry: ObjectEntry, why: str, value: Any) -> SdoValidationError:
    return SdoValidationError(f"{entry.describe()} {why} per {entry.eds}; got {value!r}")


def to_python(entry: ObjectEntry, value: Any, node_id: int | None = None) -> Any:
    """Convert a user value (Python value or string) to the Python value of the entry's
    data type and check it fits the type and the EDS limits (limits written with
    ``$NODEID`` are checked when ``node_id`` is given).

    :raises SdoValidationError: the value cannot be converted, does not fit the data
        type, or lies outside the EDS limits (the message quotes the EDS).
    """
    dt = entry.data_type
    if dt is DataType.BOOLEAN:
        if isinstance(value, str):
            low = value.strip().lower()
            if low in _TRUE:
                return True
            if low in _FALSE:
                return False
            raise _refuse(entry, "expects a boolean (true/false/1/0/on/off)", value)
        if isinstance(value, bool) or (isinstance(value, int) and value in (0, 1)):
            return bool(value)
        raise _refuse(entry, "expects a boolean (true/false/1/0/on/off)", value)
    if dt.is_integer:
        number = _to_int(entry, value)
        rng = dt.int_range()
        if rng is not None and not rng[0] <= number <= rng[1]:
            raise _refuse(entry, f"must fit {dt.name} ({rng[0]}..{rng[1]})", value)
        _check_limits(entry, number, value, node_id)
        return number
    if dt.is_float:
        real = _to_float(entry, value)
        if dt is DataType.REAL32 and math.isfinite(real) and abs(real) > _FLT_MAX:
            raise _refuse(entry, f"must fit REAL32 (|x| <= {_FLT_MAX:.7g})", value)
        low, high = entry.limits_for(node_id)
        if (low is not None or high is not None) and not math.isfinite(real):
            raise _refuse(entry, f"must be within {entry.limits_text(node_id)}", value)
        _check_limits(entry, real, value, node_id)
        if dt is DataType.REAL32 and math.isfinite(real):
            real = struct.unpack("<f", struct.pack("<f", real))[0]  # what the device stores
        return real
    if dt in (DataType.VISIBLE_STRING, DataType.UNICODE_STRING):
        if isinstance(value, (bytes, bytearray)):
            value = bytes(value).decode("ascii", errors="strict")
        if not isinstance(value, str):
            raise _refuse(entry, "expects a string", value)
        if dt is DataType.VISIBLE_STRING and not all(32 <= ord(c) < 127 for c in value):
            raise _refuse(entry, "expects printable ASCII (VISIBLE_STRING)", value)
        return value
    # OCTET_STRING, DOMAIN
    if isinstance(value, (bytes, bytearray, memoryview)):
        return bytes(value)
    if isinstance(value, str):
        hex_text = value.strip().removeprefix("0x").removeprefix("0X")
        hex_text = hex_text.replace(" ", "").replace(":", "")
        try:
            return bytes.fromhex(hex_text)
        except ValueError:
            raise _refuse(entry, "expects hex bytes (e.g. '01 02 ff')", value) from None
    raise _refuse(entry, "expects bytes", value)


def _to_int(entry: ObjectEntry, value: Any) -> int:
    if isinstance(value, bool):
        return int(value)
    if isinstance(value, int):
        return value
    if isinstance(value, float):
        if value.is_integer():
            return int(value)
        raise _refuse(entry, "expects an integer", value)
    if isinstance(value, str):
        text = value.strip().replace("_", "")
        try:
            return int(text, 0)
        except ValueError:
            pass
        try:
            return int(text, 10)  # "010"
        except ValueError:
            raise _refuse(entry, "expects an integer (decimal or 0x hex)", value) from None
    raise _refuse(entry, "expects an integer", value)


def _to_float(entry: ObjectEntry, value: Any) -> float:
    if isinstance(value, bool):
        raise _refuse(entry, "expects a number", value)
    if isinstance(value, (int, float)):
        return float(value)
    if isinstance(value, str):
        text = value.strip()
        try:
            return float(text)
        except ValueError:
            pass
        try:
            return float(int(text, 0))
        except ValueError:
            raise _refuse(entry, "expects a number", value) from None
    raise _refuse(entry, "expects a number", value)


def _check_limits(entry: ObjectEntry, number: float, original: Any, node_id: int | None
                  ) -> None:
    low, high = entry.limits_for(node_id)
    if (low is not None and number < low) or (high is not None and number > high):
        raise _refuse(entry, f"must be within {entry.limits_text(node_id)}", original)


def encode(entry: ObjectEntry, value: Any) -> bytes:
    """Encode a converted value (see :func:`to_python`) to its little-endian bytes.

    :raises SdoValidationError: the value does not fit the data type.
    """
    dt = entry.data_type
    fmt = dt.struct_format
    try:
        if fmt is not None:
            return struct.pack("<" + fmt, value)
        bits = dt.bits
        if bits is not None:
            return int(value).to_bytes(bits // 8, "little", signed=dt.is_signed)
    except (struct.error, OverflowError, TypeError) as exc:
        raise _refuse(entry, f"does not fit {dt.name} ({exc})", value) from None
    if dt is DataType.VISIBLE_STRING:
        return str(value).encode("ascii")
    if dt is DataType.UNICODE_STRING:
        return str(value).encode("utf-16-le")
    return bytes(value)


def decode(entry: ObjectEntry, data: bytes) -> Any:
    """Decode the bytes an SDO upload returned to the entry's Python value.

    A fixed-size value is truncated to its size when the device sent more (some devices
    send 4 bytes for any expedited upload); VISIBLE_STRING stops at the first NUL.

    :raises SdoValidationError: fewer bytes than the data type needs.
    """
    dt = entry.data_type
    bits = dt.bits
    if bits is not None:
        size = bits // 8
        if len(data) < size:
            raise SdoValidationError(
                f"{entry.describe()}: the device sent {len(data)} byte(s), "
                f"{dt.name} needs {size} per {entry.eds}"
            )
        data = data[:size]
        fmt = dt.struct_format
        if fmt is not None:
            return struct.unpack("<" + fmt, data)[0]
        return int.from_bytes(data, "little", signed=dt.is_signed)
    if dt is DataType.VISIBLE_STRING:
        return data.split(b"\x00", 1)[0].decode("ascii", errors="replace")
    if dt is DataType.UNICODE_STRING:
        return data.decode("utf-16-le", errors="replace")
    return bytes(data)


def _f32(value: float) -> float:
    return float(struct.unpack("<f", struct.pack("<f", value))[0])


def real32_text(value: float) -> str:
    """The shortest text that reads back as the same 32-bit float (``0.1``, not
    ``0.10000000149011612``); ``nan``/``inf`` as such."""
    if not math.isfinite(value):
        return repr(value)
    try:
        target = _f32(value)
    except OverflowError:  # beyond REAL32: not a device value
        return repr(value)
    text = repr(target)
    for precision in range(1, 10):
        candidate = f"{target:.{precision}g}"
        try:
            same = _f32(float(candidate)) == target
        except OverflowError:  # rounded up past the largest REAL32
            continue
        if same:
            text = candidate
            break
    if not any(c in text for c in ".eEn"):
        text += ".0"
    return text


def normalize(entry: ObjectEntry, value: Any) -> Any:
    """The value as the device holds it, for comparison: REAL32 rounded to 32 bits,
    BOOLEAN as ``bool``, integers as ``int``, OCTET_STRING as ``bytes``.

    :raises ValueError: the value does not fit the entry's data type at all (a string
        for an integer, ...).
    """
    dtype = entry.data_type
    if dtype is DataType.BOOLEAN:
        if isinstance(value, (bool, int)):
            return bool(value)
        raise ValueError(f"{entry.address}: {value!r} is not a boolean")
    if dtype.is_integer:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{entry.address}: {value!r} is not an integer")
        return int(value)
    if dtype.is_float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{entry.address}: {value!r} is not a number")
        real = float(value)
        if dtype is DataType.REAL32 and math.isfinite(real):
            try:
                return _f32(real)
            except OverflowError:
                return real
        return real
    if dtype.bits is None and dtype not in (DataType.VISIBLE_STRING, DataType.UNICODE_STRING):
        if isinstance(value, (bytes, bytearray, memoryview)):
            return bytes(value)
        raise ValueError(f"{entry.address}: {value!r} is not bytes")
    if isinstance(value, str):
        return value
    raise ValueError(f"{entry.address}: {value!r} is not a string")


def values_equal(entry: ObjectEntry, a: Any, b: Any) -> bool:
    """True when ``a`` and ``b`` are the same value of the entry's data type (REAL32
    compared at 32 bits, NaN equal to NaN); values of the wrong type are unequal."""
    try:
        na, nb = normalize(entry, a), normalize(entry, b)
    except ValueError:
        return False
    if isinstance(na, float) and isinstance(nb, float) and math.isnan(na) and math.isnan(nb):
        return True
    return bool(type(na) is type(nb) and na == nb)


def format_value(entry: ObjectEntry, value: Any) -> str | None:
    """The ``ParameterValue`` text of a value, or ``None`` when INI cannot carry it
    exactly (a string with leading/trailing blanks, ``;`` or a control character).

    :raises ValueError: the value does not fit the entry's data type.
    """
    value = normalize(entry, value)
    dtype = entry.data_type
    if dtype is DataType.BOOLEAN:
        return "1" if value else "0"
    if dtype.is_integer:
        default = (entry.default_text or "").strip().upper()
        if not dtype.is_signed and (default.startswith("0X") or "$NODEID" in default):
            width = (dtype.bits or 8) // 4
            return f"0x{value:0{width}X}"
        return str(value)
    if dtype is DataType.REAL32:
        return real32_text(value)
    if dtype.is_float:
        return repr(value)
    if isinstance(value, bytes):
        return value.hex().upper()
    text = str(value)
    if text != text.strip() or _BAD_STRING.search(text):
        return None
    return text


def parse_value(entry: ObjectEntry, text: str, node_id: int | None) -> Any:
    """Convert a ``ParameterValue`` text to the Python value of the entry's data type
    (integers in decimal, ``0x`` hex, two's complement hex for signed types or with
    ``$NODEID`` arithmetic; booleans ``0/1/true/false``; floats; hex octets).

    :raises ValueError: the text is not a value of the data type (or uses ``$NODEID``
        without a node id).
    """
    dtype = entry.data_type
    raw = text.strip()
    if dtype in (DataType.VISIBLE_STRING, DataType.UNICODE_STRING):
        return text
    if dtype.bits is None:
        return bytes.fromhex(raw.removeprefix("0x").removeprefix("0X").replace(" ", ""))
    if dtype.is_float:
        return parse_eds_value(dtype, raw, node_id)
    if dtype is DataType.BOOLEAN:
        low = raw.lower()
        if low in ("true", "false"):
            return low == "true"
        number = resolve_value(raw, node_id)
        if number not in (0, 1):
            raise ValueError(f"{raw!r} is not a boolean (0 or 1)")
        return bool(number)
    number = resolve_value(raw, node_id)
    bits = dtype.bits or 0
    if (dtype.is_signed and bits and number >= 1 << (bits - 1)
            and raw.upper().startswith("0X")):
        number -= 1 << bits  # two's complement written in hex
    rng = dtype.int_range()
    if rng is not None and not rng[0] <= number <= rng[1]:
        raise ValueError(f"{raw!r} does not fit {dtype.name} ({rng[0]}..{rng[1]})")
    return number
