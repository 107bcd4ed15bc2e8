"""fusionkit.native.check_mirrors: a ctypes mirror whose size is not the C struct's is refused at load, naming
the struct and the binding to update (a stale mirror would make every call read or write the wrong bytes)."""

import ctypes

import pytest

from fusionkit import native


class Mirror(ctypes.Structure):
    _fields_ = [("a", ctypes.c_double), ("b", ctypes.c_int)]


def test_a_mirror_of_the_structs_size_passes():
    native.check_mirrors(lambda which: ctypes.sizeof(Mirror), [("fk_x", 3, Mirror)], "fusionkit/native/x.py")


def test_a_stale_mirror_names_the_struct_its_sizes_and_the_binding():
    sizes = {3: ctypes.sizeof(Mirror), 4: ctypes.sizeof(Mirror) + 8}
    with pytest.raises(native.CCoreError) as err:
        native.check_mirrors(sizes.__getitem__, [("fk_x", 3, Mirror), ("fk_y", 4, Mirror)], "fusionkit/native/x.py")
    msg = str(err.value)
    assert "struct fk_y" in msg and f"({sizes[4]} bytes)" in msg and f"({ctypes.sizeof(Mirror)} bytes)" in msg
    assert "update fusionkit/native/x.py" in msg and "fk_x" not in msg


@pytest.mark.skipif(bool(native.unavailable_reason()), reason="the C core is not built")
def test_the_built_library_matches_every_bindings_mirrors():
    from fusionkit.native import euler, quaternion, tilt

    lib = native.library()
    for binding in (euler, quaternion, tilt):
        binding._declare(lib)  # raises on a stale mirror
