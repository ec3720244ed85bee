"""Compact storage of covariance matrices: little-endian float64 bytes + shape + SHA-256."""

from __future__ import annotations

import hashlib

import numpy as np


def pack(a: np.ndarray) -> tuple[bytes, list[int], str, str]:
    """(bytes, shape, dtype string, sha256 hex) of ``a`` as contiguous '<f8'."""
    arr = np.ascontiguousarray(np.asarray(a, dtype="<f8"))
    raw = arr.tobytes()
    return raw, list(arr.shape), "<f8", hashlib.sha256(raw).hexdigest()


def unpack(raw: bytes, shape: list[int], dtype: str, sha256: str | None = None) -> np.ndarray:
    """Inverse of :func:`pack`; verifies the hash when given."""
    if sha256 is not None and hashlib.sha256(raw).hexdigest() != sha256:
        raise ValueError("stored covariance does not match its SHA-256")
    return np.frombuffer(raw, dtype=dtype).reshape(shape).copy()
