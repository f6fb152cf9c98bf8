"""Cramér–Rao bounds of speed and crossing times on a noise-free passage (``bench/bench_bounds.py``).

``bounds_of(passage)`` gives, per SNR, the mean absolute error (in %) that an efficient
unbiased estimator reaches on the passage re-noised with the white noise of the SPEC
(``σ_p² = mean(s_p²) / 10^(SNR/10)`` per signal):

* ``speed_<snr>``: every signal p is the same waveform delayed by the slowness q = 1/V times
  its position x_p; waveform and a common time shift are nuisances. Fisher information of q:
  ``Σ_p E_p (x_p − x̄)²`` with ``E_p = Σ_t ṡ_p(t)² / σ_p²`` and x̄ the E-weighted mean position.
* ``times_<snr>``: the crossing time of each axle at the first sleeper (thesis eq. 3.2),
  relative to the time from the first sample, worst axle; unknowns t_1..t_K and q, each
  axle's pulse on each signal carrying ``Σ_window ṡ_p² / σ_p²`` (window halfway to the
  neighbouring axles' crossings). ``times_ms_<snr>``: the standard deviation of the worst axle
  in ms.

MAE of an efficient estimator with Gaussian errors = ``sqrt(2/π)·σ_CRB``. The bound assumes the
waveform known and ignores the pulse-width information, so it is optimistic for model-free
methods; a value below it can only come from a biased estimator (e.g. integer lags at speeds
whose delays are whole numbers of samples).

Pure numpy; the campaign report calls :func:`cell_bounds` on the noise-free passages it
simulated, ``bench/bench_bounds.py`` on the thesis-ch3 grid.
"""

from __future__ import annotations

from typing import Any, Iterable, Mapping

import numpy as np

MAE_GAUSS = float(np.sqrt(2.0 / np.pi))


def _derivative(x: np.ndarray, fs: float) -> np.ndarray:
    """ds/dt by the spectral derivative (the signals are band-limited)."""
    n = x.size
    k = np.fft.rfftfreq(n, 1.0 / fs)
    return np.fft.irfft(2j * np.pi * k * np.fft.rfft(x), n)


def bounds_of(passage: Any, snrs: Iterable[float] = (8.0, 4.0)) -> dict[str, float]:
    """Speed and first-sleeper crossing-time bounds (MAE in %) of one noise-free passage."""
    truth = passage.truth
    v = float(truth["speed_mps"])
    sigs = [s for s in passage.signals]
    pos = np.array([s.sensor.position_m for s in sigs])
    sids = [s.sensor.id for s in sigs]
    deriv = [_derivative(np.asarray(s.samples, float), s.fs) for s in sigs]
    power = np.array([np.mean(np.asarray(s.samples, float) ** 2) for s in sigs])
    out: dict[str, float] = {}
    axle_times = truth.get("axle_times_s") or {}
    first = min(axle_times, key=lambda sid: min(axle_times[sid])) if axle_times else None
    for snr in snrs:
        var = power / 10 ** (snr / 10)
        e = np.array([np.sum(d ** 2) for d in deriv]) / var
        xbar = np.sum(e * pos) / e.sum()
        fisher_q = np.sum(e * (pos - xbar) ** 2)
        out[f"speed_{snr:g}"] = MAE_GAUSS * v / np.sqrt(fisher_q) * 100.0
        if first is None:
            continue
        # crossing times: unknowns (t_1..t_K, q); pulse energies per signal and axle
        k_ax = len(axle_times[first])
        n_par = k_ax + 1
        fim = np.zeros((n_par, n_par))
        for s, sid, d, vp, xp in zip(sigs, sids, deriv, var, pos):
            tt = np.asarray(axle_times[sid], float)
            order = np.argsort(tt)
            t = np.arange(d.size) / s.fs
            edges = np.concatenate(([-np.inf], 0.5 * (tt[order][1:] + tt[order][:-1]), [np.inf]))
            for rank, k in enumerate(order):
                m = (t >= edges[rank]) & (t < edges[rank + 1])
                ek = np.sum(d[m] ** 2) / vp
                g = np.zeros(n_par)
                g[k] = 1.0
                g[-1] = xp  # d(t_k + q x_p)
                fim += ek * np.outer(g, g)
        cov = np.linalg.inv(fim)
        x1 = pos[sids.index(first)]
        t1 = np.asarray(axle_times[first], float)
        per_axle = []
        for k in range(k_ax):
            g = np.zeros(n_par)
            g[k] = 1.0
            g[-1] = x1
            per_axle.append(MAE_GAUSS * np.sqrt(g @ cov @ g) / t1[k] * 100.0)
        out[f"times_{snr:g}"] = float(np.max(per_axle))
        sel = np.eye(n_par)[:k_ax] + x1 * np.eye(n_par)[-1]
        out[f"times_ms_{snr:g}"] = float(np.sqrt(np.max(np.einsum("ki,ij,kj->k", sel, cov, sel))) * 1e3)
    return out


def cell_bounds(per_passage: Iterable[tuple[tuple[str, float], Mapping[str, float]]]
                ) -> dict[tuple[str, float], dict[str, dict[str, float]]]:
    """Bounds per cell (layout, speed) from the bounds of its passages (one per mass).

    Returns ``{cell: {"mean": {metric: mean over the passages}, "max": {metric: max}}}``: the
    mean is the bound of E_mv / E_mTimax (means over masses), the max that of the
    max-over-masses tables.
    """
    acc: dict[tuple[str, float], dict[str, list[float]]] = {}
    for cell, b in per_passage:
        d = acc.setdefault((str(cell[0]), float(cell[1])), {})
        for k, val in b.items():
            d.setdefault(k, []).append(float(val))
    return {cell: {"mean": {k: float(np.mean(v)) for k, v in d.items()},
                   "max": {k: float(np.max(v)) for k, v in d.items()}} for cell, d in acc.items()}
