"""The analyzers' FFTs without scipy.fft (issue #17): numpy gives scipy.fft's bits for float64.

``railrec.analyzers._fft`` replaces ``scipy.fft`` in TDA and FDA (importing scipy.fft costs
~0.4 s of every ``railrec analyze``). These tests pin that it computes what scipy.fft computes,
bit for bit, so a numpy or scipy upgrade that breaks it fails here, and that a warm
``railrec analyze`` no longer imports scipy.fft, scipy.special or the simulator's engine.
"""

from __future__ import annotations

import re
import subprocess
import sys

import numpy as np
import pytest
import scipy.fft

from railrec.analyzers import _fft


def test_next_fast_len_equals_scipy():
    rng = np.random.default_rng(0)
    for real in (True, False):
        for n in [*range(0, 3000), *map(int, rng.integers(3000, 10**9, 300))]:
            assert _fft.next_fast_len(n, real=real) == scipy.fft.next_fast_len(n, real=real), n
    assert _fft.next_fast_len(np.int64(1000), True) == scipy.fft.next_fast_len(1000, True)
    with pytest.raises(ValueError):
        _fft.next_fast_len(-1, True)
    with pytest.raises(TypeError):
        _fft.next_fast_len(10.5, True)


def _lengths(rng):
    """5-smooth lengths (TDA/FDA's next_fast_len), small ones, primes and random signal lengths."""
    smooth = {scipy.fft.next_fast_len(int(v), real=True)
              for v in [*range(7, 400, 7), *rng.integers(400, 70000, 40)]}
    return sorted(smooth | set(range(1, 40)) | {97, 251, 1009, 4099} |
                  set(map(int, rng.integers(40, 30000, 30))))


def test_rfft_irfft_rfftfreq_equal_scipy_bit_for_bit():
    rng = np.random.default_rng(3)
    for L in _lengths(rng):
        for n_in in (L, max(1, L // 2 + 3), L + 5):        # exact, zero-padded, truncated
            x = rng.standard_normal((3, n_in))
            a, b = _fft.rfft(x, L, axis=-1), scipy.fft.rfft(x, L, axis=-1)
            assert a.dtype == b.dtype == np.complex128 and np.array_equal(a, b), (L, n_in)
            assert np.array_equal(_fft.rfft(x[1]), scipy.fft.rfft(x[1])), n_in
            assert np.array_equal(_fft.rfft(x[[0, -1]], L), scipy.fft.rfft(x[[0, -1]], L))
        for kb in (L // 2 + 1, max(1, L // 5), L // 2 + 7):  # all bins, band-limited, more
            C = rng.standard_normal((2, kb)) + 1j * rng.standard_normal((2, kb))
            if L == scipy.fft.next_fast_len(L, real=True):  # the lengths TDA/FDA invert
                assert np.array_equal(_fft.irfft(C, L, axis=-1), scipy.fft.irfft(C, L, axis=-1))
        for d in (1.0, 1 / 2000.0, 1 / 2500.0, 0.37):
            assert np.array_equal(_fft.rfftfreq(L, d), scipy.fft.rfftfreq(L, d))
    ints = rng.integers(-5, 5, 100)
    assert np.array_equal(_fft.rfft(ints, 128), scipy.fft.rfft(ints, 128))


def test_single_precision_input_gets_scipys_result():
    rng = np.random.default_rng(5)
    x = rng.standard_normal((2, 300)).astype(np.float32)
    a, b = _fft.rfft(x, 320), scipy.fft.rfft(x, 320)
    assert a.dtype == b.dtype == np.complex64 and np.array_equal(a, b)
    assert np.array_equal(_fft.irfft(a, 320), scipy.fft.irfft(b, 320))


def test_analyze_imports_no_scipy_fft_special_or_simulator_engine(cli, samples, tmp_path):
    path = tmp_path / "p.mcap"
    cli("import", samples / "site-a.csv", "--station", samples / "site-a.toml", "-o", path,
        check=True)
    code = ("import atexit, sys\n"
            "atexit.register(lambda: print('MODULES', *sorted(sys.modules), file=sys.stderr))\n"
            "from railrec.cli import main\n"
            "sys.argv[1:] = sys.argv[2:]\n"
            "main()\n")
    for _ in range(2):  # the first run may build the WIM bases (the simulator); then warm
        r = subprocess.run([sys.executable, "-c", code, "-", "analyze", str(path)],
                           capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    assert re.search(r"p\.mcap: .*fda.*wim", r.stdout), r.stdout
    mods = set(r.stderr.split("MODULES", 1)[1].split())
    assert {"railrec.analyzers.fda", "railrec.analyzers.wim", "numpy.fft"} <= mods
    slow = {"scipy.fft", "scipy.special", "railrec.simulate.engine", "scipy.signal",
            "scipy.ndimage"}
    assert not mods & slow, sorted(mods & slow)
