"""controllers.errors.all_finite: its compiled path agrees with numpy on every input kind."""

import numpy as np
import pytest

from controllers.errors import all_finite


@pytest.mark.parametrize("bad", [None, np.nan, np.inf, -np.inf])
def test_all_finite_matches_numpy(bad):
    rng = np.random.default_rng(0)
    for shape in [(1,), (26,), (8, 3), (2, 3, 4)]:
        x = rng.normal(size=shape) * 1e300  # sums overflow: finite terms must still pass
        if bad is not None:
            x.flat[rng.integers(x.size)] = bad
        for value in (
            x,
            x.T,
            x[..., ::2] if x.ndim > 1 else x[::2],
            x.tolist(),
            (x / 1e300).astype(np.float32),
        ):
            assert all_finite(value) == bool(np.isfinite(np.asarray(value)).all())


def test_all_finite_takes_ints_and_scalars():
    assert all_finite(np.arange(4)) and all_finite(np.float64(2.0))
    assert not all_finite(np.float64("nan"))
