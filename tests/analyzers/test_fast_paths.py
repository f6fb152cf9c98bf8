"""Bit-identity of the analyzers' fast numpy paths against the numpy functions they replace.

The TDA/FDA outputs (and the committed validation campaign) rely on these being exact, not
just close: a numpy release that changes its median or short-axis reduction order makes these
tests fail rather than silently shifting results by an ulp.
"""

from __future__ import annotations

import numpy as np
import pytest

from railrec.analyzers.fda_kernels import block_mean
from railrec.analyzers.tda_kernels import median_last


def _arrays(rng: np.random.Generator, n_cases: int):
    for i in range(n_cases):
        shape = tuple(rng.integers(1, 6, size=rng.integers(0, 3))) + (int(rng.integers(1, 40)),)
        kind = i % 5
        if kind == 0:
            a = rng.normal(size=shape)
        elif kind == 1:  # many ties and signed zeros
            a = rng.choice([-0.0, 0.0, 1.0, -1.0, 2.5], size=shape)
        elif kind == 2:  # subnormals and huge values
            a = rng.choice([5e-324, -5e-324, 1e-310, 1e308, -1e308, 3.0], size=shape)
        elif kind == 3:  # NaN / inf present
            a = rng.normal(size=shape)
            a.flat[rng.integers(0, a.size)] = rng.choice([np.nan, np.inf, -np.inf])
        else:
            a = np.round(rng.normal(size=shape) * 4) / 4
        yield np.asarray(a, float)


def _same_bits(x: np.ndarray, y: np.ndarray) -> bool:
    x, y = np.asarray(x), np.asarray(y)
    return x.shape == y.shape and x.tobytes() == y.tobytes()


@pytest.mark.parametrize("keepdims", [False, True])
def test_median_last_equals_numpy_median_bit_for_bit(keepdims):
    rng = np.random.default_rng(1)
    bad = [a for a in _arrays(rng, 3000)
           if not _same_bits(median_last(a, keepdims=keepdims),
                             np.median(a, axis=-1, keepdims=keepdims))]
    assert not bad, f"{len(bad)} arrays differ, first: {bad[0]!r}"


@pytest.mark.parametrize("q", [1, 2, 3, 4, 5, 6, 7, 8, 11])
def test_block_mean_equals_reshaped_mean_bit_for_bit(q):
    rng = np.random.default_rng(q)
    for a in _arrays(rng, 600):
        n = a.shape[-1] // q
        if n == 0:
            continue
        with np.errstate(all="ignore"):
            ref = a if q == 1 else a[..., : n * q].reshape(a.shape[:-1] + (n, q)).mean(axis=-1)
            got = block_mean(a, q)
        assert _same_bits(got, ref), (q, a)
