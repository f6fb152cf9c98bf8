"""One check shared by the start-up tests (issue 17): two passages' estimates are the same bits."""

from __future__ import annotations

import numpy as np


def assert_same_estimates(ea: dict, eb: dict, required: set[str]) -> None:
    """``ea`` and ``eb`` (``Passage.estimates``) have the same analyzers (``required`` among
    them), the same keys, and equal values: arrays of the same dtype, bit for bit (NaN = NaN)."""
    assert set(ea) == set(eb) and required <= set(ea)
    for name in ea:
        assert set(ea[name]) == set(eb[name]), name
        for key, va in ea[name].items():
            vb = eb[name][key]
            if isinstance(va, np.ndarray):
                assert va.dtype == vb.dtype and np.array_equal(va, vb, equal_nan=True), (name, key)
            else:
                assert va == vb, (name, key)
