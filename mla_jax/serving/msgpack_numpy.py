"""msgpack with numpy arrays, in the wire format of openpi's ``openpi_client.msgpack_numpy``.

An ndarray travels as the map ``{b"__ndarray__": True, b"data": <raw bytes>, b"dtype": <dtype.str>,
b"shape": <shape>}``, a numpy scalar as ``{b"__npgeneric__": True, b"data": <item>, b"dtype": <str>}``.
Object, void (structured) and complex dtypes are refused both ways: they cannot be rebuilt from
bytes safely. Decoded arrays are read-only views of the message's bytes (copy to modify).
"""
from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

_REFUSED_KINDS = {"O": "object", "V": "void (structured)", "c": "complex"}


class WireFormatError(ValueError):
    """A message that is not msgpack, or holds an array this format refuses."""


def _check_dtype(dtype: np.dtype) -> None:
    if dtype.kind in _REFUSED_KINDS:
        raise WireFormatError(f"arrays of {_REFUSED_KINDS[dtype.kind]} dtype ({dtype.str}) are not supported")


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        _check_dtype(obj.dtype)
        return {b"__ndarray__": True, b"data": np.ascontiguousarray(obj).tobytes(), b"dtype": obj.dtype.str,
                b"shape": obj.shape}
    if isinstance(obj, np.generic):
        _check_dtype(obj.dtype)
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    if hasattr(obj, "__array__") and hasattr(obj, "dtype") and hasattr(obj, "shape"):  # jax arrays
        return _encode(np.asarray(obj))
    return obj


def _decode(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        dtype = np.dtype(obj[b"dtype"])
        _check_dtype(dtype)
        shape = tuple(obj[b"shape"])
        expected = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        if len(obj[b"data"]) != expected:
            raise WireFormatError(f"ndarray of shape {shape} and dtype {dtype.str} needs {expected} bytes, "
                                  f"the message holds {len(obj[b'data'])}")
        return np.frombuffer(obj[b"data"], dtype=dtype).reshape(shape)
    if b"__npgeneric__" in obj:
        dtype = np.dtype(obj[b"dtype"])
        _check_dtype(dtype)
        return dtype.type(obj[b"data"])
    return obj


def packb(obj: Any) -> bytes:
    """Serializes nested dicts/lists of numbers, strings, bytes and numpy arrays."""
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpackb(data: bytes) -> Any:
    """The inverse of :func:`packb`; raises :class:`WireFormatError` for anything else."""
    try:
        return msgpack.unpackb(data, object_hook=_decode, raw=False, strict_map_key=False)
    except WireFormatError:
        raise
    except Exception as error:  # msgpack raises several types for malformed input
        raise WireFormatError(f"not a msgpack message: {error}") from None
