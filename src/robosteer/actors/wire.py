"""The openpi policy-server wire format: msgpack with NumPy arrays as tagged maps (never pickle).

An array travels as ``{"__ndarray__": True, "data": bytes, "dtype": str, "shape": list}``, a NumPy scalar as
``{"__npgeneric__": True, "data": value, "dtype": str}``: the encoding of ``openpi_client.msgpack_numpy``,
so either side can be the real openpi package. Object, void and complex arrays are refused (they would need
pickle). A text frame is an error message (that is how openpi's client tells errors from replies).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from robosteer.errors import RobosteerError


def _msgpack():
    try:
        import msgpack
    except ImportError as e:  # pragma: no cover - the serve extra installs it
        raise RobosteerError("the actor protocol needs msgpack: pip install -e '.[serve]'") from e
    return msgpack


def _default(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in ("V", "O", "c"):
        raise ValueError(f"unsupported dtype {obj.dtype} (would need pickle)")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": np.ascontiguousarray(obj).tobytes(), b"dtype": obj.dtype.str,
                b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _hook(obj: dict) -> Any:
    # openpi's packer writes the tags as bytes keys; accept str keys too (other msgpack writers)
    o = {k.decode() if isinstance(k, bytes) else k: v for k, v in obj.items()}
    if "__ndarray__" in o:
        dtype = np.dtype(o["dtype"])
        if dtype.kind in ("V", "O", "c"):
            raise ValueError(f"unsupported dtype {dtype}")
        return np.frombuffer(o["data"], dtype=dtype).reshape(o["shape"]).copy()
    if "__npgeneric__" in o:
        return np.dtype(o["dtype"]).type(o["data"])
    return obj


def packb(obj: Any) -> bytes:
    return _msgpack().packb(obj, default=_default, use_bin_type=True)


def unpackb(data: bytes, max_bytes: int | None = None) -> Any:
    """Decode one message; ``ValueError`` for anything malformed or over ``max_bytes``."""
    if max_bytes is not None and len(data) > max_bytes:
        raise ValueError(f"message of {len(data)} bytes is over the {max_bytes}-byte limit")
    msgpack = _msgpack()
    try:
        return msgpack.unpackb(data, object_hook=_hook, raw=False, strict_map_key=False)
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, TypeError, KeyError, ValueError) as e:
        raise ValueError(f"malformed message: {type(e).__name__}: {str(e)[:120]}") from e


__all__ = ["packb", "unpackb"]
