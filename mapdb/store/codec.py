"""Pure encodings of what a pack stores (no file access): the canonical manifest JSON, the
per-tile CRC32 and the int8 / int4 quantization of dense features."""

from __future__ import annotations

import json
import zlib
from pathlib import Path
from typing import Any, Optional

import numpy as np

from mapdb.store.layout import DENSE_LEVELS


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"manifest value of type {type(obj).__name__} is not JSON serializable")


def dumps_manifest(manifest: dict) -> str:
    """The manifest as the canonical JSON string stored in the pack (sorted keys)."""
    return json.dumps(manifest, sort_keys=True, default=_json_default, allow_nan=False)


def _le_bytes(arr: Any, dtype: str) -> bytes:
    return np.ascontiguousarray(arr, dtype=np.dtype(dtype)).tobytes()


def tile_crc(transform: np.ndarray, jpeg: bytes, mask: np.ndarray, dense: np.ndarray,
             height: Optional[np.ndarray] = None, dense_scale: Optional[np.ndarray] = None) -> int:
    """CRC32 of one tile's stored rows, in this order: its `/tiles/transform` row (f8), its image
    file, its `/imagery/mask` row (bit-packed u1), its `/features/dense` row as stored (f2, or the
    i1 / u1 codes of a quantized pack), in a quantized pack its `/features/dense_scale` row (f2)
    and, in a pack with terrain, its `/tiles/height` row (f4), all little-endian C order. It
    depends on the content only, not on the row number, so merging or subsetting packs copies it
    as it is."""
    c = zlib.crc32(_le_bytes(transform, "<f8"))
    c = zlib.crc32(bytes(jpeg), c)
    c = zlib.crc32(_le_bytes(mask, "u1"), c)
    dense = np.asarray(dense)
    c = zlib.crc32(_le_bytes(dense, dense.dtype.str if dense.dtype.kind in "iu" else "<f2"), c)
    if dense_scale is not None:
        c = zlib.crc32(_le_bytes(dense_scale, "<f2"), c)
    if height is not None:
        c = zlib.crc32(_le_bytes(height, "<f4"), c)
    return c & 0xFFFFFFFF


def quantize_dense(dense: np.ndarray, dtype: str) -> tuple[np.ndarray, np.ndarray]:
    """(..., C) float features -> (codes, scale): per cell (per spatial position) one float16
    scale = max |x| / L and codes round(x / scale) in -L..L (L = 127 for int8, 7 for int4).
    int4 codes are packed two a byte, channel 2k in the high nibble, 2k+1 in the low, each in
    two's complement. Every value comes back within scale / 2 (`dequantize_dense`)."""
    levels = DENSE_LEVELS[dtype]
    x = np.asarray(dense, np.float32)
    if dtype == "int4" and x.shape[-1] % 2:
        raise ValueError(f"int4 dense features need an even channel count, got {x.shape[-1]}")
    scale = (np.abs(x).max(axis=-1) / levels).astype(np.float16)
    s = scale.astype(np.float32)
    s[~(s > 0)] = 1.0  # an all-zero cell (or one whose scale underflows) codes as zeros
    q = np.clip(np.rint(x / s[..., None]), -levels, levels).astype(np.int8)
    if dtype == "int4":
        u = q.view(np.uint8) & 0x0F
        q = ((u[..., 0::2] << 4) | u[..., 1::2]).astype(np.uint8)
    return np.ascontiguousarray(q), scale


def dequantize_dense(codes: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """float32 features from `quantize_dense`'s codes (int8: i1; int4: packed u1) and scale."""
    codes = np.asarray(codes)
    if codes.dtype == np.uint8:  # int4: two nibbles a byte, sign-extended
        hi = (codes >> 4).astype(np.int8)
        lo = (codes & 0x0F).astype(np.int8)
        q = np.empty((*codes.shape[:-1], 2 * codes.shape[-1]), np.int8)
        q[..., 0::2] = np.where(hi > 7, hi - 16, hi)
        q[..., 1::2] = np.where(lo > 7, lo - 16, lo)
    else:
        q = codes
    return q.astype(np.float32) * np.asarray(scale, np.float32)[..., None]


def dense_encoding(dtype: np.dtype) -> str:
    """The `DENSE_DTYPES` name of a stored /features/dense dtype."""
    return {"f": "float16", "i": "int8", "u": "int4"}[np.dtype(dtype).kind]
