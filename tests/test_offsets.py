"""The mirror-reduced parameter layout of the offset solver (scanfit.learning.offsets): the
reduction is the transpose of the expansion, a block of several columns is each column mirrored
alone, and D^-1 B^T B is the identity on the parameters any value uses. The solves themselves
are tested through their callers (tests/test_fit.py, tests/test_ppca.py)."""
from __future__ import annotations

import numpy as np
import pytest

from scanfit.learning.mirror import MirrorMap
from scanfit.learning.offsets import MirroredBlocks

# Rows 0 <-> 1 and 3 <-> 4 mirror each other; rows 2 and 5 are on the mid-plane.
MAP = MirrorMap.from_partners(np.array([1, 0, 2, 4, 3, 5]), 3, flip_x=True)


@pytest.mark.parametrize("columns", [1, 3])
def test_reduce_is_the_transpose_of_expand(columns):
    shape = (columns, 6, 3) if columns > 1 else (6, 3)
    blocks = MirroredBlocks({"a": MAP, "b": MAP}, {"a": shape, "b": shape}, columns)
    rng = np.random.default_rng(columns)
    x = rng.normal(size=sum(blocks.sizes))
    y = {name: rng.normal(size=shape) for name in ("a", "b")}
    full = blocks.expand(x)
    assert sum(float((full[name] * y[name]).sum()) for name in y) == pytest.approx(float(x @ blocks.reduce(y)))


def test_columns_are_mirrored_one_by_one():
    blocks = MirroredBlocks({"k": MAP}, {"k": (2, 6, 3)}, columns=2)
    p = np.random.default_rng(0).normal(size=(MAP.n_params, 2))
    full = blocks.expand(p.ravel())["k"]
    for m in range(2):
        np.testing.assert_array_equal(full[m], MAP.expand(p[:, m]).reshape(6, 3))


def test_spread_inverts_the_expansion_on_used_parameters():
    blocks = MirroredBlocks({"k": MAP}, {"k": (6, 3)})
    x = np.random.default_rng(1).normal(size=MAP.n_params)
    spread = blocks.spread()
    used = spread > 0
    assert not used.all()                        # the x of a mid-plane row is held at zero
    np.testing.assert_allclose((spread * blocks.reduce(blocks.expand(x)))[used], x[used], rtol=0, atol=1e-15)
