"""The Cramér–Rao bounds of ``bench/bench_bounds.py`` (the argument behind the thesis cells that
no unbiased estimator can beat) against Monte Carlo runs of our efficient estimators."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from railrec.analyzers.fda import FDA
from railrec.analyzers.tda import TDA
from tests.synthetic import synthetic_passage

_SPEC = importlib.util.spec_from_file_location(
    "bench_bounds", Path(__file__).resolve().parents[1] / "bench" / "bench_bounds.py")
bench_bounds = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(bench_bounds)


def test_bounds_scale_with_snr_and_layout():
    p = synthetic_passage(speed=23.7, sleepers=(64, 67))
    b = bench_bounds.bounds_of(p)
    # white noise: σ ∝ 10^(-SNR/20), the bound too
    assert b["speed_4"] / b["speed_8"] == pytest.approx(10 ** (4 / 20), rel=1e-9)
    assert b["times_4"] / b["times_8"] == pytest.approx(10 ** (4 / 20), rel=1e-9)
    # a longer lever arm (5 sleepers over 2.4 m instead of 2 over 1.8 m) lowers the speed bound
    wide = bench_bounds.bounds_of(synthetic_passage(speed=23.7, sleepers=(64, 65, 66, 67, 68)))
    assert wide["speed_8"] < b["speed_8"]


@pytest.mark.parametrize("analyzer", [TDA, FDA])
@pytest.mark.parametrize("speed,sleepers", [(23.7, (64, 67)), (47.3, (62, 65, 68))])
def test_speed_error_sits_on_the_bound(analyzer, speed, sleepers):
    """Off the integer-lag lattice, the mean absolute speed error of TDA and FDA over 200 noisy passages at
    SNR 8 dB is the bound's within Monte Carlo error (±5 % for 200 passages) and model
    differences: a wrong factor (√2, 2, units) in the bound would fail this."""
    clean = synthetic_passage(speed=speed, sleepers=sleepers)
    bound = bench_bounds.bounds_of(clean)["speed_8"]
    an = analyzer()
    errs = []
    for seed in range(200):
        p = synthetic_passage(speed=speed, sleepers=sleepers, snr_db=8.0, seed=seed)
        v = an.run(p, {}).summary["speed_mps"]
        errs.append(abs(v - speed) / speed * 100.0)
    ratio = float(np.mean(errs)) / bound
    assert 0.8 < ratio < 1.3, ratio
