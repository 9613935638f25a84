"""msgpack codec with numpy arrays as typed binary (protocol/README.md, section "Encoding").

An array travels as msgpack extension type 1 whose payload is itself a msgpack array
``[dtype, shape, data]``: ``dtype`` a numpy type string from ``ALLOWED_DTYPES`` (explicit
little-endian), ``shape`` an array of non-negative integers, ``data`` the C-order bytes
(length = prod(shape) × itemsize). Never lists of floats; never pickles.

Decoding is strict: any other extension type, a dtype outside the list, a size mismatch, a
non-string map key, or a trailing byte raises ``CodecError`` with a reason. Before msgpack builds
anything, ``structure`` walks the frame's bytes and refuses one nested deeper than
``uwb_ibe.protocol.limits.MAX_DEPTH`` or holding more than ``MAX_OBJECTS`` objects: a frame of a few
hundred bytes can otherwise hold a thousand nested arrays, and one of a few megabytes millions of
empty ones, each a Python object to build.
"""
from __future__ import annotations

import math

import msgpack
import numpy as np

from uwb_ibe.protocol.limits import MAX_DEPTH, MAX_OBJECTS

__all__ = ["CodecError", "encode", "decode", "structure", "ARRAY_EXT", "ALLOWED_DTYPES"]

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


def _unknown_ext(code: int) -> CodecError:
    return CodecError(f"unknown msgpack extension type {code}" + (" (timestamp)" if code == -1 else ""))


#: first byte → bytes of a scalar's payload after it (ints, floats, nil, booleans)
_SCALAR_BYTES = {0xc0: 0, 0xc2: 0, 0xc3: 0, 0xca: 4, 0xcb: 8, 0xcc: 1, 0xcd: 2, 0xce: 4, 0xcf: 8,
                 0xd0: 1, 0xd1: 2, 0xd2: 4, 0xd3: 8}
#: first byte → bytes of the length that follows it: str 8/16/32, bin 8/16/32
_SIZED = {0xd9: 1, 0xda: 2, 0xdb: 4, 0xc4: 1, 0xc5: 2, 0xc6: 4}
#: first byte → bytes of the length of an ext 8/16/32 (then its type byte and payload)
_EXT_SIZED = {0xc7: 1, 0xc8: 2, 0xc9: 4}
#: first byte → payload bytes of a fixext 1/2/4/8/16 (after its type byte)
_FIXEXT = {0xd4: 1, 0xd5: 2, 0xd6: 4, 0xd7: 8, 0xd8: 16}
#: first byte → (bytes of the count that follows, entries per counted item): array 16/32, map 16/32
_CONTAINER = {0xdc: (2, 1), 0xdd: (4, 1), 0xde: (2, 2), 0xdf: (4, 2)}


def structure(data, max_depth: int = MAX_DEPTH, max_objects: int = MAX_OBJECTS) -> tuple[int, int]:
    """(objects, depth) of the msgpack object that ``data`` starts with, read from its bytes
    without building it: every map, array, string, binary, extension and scalar counts as one
    object (a map's keys and values each count), depth is the deepest nesting of maps and arrays
    (a scalar alone: 0). Extension types other than ARRAY_EXT are refused here (msgpack would
    decode its timestamp, type −1, by itself). CodecError as soon as the depth exceeds
    ``max_depth``, the objects exceed ``max_objects`` or the bytes end inside an object; the work
    is bounded by ``max_objects`` whatever the frame's length."""
    view = memoryview(data).cast("B")
    n, i, objects, deepest = len(view), 0, 0, 0
    pending = [1]          # items still to read at each open level (the root: one object)
    while pending:
        if pending[-1] == 0:
            pending.pop()
            continue
        pending[-1] -= 1
        if i >= n:
            raise CodecError("not valid msgpack: the frame ends inside an object")
        b = view[i]
        i += 1
        objects += 1
        if objects > max_objects:
            raise CodecError(f"the frame holds more than {max_objects} msgpack objects (MAX_OBJECTS)")
        children = 0
        if b <= 0x7f or b >= 0xe0:
            pass
        elif b <= 0x8f:
            children = 2 * (b & 0x0f)
        elif b <= 0x9f:
            children = b & 0x0f
        elif b <= 0xbf:
            i += b & 0x1f
        elif b in _SCALAR_BYTES:
            i += _SCALAR_BYTES[b]
        elif b in _SIZED:
            size = _SIZED[b]
            i += size + int.from_bytes(view[i:i + size], "big")
        elif b in _EXT_SIZED or b in _FIXEXT:
            size = _EXT_SIZED.get(b, 0)
            length = int.from_bytes(view[i:i + size], "big") if size else _FIXEXT[b]
            i += size
            if i >= n:
                raise CodecError("not valid msgpack: the frame ends inside an object")
            code = int.from_bytes(view[i:i + 1], "big", signed=True)
            if code != ARRAY_EXT:
                raise _unknown_ext(code)
            i += 1 + length
        elif b in _CONTAINER:
            size, per_item = _CONTAINER[b]
            children = per_item * int.from_bytes(view[i:i + size], "big")
            i += size
        else:
            raise CodecError(f"not valid msgpack: byte 0x{b:02x} starts no object")
        if children:
            pending.append(children)
            deepest = max(deepest, len(pending) - 1)
            if deepest > max_depth:
                raise CodecError(f"the frame nests maps and arrays deeper than {max_depth} (MAX_DEPTH)")
        elif b in (0x80, 0x90, 0xdc, 0xdd, 0xde, 0xdf):
            deepest = max(deepest, len(pending))
    return objects, deepest


def _ext_hook(code: int, payload: bytes):
    if code != ARRAY_EXT:
        raise _unknown_ext(code)
    structure(payload, max_depth=2, max_objects=16)   # [dtype, shape (≤ 8 ints), data]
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
    structure(data)
    try:
        message = msgpack.unpackb(bytes(data), raw=False, ext_hook=_ext_hook, strict_map_key=True,
                                  use_list=True)
    except CodecError:
        raise
    except msgpack.ExtraData:
        raise CodecError("trailing bytes after the message") from None
    except (msgpack.UnpackException, ValueError, TypeError) as exc:
        raise CodecError(f"not valid msgpack: {str(exc) or type(exc).__name__}") from None
    return message

