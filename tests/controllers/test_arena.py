"""controllers.arena: one buffer, views for Python and the same views rebuilt in a kernel."""

import numpy as np
import pytest
from numba import njit

from controllers.arena import Arena, view1, view2, view3
from controllers.errors import ModelError


@njit
def _write_through_views(buf, lay):
    a, b, c = view1(buf, lay, 0), view2(buf, lay, 1), view3(buf, lay, 2)
    a[:] += 1.0
    b[1, 2] = -5.0
    c[1, 0, 1] = 7.0
    return a.sum() + b.sum() + c.sum()


def test_views_keep_values_and_share_memory_with_the_kernel():
    arrays = [np.arange(3.0), np.arange(6.0).reshape(2, 3), np.zeros((2, 2, 2))]
    arena = Arena(arrays)
    for view, array in zip(arena.views, arrays, strict=True):
        np.testing.assert_array_equal(view, array)
        assert view.flags.c_contiguous and np.shares_memory(view, arena.buffer)
    assert arena.ndims == (1, 2, 3)
    total = _write_through_views(arena.buffer, arena.layout)
    a, b, c = arena.views
    np.testing.assert_array_equal(a, [1.0, 2.0, 3.0])
    assert b[1, 2] == -5.0 and c[1, 0, 1] == 7.0
    assert total == a.sum() + b.sum() + c.sum()


def test_zero_sized_members_and_bad_shapes():
    arena = Arena([np.zeros((0, 3)), np.ones(2)])
    assert arena.views[0].shape == (0, 3) and list(arena.views[1]) == [1.0, 1.0]
    with pytest.raises(ModelError):
        Arena([np.zeros((1, 1, 1, 1))])
