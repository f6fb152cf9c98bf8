"""The four FFT functions the analyzers use, without importing ``scipy.fft`` (issue #17).

``import scipy.fft`` costs ~0.4 s of every ``railrec analyze`` process (half of it
``scipy.special``, pulled in by ``scipy.fft._fftlog``). numpy >= 2.0 runs the same C++
pocketfft for real float64 transforms, and gives the same bits as ``scipy.fft`` for
float64 input (``tests/analyzers/test_fft_numpy.py`` checks ``rfft``, ``irfft`` and
``rfftfreq`` bit for bit against scipy on the lengths the analyzers use — 5-smooth ones
from :func:`next_fast_len` and arbitrary signal lengths — and the estimates of the
reference passages are unchanged). Other input types (float32: numpy and scipy round
differently) go to ``scipy.fft`` itself, imported then, so every call gives scipy's result.

:func:`next_fast_len` is scipy's ``next_fast_len`` (pocketfft's ``good_size``): the smallest
``2^a 3^b 5^c`` (``real=True``) or ``2^a 3^b 5^c 7^d 11^e`` (``real=False``) >= target.
"""

from __future__ import annotations

import operator

import numpy as np
from numpy.fft import rfftfreq

__all__ = ["irfft", "next_fast_len", "rfft", "rfftfreq"]


def rfft(x, n: int | None = None, axis: int = -1) -> np.ndarray:
    """``scipy.fft.rfft(x, n, axis)``: numpy's pocketfft for float64/integer input."""
    x = np.asarray(x)
    if x.dtype == np.float64 or x.dtype.kind in "biu":
        return np.fft.rfft(x, n, axis)
    # lazy: start-up (scipy.fft)
    import scipy.fft  # float32 etc.: scipy's own single-precision transform

    return scipy.fft.rfft(x, n, axis)


def irfft(x, n: int | None = None, axis: int = -1) -> np.ndarray:
    """``scipy.fft.irfft(x, n, axis)``: numpy's pocketfft for complex128/float64 input."""
    x = np.asarray(x)
    if x.dtype in (np.complex128, np.float64) or x.dtype.kind in "biu":
        return np.fft.irfft(x, n, axis)
    # lazy: start-up (scipy.fft)
    import scipy.fft  # complex64 etc.: scipy's own single-precision transform

    return scipy.fft.irfft(x, n, axis)


def next_fast_len(target: int, real: bool = False) -> int:
    """The smallest FFT length >= ``target`` that pocketfft computes fast (as scipy.fft's).

    Parameters
    ----------
    target : int — length to start from (>= 0)
    real : bool — a real transform (factors 2, 3, 5) instead of a complex one (2, 3, 5, 7, 11)

    Returns
    -------
    int — ``target`` itself for ``target <= 6``, else the smallest product of those factors
    that is >= ``target``
    """
    n = operator.index(target)
    if n < 0:
        raise ValueError("Target cannot be negative")
    if n <= 6:
        return n
    best = 1 << (n - 1).bit_length()  # a power of two is always a candidate
    primes = (3, 5) if real else (3, 5, 7, 11)
    todo = [(1, 0)]  # odd smooth numbers f below ``best``, each once (factors in order)
    while todo:
        f, i = todo.pop()
        x = f << (-(-n // f) - 1).bit_length()  # the smallest f * 2^k >= n
        if x < best:
            best = x
        todo.extend((f * p, j) for j, p in enumerate(primes[i:], i) if f * p < best)
    return best
