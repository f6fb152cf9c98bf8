"""Pure numpy kernels of the wheel impact analyzer (``impact``): no passage, no I/O.

The measurement model (docs/impact.md): a sensor under (or on) one rail sees a wheel of its rail
mostly while that wheel is near it. Its largest sample while wheel ``i`` is the wheel nearest
to it (a window of ``± half_width`` of travel around the wheel's crossing time) is the wheel's
load there times the sensor's gain. The gain is calibrated on the passage itself: the median,
over the wheels of the sensor's rail, of window peak / static wheel load (WIM). A healthy wheel
then reads a dynamic factor near 1 at every sensor; a flat wheel reads its impact at the sensors
near where the flat hits the rail.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass
class WindowPeaks:
    """Window peaks of every sensor for every axle.

    peak : (n_sensors, n_axles) — largest signed sample in the window (NaN: no window)
    time_s : (n_sensors, n_axles) — time of that sample (s, passage time)
    """

    peak: np.ndarray
    time_s: np.ndarray


def half_widths_s(axle_positions_m: np.ndarray, speed_mps: float, max_half_width_m: float) -> np.ndarray:
    """Half-width (s) of each axle's window: half the distance to the nearest other axle, at
    most ``max_half_width_m``, divided by the speed."""
    x = np.asarray(axle_positions_m, dtype=np.float64)
    n = len(x)
    hw = np.full(n, float(max_half_width_m))
    if n > 1:
        d = np.abs(x[:, None] - x[None, :])
        d[np.arange(n), np.arange(n)] = np.inf
        hw = np.minimum(hw, 0.5 * d.min(axis=1))
    return hw / max(float(speed_mps), 1e-9)


def window_peaks(X: np.ndarray, t: np.ndarray, T: np.ndarray, half_s: np.ndarray,
                 polarity: np.ndarray) -> WindowPeaks:
    """Largest ``polarity * X[k]`` sample within ``T[k, i] ± half_s[i]``.

    X : (n_sensors, n) signals; t : (n,) sample times (s, increasing, uniform);
    T : (n_sensors, n_axles) crossing times (NaN: unknown); half_s : (n_axles,);
    polarity : (n_sensors,) ±1 (the sign a wheel load has in the signal)
    """
    n_s, n_ax = T.shape
    peak = np.full((n_s, n_ax), np.nan)
    when = np.full((n_s, n_ax), np.nan)
    if len(t) == 0:
        return WindowPeaks(peak, when)
    for k in range(n_s):
        y = polarity[k] * X[k]
        for i in range(n_ax):
            ti = T[k, i]
            if not np.isfinite(ti):
                continue
            a = int(np.searchsorted(t, ti - half_s[i], side="left"))
            b = int(np.searchsorted(t, ti + half_s[i], side="right"))
            if b - a < 1:
                continue
            seg = y[a:b]
            if not np.isfinite(seg).any():
                continue
            j = int(np.nanargmax(seg))
            peak[k, i] = seg[j]
            when[k, i] = t[a + j] + _parabolic_offset(seg, j) * (t[1] - t[0] if len(t) > 1 else 0.0)
    return WindowPeaks(peak, when)


def window_swings(X: np.ndarray, t: np.ndarray, T: np.ndarray, half_s: np.ndarray,
                  polarity: np.ndarray, lag_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per (sensor, axle) window ``T[k, i] ± half_s[i]`` of ``y = polarity * X[k]``: the
    largest rise of ``y`` from a trough at most ``lag_s`` before it (a flat's unloading dip,
    then its impact, in that order), the time of the rise's top, and the deepest dip
    (largest ``-y``). Returns (swing, time_s, dip), each (n_sensors, n_axles), NaN where
    the window is empty.
    """
    n_s, n_ax = T.shape
    swing = np.full((n_s, n_ax), np.nan)
    when = np.full((n_s, n_ax), np.nan)
    dip = np.full((n_s, n_ax), np.nan)
    if len(t) < 2:
        return swing, when, dip
    lag = max(1, int(round(lag_s / (t[1] - t[0]))))
    for k in range(n_s):
        y = polarity[k] * X[k]
        for i in range(n_ax):
            ti = T[k, i]
            if not np.isfinite(ti):
                continue
            a = int(np.searchsorted(t, ti - half_s[i], side="left"))
            b = int(np.searchsorted(t, ti + half_s[i], side="right"))
            if b - a < 2:
                continue
            seg = y[a:b]
            if not np.isfinite(seg).all():
                continue
            m = seg.copy()  # running minimum over the last ``lag`` samples (inclusive)
            for d in range(1, min(lag, len(seg) - 1) + 1):
                np.minimum(m[d:], seg[:-d], out=m[d:])
            j = int(np.argmax(seg - m))
            swing[k, i] = float(seg[j] - m[j])
            when[k, i] = t[a + j]
            dip[k, i] = float(np.max(-seg))
    return swing, when, dip


def _parabolic_offset(seg: np.ndarray, j: int) -> float:
    """Sub-sample position (in samples, within ±0.5) of a maximum from its two neighbours."""
    if 0 < j < len(seg) - 1:
        a, b, c = seg[j - 1], seg[j], seg[j + 1]
        den = a - 2 * b + c
        if np.isfinite(den) and den < 0:
            return float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))
    return 0.0


def fill_crossing_times(T: np.ndarray, x_m: np.ndarray, speed_mps: float,
                        direction: int) -> np.ndarray:
    """Crossing times of sensors with none (a row of NaN: a sensor the axle detector did not
    time) from the nearest timed sensors: ``T[j, i] + direction · (x_k − x_j) / v`` averaged
    over the timed sensors nearest to sensor k (both rails of a sleeper are equally near).
    Rows with any time are left as they are. T : (n_sensors, n_axles); x_m : (n_sensors,)."""
    T = np.array(T, dtype=np.float64, copy=True)
    timed = np.isfinite(T).any(axis=1)
    if timed.all() or not timed.any() or not speed_mps > 0:
        return T
    x = np.asarray(x_m, dtype=np.float64)
    for k in np.flatnonzero(~timed):
        for i in range(T.shape[1]):
            ok = np.flatnonzero(np.isfinite(T[:, i]))
            if not ok.size:
                continue
            d = np.abs(x[ok] - x[k])
            near = ok[d <= d.min() + 1e-6]
            T[k, i] = float(np.mean(T[near, i] + direction * (x[k] - x[near]) / speed_mps))
    return T


def sensor_gains(peak: np.ndarray, static_N: np.ndarray) -> np.ndarray:
    """Gain of each sensor (signal units per N of wheel load): median over the axles of
    ``peak / static`` (the passage calibrates itself: a flat wheel is one of several).

    peak : (n_sensors, n_axles); static_N : (n_sensors, n_axles) static load of the wheel of the
    sensor's rail. Sensors with fewer than ``min(3, n_axles)`` usable axles get the median gain
    of the others (NaN if none).
    """
    with np.errstate(invalid="ignore", divide="ignore"):
        r = peak / static_N
    r[~np.isfinite(r) | (static_N <= 0)] = np.nan
    n_ok = np.sum(np.isfinite(r), axis=1)
    need = min(3, peak.shape[1])
    g = np.full(peak.shape[0], np.nan)
    good = n_ok >= max(need, 1)
    if good.any():
        g[good] = np.nanmedian(r[good], axis=1)
    if (~good).any():
        pool = r[np.isfinite(r)]
        if pool.size:
            g[~good] = np.median(pool)
    g[~(g > 0)] = np.nan
    return g


def dynamic_factors(peak: np.ndarray, gains: np.ndarray, static_N: np.ndarray) -> np.ndarray:
    """Per sensor and axle: window peak / (gain · static load)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return peak / (gains[:, None] * static_N)


def wheel_factors(df: np.ndarray, sensor_rail: np.ndarray) -> np.ndarray:
    """(2, n_axles) dynamic factor of each wheel (row 0 left, 1 right): the largest over the
    sensors of its rail (NaN where no sensor saw it)."""
    out = np.full((2, df.shape[1]), np.nan)
    for r in (0, 1):
        rows = df[sensor_rail == r]
        if rows.size:
            with np.errstate(invalid="ignore"):
                ok = np.isfinite(rows).any(axis=0)
                out[r, ok] = np.nanmax(rows[:, ok], axis=0)
    return out


def impact_rail(df: np.ndarray, when: np.ndarray, pairs: list[tuple[int, int]],
                factor: np.ndarray, fraction: float = 0.5,
                dominance: float | None = None) -> np.ndarray:
    """(n_axles,) rail of each axle's largest dynamic event: 0 left, 1 right.

    A wheelset is rigid: a flat on one wheel drops and hits that wheel first, and the other
    wheel follows a few milliseconds later, often with as large a peak under its sleeper
    (docs/impact.md). So at every instrumented sleeper with both rails (``pairs`` of sensor rows
    (left, right)) whose summed increment is at least ``fraction`` of the largest, the rail whose
    peak comes first gets a vote weighted by the increment. A tie (or no pair) falls back to the
    rail with the larger dynamic factor (``factor``, (2, n_axles)). With ``dominance``, a rail
    whose ``factor`` is more than ``dominance`` times the other's is the rail whatever the
    vote (the partner's response is mostly 0.5-1.0 of the flat rail's: docs/impact.md).
    """
    n_ax = df.shape[1]
    f = np.where(np.isfinite(factor), factor, -np.inf)
    rail = np.where(f[0] >= f[1], 0, 1)
    if not pairs:
        return rail
    li = np.array([p[0] for p in pairs])
    ri = np.array([p[1] for p in pairs])
    with np.errstate(invalid="ignore"):
        inc = np.clip(df[li] - 1.0, 0, None) + np.clip(df[ri] - 1.0, 0, None)
        lead = np.sign(when[ri] - when[li])  # > 0: the left rail peaks first
    for i in range(n_ax):
        ok = np.isfinite(inc[:, i]) & np.isfinite(lead[:, i])
        if not ok.any():
            continue
        top = inc[ok, i].max()
        if not top > 0:
            continue
        sel = ok & (inc[:, i] >= fraction * top)
        vote = float(np.sum(inc[sel, i] * lead[sel, i]))
        if vote > 0:
            rail[i] = 0
        elif vote < 0:
            rail[i] = 1
    if dominance is not None:
        with np.errstate(invalid="ignore"):
            rail = np.where(f[0] > dominance * np.maximum(f[1], 0), 0,
                            np.where(f[1] > dominance * np.maximum(f[0], 0), 1, rail))
    return rail


def flag_wheels(factor: np.ndarray, peak_kN: np.ndarray, factor_limit: float,
                peak_limit_kN: float | None, rail: np.ndarray | None = None,
                increment: np.ndarray | None = None,
                increment_limit: float | None = None) -> np.ndarray:
    """(2, n_axles) bool: dynamic factor above ``factor_limit`` or peak above ``peak_limit_kN``
    (or, given ``increment`` and ``increment_limit``, the dynamic increment above its limit).

    With ``rail`` ((n_axles,) 0/1, see :func:`impact_rail`) at most one wheel per axle is
    flagged, the one on that rail, when either wheel of the axle is over a limit: the rigid
    wheelset carries a flat's impact to the other rail too (docs/impact.md).
    """
    with np.errstate(invalid="ignore"):
        over = factor > factor_limit
        if peak_limit_kN is not None:
            over |= peak_kN > peak_limit_kN
        over &= np.isfinite(factor)
        if increment is not None and increment_limit is not None:
            over |= np.isfinite(increment) & (increment > increment_limit)
    if rail is not None and factor.shape[1]:
        axle = over.any(axis=0)
        over = np.zeros_like(over)
        cols = np.flatnonzero(axle)
        over[np.asarray(rail)[cols], cols] = True
    return over


def impact_positions(df_col: np.ndarray, when_col: np.ndarray, T_col: np.ndarray,
                     x_sensor: np.ndarray, direction: int, speed_mps: float,
                     fraction: float, merge_m: float) -> np.ndarray:
    """Station positions (m, increasing) of the impacts of one wheel seen by the sensors of its
    rail: sensors whose dynamic increment is at least ``fraction`` of the wheel's largest one
    place an impact where the wheel was at the sensor's peak (``x_k + direction · v · (t_peak −
    T_k)``); impacts closer than ``merge_m`` merge (the strongest sensor's position is kept)."""
    ok = np.isfinite(df_col) & np.isfinite(when_col) & np.isfinite(T_col)
    if not ok.any():
        return np.zeros(0)
    inc = df_col - 1.0
    top = np.nanmax(np.where(ok, inc, -np.inf))
    if not top > 0:
        return np.zeros(0)
    sel = ok & (inc >= fraction * top)
    x = x_sensor[sel] + direction * speed_mps * (when_col[sel] - T_col[sel])
    w = inc[sel]
    order = np.argsort(x)
    x, w = x[order], w[order]
    out: list[float] = []
    start = 0
    for j in range(1, len(x) + 1):  # clusters: neighbours closer than merge_m
        if j == len(x) or x[j] - x[j - 1] > merge_m:
            c = start + int(np.argmax(w[start:j]))
            out.append(float(x[c]))
            start = j
    return np.asarray(out)


def repetition_distance(positions_m: np.ndarray, circumference_range_m: tuple[float, float]) -> float | None:
    """Distance between successive impacts of one wheel (m): the mean of the gaps between
    neighbouring impacts that lie within the plausible wheel circumferences; gaps of two or three
    circumferences (an impact between instrumented sleepers was missed) count divided by 2 or 3
    when that lands in the range and no single gap is available. None: fewer than two impacts."""
    p = np.sort(np.asarray(positions_m, dtype=np.float64))
    if len(p) < 2:
        return None
    lo, hi = circumference_range_m
    gaps = np.diff(p)
    single = gaps[(gaps >= lo) & (gaps <= hi)]
    if single.size:
        return float(single.mean())
    for m in (2, 3):
        g = gaps / m
        multi = g[(g >= lo) & (g <= hi)]
        if multi.size:
            return float(multi.mean())
    return None


def flat_length_m(factor: float, speed_mps: float, coef: tuple[float, float, float]) -> float | None:
    """Flat length (m) from a wheel's dynamic factor and the speed with the power law
    ``L = a · (factor − 1)^b · v^c`` (``coef = (a, b, c)``, L in m, v in m/s; fitted to the
    simulator, docs/impact.md). None when the factor is not above 1."""
    a, b, c = coef
    if not (np.isfinite(factor) and factor > 1.0 and speed_mps > 0):
        return None
    return float(a * (factor - 1.0) ** b * speed_mps ** c)


def highpass(y: np.ndarray, fs: float, fc_hz: float, order: int = 4) -> np.ndarray:
    """Zero-phase high-pass of a uniformly sampled signal through the FFT: the magnitude of a
    Butterworth filter of ``order`` squared (what a forward–backward IIR pass gives). NaN
    samples count as the mean; the record is extended by its mirror image (continuous at
    both ends, so no wrap-around step)."""
    y = np.asarray(y, dtype=np.float64)
    n = len(y)
    if n < 4:
        return np.zeros(n)
    ok = np.isfinite(y)
    z = np.where(ok, y, y[ok].mean() if ok.any() else 0.0)
    z = np.concatenate([z, z[::-1]])
    f = np.fft.rfftfreq(2 * n, 1.0 / float(fs))
    with np.errstate(divide="ignore", over="ignore"):
        h = 1.0 / (1.0 + (float(fc_hz) / np.maximum(f, 1e-12)) ** (2 * order))
    return np.fft.irfft(np.fft.rfft(z) * h, 2 * n)[:n]


def noise_sigma(r: np.ndarray) -> float:
    """Robust standard deviation (1.4826 · median absolute deviation) of a residual signal:
    impacts and passing wheels are short, the rest of the record is the sensor's noise."""
    r = np.asarray(r, dtype=np.float64)
    r = r[np.isfinite(r)]
    if r.size == 0:
        return float("nan")
    return float(1.4826 * np.median(np.abs(r - np.median(r))))


def relative_loads(peak: np.ndarray, sensor_rail: np.ndarray, iterations: int = 3) -> np.ndarray:
    """(2, n_axles) wheel loads up to one scale per rail when no weighing is available: the
    window peaks factored as gain (sensor) × load (wheel) by alternating medians (a flat wheel
    is one of several, a high sensor one of several). Loads are scaled to median 1 per rail;
    NaN where no sensor of the rail saw the wheel."""
    out = np.full((2, peak.shape[1]), np.nan)
    for r in (0, 1):
        p = peak[sensor_rail == r]
        if not p.size or not np.isfinite(p).any():
            continue
        with np.errstate(invalid="ignore", divide="ignore"):
            g = np.nanmedian(p, axis=1)
            w = np.ones(p.shape[1])
            for _ in range(iterations):
                ok = np.isfinite(g) & (g > 0)
                if not ok.any():
                    break
                w = np.nanmedian(p[ok] / g[ok, None], axis=0) if ok.sum() > 0 else w
                w = w / np.nanmedian(w)
                g = np.nanmedian(p / w[None, :], axis=1)
        out[r] = np.where(np.isfinite(w) & (w > 0), w, np.nan)
    return out



def mask_echoes(inc: np.ndarray, when: np.ndarray, tol_s: float,
                period_s: float | None = None, period_tol: float = 0.06) -> np.ndarray:
    """Increments with the echoes of another axle's impact removed (set to 0).

    An impact happens at one time and every sensor near it sees it at once; a large one also
    reaches sensors inside the window of a neighbouring axle (the other axle of the bogie), and
    a flat wheel hits again every revolution (``period_s`` = circumference / speed), also when
    it has left the instrumented sleepers and its neighbour is over them. An entry (sensor k,
    axle j) whose residual peak lies within ``tol_s`` of a larger entry of another axle (any
    sensor), or of that entry shifted by whole periods (± ``period_tol`` of the shift, the
    wheel diameter being nominal), is that axle's impact, not axle j's.
    inc, when : (n_sensors, n_axles) increments and residual peak times.
    """
    out = np.array(inc, dtype=np.float64, copy=True)
    n_s, n_ax = inc.shape
    if n_ax < 2:
        return out
    ok = np.isfinite(inc) & np.isfinite(when)
    v = np.where(ok, inc, -np.inf).ravel()
    t = np.where(ok, when, np.nan).ravel()
    axle = np.tile(np.arange(n_ax), n_s)
    with np.errstate(invalid="ignore"):
        dt = t[:, None] - t[None, :]  # (entry, other entry)
        near = np.abs(dt) <= tol_s
        if period_s is not None and period_s > 0:
            k = np.round(dt / period_s)
            near |= (k != 0) & (np.abs(dt - k * period_s) <= tol_s + period_tol * np.abs(k) * period_s)
        echo = near & (v[None, :] > v[:, None]) & (axle[:, None] != axle[None, :])
    out.ravel()[echo.any(axis=1)] = 0.0
    return out


def lone_spikes(U: list[np.ndarray], ts: list[np.ndarray], z: np.ndarray, z_corr: np.ndarray,
                tol_s: float, fraction: float, shadow_s: float = 0.0,
                inside: list[np.ndarray] | None = None,
                spiky: np.ndarray | None = None) -> tuple[list[np.ndarray], np.ndarray]:
    """Samples of each residual that are electrical spikes, and which sensors have them.

    An impact is one event on the track, at a wheel's time: the sensors near it (the same
    sleeper's sensor on the other rail, the neighbouring sleepers) see it within a few ms,
    while a wheel is near. An electrical spike (EMI) is 1-3 samples of one sensor, at any time.
    A sample of sensor k is *lone* when its residual ``|U[k]|`` is above ``z[k]`` while no
    other sensor's ``|U|`` within ``± tol_s`` is both above ``z_corr`` (its own noise gate) and
    at least ``fraction`` of it. A sensor is *spiky* when it has a lone event outside every
    wheel's window (``inside[k]`` False: no impact can be there) or is given as such
    (``spiky``). On a sparse layout (sleepers 1.8-2.4 m apart) a short impact may be seen by
    one sensor only: so only spiky sensors are repaired, and there only what no sensor that is
    not spiky corroborates (two spiky sensors can coincide). A run of lone samples is a spike's
    core where it is at least half the run's peak; runs whose peak is less than half that of a
    larger lone run within ``± shadow_s`` (the high-pass ringing around a large spike) are left
    for the next pass. ``inside`` None: every sensor with a lone sample counts as spiky.

    U : per sensor the residual in common units (per unit static load; sign irrelevant);
    ts : per sensor its sample times (s, increasing); z, z_corr : (n_sensors,) thresholds in
    the same units (e.g. 6 and 4 robust noise sigmas); inside : per sensor a bool mask of the
    samples inside some wheel's window.
    Returns per sensor a bool mask of the spike cores (grown by one sample each side), and
    (n_sensors,) bool: the spiky sensors (the given ones included).
    """
    n_s = len(U)
    A = [np.where(np.isfinite(u), np.abs(u), 0.0) for u in U]
    out = [np.zeros(len(u), bool) for u in U]
    spiky = np.zeros(n_s, bool) if spiky is None else np.array(spiky, bool, copy=True)
    cand = [np.flatnonzero(a > z[k]) for k, a in enumerate(A)]
    if n_s < 2 or not any(c.size for c in cand):
        return out, spiky
    near = []  # every sensor's largest gated residual within +- tol of each of its samples
    for j, a in enumerate(A):
        g = np.where(a > z_corr[j], a, 0.0)
        dt = float(ts[j][1] - ts[j][0]) if len(ts[j]) > 1 else 1.0
        h = max(int(math.ceil(tol_s / dt - 1e-9)), 0)
        m = g.copy()
        for d in range(1, min(h, len(g) - 1) + 1):
            np.maximum(m[d:], g[:-d], out=m[d:])
            np.maximum(m[:-d], g[d:], out=m[:-d])
        near.append(m)

    def lone(k: int, use: np.ndarray) -> np.ndarray:
        c = cand[k]
        tk = ts[k][c]
        best = np.zeros(c.size)
        for j in np.flatnonzero(use):
            if j == k or not len(ts[j]):
                continue
            dtj = float(ts[j][1] - ts[j][0]) if len(ts[j]) > 1 else 0.0
            idx = np.clip(np.searchsorted(ts[j], tk), 0, len(ts[j]) - 1)
            lo = np.clip(idx - 1, 0, len(ts[j]) - 1)  # the nearer of the two neighbours
            pick = np.where(np.abs(ts[j][lo] - tk) < np.abs(ts[j][idx] - tk), lo, idx)
            ok = np.abs(ts[j][pick] - tk) <= tol_s + 0.5 * dtj
            np.maximum(best, np.where(ok, near[j][pick], 0.0), out=best)
        return c[best < fraction * A[k][c]]

    every = np.ones(n_s, bool)
    for k in range(n_s):
        if cand[k].size and not spiky[k]:
            lk = lone(k, every)
            spiky[k] = bool(lk.size) and (inside is None or not inside[k][lk].all())
    for k in np.flatnonzero(spiky):
        if not cand[k].size:
            continue
        lk = lone(k, ~spiky)
        if not lk.size:
            continue
        # runs of lone samples (neighbours at most 2 samples apart), their peaks and times
        runs = np.split(lk, np.flatnonzero(np.diff(lk) > 2) + 1)
        pk = np.array([A[k][r].max() for r in runs])
        tp = np.array([ts[k][r[np.argmax(A[k][r])]] for r in runs])
        m = out[k]
        for r, p, t in zip(runs, pk, tp):
            if shadow_s > 0 and np.any((np.abs(tp - t) <= shadow_s) & (pk > 2.0 * p)):
                continue  # ringing of a larger spike: gone once that one is repaired
            seg = np.arange(r[0], r[-1] + 1)
            m[seg[A[k][seg] >= 0.5 * p]] = True
        m[1:] |= m[:-1].copy()
        m[:-1] |= m[1:].copy()
    return out, spiky


def fill_masked(y: np.ndarray, bad: np.ndarray) -> np.ndarray:
    """``y`` with the ``bad`` samples replaced by the straight line between the good samples
    either side (the ends: the nearest good sample)."""
    y = np.array(y, dtype=np.float64, copy=True)
    bad = np.asarray(bad, bool)
    if not bad.any() or bad.all():
        return y
    i = np.arange(len(y))
    good = ~bad & np.isfinite(y)
    y[bad] = np.interp(i[bad], i[good], y[good])
    return y
