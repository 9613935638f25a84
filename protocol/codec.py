"""msgpack codec with numpy arrays as typed binary (protocol/README.md, section "Encoding").

An array travels as msgpack extension type 1 whose payload is itself a msgpack array
``[dtype, shape, data]``: ``dtype`` a numpy type string from ``ALLOWED_DTYPES`` (explicit
little-endian), ``shape`` an array of non-negative integers, ``data`` the C-order bytes
(length = prod(shape) × itemsize). Never lists of floats; never pickles.

Decoding is strict: any other extension type, a dtype outside the list, a size mismatch, a
non-string map key, or a trailing byte raises ``CodecError`` with a reason.
"""
from __future__ import annotations

import math

import msgpack
import numpy as np

__all__ = ["CodecError", "encode", "decode", "ARRAY_EXT", "ALLOWED_DTYPES"]

ARRAY_EXT = 1

#: dtypes that may travel, as numpy type strings (little-endian where it matters).
ALLOWED_DTYPES = ("<f8", "<f4", "<i8", "<i4", "<u4", "|u1", "|b1")


class CodecError(ValueError):
    """Bytes that are not a valid message encoding."""


def _default(obj):
    if isinstance(obj, np.ndarray):
        arr = obj
        dt = arr.dtype.str.replace(">", "<").replace("=", "<")
        if dt not in ALLOWED_DTYPES:
            raise CodecError(f"arrays of dtype {arr.dtype} cannot be encoded (allowed: {', '.join(ALLOWED_DTYPES)})")
        data = np.ascontiguousarray(arr, dtype=np.dtype(dt)).tobytes()
        payload = msgpack.packb([dt, list(arr.shape), data], use_bin_type=True)
        return msgpack.ExtType(ARRAY_EXT, payload)
    if isinstance(obj, np.generic):
        return obj.item()
    raise CodecError(f"cannot encode a {type(obj).__name__}")


def encode(message) -> bytes:
    """A message (maps, lists, str, int, float, bool, None, bytes, numpy arrays) → bytes."""
    try:
        return msgpack.packb(message, default=_default, use_bin_type=True, strict_types=False)
    except CodecError:
        raise
    except (TypeError, ValueError, OverflowError) as exc:
        raise CodecError(f"cannot encode message: {exc}") from None


def _ext_hook(code: int, payload: bytes):
    if code != ARRAY_EXT:
        raise CodecError(f"unknown msgpack extension type {code}")
    try:
        dt, shape, data = msgpack.unpackb(payload, raw=False, use_list=True)
    except Exception as exc:  # noqa: BLE001 - any failure here is a bad payload
        raise CodecError(f"malformed array payload: {exc}") from None
    if not isinstance(dt, str) or dt not in ALLOWED_DTYPES:
        raise CodecError(f"array dtype {dt!r} not allowed (allowed: {', '.join(ALLOWED_DTYPES)})")
    if (not isinstance(shape, list) or len(shape) > 8
            or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape)):
        raise CodecError(f"array shape {shape!r} is not a list of non-negative integers (at most 8)")
    if not isinstance(data, bytes):
        raise CodecError("array data is not binary")
    dtype = np.dtype(dt)
    count = math.prod(shape)
    if count * dtype.itemsize != len(data):
        raise CodecError(f"array data has {len(data)} bytes, shape {shape} of {dt} needs {count * dtype.itemsize}")
    return np.frombuffer(data, dtype=dtype).reshape(shape).copy()


def decode(data: bytes):
    """bytes → message; raises CodecError on anything that is not one valid msgpack object
    made of the allowed types."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise CodecError("message is not bytes")
    try:
        message = msgpack.unpackb(bytes(data), raw=False, ext_hook=_ext_hook, strict_map_key=True,
                                  use_list=True)
    except CodecError:
        raise
    except msgpack.ExtraData:
        raise CodecError("trailing bytes after the message") from None
    except (msgpack.UnpackException, ValueError, TypeError) as exc:
        raise CodecError(f"not valid msgpack: {str(exc) or type(exc).__name__}") from None
    _refuse_timestamps(message)
    return message


def _refuse_timestamps(obj) -> None:
    """CodecError for a msgpack Timestamp (extension type -1, which msgpack decodes by itself
    instead of passing it to the ext hook): the spec allows extension type 1 alone."""
    if isinstance(obj, msgpack.Timestamp):
        raise CodecError("unknown msgpack extension type -1 (timestamp)")
    if isinstance(obj, dict):
        for value in obj.values():
            _refuse_timestamps(value)
    elif isinstance(obj, list):
        for value in obj:
            _refuse_timestamps(value)
