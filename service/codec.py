"""A fast binary form for named arrays: a small JSON header, then the raw bytes.

Roadmaps are derivable, written on every build and read by every replica that did not build
them, so their form is chosen for speed: compressing a 20,000-sample roadmap with
``np.savez_compressed`` took longer than building it. Here writing is one join of the
arrays' buffers and reading is one ``np.frombuffer`` per array, with no copy.

Layout: ``MAGIC`` (4 bytes), the header length (uint32, little-endian), the header (UTF-8
JSON: name, dtype, shape and offset of each array), then the arrays, each C-ordered,
little-endian and aligned to 8 bytes. Blobs written by earlier versions as ``.npz`` files
(zip archives) are still read.
"""

from __future__ import annotations

import io
import json
import struct
from typing import Any

import numpy as np

MAGIC = b"CPA1"
_LENGTH = struct.Struct("<I")
_ALIGN = 8


class CorruptBlobError(ValueError):
    """A stored blob is neither this form nor an .npz archive, or is cut short."""


def pack_arrays(arrays: dict[str, np.ndarray]) -> bytes:
    """The arrays as one blob (see the module docstring); numeric dtypes only."""
    entries, chunks, offset = [], [], 0
    for name, array in arrays.items():
        array = np.asarray(array, order="C")  # (ascontiguousarray makes 0-d arrays 1-d)
        if array.dtype.kind not in "biuf":
            raise TypeError(f"array {name!r} has dtype {array.dtype}; only numbers are stored")
        array = array.astype(array.dtype.newbyteorder("<"), copy=False)
        entries.append({"name": name, "dtype": array.dtype.str, "shape": list(array.shape),
                        "offset": offset})
        data = array.tobytes()
        padding = -len(data) % _ALIGN
        chunks.append(data + b"\0" * padding)
        offset += len(data) + padding
    header = json.dumps(entries, separators=(",", ":")).encode()
    header += b" " * (-(len(MAGIC) + _LENGTH.size + len(header)) % _ALIGN)
    return b"".join([MAGIC, _LENGTH.pack(len(header)), header, *chunks])


def unpack_arrays(blob: bytes | memoryview) -> dict[str, np.ndarray]:
    """The arrays of a blob from :func:`pack_arrays` (read-only views of it) or of a legacy
    ``.npz`` archive."""
    view = memoryview(blob)
    if view[:2] == b"PK":
        with np.load(io.BytesIO(bytes(view)), allow_pickle=False) as data:
            return {name: data[name] for name in data.files}
    if view[:len(MAGIC)] != MAGIC:
        raise CorruptBlobError("stored arrays are in an unknown form")
    start = len(MAGIC) + _LENGTH.size
    (length,) = _LENGTH.unpack(view[len(MAGIC):start])
    try:
        entries = json.loads(bytes(view[start:start + length]))
    except ValueError as exc:
        raise CorruptBlobError("the header of stored arrays is damaged") from exc
    base = start + length
    out = {}
    for entry in entries:
        dtype = np.dtype(entry["dtype"])
        count = int(np.prod(entry["shape"], dtype=np.int64))
        begin = base + entry["offset"]
        if begin + count * dtype.itemsize > len(view):
            raise CorruptBlobError(f"stored array {entry['name']!r} is cut short")
        out[entry["name"]] = np.frombuffer(view, dtype, count, begin).reshape(entry["shape"])
    return out


def geojson_positions(value: Any) -> int:
    """How many [x, y] positions a raw (parsed, unvalidated) GeoJSON value holds: what a
    field's obstacles cost to decode, counted before any geometry is made."""
    count, stack = 0, [value]
    while stack:
        item = stack.pop()
        if isinstance(item, list):
            if item and all(isinstance(v, (int, float)) for v in item):
                count += 1
            else:
                stack.extend(item)
        elif isinstance(item, dict):
            stack.extend(item.values())
    return count
