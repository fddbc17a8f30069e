"""Many small float64 arrays in one buffer, for the compiled kernels that run every tick.

numba's dispatcher types and unboxes every argument of a call from Python: ~80 ns per array,
plus the typing of the tuples that carry them (~5 µs for the ~60 arrays `dynamics_kernel.compute`
took). Carved out of one buffer, the arrays reach a kernel as two arguments, the buffer and its
layout table, and the kernel takes its views back with `view1` / `view2` / `view3` (a slice
and a reshape: no copy). Python keeps using the same views: one memory, two ways in.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numba import njit

from controllers.errors import ModelError

MAX_NDIM = 3


class Arena:
    """`views[i]`: a C-contiguous view of `buffer` (float64, or `dtype`), shaped and filled
    like `arrays[i]`; `layout[i]` = (offset, dim 0, dim 1, dim 2) for the kernels' `view*`."""

    def __init__(self, arrays: Sequence[np.ndarray], dtype: type = np.float64):
        shapes = [np.shape(a) for a in arrays]
        if any(len(s) not in range(1, MAX_NDIM + 1) for s in shapes):
            raise ModelError("arena arrays have 1 to 3 dimensions", shapes=shapes)
        sizes = [int(np.prod(s)) for s in shapes]
        offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        self.buffer: np.ndarray = np.zeros(int(offsets[-1]), dtype=dtype)
        self.layout = np.ones((len(shapes), 1 + MAX_NDIM), dtype=np.int64)
        self.views: list[np.ndarray] = []
        for i, (array, shape) in enumerate(zip(arrays, shapes, strict=True)):
            self.layout[i, 0] = offsets[i]
            self.layout[i, 1 : 1 + len(shape)] = shape
            view = self.buffer[offsets[i] : offsets[i + 1]].reshape(shape)
            view[...] = array
            self.views.append(view)

    @property
    def ndims(self) -> tuple[int, ...]:
        return tuple(v.ndim for v in self.views)


@njit(cache=True, inline="always")
def view1(buf, layout, i):
    o = layout[i, 0]
    return buf[o : o + layout[i, 1]]


@njit(cache=True, inline="always")
def view2(buf, layout, i):
    o, n0, n1 = layout[i, 0], layout[i, 1], layout[i, 2]
    return buf[o : o + n0 * n1].reshape((n0, n1))


@njit(cache=True, inline="always")
def view3(buf, layout, i):
    o, n0, n1, n2 = layout[i, 0], layout[i, 1], layout[i, 2], layout[i, 3]
    return buf[o : o + n0 * n1 * n2].reshape((n0, n1, n2))
