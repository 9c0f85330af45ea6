"""numpy structured values → plain Python (dicts, lists, str) for ``to_dict`` and JSON output.

A converter is compiled once per dtype, so turning thousands of packets into dicts costs one
``tolist()`` in C plus a zip per struct, not a numpy scalar access per field.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np


def _identity(value: Any) -> Any:
    return value


def _decode_chars(value: bytes) -> str:
    return value.decode("utf-8", errors="replace")


def _is_union(dt: np.dtype) -> bool:
    return dt.names is not None and len({dt.fields[n][1] for n in dt.names}) < len(dt.names)


def converter(dt: np.dtype) -> Callable[[Any], Any]:
    """A function from the ``tolist()``/``item()`` form of a ``dt`` value to plain Python."""
    if dt.subdtype is not None:
        base, shape = dt.subdtype
        inner = converter(base)
        if inner is _identity:
            return lambda v: v.tolist()
        depth = len(shape)

        def conv_array(v: Any, _inner=inner, _depth=depth) -> list:
            items = v.tolist() if isinstance(v, np.ndarray) else v
            return _nested(items, _inner, _depth)

        return conv_array
    if dt.names is not None:
        if _is_union(dt):
            return lambda v: None  # unions are resolved by their owner (the event packet)
        names = tuple(dt.names)
        convs = tuple(converter(dt.fields[n][0]) for n in names)
        if all(c is _identity for c in convs):
            return lambda v: dict(zip(names, v, strict=False))

        def conv_struct(v: Any, _names=names, _convs=convs) -> dict:
            return {n: c(x) for n, c, x in zip(_names, _convs, v, strict=False)}

        return conv_struct
    if dt.kind == "S":
        return _decode_chars
    return _identity


def _nested(items: list, inner: Callable[[Any], Any], depth: int) -> list:
    if depth == 1:
        return [inner(x) for x in items]
    return [_nested(x, inner, depth - 1) for x in items]


def jsonable(value: Any) -> Any:
    """Best-effort conversion of numpy values (scalars, arrays, records) to JSON-able Python."""
    if isinstance(value, np.void):
        return converter(value.dtype)(value.item())
    if isinstance(value, np.ndarray):
        if value.dtype.names is not None or value.dtype.kind == "S":
            conv = converter(value.dtype)
            items = value.tolist()
            return _nested(items, conv, value.ndim) if value.ndim else conv(items)
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, bytes):
        return _decode_chars(value)
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    return value
