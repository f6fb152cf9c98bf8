"""Pure numpy/scipy kernels of the time-domain approach (TDA, thesis §2.1).

Everything here speaks samples, Hz and metres; nothing reads a Passage. The
plugin :mod:`railrec.analyzers.tda` converts units and builds estimates.

Pipeline of :func:`tda_core` (one call per passage)
---------------------------------------------------
1. ``x`` (positions × samples): one signal per track position (the mean of the
   left and right rail when both are instrumented), baseline removed.
2. One real FFT per position, zero padded so that circular correlation equals
   linear correlation over the searched lags.
3. Cross-correlation of every position pair ``R_ij = irfft(conj(X_i) X_j W²)``
   where ``W`` is a zero-phase Butterworth low-pass magnitude (filtering the
   signals and filtering the correlation are the same linear operation).
   The peak is searched only over physically possible lags
   ``d/v_max <= |tau| <= d/v_min``. Speed-dependent decimation: only the rfft
   bins of the low-pass band are kept and the inverse FFT is shorter (exact
   band-limited decimation, the truncation is the anti-alias filter): pass 1 at
   ~3 x its 105 Hz cut-off on its longest baselines only, the final pass, the
   stack and the autocorrelation at ``max(2·BAND_LIMIT·fc, 100 Hz)`` (about
   100 Hz instead of 1 kHz at 2 m/s).
4. Sub-sample peak refinement (``integer`` = thesis, ``parabolic`` or
   ``fourier`` = Newton iterations on the band-limited correlation evaluated
   exactly from the cross-spectrum, all pairs at once, started from the
   parabola through the reduced-rate peak: the delays are those of the
   full-rate band-limited correlation, independent of the reduced rate).
5. Speed from the pair delays (``mean`` of the pair speeds = thesis Tab. 2.2,
   or ``lsq``: slowness fitted through the origin, weighting long baselines).
6. Two passes: the first with a wide low-pass, the second with the
   speed-dependent cut-off of thesis Tab. 2.1 (``fc = v + 25 Hz``, ``tab2.1``) or
   ``adaptive`` = ``min(v + 25, 1.5 v)`` (narrower below 50 m/s, measured better).
7. Train presence: the best normalised cross-correlation coefficient between
   positions (coherence) and the peak of the delay-and-sum stack relative to
   the noise level must both be high; otherwise nothing is reported.
8. Axle count: ``stack`` = peaks of the delay-and-sum stack (all positions
   aligned by the estimated delays, sub-sample exact Fourier shifts) above
   ``max(axle_sigma·σ, axle_rel_threshold·local max)`` whose prominence (rise above
   the valley separating the peak from any higher part of the stack) also exceeds that
   threshold (``axle_peak_test="prominence"``; ``"height"`` = height only, version 1.1.0),
   with a minimum axle spacing; ``thesis`` = number of positive-lag peaks of the normalised
   autocorrelation above 0.12 (exact only for vehicles whose number of
   distinct axle distances equals their number of axles, e.g. the 4-axle
   Manchester wagon).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal, get_args

import numpy as np
from railrec.analyzers import _fft as sfft  # numpy FFT, scipy.fft bits, no scipy import (#17)

try:  # the ufunc behind np.clip, without np.clip's Python wrapper (same computation)
    from numpy._core.umath import clip as _clip
except ImportError:  # pragma: no cover - numpy < 2
    from numpy.core.umath import clip as _clip

#: thesis Tab. 2.1: speed (m/s) -> low-pass cut-off (Hz)
TAB21_SPEED_MPS = np.array([2.0, 10, 20, 30, 40, 50, 60, 70, 80])
TAB21_CUTOFF_HZ = np.array([27.0, 35, 45, 55, 65, 75, 85, 95, 105])
#: spectral bins above BAND_LIMIT x cut-off are left out of Newton refinement and stacking
#: (Butterworth order 4: |H|^2 < 1.6e-5 there; noise only, the pulses have no energy there)
BAND_LIMIT = 4.0
#: pass 1 only picks the cut-off: its correlations keep bins below FIRST_PASS_BAND x its cut-off
#: (|H|^2 = 0.038 there), i.e. they run at ~3 x 105 = 315 Hz
FIRST_PASS_BAND = 1.5
#: the final pass (correlations, stack, autocorrelation) runs at a reduced rate of at least
#: 2 x BAND_LIMIT x cut-off and at least this rate (Hz), so that the stack peaks stay finely
#: sampled for their parabolic time refinement
MIN_REDUCED_RATE_HZ = 100.0
#: pass 1 is decimated only below this inverse-FFT length (short records: full rate, as cheap)
FIRST_PASS_MIN_LENGTH = 8192
#: pass 1 correlates only the pairs with the longest baselines (at most this many)
FIRST_PASS_MAX_PAIRS = 3


def cutoff_for_speed(speed_mps: float) -> float:
    """Low-pass cut-off of thesis Tab. 2.1 for a speed.

    Parameters
    ----------
    speed_mps : float — speed in m/s

    Returns
    -------
    float — cut-off in Hz. The table is exactly ``fc = v + 25``; it is used
    linearly inside 2–80 m/s, clamped at 27 Hz below and extended with
    ``v + 25`` above 80 m/s.
    """
    v = abs(float(speed_mps))
    if v > TAB21_SPEED_MPS[-1]:
        return v + 25.0
    return float(np.interp(v, TAB21_SPEED_MPS, TAB21_CUTOFF_HZ))


def adaptive_cutoff(speed_mps: float, per_mps: float = 1.5) -> float:
    """Cut-off ``min(Tab. 2.1, per_mps · v)`` in Hz.

    The band of the axle pulses scales with the speed (a pulse of fixed length in
    metres); Tab. 2.1's ``v + 25 Hz`` lets in needless noise at low speed. Measured on the
    simulator (bench/bench_tda.py history, L1/L7, SNR 8 dB): at 2 m/s the speed error falls
    by 20-40 %, unchanged at 10-80 m/s. Equal to Tab. 2.1 from 50 m/s up.
    """
    return min(cutoff_for_speed(speed_mps), per_mps * abs(float(speed_mps)))


def lowpass_weight(nfft: int, fs: float, cutoff_hz: float, order: int = 4,
                   n_bins: int | None = None) -> np.ndarray:
    """Zero-phase Butterworth magnitude ``|H(f)| = 1/sqrt(1 + (f/fc)^(2n))`` on the rfft bins.

    Parameters
    ----------
    nfft : int — FFT length in samples
    fs : float — sampling rate in Hz
    cutoff_hz : float — -3 dB cut-off in Hz
    order : int — Butterworth order n
    n_bins : int or None — only the first ``n_bins`` bins (default all ``nfft//2 + 1``)

    Returns
    -------
    numpy.ndarray — (n_bins,) weights in [0, 1]
    """
    nb = nfft // 2 + 1 if n_bins is None else min(int(n_bins), nfft // 2 + 1)
    f = np.arange(nb) * (fs / nfft)
    return 1.0 / np.sqrt(1.0 + (f / cutoff_hz) ** (2 * order))


_LOWPASS_CACHE: dict[tuple, np.ndarray] = {}


def _lowpass_weight_cached(nfft: int, fs: float, cutoff_hz: float, order: int,
                           n_bins: int) -> np.ndarray:
    """:func:`lowpass_weight` memoised by its arguments (read-only array; the same values).

    Pass 1 and the polarity vote use the same weights, and records of equal length share them.
    """
    key = (int(nfft), float(fs), float(cutoff_hz), int(order), int(n_bins))
    w = _LOWPASS_CACHE.get(key)
    if w is None:
        w = lowpass_weight(nfft, fs, cutoff_hz, order, n_bins=n_bins)
        w.flags.writeable = False
        if len(_LOWPASS_CACHE) >= 64:
            _LOWPASS_CACHE.clear()
        _LOWPASS_CACHE[key] = w
    return w


def noise_power_gain(weight: np.ndarray, nfft: int) -> float:
    """Variance gain of white noise filtered with the zero-phase magnitude ``weight``.

    Parameters
    ----------
    weight : numpy.ndarray — rfft-bin magnitude response (nfft//2 + 1,)
    nfft : int — FFT length

    Returns
    -------
    float — var(filtered) / var(white input), in [0, 1]
    """
    w2 = weight**2
    full = 2.0 * w2.sum() - w2[0] - (w2[-1] if nfft % 2 == 0 else 0.0)
    return float(full / nfft)


def median_last(a: np.ndarray, keepdims: bool = False) -> np.ndarray:
    """``np.median(a, axis=-1, keepdims=keepdims)``, bit for bit, about 3-7x faster.

    numpy's median partitions at the middle element(s) *and* at the last element (its NaN
    check), which costs more than the selection itself. Here: one ``np.partition`` at the
    upper middle element, the lower middle one as the maximum of the lower part, their mean
    as numpy computes it (``(lo + hi) / 2``). Order statistics are unique values except for
    the sign of a zero, so the result is numpy's wherever it is finite and nonzero; any other
    result (a NaN or inf in the data, a zero median) is recomputed with ``np.median``.

    Parameters
    ----------
    a : numpy.ndarray — (..., n) float64 values
    keepdims : bool — keep the reduced axis (length 1)

    Returns
    -------
    numpy.ndarray — (...,) or (..., 1) medians
    """
    a = np.asarray(a)
    if a.dtype != np.float64 or a.ndim == 0 or a.shape[-1] == 0:
        return np.median(a, axis=-1, keepdims=keepdims)
    n = a.shape[-1]
    h = n // 2
    part = np.partition(a, h, axis=-1)
    hi = part[..., h]
    med = hi.copy() if n % 2 else (part[..., :h].max(axis=-1) + hi) / 2.0
    # NaNs sort last: any NaN (or inf) lies in part[..., h:]
    if not (np.all(med != 0.0) and np.isfinite(part[..., h:].max(axis=-1)).all()):
        return np.median(a, axis=-1, keepdims=keepdims)
    return med[..., None] if keepdims else med


def remove_baseline(x: np.ndarray, edge_fraction: float = 0.05) -> np.ndarray:
    """Subtract the median of the first and last ``edge_fraction`` of each row.

    A standard record starts and ends with the track unloaded, so the edges
    give the zero level even for long trains that load the track most of the time.

    Parameters
    ----------
    x : numpy.ndarray — (n_signals, n_samples)
    edge_fraction : float — share of the record at each end used for the baseline

    Returns
    -------
    numpy.ndarray — baseline-free copy
    """
    n = x.shape[-1]
    m = max(1, int(round(edge_fraction * n)))
    edges = np.concatenate([x[..., :m], x[..., n - m:]], axis=-1)
    return x - median_last(edges, keepdims=True)


def robust_noise_sigma(x: np.ndarray, max_samples: int | None = 8192) -> np.ndarray:
    """White-noise standard deviation from the MAD of the first difference.

    The first difference of white noise of std σ has std σ·√2; train pulses are
    smooth at the sampling rate and occupy a minority of the samples, so the
    median absolute deviation is dominated by the noise.

    Parameters
    ----------
    x : numpy.ndarray — (..., n_samples) signals in any unit
    max_samples : int or None — use at most about this many differences, evenly strided over
        the record (the MAD of 8192 differences has a relative std of ~1 %; the medians
        dominate the cost of long records); None = all

    Returns
    -------
    numpy.ndarray — (...,) σ in the unit of ``x``
    """
    d = np.diff(x, axis=-1)
    if max_samples is not None and d.shape[-1] > max_samples:
        d = d[..., ::int(np.ceil(d.shape[-1] / max_samples))]
    med = median_last(d, keepdims=True)
    mad = median_last(np.abs(d - med))
    return 1.482602218505602 * mad / np.sqrt(2.0)


def xcorr_direct(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Reference linear cross-correlation ``c[k] = sum_n a[n] b[n+k]``, k = -(N-1)..(N-1).

    Slow and obviously correct (``np.correlate``); ``c`` peaks at the delay of ``b``
    relative to ``a``.
    """
    return np.correlate(b, a, mode="full")


def xcorr_fft(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """FFT cross-correlation with the same output as :func:`xcorr_direct`."""
    n = len(a)
    nfft = sfft.next_fast_len(2 * n - 1, real=True)
    c = sfft.irfft(np.conj(sfft.rfft(a, nfft)) * sfft.rfft(b, nfft), nfft)
    return np.concatenate([c[nfft - (n - 1):], c[:n]])


def parabolic_offset(ym1: np.ndarray, y0: np.ndarray, yp1: np.ndarray) -> np.ndarray:
    """Vertex offset (samples, in [-0.5, 0.5] for a true peak) of the parabola through 3 points."""
    den = ym1 - 2.0 * y0 + yp1
    with np.errstate(divide="ignore", invalid="ignore"):
        off = np.where(den < 0, 0.5 * (ym1 - yp1) / den, 0.0)
    return _clip(off, -0.5, 0.5)


def fourier_refine(spectrum: np.ndarray, tau0: float, nfft: int, iters: int = 4,
                   max_shift: float = 1.0) -> float:
    """Maximise the band-limited correlation ``R(tau)`` near ``tau0`` by Newton iterations.

    ``R(tau) = sum_k a_k Re(C_k exp(i w_k tau))`` with ``w_k = 2 pi k / nfft`` is the
    exact band-limited interpolation of ``irfft(C)`` between samples.

    Parameters
    ----------
    spectrum : numpy.ndarray — cross-spectrum ``C_k`` on rfft bins 0..K-1 (complex); bins
        above the low-pass band may be left out (they are ~0 after the filter)
    tau0 : float — start lag in samples (integer peak or parabolic estimate)
    nfft : int — FFT length
    iters : int — maximal Newton iterations
    max_shift : float — basin in samples: ``tau0`` is returned if Newton leaves
        ``tau0 ± max_shift`` (1 sample when ``tau0`` comes from the full-rate correlation,
        the decimation factor when it comes from a reduced-rate one)

    Returns
    -------
    float — refined lag in samples; ``tau0`` if the iteration leaves the basin
    """
    k = np.arange(spectrum.size)
    if k.size == 0:
        return float(tau0)
    c = spectrum * np.where((k == 0) | (2 * k == nfft), 1.0, 2.0)
    w = (2.0 * np.pi / nfft) * k
    # contiguous real arrays: Re/Im views of complex arrays make np.dot ~20x slower
    wa, wb = w * c.real, w * c.imag
    w2a, w2b = w * wa, w * wb
    tau = float(tau0)
    for _ in range(iters):
        cs, sn = np.cos(w * tau), np.sin(w * tau)
        # R' = -sum w Im(c e^{iwt}),  R'' = -sum w^2 Re(c e^{iwt})
        d1 = -(np.dot(wa, sn) + np.dot(wb, cs))
        d2 = -(np.dot(w2a, cs) - np.dot(w2b, sn))
        if not d2 < 0:
            return float(tau0)
        step = -d1 / d2
        tau += step
        if abs(tau - tau0) > max_shift:
            return float(tau0)
        if abs(step) < 1e-6:
            break
    return tau


def fourier_refine_many(spectra: np.ndarray, tau0: np.ndarray, nfft: int, iters: int = 8,
                        max_shift: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """:func:`fourier_refine` of several pairs at once, plus the correlation at the result.

    Parameters
    ----------
    spectra : numpy.ndarray — (n_pairs, K) cross-spectra on rfft bins 0..K-1
    tau0 : numpy.ndarray — (n_pairs,) start lags in samples
    nfft : int — FFT length
    iters : int — maximal Newton iterations
    max_shift : float — basin in samples (see :func:`fourier_refine`)

    Returns
    -------
    (tau, value) — (n_pairs,) refined lags in samples (``tau0`` where Newton fails or leaves
    the basin, exactly as :func:`fourier_refine`) and ``irfft(C)`` evaluated there
    (:func:`bandlimited_value`)
    """
    C = np.atleast_2d(spectra)
    t0 = np.asarray(tau0, dtype=np.float64).reshape(-1)
    k = np.arange(C.shape[-1])
    a = np.where((k == 0) | (2 * k == nfft), 1.0, 2.0)
    c = C * a
    w = (2.0 * np.pi / nfft) * k
    ca, cb = np.ascontiguousarray(c.real), np.ascontiguousarray(c.imag)
    ww = w * w
    tau = t0.copy()
    active = np.ones(t0.size, dtype=bool)
    for _ in range(iters):
        if not active.any():
            break
        idx = np.nonzero(active)[0]
        th = np.outer(tau[idx], w)
        cs, sn = np.cos(th), np.sin(th)
        A, B = (ca, cb) if idx.size == t0.size else (ca[idx], cb[idx])
        d1 = -((A * sn + B * cs) @ w)           # R'
        d2 = -((A * cs - B * sn) @ ww)          # R''
        bad = ~(d2 < 0)
        step = np.where(bad, 0.0, -d1 / np.where(bad, -1.0, d2))
        new = tau[idx] + step
        out = bad | (np.abs(new - t0[idx]) > max_shift)
        tau[idx] = np.where(out, t0[idx], new)
        active[idx] = ~out & (np.abs(step) >= 1e-6)
    th = np.outer(tau, w)
    value = np.sum(ca * np.cos(th) - cb * np.sin(th), axis=-1) / nfft
    return tau, value


def bandlimited_value(spectrum: np.ndarray, tau: np.ndarray, nfft: int) -> np.ndarray:
    """Band-limited correlation ``irfft(C)`` evaluated exactly at fractional lags.

    Parameters
    ----------
    spectrum : numpy.ndarray — (n_pairs, K) cross-spectra on rfft bins 0..K-1 (K <= nfft//2)
    tau : numpy.ndarray — (n_pairs,) lags in samples
    nfft : int — FFT length

    Returns
    -------
    numpy.ndarray — (n_pairs,) ``(1/nfft) sum_k a_k Re(C_k exp(2 pi i k tau / nfft))``
    """
    C = np.atleast_2d(spectrum)
    k = np.arange(C.shape[-1])
    a = np.where((k == 0) | (2 * k == nfft), 1.0, 2.0)
    ph = np.exp(2j * np.pi * np.outer(np.asarray(tau, float), k) / nfft)
    return np.real(np.sum(C * ph * a, axis=-1)) / nfft


def reduced_length(nfft: int, n_bins: int, fs: float, min_rate_hz: float = 0.0) -> int:
    """Inverse-FFT length holding rfft bins ``0..n_bins-1`` without their Nyquist bin.

    Correlating at the reduced rate ``fs · m / nfft`` is exact band-limited decimation: the
    bins dropped are above the low-pass band (FFT-domain truncation is the anti-alias filter).

    Parameters
    ----------
    nfft : int — full FFT length
    n_bins : int — bins kept
    fs : float — full sampling rate in Hz
    min_rate_hz : float — lower bound of the reduced rate in Hz

    Returns
    -------
    int — m with ``m // 2 >= n_bins`` (or ``nfft``), ``m <= nfft``
    """
    need = max(2 * int(n_bins), int(np.ceil(min_rate_hz * nfft / fs)), 8)
    m = sfft.next_fast_len(need, real=True)
    return int(min(m, nfft))


def beam_refine(spectra: np.ndarray, lag_per_slowness: np.ndarray, s0: float, nfft: int,
                iters: int = 6) -> float:
    """Slowness maximising the sum of all pair correlations at consistent lags (delay-and-sum).

    ``F(s) = sum_ij R_ij(s · D_ij)`` where ``R_ij`` is the band-limited pair
    correlation (exact Fourier interpolation of its cross-spectrum) and
    ``D_ij`` converts slowness to a lag in samples (``d_ij · fs``). This is the
    maximum-likelihood slowness of one waveform seen at all positions in white
    noise; it uses every pair jointly instead of averaging pair estimates.

    Parameters
    ----------
    spectra : numpy.ndarray — (n_pairs, n_bins) cross-spectra ``conj(X_i) X_j W²``
    lag_per_slowness : numpy.ndarray — (n_pairs,) ``d_ij · fs`` in samples per (s/m)
    s0 : float — start slowness in s/m (signed)
    nfft : int — FFT length
    iters : int — maximal Newton iterations

    Returns
    -------
    float — refined slowness in s/m; ``s0`` if Newton leaves the ±1-sample basin
    """
    k = np.arange(spectra.shape[-1])
    if k.size == 0:
        return float(s0)
    c = spectra * np.where((k == 0) | (2 * k == nfft), 1.0, 2.0)
    w = (2.0 * np.pi / nfft) * k
    D = np.asarray(lag_per_slowness, float)
    s = float(s0)
    dmax = float(np.max(np.abs(D)))
    a, b = np.ascontiguousarray(c.real), np.ascontiguousarray(c.imag)
    for _ in range(iters):
        th = np.outer(D * s, w)
        cs, sn = np.cos(th), np.sin(th)
        im = (a * sn + b * cs) @ w                 # Im(c e^{i w D s}) · w per pair
        re = (a * cs - b * sn) @ (w * w)
        d1 = -np.sum(D * im)                       # dF/ds
        d2 = -np.sum(D * D * re)                   # d2F/ds2
        if not d2 < 0:
            return float(s0)
        step = -d1 / d2
        s += step
        if abs(s - s0) * dmax > 1.0:
            return float(s0)
        if abs(step) * dmax < 1e-7:
            break
    return s


def window_argmax(c: np.ndarray, lo: int, hi: int) -> tuple[int, float]:
    """Lag (samples) of the maximum of a circular correlation over ``lo <= |lag| <= hi``.

    Parameters
    ----------
    c : numpy.ndarray — circular correlation of length nfft (lag k at index k mod nfft)
    lo, hi : int — lag window in samples, 1 <= lo <= hi < nfft/2

    Returns
    -------
    (lag, value) — integer lag (negative lags allowed) and the correlation there
    """
    nfft = len(c)
    pos = c[lo:hi + 1]
    neg = c[nfft - hi:nfft - lo + 1]  # lags -hi .. -lo
    ip = int(np.argmax(pos))
    ineg = int(np.argmax(neg))
    if pos[ip] >= neg[ineg]:
        return lo + ip, float(pos[ip])
    return -hi + ineg, float(neg[ineg])


def peak_prominences(x: np.ndarray, peaks: np.ndarray) -> np.ndarray:
    """Topographic prominence of local maxima (``scipy.signal.peak_prominences`` without ``wlen``).

    From each peak, scan left (right) until a sample strictly higher than the peak or the end
    of the signal; the lowest sample on the way is the left (right) base. The prominence is the
    peak height minus the higher of the two bases: how far the peak rises above the valley that
    separates it from any higher part of the signal.

    Only local maxima can stop a scan before the edge (the first higher sample lies on the flank
    of a higher local maximum), so the scans run on the sequence of local maxima at least as high
    as the lowest requested peak and the minima of ``x`` between them (one
    ``np.minimum.reduceat``), with a monotonic stack: O(n) numpy plus O(number of those maxima)
    Python steps, instead of one scan per peak.

    Parameters
    ----------
    x : numpy.ndarray — (n,) signal
    peaks : numpy.ndarray — int indices of local maxima of ``x`` (``x[i-1] < x[i] >= x[i+1]``)

    Returns
    -------
    numpy.ndarray — (len(peaks),) prominences in the unit of ``x`` (>= 0)
    """
    x = np.asarray(x, float)
    peaks = np.asarray(peaks, dtype=np.int64)
    if peaks.size == 0:
        return np.zeros(0)
    mid = x[1:-1]
    return _prominences(x, (mid > x[:-2]) & (mid >= x[2:]), peaks)


def _prominences(x: np.ndarray, is_max: np.ndarray, peaks: np.ndarray,
                 checked: bool = False) -> np.ndarray:
    """:func:`peak_prominences` given the local-maximum mask ``is_max`` of ``x[1:-1]``.

    ``checked`` = the caller guarantees that ``peaks`` are sorted local maxima of ``x``.
    """
    floor = float(np.min(x[peaks]))
    seq = np.flatnonzero(is_max & (x[1:-1] >= floor)) + 1
    at = np.searchsorted(seq, peaks)
    if not checked and (np.any(at >= seq.size)
                        or np.any(seq[np.minimum(at, seq.size - 1)] != peaks)):
        seq = np.union1d(seq, peaks)              # a requested peak is not a local maximum
        at = np.searchsorted(seq, peaks)
    h = x[seq].tolist()
    seg = np.minimum.reduceat(x, seq)             # min over [seq[k], seq[k+1]) and the tail
    valley = seg[:-1].tolist()                    # valley[k]: between maxima k and k+1
    left_edge = float(np.min(x[:seq[0] + 1]))
    right_edge = float(seg[-1])

    def bases(heights: list, gaps: list, edge: float) -> list:
        # gaps[k-1] = lowest sample between maxima k-1 and k; stack entries (height, lowest
        # sample between the entry below and this one); the bottom entry is the signal edge
        out = []
        stack = [(np.inf, edge)]
        for k, hk in enumerate(heights):
            cur = edge if k == 0 else gaps[k - 1]
            while len(stack) > 1 and stack[-1][0] <= hk:
                cur = min(cur, stack.pop()[1])
            if len(stack) == 1:
                cur = min(cur, edge)
            out.append(cur)
            stack.append((hk, cur))
        return out

    lb = bases(h, valley, left_edge)
    rb = bases(h[::-1], valley[::-1], right_edge)[::-1]
    prom = np.asarray(h) - np.maximum(lb, rb)
    return prom[at]


def peak_prominences_reference(x: np.ndarray, peaks: np.ndarray) -> np.ndarray:
    """Slow reference of :func:`peak_prominences` (one scan per peak, pure Python)."""
    x = [float(v) for v in x]
    out = []
    for i in peaks:
        lo = hi = x[i]
        j = i
        while j >= 0 and x[j] <= x[i]:
            lo = min(lo, x[j])
            j -= 1
        j = i
        while j < len(x) and x[j] <= x[i]:
            hi = min(hi, x[j])
            j += 1
        out.append(x[i] - max(lo, hi))
    return np.array(out)


def peaks_min_distance(x: np.ndarray, threshold: np.ndarray | float, distance: float,
                       prominence: np.ndarray | float | None = None) -> np.ndarray:
    """Local maxima of ``x`` above ``threshold``, thinned to a minimal spacing.

    Candidates are strict local maxima (``x[i-1] < x[i] >= x[i+1]``) above the
    threshold (and, if ``prominence`` is given, whose :func:`peak_prominences` exceeds it);
    going from the highest down, a candidate is kept unless a kept
    peak lies closer than ``distance`` samples (scipy ``find_peaks`` semantics).

    Parameters
    ----------
    x : numpy.ndarray — (n,) signal
    threshold : float or numpy.ndarray — (n,) minimal height
    distance : float — minimal spacing in samples (>= 1)
    prominence : float or numpy.ndarray or None — (n,) minimal prominence at each sample;
        None = no prominence test

    Returns
    -------
    numpy.ndarray — sorted int indices of the peaks
    """
    x = np.asarray(x, float)
    if x.size < 3:
        return np.zeros(0, dtype=np.int64)
    thr = np.asarray(threshold, float)
    if thr.ndim:  # a scalar threshold compares as its broadcast array would
        thr = thr if thr.shape == x.shape else np.broadcast_to(thr, x.shape)
        thr = thr[1:-1]
    mid = x[1:-1]
    is_max = (mid > x[:-2]) & (mid >= x[2:])
    cand = np.flatnonzero(is_max & (mid > thr)) + 1
    if prominence is not None and cand.size:
        pthr = np.asarray(prominence, float)
        if pthr.ndim:
            pthr = pthr if pthr.shape == x.shape else np.broadcast_to(pthr, x.shape)
            pthr = pthr[cand]
        cand = cand[_prominences(x, is_max, cand, checked=True) > pthr]
    if cand.size <= 1 or distance <= 1:
        return cand.astype(np.int64)
    order = cand[np.argsort(-x[cand], kind="stable")]
    keep = np.zeros(x.size, dtype=bool)
    # positions of kept peaks are marked; a candidate is rejected if any kept
    # peak lies within the distance: a running "blocked" mask is exact and O(n_cand·d)
    blocked = np.zeros(x.size + 1, dtype=bool)
    d = int(np.ceil(distance)) - 1  # |i-j| < distance  <=>  |i-j| <= d
    for i in order:
        if blocked[i]:
            continue
        keep[i] = True
        blocked[max(0, i - d):i + d + 1] = True
    return np.nonzero(keep)[0].astype(np.int64)


def peaks_min_distance_reference(x: np.ndarray, threshold, distance: float,
                                 prominence=None) -> np.ndarray:
    """Slow reference of :func:`peaks_min_distance` (pure Python loops)."""
    x = [float(v) for v in x]
    n = len(x)
    thr = np.broadcast_to(np.asarray(threshold, float), (n,))
    cand = [i for i in range(1, n - 1) if x[i - 1] < x[i] >= x[i + 1] and x[i] > thr[i]]
    if prominence is not None and cand:
        pthr = np.broadcast_to(np.asarray(prominence, float), (n,))
        prom = peak_prominences_reference(x, cand)
        cand = [i for i, pr in zip(cand, prom) if pr > pthr[i]]
    cand.sort(key=lambda i: -x[i])
    kept: list[int] = []
    for i in cand:
        if all(abs(i - j) >= distance for j in kept):
            kept.append(i)
    return np.array(sorted(kept), dtype=np.int64)


def sliding_max(x: np.ndarray, half_width: int) -> np.ndarray:
    """Maximum of ``x`` over ``[i - half_width, i + half_width]`` (clipped at the ends).

    The values of ``scipy.ndimage.maximum_filter1d(x, 2 half_width + 1, mode="nearest")``
    along the last axis (a maximum involves no rounding); numpy for finite float input and
    windows up to 512 samples, scipy otherwise (importing scipy.ndimage costs start-up time).
    """
    h = int(half_width)
    x = np.asarray(x)
    if x.dtype == np.float64 and x.ndim >= 1 and x.shape[-1] > 0 and 0 <= h <= 256 \
            and np.isfinite(x).all():
        xp = np.concatenate([np.repeat(x[..., :1], h, axis=-1), x,
                             np.repeat(x[..., -1:], h, axis=-1)], axis=-1)
        return np.lib.stride_tricks.sliding_window_view(xp, 2 * h + 1, axis=-1).max(axis=-1)
    # lazy: start-up (scipy.ndimage)
    from scipy.ndimage import maximum_filter1d

    return maximum_filter1d(x, size=2 * h + 1, mode="nearest")


def sliding_max_reference(x: np.ndarray, half_width: int) -> np.ndarray:
    """Slow reference of :func:`sliding_max`."""
    n = len(x)
    return np.array([max(x[max(0, i - half_width):min(n, i + half_width + 1)]) for i in range(n)])


def decimate_curve(lag: np.ndarray, value: np.ndarray,
                   max_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Keep at most ``max_points`` points of a curve by striding (for the viewer)."""
    step = max(1, int(np.ceil(len(lag) / max_points)))
    return lag[::step].copy(), value[::step].copy()


Interpolation = Literal["integer", "parabolic", "fourier"]
Combine = Literal["mean", "lsq", "beam"]
CountMethod = Literal["stack", "thesis"]
Rectify = Literal["as_is", "positive"]
Polarity = Literal["auto", "positive", "negative"]
CutoffMode = Literal["tab2.1", "adaptive"]
AxlePeakTest = Literal["prominence", "height"]


@dataclass(frozen=True)
class TDAParams:
    """Parameters of :func:`tda_core` (defaults = the measured best; thesis variants selectable).

    The plugin configuration :class:`railrec.analyzers.tda.TDAConfig` extends it with the
    sensor ``kind``; this is the one definition of every numerical parameter.

    Parameters
    ----------
    interpolation : correlation-peak refinement: ``integer`` (thesis, integer lags),
        ``parabolic`` (3-point vertex) or ``fourier`` (Newton on the exact band-limited
        correlation; removes the 70 m/s quantisation error)
    combine : pair delays -> speed: ``mean`` of pair speeds (thesis Tab. 2.2), ``lsq``
        (slowness fitted through the origin) or ``beam`` (joint maximum of all pair
        correlations, needs ``interpolation="fourier"``)
    count_method : ``stack`` (pulses of the delay-and-sum stack) or ``thesis`` (number of
        positive-lag peaks of the normalised autocorrelation above ``autocorr_threshold``)
    cutoff_hz : fixed low-pass cut-off in Hz; None = speed dependent from a first-pass speed
    cutoff_mode : ``tab2.1`` (thesis, ``v + 25`` Hz) or ``adaptive`` (``min(v + 25, k·v)``)
    cutoff_per_mps : k of the adaptive cut-off in Hz per m/s
    first_pass_cutoff_hz : cut-off of the first pass in Hz
    filter_order : Butterworth order of the zero-phase low-pass
    passes : number of passes (2 = first speed estimate, then Tab. 2.1 cut-off)
    v_min_mps, v_max_mps : plausible speed range in m/s (limits the searched lags)
    rectify : ``positive`` = use the positive part of the (polarity-corrected) signals
    polarity : sign of the axle pulses; ``auto`` = from the skewness of the signals
    autocorr_threshold : threshold of the normalised autocorrelation peaks (thesis 0.12)
    axle_sigma : axle peaks must exceed this many noise σ of the stack
    axle_rel_threshold : ... and this fraction of the largest peak within ``section_m``
    all_positions_test : an axle pulse must also exceed its threshold (``axle_sigma`` of that
        stack's noise, ``axle_rel_threshold`` of the local maximum) in the stack without the
        position that contributes most to it (issue #15: a fault on one sensor, e.g. spikes,
        is in one position only); False: not tested (TDA <= 1.2.0)
    axle_peak_test : ``prominence`` = the peak must also rise by that threshold above the
        valley separating it from any higher part of the stack (rejects noise bumps on the
        flank of a strong pulse); ``height`` = height only (version 1.1.0)
    presence_sigma : a train is present only if the stack peak exceeds this many σ ...
    min_coherence : ... and the best normalised pair cross-correlation exceeds this
    min_axle_spacing_m : peaks closer than this (m, at the estimated speed) are one axle
    section_m : length in m of the sections on which the relative threshold is computed
    max_pair_span : pairs (i, j) of positions with j - i <= span (all pairs up to span + 1
        positions; keeps the cost linear in the number of positions beyond that)
    max_curve_points : maximal length of the curves stored for the viewer
    """

    interpolation: Interpolation = "fourier"
    combine: Combine = "lsq"
    count_method: CountMethod = "stack"
    cutoff_hz: float | None = None
    cutoff_mode: CutoffMode = "adaptive"
    cutoff_per_mps: float = 1.5
    first_pass_cutoff_hz: float = 105.0
    filter_order: int = 4
    passes: int = 2
    v_min_mps: float = 0.5
    v_max_mps: float = 120.0
    rectify: Rectify = "as_is"
    polarity: Polarity = "auto"
    autocorr_threshold: float = 0.12
    axle_sigma: float = 6.0
    axle_rel_threshold: float = 0.12
    axle_peak_test: AxlePeakTest = "prominence"
    all_positions_test: bool = True
    presence_sigma: float = 8.0
    min_coherence: float = 0.5
    min_axle_spacing_m: float = 1.2
    section_m: float = 30.0
    max_pair_span: int = 4
    max_curve_points: int = 2000

    def __post_init__(self) -> None:
        for name, tp in (("interpolation", Interpolation),
                         ("combine", Combine), ("count_method", CountMethod),
                         ("rectify", Rectify), ("polarity", Polarity),
                         ("cutoff_mode", CutoffMode), ("axle_peak_test", AxlePeakTest)):
            value = getattr(self, name)
            if value not in get_args(tp):
                raise ValueError(f"{name}={value!r} must be one of {get_args(tp)}")
        positive = ("first_pass_cutoff_hz", "cutoff_per_mps", "v_min_mps", "v_max_mps",
                    "min_axle_spacing_m", "section_m")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}={getattr(self, name)!r} must be > 0")
        if self.cutoff_hz is not None and not self.cutoff_hz > 0:
            raise ValueError(f"cutoff_hz={self.cutoff_hz!r} must be > 0 or None")
        if not self.v_max_mps > self.v_min_mps:
            raise ValueError(f"v_max_mps={self.v_max_mps!r} must exceed "
                             f"v_min_mps={self.v_min_mps!r}")
        for name in ("filter_order", "passes", "max_pair_span"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)!r} must be >= 1")
        if self.max_curve_points < 2:
            raise ValueError(f"max_curve_points={self.max_curve_points!r} must be >= 2")
        for name in ("autocorr_threshold", "axle_rel_threshold", "min_coherence"):
            if not 0 <= getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)!r} must be in [0, 1)")
        for name in ("axle_sigma", "presence_sigma"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name}={getattr(self, name)!r} must be >= 0")


@dataclass
class TDAResult:
    """Output of :func:`tda_core` (SI units: s, m/s, m)."""

    present: bool
    speed_mps: float | None
    direction: int | None
    axle_count: int
    pairs: list[tuple[int, int]] = field(default_factory=list)
    pair_distance_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    pair_delay_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    pair_coherence: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cutoff_hz: float = 0.0
    first_speed_mps: float | None = None
    coherence: float = 0.0
    stack_snr: float = 0.0
    polarity: int = 1
    axle_times_s: np.ndarray = field(default_factory=lambda: np.zeros(0))  # at positions[0]
    autocorr_lag_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    autocorr_value: np.ndarray = field(default_factory=lambda: np.zeros(0))
    autocorr_peak_lag_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    xcorr_curves: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    thesis_count: int = 0
    stack_count: int = 0
    #: the smallest height above its threshold of an accepted axle pulse, in noise sigmas of
    #: the stack (inf: no pulse); the analyzer calls a count within 3 sigma marginal
    count_margin_sigma: float = float("inf")
    #: (stack, threshold, min_sep, sigma, prominence test) of the axle count, or None
    stack_decision: Any = None

    def near_miss_count(self, margin_sigma: float) -> int:
        """Axle pulses of the stack with the threshold lowered by ``margin_sigma`` noise sigmas
        (the same height, prominence and spacing rules); equals ``stack_count`` when no
        rejected pulse misses its threshold by less than that."""
        if self.stack_decision is None:
            return self.stack_count
        stack, thr, min_sep, sig, prom = self.stack_decision
        low = thr - margin_sigma * sig
        return int(peaks_min_distance(stack, low, min_sep, prominence=low if prom else None).size)


def _pairs(n_pos: int, max_span: int) -> list[tuple[int, int]]:
    return [(i, j) for i in range(n_pos) for j in range(i + 1, min(n_pos, i + 1 + max_span))]


def tda_core(x: np.ndarray, fs: float, positions: np.ndarray,
             params: TDAParams | None = None,
             speed_line: tuple[float, float, float] | None = None) -> TDAResult:
    """Time-domain analysis of one passage.

    One real FFT per position (length ``nfft >= 2n``) serves both passes, the stack and the
    autocorrelation. Every correlation is then computed at a reduced rate by keeping only the
    rfft bins of the low-pass band and taking a shorter inverse FFT (exact band-limited
    decimation; pass 1 at ~3 x its cut-off, the final pass at >= 2 x ``BAND_LIMIT`` x the
    speed-dependent cut-off): the integer peaks are searched there, and the sub-sample delays
    are refined by Newton on the exact band-limited correlation (all kept bins, original
    sample units), so the delays do not depend on the reduced rate.

    Parameters
    ----------
    x : numpy.ndarray — (n_positions, n_samples) one signal per track position
        (any unit; left/right already averaged)
    fs : float — sampling rate in Hz
    positions : numpy.ndarray — (n_positions,) track positions in m, distinct
    params : TDAParams — numerical parameters
    speed_line : (t_s, v_mps, a_mps2) or None — (1.2.2, time-varying speed) the stack and the
        all-positions test align each time of the reference position with the arrival
        offsets of one constant acceleration ``a`` through speed ``v`` at time ``t`` (s from
        the first sample) instead of one delay per position; None: one delay (the default)

    Returns
    -------
    TDAResult — speed in m/s, direction (+1 towards increasing x), axle count,
    pair delays in s (arrival at the farther-x position minus the nearer),
    curves for the viewer. ``present`` False means no train was detected:
    speed None, direction None, axle_count 0.
    """
    p = params or TDAParams()
    x = np.atleast_2d(np.asarray(x, dtype=np.float64))
    positions = np.asarray(positions, dtype=np.float64)
    order = np.argsort(positions, kind="stable")
    x, positions = x[order], positions[order]
    n_pos, n = x.shape
    x = remove_baseline(x)
    sig = robust_noise_sigma(x)

    res = TDAResult(present=False, speed_mps=None, direction=None, axle_count=0)
    if n < 8 or not np.all(np.isfinite(x)) or float(np.max(np.abs(x))) == 0.0:
        return res

    pairs = _pairs(n_pos, p.max_pair_span)
    dist = np.array([positions[j] - positions[i] for i, j in pairs])
    ii = np.array([a for a, _ in pairs], dtype=np.int64)
    jj = np.array([b for _, b in pairs], dtype=np.int64)
    lag_hi_s = dist / p.v_min_mps if pairs else np.zeros(0)
    max_lag = int(min(n - 1, np.ceil(lag_hi_s.max() * fs) if pairs else 0))
    # physically possible lags per pair, in full-rate samples
    lag_lo = np.maximum(1, np.floor(dist / p.v_max_mps * fs)).astype(np.int64)
    lag_hi = np.maximum(lag_lo, np.minimum(max_lag, np.ceil(dist / p.v_min_mps * fs))
                        ).astype(np.int64)
    # 2n: linear (not circular) correlation at every lag, also for the autocorrelation
    nfft = sfft.next_fast_len(2 * n, real=True)
    nbins = nfft // 2 + 1

    def bins_for(cut: float, mult: float) -> int:
        return int(min(nbins, np.ceil(mult * cut * nfft / fs) + 1))

    cut1 = min(p.first_pass_cutoff_hz, 0.45 * fs)
    kb1 = bins_for(cut1, FIRST_PASS_BAND)
    X = sfft.rfft(x, nfft, axis=-1)
    # polarity: axle pulses must be positive peaks (load cells are; strain/FBG may not be).
    # Correlations do not depend on it; the stack and the positive part do. ``auto`` compares
    # the extremes of the low-passed signal (in-band SNR is high even at 4 dB record SNR).
    pol = 1 if p.polarity != "negative" else -1
    if p.polarity == "auto":
        w0 = _lowpass_weight_cached(nfft, fs, cut1, p.filter_order, kb1)
        m0 = reduced_length(nfft, kb1, fs)
        n0 = min(m0, int(np.ceil(n * m0 / nfft)))
        g = sfft.irfft(X[:4, :kb1] * w0, m0, axis=-1)[:, :n0]  # up to 4 positions vote
        pol = 1 if float(np.sum(g.max(axis=-1) + g.min(axis=-1))) >= 0 else -1
    res.polarity = pol
    if pol < 0:
        x, X = -x, -X
    if p.rectify == "positive":
        x = np.maximum(x, 0.0)
        X = sfft.rfft(x, nfft, axis=-1)

    def passes_for(cut: float, final: bool, sel: np.ndarray) -> tuple:
        """Correlations of the pairs ``sel`` at the reduced rate for one cut-off; delays in s."""
        # bins above BAND_LIMIT·fc hold only filtered-out noise (final pass); pass 1 only
        # needs a speed good enough to pick the cut-off
        kb = bins_for(cut, BAND_LIMIT if final else FIRST_PASS_BAND)
        if final:
            m = reduced_length(nfft, kb, fs, MIN_REDUCED_RATE_HZ)
        else:
            m = max(reduced_length(nfft, kb, fs), min(nfft, FIRST_PASS_MIN_LENGTH))
        w = _lowpass_weight_cached(nfft, fs, cut, p.filter_order, kb)
        w2 = w * w
        Xb = X[:, :kb]
        # zero-lag energies of the filtered signals (Parseval on the kept rfft bins)
        ew = (Xb.real ** 2 + Xb.imag ** 2) * w2
        e = (2.0 * ew.sum(axis=-1) - ew[:, 0]) / nfft
        if not sel.size:
            return w, m, np.zeros(0), np.zeros(0), np.zeros((0, m)), e, np.zeros((0, kb), complex)
        si, sj = ii[sel], jj[sel]
        C = np.conj(Xb[si]) * Xb[sj] * w2
        # c[j] = R(j·r) with r = nfft/m full-rate samples per reduced sample
        c = sfft.irfft(C, m, axis=-1) * (m / nfft)
        r = nfft / m
        lo = np.maximum(1, np.floor(lag_lo[sel] / r)).astype(np.int64)
        hi = np.minimum(m // 2 - 1, np.ceil(lag_hi[sel] / r)).astype(np.int64)
        hi = np.maximum(hi, lo)
        peak = np.array([window_argmax(c[k], int(lo[k]), int(hi[k])) for k in range(sel.size)])
        lag = peak[:, 0].astype(np.int64)
        vals = peak[:, 1]
        rows = np.arange(sel.size)[:, None]
        y = c[rows, (lag[:, None] + np.array([-1, 0, 1])) % m]
        t = (lag + parabolic_offset(y[:, 0], y[:, 1], y[:, 2])) * r   # full-rate samples
        if p.interpolation == "integer" and r == 1.0:
            return w, m, lag / fs, vals / np.sqrt(np.maximum(e[si] * e[sj], 1e-300)), c, e, C
        # Newton on the exact band-limited correlation: always in the final pass (fourier);
        # in pass 1 only for short lags where the coarse parabola is relatively imprecise; for
        # the thesis variants whenever the coarse grid is not the full-rate one
        if p.interpolation == "fourier":
            todo = np.ones(sel.size, bool) if final else (np.abs(lag) < 16) & (r > 1.0)
        else:
            todo = np.full(sel.size, r > 1.0)
        if todo.any():
            tt, vv = fourier_refine_many(C[todo], t[todo], nfft, iters=8, max_shift=max(1.0, r))
            t[todo] = tt
            if final:  # coherence at the refined peak (exact, not the coarse grid sample)
                vals[todo] = vv
        if p.interpolation == "integer":
            t = np.round(t)
        elif p.interpolation == "parabolic" and final and r > 1.0:
            # thesis-like variant: parabola through the full-rate samples around the peak
            t0 = np.round(t)
            y3 = bandlimited_value(np.repeat(C, 3, axis=0),
                                   (t0[:, None] + np.array([-1.0, 0.0, 1.0])).ravel(), nfft)
            y3 = y3.reshape(-1, 3)
            t = t0 + parabolic_offset(y3[:, 0], y3[:, 1], y3[:, 2])
        lags = t
        coh = vals / np.sqrt(np.maximum(e[si] * e[sj], 1e-300))
        return w, m, lags / fs, coh, c, e, C

    def speed_from(delays: np.ndarray, C: np.ndarray, final: bool,
                   sel: np.ndarray) -> tuple[float | None, int | None]:
        ok = delays != 0
        if not np.any(ok):
            return None, None
        d, t = dist[sel][ok], delays[ok]
        if p.combine in ("lsq", "beam"):
            s = float(np.dot(d, t) / np.dot(d, d))
            if p.combine == "beam" and len(pairs) > 1 and p.interpolation == "fourier" and final:
                s = beam_refine(C, dist[sel] * fs, s, nfft)
            if s == 0:
                return None, None
            return 1.0 / abs(s), (1 if s > 0 else -1)
        v = d / t
        direction = 1 if np.sum(np.sign(v)) >= 0 else -1
        return float(np.mean(np.abs(v))), direction

    all_pairs = np.arange(len(pairs))
    sel1 = np.sort(np.argsort(-dist, kind="stable")[:FIRST_PASS_MAX_PAIRS]) if pairs else all_pairs
    speed = direction = None
    cut = cut1 if p.cutoff_hz is None else min(p.cutoff_hz, 0.45 * fs)
    npass = max(1, p.passes) if p.cutoff_hz is None else 1
    for ip in range(npass):
        final = ip + 1 == npass
        # pass 1 only picks the cut-off: its longest baselines suffice
        sel = all_pairs if final else sel1
        w, m, delays, coh, c, e, C = passes_for(cut, final, sel)
        speed, direction = speed_from(delays, C, final, sel) if pairs else (None, None)
        if ip == 0:
            res.first_speed_mps = speed
        if not final and speed is not None:
            fc = cutoff_for_speed(speed) if p.cutoff_mode == "tab2.1" else \
                adaptive_cutoff(speed, p.cutoff_per_mps)
            cut = min(max(fc, 4.0 * fs / nfft), 0.45 * fs)
    res.cutoff_hz = cut
    res.pairs = pairs
    res.pair_distance_m = dist
    res.pair_delay_s = delays
    res.pair_coherence = coh
    res.coherence = float(np.max(coh)) if coh.size else 0.0

    # everything below runs at the reduced rate fs·m/nfft of the final pass
    r = nfft / m                     # full-rate samples per reduced sample
    n_r = min(m, int(np.ceil(n / r)))
    kb = w.size
    # delay-and-sum stack aligned on positions[0]
    slowness = (direction / speed) if speed else 0.0
    shift = slowness * (positions - positions[0]) * fs  # arrival offsets in full-rate samples
    phase = np.exp(1j * 2.0 * np.pi * np.outer(shift, np.arange(kb)) / nfft)
    stack = sfft.irfft((X[:, :kb] * phase).mean(axis=0) * w, m)[:n_r] * (m / nfft)
    Y_tv = None
    if speed_line is not None and speed and n_pos >= 2:
        # (1.2.2) time-varying delays: each position's filtered signal read at the arrival
        # time of the axle that is at positions[0] at t (band-limited signals at >= 8x the
        # cut-off: linear interpolation)
        Y0 = sfft.irfft(X[:, :kb] * w, m, axis=-1)[:, :n_r] * (m / nfft)
        t_r = np.arange(n_r) * r / fs
        tau = varying_delays(t_r, positions - positions[0], direction, *speed_line,
                             v_min=p.v_min_mps)
        Y_tv = np.array([np.interp(t_r + tau[k], t_r, Y0[k]) for k in range(n_pos)])
        stack = Y_tv.mean(axis=0)
    w2 = w * w
    gain = float((2.0 * w2.sum() - w2[0]) / nfft)  # noise_power_gain on the kept bins
    sig_stack = float(np.sqrt(np.sum(sig**2)) / n_pos * np.sqrt(gain))
    peak = float(stack.max())
    res.stack_snr = peak / sig_stack if sig_stack > 0 else np.inf

    present = res.stack_snr >= p.presence_sigma
    if pairs:
        present = present and res.coherence >= p.min_coherence and speed is not None
    if not present:
        res.speed_mps = res.direction = None
        return res
    res.present = True
    res.speed_mps = speed
    res.direction = direction

    v_ref = speed if speed else 20.0  # single position: no speed, assume a moderate one
    min_sep = max(1.0, p.min_axle_spacing_m / v_ref * fs / r)  # reduced samples

    # axle pulses on the stack
    half = max(1, int(round(p.section_m / v_ref * fs / r / 2)))
    local = sliding_max(stack, half)
    thr = np.maximum(p.axle_sigma * sig_stack, p.axle_rel_threshold * local)
    # an axle must rise above the valley separating it from any higher part of the stack by the
    # same threshold (prominence): a noise bump on the flank of a strong pulse reaches the height
    # threshold thanks to the pulse, not to an axle of its own
    idx = peaks_min_distance(stack, thr, min_sep,
                             prominence=thr if p.axle_peak_test == "prominence" else None)
    if p.all_positions_test and n_pos >= 2 and idx.size:
        # an axle passes every position: the pulse must stand above its threshold in the stack
        # of the other positions too (without the position that contributes most to it). A
        # spike or another fault on one sensor sits in one position only (issue #15: spikes
        # the health stage left in a sensor were counted as axles at 80 m/s)
        Yp = sfft.irfft(X[:, :kb] * phase * w, m, axis=-1)[:, :n_r] * (m / nfft) \
            if Y_tv is None else Y_tv
        Yi = Yp[:, idx]                                         # (n_pos, n_axles)
        top = np.argmax(Yi, axis=0)
        loo = (Yi.sum(axis=0) - Yi[top, np.arange(idx.size)]) / (n_pos - 1)
        sig2 = sig ** 2
        sig_loo = np.sqrt(sig2.sum() - sig2[top]) / (n_pos - 1) * np.sqrt(gain)
        thr_loo = np.maximum(p.axle_sigma * sig_loo, p.axle_rel_threshold * local[idx])
        idx = idx[loo >= thr_loo]
    if idx.size:
        ym1 = stack[np.maximum(idx - 1, 0)]
        yp1 = stack[np.minimum(idx + 1, n_r - 1)]
        res.axle_times_s = (idx + parabolic_offset(ym1, stack[idx], yp1)) * r / fs
    res.stack_count = int(idx.size)
    # what the count was decided on (marginal_peak of the analyzer: the count at a threshold
    # lowered by a margin of noise sigmas); not an estimate
    res.stack_decision = (stack, thr, min_sep, sig_stack, p.axle_peak_test == "prominence")
    if idx.size and sig_stack > 0:
        res.count_margin_sigma = float(np.min(stack[idx] - thr[idx])) / sig_stack

    # normalised autocorrelation of the reference (first) position, positive lags (thesis)
    X0 = X[0, :kb]
    ac = sfft.irfft((X0.real ** 2 + X0.imag ** 2) * w2, m)[:n_r]
    ac = ac / ac[0] if ac[0] > 0 else ac
    # skip the zero-lag lobe: up to the first local minimum
    dr = np.diff(ac)
    first_min = int(np.argmax(dr > 0)) if np.any(dr > 0) else n_r - 1
    rr = ac.copy()
    rr[:first_min] = -np.inf
    apk = peaks_min_distance(rr, p.autocorr_threshold, max(1.0, min_sep / 2))
    res.autocorr_peak_lag_s = apk * r / fs
    res.thesis_count = int(apk.size)
    res.axle_count = res.thesis_count if p.count_method == "thesis" else res.stack_count
    lag_all = np.arange(n_r) * r / fs
    res.autocorr_lag_s, res.autocorr_value = decimate_curve(lag_all, ac, p.max_curve_points)

    # xcorr curves over the searched lag range [-hi, hi]
    for k in range(len(pairs)):
        hi = int(min(m // 2 - 1, np.ceil(lag_hi[k] / r)))
        lagk = np.arange(-hi, hi + 1)
        val = c[k][lagk % m] / np.sqrt(max(e[ii[k]] * e[jj[k]], 1e-300))
        res.xcorr_curves.append(decimate_curve(lagk * r / fs, val, p.max_curve_points))
    return res


# ---------------------------------------------------------------- time-varying speed

def standing_intervals(x: np.ndarray, fs: float, *, block_s: float = 0.25, min_s: float = 2.0,
                       still_sigma: float = 6.0, load_fraction: float = 0.1) -> list[tuple[float, float]]:
    """Intervals (s from the first sample) in which a train stands loaded on the site.

    ``x`` (n_positions, n) are the signals. Per row, the white-noise level comes from the first
    differences (robust); the record is cut into blocks of ``block_s``; a block is *still* when
    no row's block mean moves from the previous block by more than ``still_sigma`` standard
    errors of a block mean plus 1 % of the row's range, and *loaded* when some row's block mean
    stands more than ``load_fraction`` of its range (and ``still_sigma`` standard errors) away from
    the row's idle level (median of the first and last 5 % of the record). A run of still, loaded
    blocks of at least ``min_s`` is an interval in which the train stood (a moving axle changes a
    sensor's signal by far more within a block at any speed above a few cm/s).
    """
    x = np.asarray(x, float)
    npos, n = x.shape
    nb = max(1, int(round(block_s * fs)))
    m = n // nb
    if m < 4 or m * block_s < min_s:
        return []
    sigma = 1.4826 * median_last(np.abs(np.diff(x, axis=1))) / np.sqrt(2.0)
    blocks = x[:, :m * nb].reshape(npos, m, nb).mean(axis=2)
    rng = x.max(axis=1) - x.min(axis=1)
    edge = max(1, n // 20)
    idle = np.median(np.concatenate([x[:, :edge], x[:, -edge:]], axis=1), axis=1)
    se = sigma / np.sqrt(nb)
    step = np.abs(np.diff(blocks, axis=1))
    still = np.all(step <= still_sigma * se[:, None] * np.sqrt(2.0) + 0.01 * rng[:, None], axis=0)
    still = np.concatenate([[False], still])
    dev = np.abs(blocks - idle[:, None])
    # (1.2.2) the block mean's standard error, not one sample's noise, against the idle level:
    # at SNR 8 dB one sample's 6 sigma exceed a standing axle's whole load (no stand was found)
    loaded = np.any((dev > load_fraction * rng[:, None]) & (dev > still_sigma * se[:, None]),
                    axis=0)
    ok = still & loaded
    out = []
    k = 0
    need = int(np.ceil(min_s / block_s))
    while k < m:
        if ok[k]:
            j = k
            while j < m and ok[j]:
                j += 1
            if j - k >= need:
                out.append(((k - 1) * nb / fs if k > 0 else 0.0, j * nb / fs))
            k = j
        else:
            k += 1
    return out


def varying_delays(t: np.ndarray, dx: np.ndarray, direction: int, t0: float, v0: float,
                   a: float, v_min: float = 0.5) -> np.ndarray:
    """Arrival offsets (s; (n_positions, len(t))) at positions ``dx`` m from the reference
    position (signed along x) of the axle that is at the reference at time ``t``, for a train
    whose speed at the reference is ``v0 + a (t - t0)`` (kept at >= ``v_min``) and which
    accelerates at ``a`` over the layout; ``direction`` +1: towards larger x. For a = 0 the
    offsets are ``direction · dx / v0`` (the one-delay stack)."""
    t = np.asarray(t, float)
    v = np.maximum(v0 + a * (t - t0), v_min)[None, :]
    s = direction * np.asarray(dx, float)[:, None]        # distance travelled (m) to get there
    if a == 0.0:
        return np.broadcast_to(s / v, (len(dx), len(t))).copy()
    disc = np.maximum(v * v + 2.0 * a * s, (v_min * v_min))
    return (np.sqrt(disc) - v) / a


def axle_speeds(x_a: np.ndarray, x_b: np.ndarray, fs: float, distance_m: float,
                times: np.ndarray, speed: float, direction: int = 1,
                smooth_s: float = 0.01) -> np.ndarray:
    """Each axle's own speed (m/s; NaN where not found) from its pulse peaks: the maximum of
    ``x_a`` (smoothed over ``smooth_s``) within half the gap to the neighbouring axles of
    ``times`` (s, sorted), and of ``x_b`` (``distance_m`` further along ``direction``) within
    the same half gap of the time predicted at ``speed``."""
    t = np.asarray(times, float)
    n = len(x_a)
    k = max(1, int(round(smooth_s * fs)))
    box = np.ones(k) / k
    ya = np.convolve(x_a, box, mode="same")
    yb = np.convolve(x_b, box, mode="same")
    gaps = np.diff(t)
    g = 0.5 * np.minimum(np.r_[np.inf, gaps], np.r_[gaps, np.inf])
    g = np.where(np.isfinite(g), g, 0.5 * distance_m / speed)
    tau = direction * distance_m / speed
    out = np.full(len(t), np.nan)

    def peak(y, c, h):
        a, b = max(0, int((c - h) * fs)), min(n, int(np.ceil((c + h) * fs)) + 1)
        if b - a < 3:
            return np.nan
        i = a + int(np.argmax(y[a:b]))
        if i in (a, b - 1):          # no maximum inside: not this axle's pulse
            return np.nan
        y0, y1, y2 = y[i - 1], y[i], y[i + 1]
        den = y0 - 2 * y1 + y2
        return (i + (0.5 * (y0 - y2) / den if den != 0 else 0.0)) / fs

    for m, (tk, h) in enumerate(zip(t, g)):
        ta = peak(ya, tk, h)
        tb = peak(yb, tk + tau, h) if np.isfinite(ta) else np.nan
        if np.isfinite(tb) and tb != ta:
            out[m] = abs(distance_m / (tb - ta))
    return out


def theil_sen_slope(t: np.ndarray, v: np.ndarray) -> float:
    """Median of the pairwise slopes of ``v`` over ``t`` (0 for fewer than 2 distinct t)."""
    t, v = np.asarray(t, float), np.asarray(v, float)
    i, j = np.triu_indices(len(t), 1)
    dt = t[j] - t[i]
    ok = dt != 0
    return float(np.median((v[j] - v[i])[ok] / dt[ok])) if ok.any() else 0.0


def standing_loads(x: np.ndarray, fs: float, stands: list[tuple[float, float]]) -> np.ndarray:
    """Per row of ``x`` (n_positions, n): the largest load it carries while the train stands
    (the intervals of :func:`standing_intervals`), as a fraction of the row's range: the mean
    over each interval minus the row's idle level (median of the first and last 5 % of the
    record). 0 for rows of zero range."""
    x = np.asarray(x, float)
    npos, n = x.shape
    edge = max(1, n // 20)
    idle = np.median(np.concatenate([x[:, :edge], x[:, -edge:]], axis=1), axis=1)
    rng = x.max(axis=1) - x.min(axis=1)
    out = np.zeros(npos)
    for a, b in stands:
        i, j = max(0, int(a * fs)), min(n, int(np.ceil(b * fs)))
        if j > i:
            dev = np.abs(x[:, i:j].mean(axis=1) - idle)
            out = np.maximum(out, np.where(rng > 0, dev / np.where(rng > 0, rng, 1.0), 0.0))
    return out


def segment_speed(x_a: np.ndarray, x_b: np.ndarray, fs: float, distance_m: float, a: int, b: int,
                  max_lag: int) -> float:
    """Speed (m/s) from the delay of the segment ``[a, b)`` of ``x_a`` found in ``x_b`` (lags
    of either sign up to ``max_lag`` samples; baseline = the segment median; parabolic sub-sample
    peak). NaN when the segment is empty or the correlation has no interior peak."""
    a, b = max(0, a), min(len(x_a), b)
    if b - a < 8:
        return float("nan")
    seg = x_a[a:b] - np.median(x_a[a:b])
    lo, hi = max(0, a - max_lag), min(len(x_b), b + max_lag)
    other = x_b[lo:hi] - np.median(x_b[lo:hi])
    L = len(seg)
    if len(other) < L + 2:
        return float("nan")
    # lag k: other[k:k+L] against seg ("valid" correlation, by FFT)
    nfft = sfft.next_fast_len(len(other) + L)
    c = sfft.irfft(sfft.rfft(other, nfft) * np.conj(sfft.rfft(seg, nfft)), nfft)
    c = c[:len(other) - L + 1]
    k = int(np.argmax(c))
    if k == 0 or k == len(c) - 1:
        return float("nan")
    y0, y1, y2 = c[k - 1], c[k], c[k + 1]
    den = y0 - 2 * y1 + y2
    frac = 0.5 * (y0 - y2) / den if den != 0 else 0.0
    lag = (lo + k + frac) - a
    if lag == 0:
        return float("nan")
    return abs(distance_m * fs / lag)

#: numpy's clip ufunc without the Python wrapper (shared with FDA)
clip = _clip


def outside_intervals(times: np.ndarray, intervals: list[tuple[float, float]],
                      margin_s: float = 0.25) -> np.ndarray:
    """(1.2.3) Mask of the ``times`` (s) that lie outside every interval ``(a, b + margin_s)``
    (``standing_intervals`` starts an interval with the last moving block and ends it with the
    last still block; ``margin_s`` = one block): no axle crosses a position free of load while
    the train stands, nor within one block of its stop or its start (from rest it moves
    ``a t²/2``: < 5 cm in 0.25 s below 1.5 m/s², and a free position's nearest axle stands
    farther off), so a pulse there is the standing load's noise or its arrival/departure."""
    t = np.asarray(times, float)
    keep = np.ones(t.shape, bool)
    for a, b in intervals:
        keep &= ~((t > a) & (t < b + margin_s))
    return keep


def crossings_ordered(times: list[np.ndarray]) -> bool:
    """(1.2.3) Are per-position pulse times (one array per position, sorted by position, the
    same number of pulses each) the crossings of the same axles in order: for every pulse
    index the time changes with the same sign from each position to the next (every axle
    passes the positions one after the other, in the train's direction)? True for one
    position."""
    if len(times) < 2:
        return True
    t = np.array([np.sort(np.asarray(ti, float)) for ti in times])
    if t.shape[1] == 0:
        return False
    d = np.diff(t, axis=0)
    return bool(np.all(d > 0) or np.all(d < 0))
