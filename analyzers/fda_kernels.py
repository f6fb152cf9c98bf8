"""Pure numpy/scipy kernels of the frequency-domain approach (FDA, thesis §2.2, ch. 4).

Everything here speaks *samples* and arrays; the plugin layer
(:mod:`railrec.analyzers.fda`) reads passages, converts units and names the
results. Each fast kernel has a slow, obviously-correct reference
implementation in ``tests/analyzers/test_fda.py``.

Conventions: a 2-D signal array ``X`` has shape ``(n_positions, n_samples)``;
a spectrogram curve has shape ``(n_positions, n_slices)`` and slice ``p`` is
centred on sample ``p * hop``.
"""

from __future__ import annotations

import contextlib
import math
import sys
from typing import Iterator

import numpy as np
from railrec.analyzers import _fft  # numpy FFT, scipy.fft bits, no scipy import (#17)

from railrec.analyzers.tda_kernels import clip as _clip, median_last

# scipy.signal is not imported here: importing it pulls in scipy.stats, optimize, interpolate
# and spatial (~1 s of start-up per process). The few pieces FDA needs on its default path are
# below, operation for operation as scipy 1.17 computes them (tests/analyzers/
# test_fast_paths.py checks them bit for bit against scipy); the rest imports scipy lazily.

#: Thesis Tab. 2.4: spectrogram window size in samples at 1 kHz vs speed in m/s.
TAB_2_4: tuple[tuple[float, int], ...] = (
    (2.0, 120), (10.0, 83), (20.0, 43), (30.0, 30), (40.0, 23),
    (50.0, 20), (60.0, 17), (70.0, 15), (80.0, 13),
)

_TINY = 1e-300


def window_samples(speed_mps: float, fs: float,
                   table: tuple[tuple[float, int], ...] = TAB_2_4, scale: float = 1.0,
                   min_samples: int = 5) -> int:
    """Window length in samples for a speed (Tab. 2.4 interpolated linearly, clipped at the ends).

    Parameters
    ----------
    speed_mps : float — train speed in m/s (absolute value used)
    fs : float — sampling rate in Hz; the table (given at 1 kHz) is scaled by fs / 1000
    table : tuple of (speed m/s, samples at 1 kHz) — increasing speeds
    scale : float — extra factor on the length (dimensionless)
    min_samples : int — lower bound of the result

    Returns
    -------
    int — window length in samples (>= min_samples)
    """
    sp = np.array([r[0] for r in table], float)
    n = np.array([r[1] for r in table], float)
    n1k = float(np.interp(abs(speed_mps), sp, n))
    return max(int(min_samples), int(round(n1k * fs / 1000.0 * scale)))


def taylor_window(M: int, nbar: int = 4, sll: float = 30.0, norm: bool = True) -> np.ndarray:
    """Symmetric Taylor window, as ``scipy.signal.windows.taylor(M, nbar, sll, norm, sym=True)``.

    Parameters
    ----------
    M : int — length in samples; nbar : int — nearly constant side lobes;
    sll : float — side-lobe level below the main lobe, dB (positive); norm : bool — peak 1
    """
    if int(M) != M or M < 0:
        raise ValueError("Window length M must be a non-negative integer")
    if M <= 1:
        return np.ones(M, dtype=np.float64)
    B = np.asarray(10 ** (sll / 20))
    A = np.arccosh(B) / np.pi
    s2 = nbar ** 2 / (A ** 2 + (nbar - 0.5) ** 2)
    ma = np.arange(1, nbar, dtype=np.float64)
    Fm = np.empty(nbar - 1, dtype=np.float64)
    signs = np.empty_like(ma)
    signs[::2] = 1
    signs[1::2] = -1
    m2 = ma * ma
    for mi, m in enumerate(ma):
        numer = signs[mi] * np.prod(1 - m2[mi] / s2 / (A ** 2 + (ma - 0.5) ** 2))
        denom = 2 * np.prod(1 - m2[mi] / m2[:mi]) * np.prod(1 - m2[mi] / m2[mi + 1:])
        Fm[mi] = numer / denom

    def W(n):
        return 1 + 2 * np.matmul(Fm, np.cos(2 * np.pi * ma[:, np.newaxis] * (n - M / 2. + 0.5) / M))

    w = W(np.arange(M, dtype=np.float64))
    if norm:
        w *= 1.0 / W((M - 1) / 2)
    return w


def bartlett_window(M: int) -> np.ndarray:
    """Symmetric Bartlett window, as ``scipy.signal.windows.bartlett(M)`` (zero end points)."""
    if int(M) != M or M < 0:
        raise ValueError("Window length M must be a non-negative integer")
    if M <= 1:
        return np.ones(M, dtype=np.float64)
    n = np.arange(0, M, dtype=np.float64)
    return np.where(n <= (M - 1) / 2.0, 2.0 * n / (M - 1), 2.0 - 2.0 * n / (M - 1))


class STFTPlan:
    """A planned one-sided spectrogram: window, hop, FFT length and frequency axis.

    The attributes FDA's kernels use (``win``, ``hop``, ``fs``, ``mfft``, ``m_num``,
    ``m_num_mid``, ``f``) with the values ``scipy.signal.ShortTimeFFT(win, hop, fs,
    fft_mode="onesided", mfft=mfft)`` has; anything else (``spectrogram``, ``p_max``, ...) is
    delegated to that ShortTimeFFT, built on first use.
    """

    def __init__(self, win: np.ndarray, hop: int, fs: float, mfft: int):
        self.win = win
        self.win.setflags(write=False)
        self.hop, self.fs, self.mfft = hop, fs, mfft
        self.m_num = len(win)
        self.m_num_mid = self.m_num // 2
        self.f = _fft.rfftfreq(self.mfft, 1 / self.fs)
        self._scipy = None

    def __getattr__(self, name: str):
        if name.startswith("__") or name == "_scipy":
            raise AttributeError(name)
        if self._scipy is None:
            # lazy: start-up (scipy.signal)
            from scipy.signal import ShortTimeFFT

            self._scipy = ShortTimeFFT(self.win, hop=self.hop, fs=self.fs, fft_mode="onesided",
                                       mfft=self.mfft)
        return getattr(self._scipy, name)


def make_stft(kind: str, n_win: int, overlap: float, fs: float,
              taylor_sll_db: float = 50.0, taylor_nbar: int = 8) -> STFTPlan:
    """Plan a spectrogram: Taylor (detection) or Bartlett (crossing times) window.

    Parameters
    ----------
    kind : str — ``"taylor"`` or ``"bartlett"``
    n_win : int — window length in samples
    overlap : float — fraction of overlap between consecutive windows, in [0, 1)
    fs : float — sampling rate in Hz
    taylor_sll_db : float — Taylor side-lobe level below the main lobe, dB (positive)
    taylor_nbar : int — Taylor number of nearly constant side lobes

    Returns
    -------
    STFTPlan — with ``hop = max(1, round(n_win * (1 - overlap)))`` (the attributes of
    ``scipy.signal.ShortTimeFFT``; its methods are delegated)
    """
    if kind == "taylor":
        win = taylor_window(n_win, nbar=taylor_nbar, sll=taylor_sll_db, norm=True)
    elif kind == "bartlett":
        # scipy's bartlett has zero end points; use n_win + 2 points and drop them
        win = bartlett_window(n_win + 2)[1:-1]
    else:
        raise ValueError(f"{kind=} must be 'taylor' or 'bartlett'")
    hop = max(1, int(round(n_win * (1.0 - overlap))))
    return STFTPlan(win, hop=hop, fs=fs, mfft=n_win)


def find_peaks_prominent(x: np.ndarray, height: float, prominence: float) -> np.ndarray:
    """Indices of peaks, as ``scipy.signal.find_peaks(x, height=h, prominence=p)[0]``.

    Local maxima (the middle of a flat top, rounded down), then those with ``x >= height``,
    then those whose topographic prominence (without a window) is ``>= prominence``; the
    same comparisons as scipy's implementation, so the same peaks (NaN stops a search).
    """
    x = np.ascontiguousarray(np.asarray(x, dtype=np.float64).reshape(-1))
    n = len(x)
    peaks = []
    i, i_max = 1, n - 1
    xs = x.tolist()
    while i < i_max:
        if xs[i - 1] < xs[i]:
            i_ahead = i + 1
            while i_ahead < i_max and xs[i_ahead] == xs[i]:
                i_ahead += 1
            if xs[i_ahead] < xs[i]:
                peaks.append((i + i_ahead - 1) // 2)
                i = i_ahead
        i += 1
    pk = np.array(peaks, dtype=np.intp)
    pk = pk[height <= x[pk]]
    keep = np.zeros(len(pk), bool)
    for j, p in enumerate(pk.tolist()):
        xp_ = x[p]
        stop_l = np.flatnonzero(~(x[:p] <= xp_))
        lo = stop_l[-1] + 1 if len(stop_l) else 0
        stop_r = np.flatnonzero(~(x[p + 1:] <= xp_))
        hi = p + 1 + stop_r[0] if len(stop_r) else n
        left_min, right_min = x[lo:p + 1].min(), x[p:hi].min()
        keep[j] = prominence <= xp_ - max(left_min, right_min)
    return pk[keep]


def max_psd_db(stft: STFTPlan, X: np.ndarray, fmax_hz: float | None = None,
               density: bool = False) -> np.ndarray:
    """Maximum over frequency of the spectrogram of each row, per window, in dB.

    The plan ``stft`` gives window, hop and frequency axis; the transform itself is one batched
    real FFT over all frames (``ShortTimeFFT.spectrogram`` loops over slices in Python, which is
    ~30x slower for short windows; it is the reference implementation in the tests).

    Parameters
    ----------
    stft : STFTPlan — the planned transform (window, hop, fs, mfft)
    X : ndarray (n_positions, n_samples) — conditioned signals (dimensionless)
    fmax_hz : float or None — only bins at or below this frequency (Hz) enter the maximum
    density : bool — scale as MATLAB's one-sided power spectral density ``P`` of
        ``spectrogram(x, w, noverlap, nfft, fs)`` (the thesis' curve): ``|STFT|^2 / (fs Σw²)``,
        doubled in every bin but DC and Nyquist; the value is then in dB/Hz of the normalised
        signal (absolute, not relative to the peak)

    Returns
    -------
    ndarray (n_positions, n_slices) — ``10 log10(max_f |STFT|^2)`` (unscaled); slice p is centred
    on sample ``p * stft.hop`` (window sample ``m_num_mid``), zero padding outside the record,
    ``n_slices = ceil(n_samples / hop)``
    """
    X = np.atleast_2d(np.asarray(X, float))
    n = X.shape[-1]
    hop, L, mid = stft.hop, stft.m_num, stft.m_num_mid
    p1 = -(-n // hop)
    total = (p1 - 1) * hop + L
    Xp = np.zeros(X.shape[:-1] + (total,))
    Xp[..., mid: mid + n] = X[..., : total - mid]
    # frame p = Xp[..., p hop : p hop + L] (the view of sliding_window_view(...)[..., ::hop, :])
    st = Xp.strides
    frames = np.lib.stride_tricks.as_strided(Xp, X.shape[:-1] + (p1, L),
                                             st[:-1] + (st[-1] * hop, st[-1]), writeable=False)
    S = np.abs(_fft.rfft(frames * stft.win, n=stft.mfft, axis=-1))
    np.square(S, out=S)                                   # = ** 2
    if density:
        scale = np.full(S.shape[-1], 2.0 / (stft.fs * float(np.sum(stft.win ** 2))))
        scale[0] *= 0.5
        if stft.mfft % 2 == 0:
            scale[-1] *= 0.5
        S = S * scale
    if fmax_hz is not None:
        k = int(np.searchsorted(stft.f, fmax_hz, side="right"))
        S = S[..., : max(k, 1)]
    return 10.0 * np.log10(S.max(axis=-1) + _TINY)


def max_psd_db_at(stft: STFTPlan, X: np.ndarray, rows: np.ndarray, slices: np.ndarray
                  ) -> np.ndarray:
    """:func:`max_psd_db` evaluated only at given (row, slice) pairs (same values).

    For the crossing-time spectrogram only the slices near each axle are searched; at low speeds
    (long records) the full curve is mostly wasted work.

    Parameters
    ----------
    stft : STFTPlan — the planned transform (window, hop, mfft)
    X : ndarray (n_positions, n_samples) — conditioned signals (dimensionless)
    rows, slices : int ndarrays of one shape — row and slice index of each value
        (``0 <= slices < ceil(n_samples / hop)``)

    Returns
    -------
    ndarray like rows — ``max_psd_db(stft, X)[rows, slices]``
    """
    X = np.atleast_2d(np.asarray(X, float))
    rows = np.asarray(rows, np.intp)
    slices = np.asarray(slices, np.intp)
    n = X.shape[-1]
    hop, L, mid = stft.hop, stft.m_num, stft.m_num_mid
    # slice p covers padded samples [p hop, p hop + L), i.e. samples p hop - mid + [0, L)
    k = (slices.ravel() * hop - mid)[:, None] + np.arange(L)[None, :]
    inside = (k >= 0) & (k < n)
    if inside.all():  # no frame reaches an end of the record
        frames = X[rows.ravel()[:, None], k]
    else:
        frames = np.where(inside, X[rows.ravel()[:, None], _clip(k, 0, n - 1)], 0.0)
    S = np.abs(_fft.rfft(frames * stft.win, n=stft.mfft, axis=-1)) ** 2
    return (10.0 * np.log10(S.max(axis=-1) + _TINY)).reshape(rows.shape)


def moving_average(c: np.ndarray, k: int) -> np.ndarray:
    """Centred moving average of length k along the last axis; the edges average what exists.

    Parameters
    ----------
    c : ndarray (..., n) — values
    k : int — odd window length in points (k <= 1 returns a copy)

    Returns
    -------
    ndarray (..., n)
    """
    c = np.asarray(c, float)
    if k <= 1:
        return c.copy()
    h = k // 2
    n = c.shape[-1]
    cs = np.concatenate([np.zeros(c.shape[:-1] + (1,)), np.cumsum(c, axis=-1)], axis=-1)
    i = np.arange(n)
    lo = np.maximum(i - h, 0)
    hi = np.minimum(i + h + 1, n)
    return (cs[..., hi] - cs[..., lo]) / (hi - lo)


def runs_above(c: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Maximal runs of consecutive points strictly above a threshold.

    Parameters
    ----------
    c : ndarray (n,) — curve
    threshold : float — same unit as c

    Returns
    -------
    (start, stop) : int arrays — run r covers ``c[start[r]:stop[r]]`` (stop exclusive)
    """
    above = np.concatenate([[False], np.asarray(c) > threshold, [False]])
    d = np.diff(above.astype(np.int8))
    return np.flatnonzero(d == 1), np.flatnonzero(d == -1)


def detect_peaks(c: np.ndarray, threshold: float, prominence: float | None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Axle candidates on a max-PSD curve.

    ``prominence=None`` is the thesis rule: one axle per maximal run above ``threshold``, located
    at the run's maximum. Otherwise every local maximum above ``threshold`` whose topographic
    prominence is at least ``prominence`` (same unit as c, e.g. dB) is an axle, so two axles
    whose runs merge (short bogies, wide windows, noise filling the dip) are still separated.

    Parameters
    ----------
    c : ndarray (n,) — curve (dB)
    threshold : float — height threshold, same unit
    prominence : float or None — minimum prominence, same unit

    Returns
    -------
    (peak, start, stop) : int arrays — index of each axle's maximum and the extent
    ``[start, stop)`` of its region above the threshold (regions of peaks sharing a run are
    split halfway between the peaks)
    """
    starts, stops = runs_above(c, threshold)
    if prominence is None:
        peaks = np.array([a + int(np.argmax(c[a:b])) for a, b in zip(starts, stops)], int)
        return peaks, starts, stops
    # pad with -inf so that maxima on the edges count too
    cp = np.concatenate([[-np.inf], c, [-np.inf]])
    peaks = find_peaks_prominent(cp, height=threshold, prominence=prominence)
    peaks = peaks - 1
    if len(peaks) == 0:
        z = np.zeros(0, int)
        return z, z, z
    run = np.searchsorted(starts, peaks, side="right") - 1
    st = starts[run].copy()
    sp = stops[run].copy()
    same = run[1:] == run[:-1]
    mid = (peaks[1:] + peaks[:-1] + 1) // 2
    sp[:-1] = np.where(same, mid, sp[:-1])
    st[1:] = np.where(same, mid, st[1:])
    return peaks.astype(int), st.astype(int), sp.astype(int)


def peak_decisions(c: np.ndarray, threshold: float, prominence: float | None,
                   margin: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every local maximum of a curve that comes within ``margin`` of being an axle (marginal_peak).

    The local maxima of :func:`detect_peaks` (edges count: the curve is padded with -inf) whose
    height is at least ``threshold - margin``, with their height above the threshold and their
    topographic prominence (as :func:`find_peaks_prominent` computes it; ``inf`` for the highest).

    Parameters
    ----------
    c : ndarray (n,) — curve (dB)
    threshold : float — height threshold of the detection, same unit
    prominence : float or None — prominence threshold (None: the thesis rule, one axle per run;
        the prominences are then not tested and returned as ``inf``)
    margin : float — how far below the height threshold maxima are still reported, same unit

    Returns
    -------
    (peak, above, prom) — indices into c, height minus threshold, prominence
    """
    x = np.concatenate([[-np.inf], np.asarray(c, float), [-np.inf]])
    n = len(x)
    mid = x[1:-1]
    # local maxima as find_peaks_prominent (flat tops: the middle, rounded down), searched only
    # from the rising samples at least threshold - margin high (few; no loop over the curve)
    peaks = []
    for i in (np.flatnonzero((mid > x[:-2]) & (mid >= threshold - margin)) + 1).tolist():
        j = i + 1
        while j < n - 1 and x[j] == x[i]:
            j += 1
        if x[j] < x[i]:
            peaks.append((i + j - 1) // 2)
    pk = np.array(peaks, dtype=np.intp)
    prom = np.full(len(pk), np.inf)
    if prominence is not None:
        for j, p in enumerate(pk.tolist()):
            xp_ = x[p]
            stop_l = np.flatnonzero(~(x[:p] <= xp_))
            lo = stop_l[-1] + 1 if len(stop_l) else 0
            stop_r = np.flatnonzero(~(x[p + 1:] <= xp_))
            hi = p + 1 + stop_r[0] if len(stop_r) else n
            prom[j] = xp_ - max(x[lo:p + 1].min(), x[p:hi].min())
    return pk - 1, x[pk] - threshold, prom


def marginal_decisions(above: np.ndarray, prom: np.ndarray, prominence: float | None,
                       margin: float) -> np.ndarray:
    """Which maxima of :func:`peak_decisions` make the count rest on a marginal peak.

    An accepted maximum (height >= threshold, prominence >= ``prominence``) within ``margin`` of
    either threshold, or a rejected one that misses them by less than ``margin``: a change of
    the curve by ``margin`` (same unit, e.g. dB) would change the axle count. Returns a bool
    array over the maxima.
    """
    p = -np.inf if prominence is None else float(prominence)
    acc = (above >= 0) & (prom >= p)
    near = (above < margin) | (prom - p < margin)
    could = (above >= -margin) & (prom >= p - margin)
    return np.where(acc, near, could)


def triangle_filter(X: np.ndarray, m: int) -> np.ndarray:
    """Triangular smoothing (boxcar of m convolved with itself, length 2m-1, unit gain), 'same' size.

    O(n) with cumulative sums and slices. Parameters: X (n_positions, n_samples); m (int, >= 1)
    half length in samples. Returns an array of X's shape; at the edges missing samples count as
    zeros.
    """
    X = np.atleast_2d(np.asarray(X, float))
    n = X.shape[-1]
    # 'same' boxcar of length m whose extra sample (even m) sits on the left, then one whose extra
    # sample sits on the right: the two passes are centred exactly. Zero padding of 2m per side.
    Z = np.zeros(X.shape[:-1] + (n + 4 * m + 1,))
    np.cumsum(X, axis=-1, out=Z[..., 2 * m + 1: 2 * m + 1 + n])
    Z[..., 2 * m + 1 + n:] = Z[..., 2 * m + n: 2 * m + 1 + n]
    # Z[k] = sum of padded samples < k (padded index = original + 2m)
    a = m // 2                      # first pass: samples i - a .. i - a + m - 1
    i0, i1 = m, n + 3 * m          # first pass evaluated on padded indices [m, n + 3m)
    Y1 = (Z[..., i0 - a + m: i1 - a + m] - Z[..., i0 - a: i1 - a]) / m
    C = np.zeros(Y1.shape[:-1] + (Y1.shape[-1] + 1,))
    np.cumsum(Y1, axis=-1, out=C[..., 1:])
    b = m // 2 - (1 if m % 2 == 0 else 0)   # second pass: samples i - b .. i - b + m - 1
    j = np.arange(2 * m, 2 * m + n) - i0     # output padded indices, relative to Y1's start
    return (C[..., j[0] - b + m: j[-1] - b + m + 1] - C[..., j[0] - b: j[-1] - b + 1]) / m


def block_mean(X: np.ndarray, q: int) -> np.ndarray:
    """Decimate by an integer factor by averaging blocks of q samples (the last partial block dropped).

    For white noise this is an exact decimation (the block means are again white, variance / q);
    a signal whose bandwidth is far below the new Nyquist frequency ``fs / (2 q)`` passes with the
    boxcar gain ``sinc(f q / fs)`` (> 0.99 below ``fs / (10 q)``). Output sample k is centred on
    input sample ``k q + (q - 1) / 2``.

    Parameters
    ----------
    X : ndarray (..., n) — samples
    q : int — decimation factor (>= 1)

    Returns
    -------
    ndarray (..., n // q)
    """
    X = np.asarray(X, float)
    if q <= 1:
        return X
    n = X.shape[-1] // q
    B = X[..., : n * q].reshape(X.shape[:-1] + (n, q))
    if q >= 8 or not X.flags.c_contiguous:
        return B.mean(axis=-1)
    # the mean over a short last axis, as numpy computes it (reduction axis outermost: from
    # the identity 0.0, one block column after the other, then / q), without its slow
    # short-axis loop; bit-identical (tests: q = 2..7, with signed zeros and subnormals)
    out = 0.0 + B[..., 0]
    for j in range(1, q):
        out += B[..., j]
    out /= q
    return out


def local_triangle_peak(X: np.ndarray, rows: np.ndarray, i_c: np.ndarray, m: int, h: int,
                        search: int) -> np.ndarray:
    """Sub-sample peak of the triangle-smoothed signal near given samples, computed only locally.

    For each k: ``F = triangle_filter(X[rows[k]], m)`` (zeros outside the record), its maximum
    within ``i_c[k] ± search``, then the least-squares parabola through ``F[i0-h : i0+h+1]``
    (:func:`parabola_vertex`). Identical to evaluating ``triangle_filter`` on whole rows, at
    the cost of segments of ``2 (search + h + m) + 1`` samples.

    Parameters
    ----------
    X : ndarray (n_rows, n) — signals at the full sampling rate
    rows : int ndarray (k,) — row of each peak
    i_c : int ndarray (k,) — approximate sample index of each peak
    m : int — triangle half length in samples (>= 1)
    h : int — half width of the parabola fit in samples (>= 1)
    search : int — half width of the search for the discrete maximum in samples (>= 0)

    Returns
    -------
    ndarray (k,) — fractional sample index of each peak
    """
    X = np.atleast_2d(np.asarray(X, float))
    rows = np.asarray(rows, int)
    i_c = np.asarray(i_c, int)
    if len(i_c) == 0:
        return np.zeros(0)
    n = X.shape[1]
    i_c = _clip(i_c, 0, n - 1)
    half = search + h + m
    u = np.arange(-half, half + 1)
    idx = i_c[:, None] + u[None, :]
    inside = (idx >= 0) & (idx < n)
    if inside.all():  # no segment reaches an end of the record: the masks below are no-ops
        F = Fs = triangle_filter(X[rows[:, None], idx], m)
    else:
        idx_c = _clip(idx, 0, n - 1)
        seg = np.where(inside, X[rows[:, None], idx_c], 0.0)
        F = triangle_filter(seg, m)
        # beyond the record's ends the whole-row version sees the edge value (clipped indices)
        # and searches the maximum inside the record only
        F = np.take_along_axis(F, idx_c - (i_c[:, None] - half), axis=1)
        Fs = np.where(inside, F, -np.inf)
    c = half
    win = Fs[:, c - search: c + search + 1]
    i0 = c - search + np.argmax(win, axis=1)
    return i_c - half + parabola_vertex(F, i0, h)


def parabola_vertex(Y: np.ndarray, i0: np.ndarray, h: int) -> np.ndarray:
    """Sub-sample peak location: least-squares parabola through ``Y[r, i0[r]-h : i0[r]+h+1]``.

    Parameters
    ----------
    Y : ndarray (n_rows, n) — curves; row r of the result refers to ``Y[r]``
    i0 : int ndarray (n_rows,) — index of the discrete maximum of each row (h <= i0 < n-h is not
        required: indices are clipped at the edges, which only degrades the fit there)
    h : int — half width of the fit in points (>= 1)

    Returns
    -------
    ndarray (n_rows,) — fractional index of the vertex, limited to ``i0 ± h``; ``i0`` itself
    where the fitted parabola is not concave
    """
    Y = np.atleast_2d(Y)
    i0 = np.asarray(i0, int)
    u = np.arange(-h, h + 1)
    idx = _clip(i0[:, None] + u[None, :], 0, Y.shape[-1] - 1)
    return _parabola_vertex_points(np.take_along_axis(Y, idx, axis=-1), i0, u, h)


def parabola_vertex_rows(Y: np.ndarray, rows: np.ndarray, i0: np.ndarray, h: int) -> np.ndarray:
    """``parabola_vertex(Y[rows], i0, h)`` (same values) without copying the rows ``Y[rows]``."""
    Y = np.atleast_2d(Y)
    i0 = np.asarray(i0, int)
    u = np.arange(-h, h + 1)
    idx = _clip(i0[:, None] + u[None, :], 0, Y.shape[-1] - 1)
    return _parabola_vertex_points(Y[np.asarray(rows, np.intp)[:, None], idx], i0, u, h)


def _parabola_vertex_points(y: np.ndarray, i0: np.ndarray, u: np.ndarray, h: int) -> np.ndarray:
    N = 2 * h + 1
    s2 = float((u**2).sum())
    s4 = float((u**4).sum())
    b = (y * u).sum(-1) / s2
    c = ((y * u**2).sum(-1) - s2 / N * y.sum(-1)) / (s4 - s2 * s2 / N)
    with np.errstate(divide="ignore", invalid="ignore"):
        off = np.where(c < 0, -b / (2 * c), 0.0)
    return i0 + _clip(off, -h, h)


def decimation_factor(bandwidth_hz: float, fs: float, window_samples: int,
                      oversample: float = 20.0, min_window: int = 10) -> int:
    """Integer decimation factor that keeps a signal band and a minimum spectrogram window.

    Parameters
    ----------
    bandwidth_hz : float — signal bandwidth in Hz (0 or less: unknown, no decimation)
    fs : float — sampling rate in Hz
    window_samples : int — shortest spectrogram window at fs, samples
    oversample : float — the decimated rate stays at least this many times the bandwidth
    min_window : int — the window keeps at least this many samples after decimation

    Returns
    -------
    int — q >= 1 with ``fs / q >= oversample * bandwidth_hz`` and ``window_samples / q >= min_window``
    """
    if not bandwidth_hz > 0 or not math.isfinite(bandwidth_hz):
        return 1
    q_bw = int(fs / (oversample * bandwidth_hz))
    q_win = int(window_samples // min_window)
    return max(1, min(q_bw, q_win))


def xcorr_lag(a: np.ndarray, b: np.ndarray, lag_lo: int, lag_hi: int) -> tuple[float, float]:
    """Lag (samples) maximising ``r[k] = sum_n a[n] b[n + k]`` over ``lag_lo <= |k| <= lag_hi``.

    FFT correlation; the peak is refined with a 3-point parabola.

    Parameters
    ----------
    a, b : ndarray (n,) — signals (b is a delayed by k samples when k > 0)
    lag_lo, lag_hi : int — admissible lag magnitudes in samples, 0 <= lag_lo <= lag_hi

    Returns
    -------
    (lag, peak) : float lag in samples (sign = direction of delay) and the correlation value
    """
    n = len(a)
    L = xcorr_fft_len(n, lag_hi)
    return xcorr_lag_spectra(_fft.rfft(a, L), _fft.rfft(b, L), L, n, lag_lo, lag_hi)


def xcorr_fft_len(n: int, lag_hi: int) -> int:
    """FFT length for a linear (not circular) correlation of two n-sample signals up to lag_hi."""
    return _fft.next_fast_len(n + int(min(lag_hi, n - 1)) + 1, real=True)


def xcorr_lag_spectra(A: np.ndarray, B: np.ndarray, L: int, n: int, lag_lo: int, lag_hi: int
                      ) -> tuple[float, float]:
    """:func:`xcorr_lag` from precomputed spectra ``A = rfft(a, L)``, ``B = rfft(b, L)``.

    Parameters: A, B (complex ndarray) spectra; L (int) FFT length from :func:`xcorr_fft_len`;
    n (int) signal length in samples; lag_lo, lag_hi (int) admissible lag magnitudes in samples.
    Returns (lag in samples, correlation value) as :func:`xcorr_lag`.
    """
    lag_hi = int(min(lag_hi, n - 1))
    lag_lo = int(min(lag_lo, lag_hi))
    r = _fft.irfft(np.conj(A) * B, L)
    # rk[i] = r[k % L] at lag k = i - lag_hi (k = -lag_hi..lag_hi), -inf where |k| < lag_lo
    if lag_hi < L:
        rk = np.concatenate([r[L - lag_hi:], r[:lag_hi + 1]])
        if lag_lo > 0:
            rk[lag_hi - lag_lo + 1: lag_hi + lag_lo] = -np.inf
    else:  # pragma: no cover - not with xcorr_fft_len
        k = np.arange(-lag_hi, lag_hi + 1)
        rk = np.where(np.abs(k) >= lag_lo, r[k % L], -np.inf)
    j = int(np.argmax(rk))
    lag = float(j - lag_hi)
    if 0 < j < len(rk) - 1 and np.isfinite(rk[j - 1]) and np.isfinite(rk[j + 1]):
        den = rk[j - 1] - 2 * rk[j] + rk[j + 1]
        if den < 0:
            lag += 0.5 * (rk[j - 1] - rk[j + 1]) / den
    return lag, float(rk[j])


def align_mean_db(C: np.ndarray, hop_s: float, delays_s: np.ndarray) -> np.ndarray:
    """Mean in linear power of curves shifted onto the timeline of row 0.

    Parameters
    ----------
    C : ndarray (n_positions, n_slices) — curves in dB, slice p at time p * hop_s
    hop_s : float — time step of the curves in s
    delays_s : ndarray (n_positions,) — time of an event at row j minus its time at row 0, s

    Returns
    -------
    ndarray (n_slices,) — 10 log10 of the mean power of the rows sampled at t + delay_j (linear
    interpolation; outside a row's time span that row contributes its edge value)
    """
    P = 10.0 ** (C / 10.0)
    t = np.arange(C.shape[-1]) * hop_s
    acc = np.zeros(C.shape[-1])
    for j in range(C.shape[0]):
        acc += np.interp(t + delays_s[j], t, P[j])
    return 10.0 * np.log10(acc / C.shape[0] + _TINY)


def fit_constant_speed(T: np.ndarray, x: np.ndarray) -> tuple[float, np.ndarray, float]:
    """Least-squares fit of ``T[i, j] = tau_i + p * x_j`` (one slowness p shared by all axles).

    Parameters
    ----------
    T : ndarray (n_axles, n_positions) — crossing times in s (NaN = missing)
    x : ndarray (n_positions,) — positions along the track in m

    Returns
    -------
    (p, tau, rms) : slowness in s/m (sign = direction: p > 0 means increasing x), axle times tau_i
    at x = 0 in s, rms residual in s
    """
    T = np.asarray(T, float)
    ok = np.isfinite(T)
    X = np.asarray(x)[None, :]       # broadcast against T (same values as np.broadcast_to)
    cnt = ok.sum(1)
    use = cnt >= 2
    xm = np.where(ok, X, 0).sum(1) / np.maximum(cnt, 1)
    tm = np.where(ok, T, 0).sum(1) / np.maximum(cnt, 1)
    dx = np.where(ok & use[:, None], X - xm[:, None], 0)
    dt = np.where(ok & use[:, None], T - tm[:, None], 0)
    sxx = (dx * dx).sum()
    p = float((dx * dt).sum() / sxx) if sxx > 0 else float("nan")
    tau = tm - p * xm
    res = np.where(ok, T - tau[:, None] - p * X, 0)
    dof = max(int(ok.sum()) - len(tau) - 1, 1)
    return p, tau, float(np.sqrt((res**2).sum() / dof))


def axle_slownesses(T: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Each axle's own slowness: :func:`fit_constant_speed` of every row alone, vectorised.

    Parameters
    ----------
    T : ndarray (n_axles, n_positions) — crossing times in s (NaN = missing)
    x : ndarray (n_positions,) — positions along the track in m

    Returns
    -------
    ndarray (n_axles,) — slowness in s/m of the line through each row's finite times (NaN with
    fewer than two of them or a single distinct position)
    """
    T = np.asarray(T, float)
    ok = np.isfinite(T)
    X = np.asarray(x, float)[None, :]   # broadcast against T (same values as np.broadcast_to)
    cnt = ok.sum(1)
    den = np.maximum(cnt, 1)
    xm = np.where(ok, X, 0).sum(1) / den
    tm = np.where(ok, T, 0).sum(1) / den
    use = ok & (cnt >= 2)[:, None]
    dx = np.where(use, X - xm[:, None], 0)
    dt = np.where(use, T - tm[:, None], 0)
    sxx = (dx * dx).sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(sxx > 0, (dx * dt).sum(1) / np.where(sxx > 0, sxx, 1.0), np.nan)


def fit_accelerating(T: np.ndarray, x: np.ndarray, direction: int
                     ) -> tuple[float, float, float, np.ndarray, float]:
    """Least-squares fit of constant acceleration: ``dir * x_j = c + v0 t + a t^2 / 2 - d_i``.

    The train's front travels ``s(t) = c + v0 t + a t²/2``; axle i sits ``d_i`` behind the front
    (``d_0 = 0``). Each crossing (axle i at position j at time ``T[i, j]``) is one equation.

    Parameters
    ----------
    T : ndarray (n_axles, n_positions) — crossing times in s (NaN = missing)
    x : ndarray (n_positions,) — positions in m
    direction : int — +1 or -1

    Returns
    -------
    (v0, a, a_se, d, rms) : speed at t = 0 in m/s, acceleration in m/s², its standard error,
    axle offsets behind the first axle d (n_axles,) in m, rms residual in m
    """
    # Solved by eliminating each axle's intercept (Frisch–Waugh–Lovell): demeaned within each
    # axle, only (v0, a) remain — the same estimates and covariance as the full least squares
    # with one column per axle offset, in O(n_obs) instead of an (n_obs x n_axles) lstsq.
    T = np.asarray(T, float)
    na, npos = T.shape
    ok = np.isfinite(T)
    cnt = ok.sum(1)
    y = np.where(ok, direction * np.asarray(x, float)[None, :], 0.0)
    t = np.where(ok, T, 0.0)
    t2 = 0.5 * t * t
    den = np.maximum(cnt, 1)
    my, mt, mt2 = y.sum(1) / den, t.sum(1) / den, t2.sum(1) / den
    Y = np.where(ok, y - my[:, None], 0.0)
    Z1 = np.where(ok, t - mt[:, None], 0.0)
    Z2 = np.where(ok, t2 - mt2[:, None], 0.0)
    g12 = (Z1 * Z2).sum()
    G = np.array([[(Z1 * Z1).sum(), g12], [g12, (Z2 * Z2).sum()]])
    r = np.array([(Z1 * Y).sum(), (Z2 * Y).sum()])
    try:
        Ginv = np.linalg.inv(G)
        v0, a = Ginv @ r
    except np.linalg.LinAlgError:
        Ginv = None
        (v0, a), *_ = np.linalg.lstsq(G, r, rcond=None)
    res = np.where(ok, Y - v0 * Z1 - a * Z2, 0.0)
    n_obs = int(cnt.sum())
    n_par = int((cnt > 0).sum()) + 2
    dof = n_obs - n_par
    rms = float(np.sqrt((res**2).sum() / dof)) if dof > 0 else 0.0
    a_se = float("inf")
    if dof > 0 and Ginv is not None:
        a_se = float(np.sqrt(max(Ginv[1, 1], 0.0)) * rms)
    b = my - v0 * mt - a * mt2                  # intercept of each axle: c - d_i
    d = np.where(cnt > 0, b[0] - b, np.nan)
    d[0] = 0.0
    return float(v0), float(a), a_se, d, rms


def group_vehicles(spacing_m: np.ndarray, bogie_max_m: float = 3.5,
                   alone_penalty_m: tuple[float, float, float] = (40.0, 20.0, 10.0)
                   ) -> list[tuple[int, int]]:
    """Group axles into vehicles from the axle spacing pattern.

    1. Consecutive axles closer than ``bogie_max_m`` form a running-gear unit (a bogie, or a
       block of bogies such as a b-b-b locomotive); other axles are single-axle units.
    2. Units are partitioned into vehicles of one or two units by dynamic programming that
       maximises ``sum(gaps inside vehicles) - sum(gaps between vehicles)`` minus a penalty for
       a vehicle made of one unit of 1, 2 or 3 axles (``alone_penalty_m``; none for >= 4 axles):
       inside a vehicle the bogie/axle gap is long, couplings are short.

    Parameters
    ----------
    spacing_m : ndarray (n_axles - 1,) — distances between consecutive axles in m
    bogie_max_m : float — largest axle distance inside a bogie, m
    alone_penalty_m : (float, float, float) — penalties in m for lone units of 1, 2, 3 axles

    Returns
    -------
    list of (first_axle_index, axle_count) — 0-based first axle of each vehicle
    """
    s = np.asarray(spacing_m, float)
    n_ax = len(s) + 1
    # units
    starts = [0] + [i + 1 for i in range(len(s)) if not s[i] <= bogie_max_m]
    counts = [b - a for a, b in zip(starts, starts[1:] + [n_ax])]
    gaps = [float(s[st - 1]) for st in starts[1:]]  # gap before unit k (k >= 1)
    nu = len(starts)

    def alone(k: int) -> float:
        c = counts[k]
        return alone_penalty_m[c - 1] if c <= 3 else 0.0

    # best[k] = best score for units[:k]; a gap between two vehicles counts negatively
    best = [0.0] + [-np.inf] * nu
    choice = [0] * (nu + 1)
    for k in range(1, nu + 1):
        # last vehicle = unit k-1 alone
        cand = best[k - 1] - alone(k - 1) - (gaps[k - 2] if k >= 2 else 0.0)
        best[k], choice[k] = cand, 1
        if k >= 2:  # last vehicle = units k-2, k-1
            cand = best[k - 2] + gaps[k - 2] - (gaps[k - 3] if k >= 3 else 0.0)
            if cand > best[k]:
                best[k], choice[k] = cand, 2
    out = []
    k = nu
    while k > 0:
        c = choice[k]
        first = starts[k - c]
        out.append((first, sum(counts[k - c:k])))
        k -= c
    return out[::-1]


# ----------------------------------------------------------------------------- model-based resolution
def signal_bandwidth_hz(x: np.ndarray, fs: float, q: float = 0.99) -> float:
    """Frequency below which a fraction ``q`` of the signal's excess power lies, in Hz.

    Only the power above five times the white-noise level (mean power of the upper half of the
    spectrum; an exponential periodogram bin of pure noise exceeds it with probability 0.7 %)
    enters the cumulative sum, so additive white noise hardly moves the estimate.

    Parameters
    ----------
    x : ndarray (n,) — signal (any unit; the median is removed)
    fs : float — sampling rate in Hz
    q : float — energy fraction in (0, 1)

    Returns
    -------
    float — bandwidth in Hz (0 for a flat signal)
    """
    x = np.asarray(x, float)
    x = x - median_last(x.reshape(-1))
    S = np.abs(_fft.rfft(x)) ** 2
    return power_bandwidth_hz(S, _fft.rfftfreq(len(x), 1.0 / fs), q)


def power_bandwidth_hz(S: np.ndarray, f: np.ndarray, q: float = 0.99) -> float:
    """:func:`signal_bandwidth_hz` from a power spectrum ``S`` (any scale) on frequencies ``f`` (Hz).

    The white-noise level is the mean of the upper half of ``S``; returns the bandwidth in Hz
    (0 when no bin stands above five times that level).
    """
    S = np.asarray(S, float)
    floor = 5.0 * float(np.mean(S[len(S) // 2:])) if len(S) > 8 else 0.0
    E = np.maximum(S - floor, 0.0)
    tot = E.sum()
    if tot <= 0:
        return 0.0
    return float(f[min(int(np.searchsorted(np.cumsum(E) / tot, q)), len(f) - 1)])


def boef_pulse(t: np.ndarray, w: float) -> np.ndarray:
    """Quasi-static beam-on-elastic-foundation influence shape ``e^-|s| (cos s + sin |s|)``, s = t / w.

    Parameters: t (ndarray) time in s; w (float, > 0) characteristic time 1 / (beta V) in s.
    Returns an array like t, peak 1 at t = 0.
    """
    s = np.abs(t) / w
    return np.exp(-s) * (np.cos(s) + np.sin(s))


def pulse_template(w: float, fc_hz: float | None, fs: float, half_s: float, oversample: int = 8
                   ) -> tuple[np.ndarray, np.ndarray]:
    """One-axle pulse: BOEF shape (``w`` s) through a zero-phase 4th-order Butterworth at ``fc_hz``.

    Parameters
    ----------
    w : float — BOEF characteristic time in s
    fc_hz : float or None — cut frequency of the observed bandwidth, Hz (None: no filter)
    fs : float — sampling rate of the signal in Hz (the template is ``oversample`` times finer)
    half_s : float — half length of the template in s
    oversample : int — grid refinement factor

    Returns
    -------
    (t, g) : template times in s (centred on 0) and shape with peak 1 (zero-phase: peak at t = 0)
    """
    # lazy: start-up (scipy.signal)
    from scipy.signal import butter, sosfiltfilt

    fo = fs * oversample
    t = np.arange(-int(half_s * fo), int(half_s * fo) + 1) / fo
    g = boef_pulse(t, w)
    if fc_hz is not None and fc_hz < 0.45 * fo:
        sos = butter(4, fc_hz, fs=fo, output="sos")
        g = sosfiltfilt(sos, g)
    return t, g / np.abs(g).max()


def _pulse_matrix(tt: np.ndarray, tau: np.ndarray, tg: np.ndarray, g: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(tt - ti, tg, g, left=0.0, right=0.0) for ti in tau], axis=1)


def fit_pulse_train(y: np.ndarray, tt: np.ndarray, tau0: np.ndarray, w0: float, fc0: float | None,
                    fs: float, fit_shape: bool = True, max_shift_s: float | None = None
                    ) -> tuple[np.ndarray, np.ndarray, float, float | None, float]:
    """Least-squares fit of ``y(t) = sum_i a_i g(t - tau_i; w, fc)`` (variable projection on a_i).

    Parameters
    ----------
    y : ndarray (n,) — signal samples
    tt : ndarray (n,) — their times in s
    tau0 : ndarray (k,) — initial pulse times in s
    w0 : float — initial BOEF characteristic time in s
    fc0 : float or None — initial cut frequency in Hz (None: unfiltered shape, not fitted)
    fs : float — sampling rate in Hz
    fit_shape : bool — also fit w and fc (else they stay fixed)
    max_shift_s : float or None — bound on |tau - tau0| in s

    Returns
    -------
    (tau, a, w, fc, rss) : fitted times (s), amplitudes, shape parameters and residual sum of squares
    """
    # lazy: start-up (scipy.optimize)
    from scipy.optimize import least_squares

    tau0 = np.asarray(tau0, float)
    k = len(tau0)
    half = 6.0 * w0 + (4.0 / fc0 if fc0 else 0.0)
    use_fc = fc0 is not None

    def unpack(p):
        tau = p[:k]
        if fit_shape:
            w = float(np.exp(p[k]))
            fc = float(np.exp(p[k + 1])) if use_fc else None
        else:
            w, fc = w0, fc0
        return tau, w, fc

    fixed = None if fit_shape else pulse_template(w0, fc0, fs, half)

    def resid(p):
        tau, w, fc = unpack(p)
        tg, g = fixed if fixed is not None else pulse_template(w, fc, fs, half)
        M = _pulse_matrix(tt, tau, tg, g)
        a, *_ = np.linalg.lstsq(M, y, rcond=None)
        return M @ a - y

    p0 = list(tau0)
    lo = list(tau0 - (max_shift_s if max_shift_s else np.inf))
    hi = list(tau0 + (max_shift_s if max_shift_s else np.inf))
    if fit_shape:
        p0.append(math.log(w0)); lo.append(math.log(w0 / 4)); hi.append(math.log(w0 * 4))
        if use_fc:
            p0.append(math.log(fc0)); lo.append(math.log(fc0 / 3)); hi.append(math.log(fc0 * 3))
    p0 = np.clip(np.array(p0), np.array(lo) + 1e-12, np.array(hi) - 1e-12)
    sol = least_squares(resid, p0, bounds=(lo, hi), x_scale="jac", max_nfev=200)
    tau, w, fc = unpack(sol.x)
    tg, g = pulse_template(w, fc, fs, half)
    M = _pulse_matrix(tt, tau, tg, g)
    a, *_ = np.linalg.lstsq(M, y, rcond=None)
    r = M @ a - y
    return tau, a, w, fc, float(r @ r)


def resolve_pulses(y: np.ndarray, tt: np.ndarray, w0: float, fc0: float | None, fs: float,
                   noise_var: float, max_pulses: int, min_gain: float = 0.3,
                   min_amp_ratio: float = 0.3, min_sep_s: float = 0.0
                   ) -> tuple[np.ndarray, float, float | None]:
    """Count and time the pulses of ``y`` by greedy superposition fits (model order selection).

    Pulses are added one at a time at the largest positive residual, all times and the shape are
    refitted, and a new pulse is kept only if it removes at least ``min_gain`` of the residual
    power, the gain is significant against the noise (> 25 noise variances), every amplitude is at
    least ``min_amp_ratio`` of the largest and pulses are at least ``min_sep_s`` apart.

    Parameters
    ----------
    y : ndarray (n,) — signal (positive pulses)
    tt : ndarray (n,) — sample times in s
    w0 : float — initial BOEF characteristic time in s
    fc0 : float or None — initial observed bandwidth in Hz
    fs : float — sampling rate in Hz
    noise_var : float — variance of the white noise on y
    max_pulses : int — upper bound of the count
    min_gain, min_amp_ratio, min_sep_s : acceptance rules (fraction, fraction, s)

    Returns
    -------
    (tau, w, fc) : sorted pulse times in s, fitted shape parameters
    """
    # counting with the initial shape fixed (a free shape would widen one pulse over two merged
    # axles); candidates for a new pulse: the largest residual, or splitting an existing pulse
    tau = np.array([tt[int(np.argmax(y))]])
    tau, a, w, fc, rss = fit_pulse_train(y, tt, tau, w0, fc0, fs, fit_shape=False)
    half = 6.0 * w0 + (4.0 / fc0 if fc0 else 0.0)
    tg, g = pulse_template(w0, fc0, fs, half)
    split = max(min_sep_s, w0)
    while len(tau) < max_pulses:
        r = y - _pulse_matrix(tt, tau, tg, g) @ a
        cands = [np.append(tau, tt[int(np.argmax(r))])]
        for i in range(len(tau)):
            cands.append(np.concatenate([np.delete(tau, i), [tau[i] - split / 2, tau[i] + split / 2]]))
        best = None
        for c in cands:
            t2, a2, _, _, rss2 = fit_pulse_train(y, tt, c, w0, fc0, fs, fit_shape=False)
            if best is None or rss2 < best[2]:
                best = (t2, a2, rss2)
        t2, a2, rss2 = best
        o = np.argsort(t2)
        t2, a2 = t2[o], a2[o]
        ok = (rss - rss2 > min_gain * rss and rss - rss2 > 25.0 * noise_var
              and a2.min() >= min_amp_ratio * a2.max()
              and (len(t2) < 2 or np.diff(t2).min() >= min_sep_s))
        if not ok:
            break
        tau, a, rss = t2, a2, rss2
    tau, a, w, fc, rss = fit_pulse_train(y, tt, tau, w0, fc0, fs, fit_shape=True)
    o = np.argsort(tau)
    return tau[o], w, fc


# ----------------------------------------------------------------------------- model-based crossing times
def interp_table(xi0: float, dxi: float, G: np.ndarray, xi: np.ndarray, *more: np.ndarray
                 ) -> np.ndarray | tuple[np.ndarray, ...]:
    """Linear interpolation of row-wise tabulated functions, zero outside the grid.

    Parameters
    ----------
    xi0, dxi : float — first grid point and grid step (m)
    G : ndarray (n_rows, m) — tabulated values of each row
    xi : ndarray (n_rows, ...) — evaluation points of each row (m)
    *more : ndarray (n_rows, m) — further tables on the same grid, interpolated at the same points
        (the indices are computed once)

    Returns
    -------
    ndarray like xi — ``G[r](xi[r, ...])``, 0 where xi lies outside ``[xi0, xi0 + (m-1) dxi]``;
    a tuple (one array per table) when ``more`` is given
    """
    G = np.asarray(G, float)
    m = G.shape[-1]
    p = (np.asarray(xi, float) - xi0) / dxi
    i0 = np.floor(p)
    inside = (i0 >= 0) & (i0 < m - 1)
    i0 = _clip(i0, 0, m - 2).astype(np.intp)
    w = np.where(inside, p - i0, 0.0)
    w1 = np.where(inside, 1.0 - w, 0.0)
    shp = xi.shape
    rows = np.arange(G.shape[0]).reshape((-1,) + (1,) * (len(shp) - 1))
    flat = (rows * m + i0).ravel()
    out = []
    for H in (G,) + more:
        Hf = np.asarray(H, float).ravel()
        out.append(Hf[flat].reshape(shp) * w1 + Hf[flat + 1].reshape(shp) * w)
    return out[0] if not more else tuple(out)


def axle_clusters(T: np.ndarray, speeds: np.ndarray, halfwidth_m: float) -> list[np.ndarray]:
    """Groups of consecutive axles whose model windows overlap.

    Axles ``i`` and ``i + 1`` belong to one cluster when their distance (time difference at the
    first finite position times the slower speed) is below ``2 halfwidth_m``; clusters further
    apart than that are independent least-squares problems (templates are zero beyond
    ``halfwidth_m``).

    Parameters
    ----------
    T : ndarray (n_axles, n_rows) — crossing times in s, axles in passage order
    speeds : ndarray (n_axles,) — axle speeds in m/s
    halfwidth_m : float — template half width in m

    Returns
    -------
    list of int arrays — axle indices of each cluster, in order
    """
    na = T.shape[0]
    if na == 0:
        return []
    ok = np.isfinite(T)
    t = np.where(ok, T, 0.0).sum(1) / ok.sum(1)        # mean of the finite times (nanmean)
    gap = np.abs(np.diff(t)) * np.minimum(speeds[1:], speeds[:-1])
    cuts = [0] + (np.flatnonzero(gap >= 2.0 * halfwidth_m) + 1).tolist() + [na]
    return [np.arange(a, b) for a, b in zip(cuts[:-1], cuts[1:])]


def _fit_setup(Y, t0: float, dt: float, T0, speeds, halfwidth_m: float,
               max_step_s: float | None):
    """Common start of both fit implementations: (T, v, info, y, tt, max_step_s).

    ``y`` is None (nothing to fit: no axle or no sample) with ``T`` = a copy of ``T0``.
    """
    Y = np.atleast_2d(np.asarray(Y, float))
    T = np.array(T0, float, copy=True)
    nr, n = Y.shape
    na = T.shape[0]
    v = np.asarray(speeds, float).reshape(na, -1)
    if v.shape != (na, nr):
        v = np.broadcast_to(v, (na, nr))
    info: dict = {"iterations": 0, "rss0": np.zeros(nr), "rss": np.zeros(nr),
                  "amplitudes": np.zeros((na, nr))}
    if na == 0 or n == 0:
        return T, v, info, None, None, max_step_s
    y, tt = _fit_windows(Y, t0, dt, T, v, halfwidth_m)
    info["window_samples"] = y.shape[1]
    if max_step_s is None:
        max_step_s = 0.25 * float(np.min(halfwidth_m / v))
    return T, v, info, y, tt, max_step_s


def _fit_windows(Y: np.ndarray, t0: float, dt: float, T: np.ndarray, v: np.ndarray,
                 halfwidth_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Samples and times of the fitted window of every row (shared by both fit implementations).

    Parameters: Y (n_rows, n) signals; t0, dt (s) time of sample 0 and interval; T (n_axles,
    n_rows) initial times in s; v (n_axles, n_rows) speeds in m/s; halfwidth_m (m) template half
    width. Returns ``(y, tt)``, both (n_rows, nw): the samples from the first axle's time minus the
    half width to the last axle's time plus it (one common length nw, shifted inside the record).
    """
    nr, n = Y.shape
    hw_s = halfwidth_m / v
    lo = np.min(T - hw_s, axis=0)
    hi = np.max(T + hw_s, axis=0)
    s0 = _clip(np.floor((lo - t0) / dt).astype(int), 0, n - 1)
    s1 = _clip(np.ceil((hi - t0) / dt).astype(int) + 1, 1, n)
    nw = int(np.max(s1 - s0))
    s0 = np.clip(np.minimum(s0, n - nw), 0, None)
    nw = min(nw, n)
    k = s0[:, None] + np.arange(nw)[None, :]                       # (nr, nw)
    return Y[np.arange(nr)[:, None], k], t0 + k * dt


def fit_crossing_times(Y: np.ndarray, t0: float, dt: float, T0: np.ndarray, speeds: np.ndarray,
                       xi0: float, dxi: float, G: np.ndarray, dG: np.ndarray, halfwidth_m: float,
                       iterations: int = 8, tol_s: float = 1e-5, max_step_s: float | None = None,
                       template_rows: np.ndarray | None = None, backend: str = "auto"
                       ) -> tuple[np.ndarray, dict]:
    """Gauss–Newton fit of the crossing times of a superposition of single-load responses.

    Row ``j`` (one sensor position) is modelled, near the axles of one cluster, as
    ``y_j(t) = c_j + sum_i a_ij G_j(v_i (t - T_ij))`` with the template ``G_j`` (the response of
    that position to one load, against the load's position past the sensor, m), a free offset
    ``c_j`` and free amplitudes ``a_ij`` (linear, eliminated by variable projection) and the
    crossing times ``T_ij`` as nonlinear parameters. Normal equations with column scaling per
    row; a step that does not lower a row's residual is halved (up to 3 times) and otherwise not
    taken. The iterations are common to all rows: they stop when every row's step is below
    ``tol_s``, when every taken step is, or when no row improved.

    Two implementations with the same results (to rounding): a numba loop over rows
    (``backend="numba"``, compiled once and cached on disk; ~10-20x faster on FDA's problems of
    a few axles and ~100-300 samples) and the batched numpy reference
    :func:`fit_crossing_times_numpy` (``backend="numpy"``). ``"auto"``: numba whenever it is
    importable. The choice must not depend on the history of the process (e.g. on how many
    passages it analyzed before): the two agree only to rounding, and a batch must give the
    same bytes in one process, in a pool and on Dask. Importing numba and loading the cached
    machine code costs ~0.4 s once per process.

    Parameters
    ----------
    Y : ndarray (n_rows, n) — uniformly sampled signals (any unit, one row per position)
    t0, dt : float — time of sample 0 and sample interval, s
    T0 : ndarray (n_axles, n_rows) — initial crossing times in s (finite)
    speeds : ndarray (n_axles,) or (n_axles, n_rows) — axle speeds in m/s (> 0); per row when
        independent clusters of axles are batched as rows
    xi0, dxi : float — template grid (m)
    G, dG : ndarray (n_templates, m) — templates and their derivatives along xi (per m); zero
        beyond ``halfwidth_m``; one per row unless ``template_rows`` is given
    halfwidth_m : float — template support half width, m (sets the fitted sample windows)
    iterations : int — maximum Gauss–Newton iterations
    tol_s : float — stop when every step is below this, s
    max_step_s : float or None — bound of one step per time, s (None: a quarter of the window)
    template_rows : int ndarray (n_rows,) or None — template of each row (None: row r uses G[r])
    backend : str — "auto", "numba" or "numpy"

    Returns
    -------
    (T, info) — fitted times (n_axles, n_rows) in s; info with ``iterations``, ``rss0``, ``rss``
    (per row residual sums of squares before and after) and ``amplitudes`` (n_axles, n_rows)
    """
    if backend not in ("auto", "numba", "numpy"):
        raise ValueError(f"{backend=} must be 'auto', 'numba' or 'numpy'")
    kernel = None if backend == "numpy" else _gn_kernel(required=backend == "numba")
    if kernel is None:
        if template_rows is not None:
            G, dG = np.asarray(G)[template_rows], np.asarray(dG)[template_rows]
        return fit_crossing_times_numpy(Y, t0, dt, T0, speeds, xi0, dxi, G, dG, halfwidth_m,
                                        iterations=iterations, tol_s=tol_s, max_step_s=max_step_s)
    T, v, info, y, tt, max_step_s = _fit_setup(Y, t0, dt, T0, speeds, halfwidth_m, max_step_s)
    if y is None:
        return T, info
    nr, na = y.shape[0], T.shape[0]
    rows = (np.arange(nr) if template_rows is None else np.asarray(template_rows)).astype(np.int64)
    Tr = np.ascontiguousarray(T.T)
    C = np.zeros((nr, 1 + na))
    rss0, rss = np.zeros(nr), np.zeros(nr)
    args = (np.ascontiguousarray(y), np.ascontiguousarray(tt), Tr, np.ascontiguousarray(v.T),
            np.ascontiguousarray(G, dtype=float), np.ascontiguousarray(dG, dtype=float), rows,
            float(xi0), float(dxi), int(iterations), float(tol_s), float(max_step_s), C, rss0,
            rss)
    with _light_blas_check(kernel):
        _load_for(kernel, args)
        it = kernel(*args)
    info.update(iterations=int(it), rss0=rss0, rss=rss, amplitudes=C[:, 1:].T.copy())
    return Tr.T.copy(), info


def _gn_eval_row(y, tt, Tr, vr, Gr, dGr, xi0, dxi, A, D, M, Nm, b, c, r):  # pragma: no cover
    """One row of :func:`fit_crossing_times`: design at times Tr, linear fit; returns the rss.

    Fills A, D (na, nw) (templates and d/dT per axle), c (1 + na) (offset, amplitudes) and r (nw)
    (residual); M (>= 1 + na, nw), Nm (>= 1 + na, >= 1 + na), b (>= 1 + na) are work arrays
    (design columns stored as rows: contiguous dot products). Plain loops, compiled by numba
    (:func:`_gn_kernel`).
    """
    na, nw = A.shape
    m = Gr.shape[0]
    p = na + 1
    for s in range(nw):
        M[0, s] = 1.0
    for i in range(na):
        for s in range(nw):
            xi = vr[i] * (tt[s] - Tr[i])
            q = (xi - xi0) / dxi
            f = np.floor(q)
            if f >= 0 and f < m - 1:
                k = int(f)
                w = q - f
                A[i, s] = Gr[k] * (1.0 - w) + Gr[k + 1] * w
                D[i, s] = -vr[i] * (dGr[k] * (1.0 - w) + dGr[k + 1] * w)
            else:
                A[i, s] = 0.0
                D[i, s] = 0.0
            M[i + 1, s] = A[i, s]
    _gn_solve(M, y, Nm, b, c, p)
    rss = 0.0
    for s in range(nw):
        r[s] = y[s] - c[0]
    for j in range(1, p):
        cj = c[j]
        for s in range(nw):
            r[s] -= M[j, s] * cj
    for s in range(nw):
        rss += r[s] * r[s]
    return rss


def _gn_solve(M, y, Nm, b, c, p):  # pragma: no cover
    """Least squares ``M[:p].T c = y`` by column-scaled normal equations (+1e-12 ridge); fills c.

    Nm (>= p, >= p) and b (>= p) are work arrays; the p x p system is solved in place by Gaussian
    elimination with partial pivoting (as LAPACK's gesv behind ``np.linalg.solve``).
    """
    nw = M.shape[1]
    for j in range(p):
        for k in range(j, p):
            acc = 0.0
            for s in range(nw):
                acc += M[j, s] * M[k, s]
            Nm[j, k] = acc
            Nm[k, j] = acc
        acc = 0.0
        for s in range(nw):
            acc += M[j, s] * y[s]
        b[j] = acc
    for j in range(p):             # column norms (diagonal before scaling) kept in c
        c[j] = math.sqrt(Nm[j, j]) if Nm[j, j] > 0 else 1.0
    for j in range(p):
        for k in range(p):
            Nm[j, k] = Nm[j, k] / (c[j] * c[k])
        Nm[j, j] += 1e-12
        b[j] = b[j] / c[j]
    for j in range(p):             # forward elimination
        piv = j
        big = abs(Nm[j, j])
        for k in range(j + 1, p):
            if abs(Nm[k, j]) > big:
                big = abs(Nm[k, j])
                piv = k
        if piv != j:
            for k in range(p):
                tmp = Nm[j, k]
                Nm[j, k] = Nm[piv, k]
                Nm[piv, k] = tmp
            tmp = b[j]
            b[j] = b[piv]
            b[piv] = tmp
        for k in range(j + 1, p):
            f = Nm[k, j] / Nm[j, j]
            if f != 0.0:
                for l2 in range(j, p):
                    Nm[k, l2] -= f * Nm[j, l2]
                b[k] -= f * b[j]
    for j in range(p - 1, -1, -1):  # back substitution, then undo the column scaling
        acc = b[j]
        for k in range(j + 1, p):
            acc -= Nm[j, k] * b[k]
        b[j] = acc / Nm[j, j]
    for j in range(p):
        c[j] = b[j] / c[j]


def _gn_rows(y, tt, T, V, G, dG, rows, xi0, dxi, iterations, tol_s, max_step_s,
             C, rss0, rss):  # pragma: no cover
    """The Gauss–Newton iterations of :func:`fit_crossing_times` over all rows (numba-compiled).

    y, tt (nr, nw) window samples and times; T (nr, na) times, updated in place; V (nr, na)
    speeds; G, dG (n_templates, m) and rows (nr,) the template of each row; C (nr, 1 + na),
    rss0, rss (nr,) outputs. Returns the number of iterations (as the numpy reference counts).
    """
    nr, nw = y.shape
    na = T.shape[1]
    p_lin = 1 + na
    p = 1 + 2 * na
    A = np.zeros((nr, na, nw))
    D = np.zeros((nr, na, nw))
    R = np.zeros((nr, nw))
    M = np.zeros((p, nw))
    Nm = np.zeros((p, p))
    b = np.zeros(p)
    At = np.zeros((na, nw))
    Dt = np.zeros((na, nw))
    ct = np.zeros(p_lin)
    rt = np.zeros(nw)
    Tt = np.zeros(na)
    step = np.zeros((nr, na))
    cs = np.zeros(p)
    for j in range(nr):
        rss[j] = _gn_eval_row(y[j], tt[j], T[j], V[j], G[rows[j]], dG[rows[j]], xi0, dxi,
                              A[j], D[j], M, Nm, b, C[j], R[j])
        rss0[j] = rss[j]
    it = 0
    for it in range(1, iterations + 1):
        smax = 0.0
        for j in range(nr):
            for s in range(nw):
                M[0, s] = 1.0
            for i in range(na):
                ai = C[j, 1 + i]
                for s in range(nw):
                    M[1 + i, s] = A[j, i, s]
                    M[p_lin + i, s] = D[j, i, s] * ai
            _gn_solve(M, R[j], Nm, b, cs, p)
            for i in range(na):
                st = min(max(cs[p_lin + i], -max_step_s), max_step_s)
                step[j, i] = st
                smax = max(smax, abs(st))
        if smax < tol_s:
            break
        taken_max = 0.0
        n_fail = 0
        for j in range(nr):
            h = 1.0
            ok = False
            for _ in range(4):
                for i in range(na):
                    Tt[i] = T[j, i] + step[j, i] * h
                rst = _gn_eval_row(y[j], tt[j], Tt, V[j], G[rows[j]], dG[rows[j]], xi0, dxi,
                                   At, Dt, M, Nm, b, ct, rt)
                if rst < rss[j]:
                    ok = True
                    rss[j] = rst
                    for i in range(na):
                        T[j, i] = Tt[i]
                        taken_max = max(taken_max, abs(step[j, i] * h))
                    A[j] = At
                    D[j] = Dt
                    C[j] = ct
                    R[j] = rt
                    break
                h *= 0.5
            if not ok:
                n_fail += 1
        if taken_max < tol_s or n_fail == nr:
            break
    return it


_GN_KERNEL: list = []


def _gn_kernel(required: bool = False):
    """The numba-compiled :func:`_gn_rows` (compiled on first use, cached on disk), or None.

    None when numba cannot be imported (then ``required`` raises ImportError).
    """
    if _GN_KERNEL:
        return _GN_KERNEL[0]
    try:
        # lazy: start-up (numba)
        import numba
    except ImportError:
        if required:
            raise
        return None
    g = globals()
    # reassociation only (vectorised dot products; no assumption about NaN or inf)
    jit = numba.njit(cache=True, fastmath={"reassoc", "contract"})
    # the helpers are looked up as globals when _gn_rows compiles: swap in their compiled forms
    g["_gn_solve"] = jit(_gn_solve_py)
    g["_gn_eval_row"] = jit(_gn_eval_row_py)
    kernel = jit(_gn_rows)
    _light_cache_load(kernel)
    _GN_KERNEL.append(kernel)
    return _GN_KERNEL[0]


def _load_for(dispatcher, args: tuple) -> None:
    """Before the first call of ``dispatcher`` in a process: load (or compile) it for the
    signature of ``args`` by ``dispatcher.compile(signature)``, the signature written out here.

    The first call through the dispatcher would first initialise numba's extension entry points
    (an ``importlib.metadata`` scan of every installed distribution) and type each argument in
    Python (``typeof``); ~0.04-0.05 s CPU of a warm ``railrec analyze`` (issue 17). The
    signature is the one ``typeof`` gives (C-contiguous, writeable, aligned float64/int64
    arrays, Python floats and ints); for any other argument nothing is done here and the call
    types its arguments as usual. The same machine code is loaded either way.
    """
    if getattr(dispatcher, "signatures", None) or not hasattr(dispatcher, "compile"):
        return
    try:  # lazy: start-up (numba is imported by the caller, _gn_kernel)
        from numba.core import types
    except ImportError:
        return
    sig = []
    for a in args:
        if isinstance(a, np.ndarray):
            f = a.flags
            if not (f.c_contiguous and f.writeable and f.aligned) \
                    or a.dtype not in (np.dtype(np.float64), np.dtype(np.int64)):
                return
            sig.append(types.Array(types.float64 if a.dtype == np.float64 else types.int64,
                                   a.ndim, "C"))
        elif type(a) is float:
            sig.append(types.float64)
        elif type(a) is int:
            sig.append(types.int64)
        else:
            return
    dispatcher.compile(tuple(sig))


def _light_cache_load(dispatcher) -> None:
    """Load ``dispatcher``'s machine code from numba's cache without refreshing the target context
    (issue 17: FDA's step of a warm ``railrec analyze`` 0.355 -> 0.123 s CPU, load 11-15; the
    refresh alone 0.65 s CPU when it also imports scipy.linalg).

    numba's ``load_overload`` first calls ``target_context.refresh()``, which imports numba's
    whole lowering library (every ``numba.cpython``/``numba.np``/``numba.typed`` implementation
    module, 40-odd of them, and registers them with the typing and target contexts): that is
    what a *compilation* needs; loading cached object code does not. What the loaded code needs
    at run time is NRT (``rtsys.initialize``: NRT's symbols and its atomic functions; without it
    the kernel's ``np.zeros`` crashes) and the helper symbols the target context registers when
    it is created (``numba_*``, ``PyExc_*``, C math). The cached object code of ``_gn_rows``
    references no other symbol (``nm -u``: NRT_*, numba_*, the Python C API, ``log10``,
    ``memset``). The machine code is the same bytes either way, so are the results.

    On a cache miss nothing changes: the dispatcher compiles, and numba's compiler refreshes
    both contexts itself. Other dispatchers (the simulator's) keep numba's own loader.
    Unknown numba internals: numba's loader is left in place.
    """
    cache = getattr(dispatcher, "_cache", None)
    load = getattr(cache, "_load_overload", None)
    guard = getattr(cache, "_guard_against_spurious_io_errors", None)
    try:  # lazy: start-up (numba is imported by the caller, _gn_kernel)
        from numba.core.runtime import rtsys
    except ImportError:
        return
    if load is None or guard is None or not callable(getattr(rtsys, "initialize", None)):
        return

    def load_overload(sig, target_context):
        rtsys.initialize(target_context)  # once per process; a no-op afterwards
        with guard():
            return load(sig, target_context)
        return None  # pragma: no cover - the guard swallowed an error (Windows): compile

    cache.load_overload = load_overload


_gn_solve_py = _gn_solve
_gn_eval_row_py = _gn_eval_row


@contextlib.contextmanager
def _light_blas_check(kernel) -> Iterator[None]:
    """Around the first call of the numba kernel in a process: numba's BLAS check finds
    ``scipy.linalg.cython_blas`` loaded alone, without all of scipy.linalg (issue 17: saves
    ~0.2-0.26 s CPU of every warm ``railrec analyze``).

    That first call of a cached kernel refreshes numba's target context, which imports
    ``numba.np.arraymath``, whose BLAS check (``numba.np.linalg.ensure_blas``) runs
    ``import scipy.linalg.cython_blas``: that executes ``scipy/linalg/__init__.py`` (every
    decomposition, scipy.sparse pieces) although numba only needs that extension module's
    function pointers. Here the extension module is loaded from its file and registered under
    its name for the duration of the call; numba finds it in ``sys.modules`` and uses the same
    BLAS. Afterwards the name is removed again, so that a later ``import scipy.linalg`` runs
    the package as usual (it gets the same extension module). Nothing is done when the kernel
    already ran in this process, scipy.linalg is imported, or the file is not found (numba
    then imports scipy.linalg itself).
    """
    name = "scipy.linalg.cython_blas"
    added = False
    if not getattr(kernel, "signatures", None) and name not in sys.modules \
            and "scipy.linalg" not in sys.modules:
        try:  # lazy: only for the numba kernel's first call
            import importlib.machinery
            import importlib.util
            from pathlib import Path

            import scipy

            folder = Path(scipy.__file__).parent / "linalg"
            path = next((folder / f"cython_blas{s}" for s in importlib.machinery.EXTENSION_SUFFIXES
                         if (folder / f"cython_blas{s}").is_file()), None)
            spec = None if path is None else importlib.util.spec_from_file_location(name, path)
            if spec is not None and spec.loader is not None:
                module = importlib.util.module_from_spec(spec)
                spec.loader.exec_module(module)
                sys.modules[name] = module
                added = True
        except Exception:  # noqa: BLE001 - any trouble: numba imports scipy.linalg itself
            added = False
    try:
        yield
    finally:
        if added and "scipy.linalg" not in sys.modules:
            sys.modules.pop(name, None)


def _numba_cached(dispatcher) -> bool:
    """True if a numba dispatcher has machine code in this process or an on-disk cache index."""
    if getattr(dispatcher, "signatures", None):
        return True
    try:  # numba internals, best effort: the index is empty when missing or stale (source edited)
        return bool(dispatcher._cache._cache_file._load_index())
    except Exception:  # noqa: BLE001 - unknown numba layout: say nothing
        return True


def kernels_to_compile() -> list[str]:
    """Numba kernels FDA will compile on its next run (empty: FDA's kernel is cached).

    FDA's crossing-time fit and the simulator's time loop (FDA's templates and WIM's bases
    come from the simulator) compile once per installation and numba cache directory
    (~10-30 s together); later runs load them from numba's cache. Empty without numba.
    """
    kernel = _gn_kernel()
    if kernel is None:
        return []
    if _numba_cached(kernel):  # warm: do not import the simulator's kernels just to look
        return []
    out = ["FDA's crossing-time fit"]
    try:
        # lazy: optional dependency
        from railrec.simulate.kernels import dispatchers  # type: ignore[import-not-found]
    except ImportError:
        return out
    disp = dispatchers()
    if not all(_numba_cached(d) for d in disp):
        out.append("the simulator's time loop")
    return out


def fit_crossing_times_numpy(Y: np.ndarray, t0: float, dt: float, T0: np.ndarray,
                             speeds: np.ndarray, xi0: float, dxi: float, G: np.ndarray,
                             dG: np.ndarray, halfwidth_m: float, iterations: int = 8,
                             tol_s: float = 1e-5, max_step_s: float | None = None
                             ) -> tuple[np.ndarray, dict]:
    """Gauss–Newton fit of crossing times, batched numpy version (the reference of the fast path).

    Same parameters and results as :func:`fit_crossing_times`; all rows advance together through
    batched normal equations (einsum) and the step halving evaluates every row each time.

    Row ``j`` (one sensor position) is modelled, near the axles of one cluster, as
    ``y_j(t) = c_j + sum_i a_ij G_j(v_i (t - T_ij))`` with the template ``G_j`` (the response of
    that position to one load, against the load's position past the sensor, m), a free offset
    ``c_j`` and free amplitudes ``a_ij`` (linear, eliminated by variable projection) and the
    crossing times ``T_ij`` as nonlinear parameters. All rows are solved together (batched
    normal equations with column scaling); a step that does not lower a row's residual is halved
    (up to 3 times) and otherwise not taken.

    Parameters
    ----------
    Y : ndarray (n_rows, n) — uniformly sampled signals (any unit, one row per position)
    t0, dt : float — time of sample 0 and sample interval, s
    T0 : ndarray (n_axles, n_rows) — initial crossing times in s (finite)
    speeds : ndarray (n_axles,) or (n_axles, n_rows) — axle speeds in m/s (> 0); per row when
        independent clusters of axles are batched as rows
    xi0, dxi : float — template grid (m)
    G, dG : ndarray (n_rows, m) — templates and their derivatives along xi (per m); zero beyond
        ``halfwidth_m``
    halfwidth_m : float — template support half width, m (sets the fitted sample windows)
    iterations : int — maximum Gauss–Newton iterations
    tol_s : float — stop when every step is below this, s
    max_step_s : float or None — bound of one step per time, s (None: a quarter of the window)

    Returns
    -------
    (T, info) — fitted times (n_axles, n_rows) in s; info with ``iterations``, ``rss0``, ``rss``
    (per row residual sums of squares before and after) and ``amplitudes`` (n_axles, n_rows)
    """
    T, v, info, y, tt, max_step_s = _fit_setup(Y, t0, dt, T0, speeds, halfwidth_m, max_step_s)
    if y is None:
        return T, info
    nr, na, nw = y.shape[0], T.shape[0], y.shape[1]
    p_lin = 1 + na
    vT = v.T[:, None, :]
    eye = np.eye(p_lin + na)

    def design(Tc):
        xi = vT * (tt[:, :, None] - Tc.T[:, None, :])   # (nr, nw, na)
        A, D = interp_table(xi0, dxi, G, xi, dG)
        return A, -vT * D

    def solve_lin(A):
        M = np.concatenate([np.ones((nr, nw, 1)), A], axis=2)        # (nr, nw, p)
        nrm = np.sqrt((M * M).sum(1))
        nrm[nrm == 0] = 1.0
        Ms = M / nrm[:, None, :]
        N = np.einsum("rnp,rnq->rpq", Ms, Ms) + 1e-12 * np.eye(p_lin)
        b = np.einsum("rnp,rn->rp", Ms, y)
        c = np.linalg.solve(N, b[..., None])[..., 0] / nrm
        r = y - np.einsum("rnp,rp->rn", M, c)
        return c, r, (r * r).sum(1)

    A, D = design(T)
    c, r, rss = solve_lin(A)
    info["rss0"] = rss.copy()
    it = 0
    for it in range(1, iterations + 1):
        J = D * c[:, None, 1:]
        M = np.concatenate([np.ones((nr, nw, 1)), A, J], axis=2)
        nrm = np.sqrt((M * M).sum(1))
        nrm[nrm == 0] = 1.0
        Ms = M / nrm[:, None, :]
        N = np.einsum("rnp,rnq->rpq", Ms, Ms) + 1e-12 * eye
        b = np.einsum("rnp,rn->rp", Ms, r)
        step = (np.linalg.solve(N, b[..., None])[..., 0] / nrm)[:, p_lin:].T   # (na, nr)
        step = _clip(step, -max_step_s, max_step_s)
        if np.max(np.abs(step)) < tol_s:
            break
        active = np.ones(nr, bool)
        taken = np.zeros_like(step)
        for _ in range(4):
            Tt = T + step * active[None, :]
            At, Dt = design(Tt)
            ct, rt, rsst = solve_lin(At)
            better = rsst < rss
            acc = active & better
            if acc.any():
                T[:, acc] = Tt[:, acc]
                A[acc], D[acc], c[acc], r[acc], rss[acc] = At[acc], Dt[acc], ct[acc], rt[acc], rsst[acc]
                taken[:, acc] = step[:, acc]
            active = active & ~better
            if not active.any():
                break
            step = 0.5 * step
        if np.max(np.abs(taken)) < tol_s or active.all():
            break
    info.update(iterations=it, rss=rss, amplitudes=c[:, 1:].T.copy())
    return T, info


def accelerating_times(T: np.ndarray, x: np.ndarray, direction: int, v0: float, a: float
                       ) -> np.ndarray:
    """Crossing times predicted by a constant-acceleration motion fitted to measured times.

    With ``v0`` and ``a`` from :func:`fit_accelerating`, each axle's intercept ``b_i`` (in
    ``dir x_j = b_i + v0 t + a t²/2``) is the mean over its finite measurements; the predicted
    time solves that quadratic at every position.

    Parameters
    ----------
    T : ndarray (n_axles, n_positions) — measured times in s (NaN = missing)
    x : ndarray (n_positions,) — positions in m
    direction : int — +1 or -1
    v0 : float — speed at t = 0 in m/s; a : float — acceleration in m/s²

    Returns
    -------
    ndarray (n_axles, n_positions) — predicted times in s (NaN for an axle without measurements
    or where the motion never reaches the position)
    """
    T = np.asarray(T, float)
    y = direction * np.broadcast_to(np.asarray(x, float), T.shape)
    ok = np.isfinite(T)
    resid = np.where(ok, y - v0 * T - 0.5 * a * T * T, 0.0)
    cnt = ok.sum(1)
    b = np.where(cnt > 0, resid.sum(1) / np.maximum(cnt, 1), np.nan)
    # 0.5 a t² + v0 t + (b - y) = 0, root nearest the measured time: the increasing-motion root
    disc = v0 * v0 - 2.0 * a * (b[:, None] - y)
    with np.errstate(invalid="ignore"):
        if abs(a) < 1e-12:
            return (y - b[:, None]) / v0
        return (-v0 + np.sign(v0) * np.sqrt(np.where(disc >= 0, disc, np.nan))) / a


# ---------------------------------------------------------------- time-varying speed (1.5)

def theil_sen(t: np.ndarray, v: np.ndarray) -> tuple[float, float]:
    """Robust straight line ``v = c0 + c1 t``: c1 the median of the pairwise slopes, c0 the
    median of ``v - c1 t`` (Theil–Sen; one outlier among n >= 3 points leaves it unmoved).

    Parameters
    ----------
    t, v : ndarray (n,) — abscissae (distinct) and values, n >= 2

    Returns
    -------
    (c0, c1) : intercept and slope
    """
    t = np.asarray(t, float)
    v = np.asarray(v, float)
    i, j = np.triu_indices(t.size, 1)
    dt = t[j] - t[i]
    ok = dt != 0
    c1 = float(np.median((v[j] - v[i])[ok] / dt[ok])) if ok.any() else 0.0
    return float(np.median(v - c1 * t)), c1


def axle_middle_speeds(T: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each axle's speed and time over the middle of the layout, from its own crossing times.

    The middle is ``x_c = (min x + max x) / 2``. With three or more distinct positions the
    axle's own constant-acceleration motion ``x = c0 + c1 tau + c2 tau²`` is fitted to its
    crossings (exact for constant acceleration, also when the axle nearly stops on the layout,
    where ``t(x)`` bends like a square root); its speed where it reaches ``x_c``. With two
    positions the chord (the speed at the time midpoint; exact for constant acceleration up to
    ``a² h² / v⁴``, see :func:`chord_to_middle`).

    Parameters
    ----------
    T : ndarray (n_axles, n_positions) — crossing times in s (NaN = missing)
    x : ndarray (n_positions,) — positions in m

    Returns
    -------
    (t_c, v_c) : ndarrays (n_axles,) — time in s at which each axle is over ``x_c`` and its
    speed there in m/s (NaN when fewer than two distinct positions have a time)
    """
    T = np.asarray(T, float)
    x = np.asarray(x, float)
    xc = 0.5 * (x.min() + x.max())
    na = T.shape[0]
    t_c = np.full(na, np.nan)
    v_c = np.full(na, np.nan)
    for i in range(na):
        ok = np.isfinite(T[i])
        u = x[ok] - xc
        if len(np.unique(np.round(u, 9))) < 2:
            continue
        coef = np.polyfit(u, T[i, ok], 1)
        p, t0 = coef[-2], coef[-1]
        if not (p != 0 and np.isfinite(p)):
            continue
        t_c[i] = t0
        v_c[i] = 1.0 / abs(p)
        if len(np.unique(np.round(u, 9))) >= 3:
            # constant acceleration of this axle: u = c0 + c1 tau + c2 tau² (tau = t - t0),
            # exact also when the axle nearly stops on the layout (t(x) is then far from a line)
            tau = T[i, ok] - t0
            c2, c1, c0 = np.polyfit(tau, u, 2)
            if c2 != 0:
                disc = c1 * c1 - 4 * c2 * c0
                if disc < 0:
                    continue
                r = np.array([(-c1 + np.sqrt(disc)) / (2 * c2), (-c1 - np.sqrt(disc)) / (2 * c2)])
                tc = float(r[np.argmin(np.abs(r))])
            else:
                tc = -c0 / c1 if c1 != 0 else 0.0
            vc = abs(c1 + 2 * c2 * tc)
            if np.isfinite(vc) and vc > 0:
                t_c[i] = t0 + tc
                v_c[i] = vc
    return t_c, v_c


def stop_analysis(t_c: np.ndarray, v_c: np.ndarray, *, max_gap_m: float = 30.0,
                  stand_ratio: float = 0.25) -> dict:
    """Where a train stood: between which axles the speed must have reached zero.

    Consecutive axles (in time) more than ``max_gap_m`` apart by the trapezoid of their speeds
    (``(v_i + v_k) / 2 · (t_k - t_i)``; no train has a larger gap between consecutive axles)
    had a stop between them; an axle whose own speed over the layout is below ``stand_ratio``
    of its neighbours' stood between the outermost sensors.

    Returns ``{"stood": bool array (n_axles,), "stops": [(i, k), ...] (axle indices, 0-based,
    of the moving axles before/after each stop), "interval_s": [(t_i, t_k), ...]}``.
    """
    na = len(t_c)
    good = np.isfinite(t_c) & np.isfinite(v_c)
    stood = np.zeros(na, bool)
    idx = [int(i) for i in np.argsort(np.where(good, t_c, np.inf)) if good[i]]
    for n, i in enumerate(idx):
        nb = [v_c[idx[m]] for m in (n - 1, n + 1) if 0 <= m < len(idx)]
        if nb and v_c[i] < stand_ratio * float(np.median(nb)):
            stood[i] = True
    moving = [i for i in idx if not stood[i]]
    stops, spans = [], []
    for a, b in zip(moving, moving[1:]):
        between = any(stood[m] for m in idx if t_c[a] < t_c[m] < t_c[b])
        if between or 0.5 * (v_c[a] + v_c[b]) * (t_c[b] - t_c[a]) > max_gap_m:
            stops.append((a, b))
            spans.append((float(t_c[a]), float(t_c[b])))
    return {"stood": stood, "stops": stops, "interval_s": spans}


def profile_spacing(t_c: np.ndarray, v_c: np.ndarray, stood: np.ndarray,
                    stops: list[tuple[int, int]]) -> np.ndarray:
    """Distance between consecutive axles (n_axles - 1,) from a speed profile through the axles'
    (time, speed) points at the layout middle: the trapezoid between two moving axles (exact for
    constant acceleration); across a stop, braking to rest at the deceleration of the points
    before it and starting at the acceleration of the points after it (NaN where one side has
    fewer than two points, and next to an axle that stood on the layout)."""
    na = len(t_c)
    out = np.full(max(na - 1, 0), np.nan)
    stop_after = {a: b for a, b in stops}
    mov = [i for i in range(na) if np.isfinite(t_c[i]) and not stood[i]]
    for i in range(na - 1):
        a, b = i, i + 1
        if stood[a] or stood[b] or not (np.isfinite(t_c[a]) and np.isfinite(t_c[b])):
            continue
        if stop_after.get(a) == b:
            before = [m for m in mov if t_c[m] <= t_c[a]][-2:]
            after = [m for m in mov if t_c[m] >= t_c[b]][:2]
            if len(before) < 2 or len(after) < 2:
                continue
            dec = (v_c[before[1]] - v_c[before[0]]) / (t_c[before[1]] - t_c[before[0]])
            acc = (v_c[after[1]] - v_c[after[0]]) / (t_c[after[1]] - t_c[after[0]])
            if not (dec < 0 < acc):
                continue
            out[i] = v_c[a] ** 2 / (2 * -dec) + v_c[b] ** 2 / (2 * acc)
        else:
            out[i] = 0.5 * (v_c[a] + v_c[b]) * abs(t_c[b] - t_c[a])
    return out


def chord_to_middle(T: np.ndarray, x: np.ndarray, t_c: np.ndarray, v_c: np.ndarray,
                    stood: np.ndarray, stops: list[tuple[int, int]]) -> tuple[np.ndarray, np.ndarray]:
    """Two positions: from each axle's chord speed (the speed at the time midpoint of its two
    crossings) to its speed over the middle of the layout, with the acceleration ``a`` of the
    profile at that axle (slope of the neighbouring axles' chord speeds over time, not across a
    stop): ``v_mid = sqrt((v̄ - a Δt / 2)² + a D)`` (exact for constant acceleration)."""
    T = np.asarray(T, float)
    D = float(np.max(x) - np.min(x))
    na = len(t_c)
    t_out, v_out = t_c.copy(), v_c.copy()
    seg = np.zeros(na, int)                      # profile segment of each axle (split at stops)
    order = np.argsort(np.where(np.isfinite(t_c), t_c, np.inf))
    cuts = {b for _, b in stops}
    s = 0
    for i in order:
        if i in cuts:
            s += 1
        seg[i] = s
    for i in range(na):
        if stood[i] or not np.isfinite(v_c[i]):
            continue
        nb = [k for k in order if seg[k] == seg[i] and not stood[k] and np.isfinite(v_c[k])]
        pos = nb.index(i)
        near = nb[max(0, pos - 2): pos + 3]
        if len(near) < 2:
            continue
        a = float(np.polyfit(t_c[near], v_c[near], 1)[0])
        ok = np.isfinite(T[i])
        dt = float(np.ptp(T[i, ok]))
        v1 = v_c[i] - 0.5 * a * dt
        disc = v1 * v1 + a * D
        if disc <= 0 or v1 <= 0:
            continue
        vm = float(np.sqrt(disc))
        v_out[i] = vm
        t_out[i] = float(np.min(T[i, ok]) + ((vm - v1) / a if a != 0 else 0.5 * D / v1))
    return t_out, v_out

#: public names of FDA's numba kernel loader and window fit (fda.py, fda_warm.py)
gn_kernel = _gn_kernel
fit_windows = _fit_windows
