"""FDA's default path without importing scipy.signal: the ported pieces equal scipy bit for bit."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import scipy.signal
from scipy.signal.windows import bartlett, taylor

from railrec.analyzers import fda_kernels as K


@pytest.mark.parametrize("M", [0, 1, 2, 3, 5, 13, 20, 23, 43, 64, 83, 120, 241, 1000])
def test_windows_equal_scipy_bit_for_bit(M):
    for nbar, sll in [(8, 50.0), (4, 30.0), (3, 35.5), (1, 50.0)]:
        assert np.array_equal(K.taylor_window(M, nbar=nbar, sll=sll, norm=True),
                              taylor(M, nbar=nbar, sll=sll, norm=True, sym=True))
    assert np.array_equal(K.taylor_window(M, 8, 50.0, norm=False),
                          taylor(M, nbar=8, sll=50.0, norm=False))
    assert np.array_equal(K.bartlett_window(M), bartlett(M))


def test_plan_has_shorttimefft_values_and_delegates_the_rest():
    for kind, L, ov, fs in [("taylor", 43, 0.5, 1000.0), ("bartlett", 30, 0.9, 333.3),
                            ("taylor", 7, 0.0, 2000.0)]:
        plan = K.make_stft(kind, L, ov, fs)
        ref = scipy.signal.ShortTimeFFT(plan.win.copy(), hop=plan.hop, fs=fs,
                                        fft_mode="onesided", mfft=L)
        assert (plan.m_num, plan.m_num_mid, plan.mfft, plan.hop) == (ref.m_num, ref.m_num_mid,
                                                                     ref.mfft, ref.hop)
        assert np.array_equal(plan.f, ref.f) and not plan.win.flags.writeable
        x = np.random.default_rng(1).normal(size=500)
        assert np.array_equal(plan.spectrogram(x), ref.spectrogram(x))  # delegated


def _curves(rng):
    yield rng.normal(size=400)
    yield np.round(rng.normal(size=400), 1)                  # many plateaus
    c = np.repeat(rng.normal(size=50), rng.integers(1, 6, 50)).astype(float)
    yield c
    c = rng.normal(size=300)
    c[rng.integers(0, 300, 20)] = np.nan                       # NaN stops a search as in scipy
    yield c
    yield np.zeros(10)
    yield np.array([1.0, 2.0])
    yield np.array([], float)


def test_find_peaks_equals_scipy():
    rng = np.random.default_rng(7)
    n = 0
    for _ in range(30):
        for c in _curves(rng):
            cp = np.concatenate([[-np.inf], c, [-np.inf]])
            for h, p in [(-0.5, 0.3), (0.0, 0.0), (0.5, 1.0), (-10.0, 2.0)]:
                with np.errstate(invalid="ignore"), _nowarn():
                    ref = scipy.signal.find_peaks(cp, height=h, prominence=p)[0]
                got = K.find_peaks_prominent(cp, height=h, prominence=p)
                assert np.array_equal(got, ref), (c, h, p)
                n += len(ref)
    assert n > 1000


class _nowarn:
    def __enter__(self):
        import warnings

        self._w = warnings.catch_warnings()
        self._w.__enter__()
        warnings.simplefilter("ignore")

    def __exit__(self, *exc):
        return self._w.__exit__(*exc)


def test_analyzing_a_passage_does_not_import_scipy_signal(cli, tmp_path):
    path = tmp_path / "p.mcap"
    cli("simulate", "--speed", "15", "--layout", "L5", "--fs", "500", "--snr", "20", "--seed", "3",
        "-o", path, check=True)
    code = (
        "import sys, railrec\n"
        "from railrec.analysis import Pipeline\n"
        f"p = railrec.read({str(path)!r})\n"
        "Pipeline().run_passage(p)\n"
        "slow = [m for m in ('scipy.signal', 'scipy.ndimage', 'scipy.stats') if m in sys.modules]\n"
        "print(','.join(slow) or 'none', p.estimates['fda']['axle_count'], sorted(p.estimates))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split(None, 2)[:2] == ["none", "4"], r.stdout
    assert "'wim'" in r.stdout


def test_sliding_max_equals_scipy_maximum_filter1d():
    from scipy.ndimage import maximum_filter1d

    from railrec.analyzers.tda_kernels import sliding_max

    rng = np.random.default_rng(3)
    for shape in [(1,), (7,), (500,), (3, 200), (2, 4, 50)]:
        x = np.round(rng.normal(size=shape), 2)
        for h in [0, 1, 2, 5, 40, 300]:
            got = sliding_max(x, h)
            ref = maximum_filter1d(x, size=2 * h + 1, mode="nearest")
            assert got.dtype == ref.dtype and np.array_equal(got, ref), (shape, h)
    x = rng.normal(size=100)
    x[5] = np.nan  # not finite: scipy decides
    assert np.array_equal(sliding_max(x, 3), maximum_filter1d(x, 7, mode="nearest"),
                          equal_nan=True)
