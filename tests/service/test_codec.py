"""The raw array form: exact round trips, legacy .npz blobs, damaged blobs refused."""

from __future__ import annotations

import io

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from service.codec import CorruptBlobError, pack_arrays, unpack_arrays

DTYPES = st.sampled_from([np.float64, np.float32, np.int32, np.int64, np.uint8, np.bool_])


@settings(max_examples=60, deadline=None)
@given(st.dictionaries(st.text("abcxyz_", min_size=1, max_size=8),
                       DTYPES.flatmap(lambda dt: hnp.arrays(dt, hnp.array_shapes(
                           min_dims=0, max_dims=3, min_side=0, max_side=6))),
                       max_size=4))
def test_every_numeric_array_round_trips_exactly(arrays):
    back = unpack_arrays(pack_arrays(arrays))
    assert list(back) == list(arrays)
    for name, array in arrays.items():
        assert back[name].dtype == array.dtype and back[name].shape == array.shape
        assert back[name].tobytes() == np.ascontiguousarray(array).tobytes()


def test_arrays_are_aligned_read_only_views_and_big_endian_input_is_stored_little():
    blob = pack_arrays({"a": np.arange(3, dtype=">i4"), "b": np.ones((2, 2))})
    back = unpack_arrays(blob)
    assert back["a"].tolist() == [0, 1, 2] and back["a"].dtype == np.dtype("<i4")
    base = np.frombuffer(blob, np.uint8).ctypes.data
    assert not back["b"].flags.writeable
    assert len(blob) % 8 == 0
    assert all((array.ctypes.data - base) % 8 == 0 for array in back.values())


def test_legacy_npz_blobs_still_read():
    buffer = io.BytesIO()
    np.savez_compressed(buffer, vertices=np.ones((3, 2)), edges=np.zeros((1, 2), np.int32))
    back = unpack_arrays(buffer.getvalue())
    assert back["vertices"].shape == (3, 2) and back["edges"].dtype == np.int32


def test_damaged_blobs_are_refused_not_misread():
    blob = pack_arrays({"v": np.arange(100.0)})
    with pytest.raises(CorruptBlobError, match="cut short"):
        unpack_arrays(blob[:-16])
    with pytest.raises(CorruptBlobError, match="unknown form"):
        unpack_arrays(b"XXXX" + blob[4:])
    with pytest.raises(TypeError, match="only numbers"):
        pack_arrays({"s": np.array(["text"])})
