"""fusionkit.native.address_reader: the data address the C drivers are given, without building
``__array_interface__`` per call; it must agree with it on every kind of array a driver gets."""

import numpy as np

from fusionkit.native import _data_offset, address_reader


def test_the_address_is_numpys_for_slices_views_and_fresh_arrays():
    addr = address_reader()
    base = np.arange(3000.0).reshape(1000, 3)
    arrays = [
        base,
        base[17:400],  # a window's row slice
        base[:, 0].copy(),
        np.ascontiguousarray(base[5:9]),
        np.empty(0),
        np.empty((0, 3)),
        np.zeros(5, np.intc),
        np.broadcast_to(np.float64(np.nan), (4, 7)),  # uncomputed values: a read-only broadcast view
        np.frombuffer(bytearray(64), dtype=np.float64),
        np.asarray(np.ma.masked_array([1.0, 2.0])),
    ]
    for a in arrays:
        assert addr(a) == a.__array_interface__["data"][0], a
    sub = np.ma.masked_array([1.0, 2.0])  # a subclass: read through __array_interface__
    assert addr(sub) == sub.__array_interface__["data"][0]
    assert _data_offset() is not None  # on this CPython and numpy the fast path is the one in use
