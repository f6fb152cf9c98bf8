"""Export passages and their estimates to a rerun recording (.rrd) for visual review.

One recording holds any number of passages, each under its own entity path
``/<name>`` (``name`` from the file stem, made unique)::

    /<name>/signals/x_<pos>m/<rail>/<sensor>_<unit>/raw          Scalars on timeline "time" (s)
    /<name>/signals/x_<pos>m/<rail>/<sensor>_<unit>/filtered     low-pass (TDA cut-off, Tab. 2.1)
    /<name>/signals/x_<pos>m/<rail>/<sensor>_<unit>/axles_fda    SeriesPoints at estimated crossings
    /<name>/signals/x_<pos>m/<rail>/<sensor>_<unit>/axles_truth  SeriesPoints at true crossings
    /<name>/fda/spectrogram/<sensor>/db       SegmentationImage of dB levels (colours, labels from
                                              the AnnotationContext on .../spectrogram),
                                              Transform3D to scene (time ms, -frequency Hz)
    /<name>/fda/max_psd_db/<sensor>           max-PSD curve on "time"; .../threshold: the cut-off
    /<name>/fda/axles                         TextLog, one line per axle at its crossing time
    /<name>/tda/autocorr, /<name>/tda/xcorr/<a>-<b>   BarCharts over lag (s) + picked peaks
    /<name>/wim/wheel_loads_kN/<rail>[_truth], /<name>/wim/axle_loads_kN[_truth],
    /<name>/wim/vehicle_mass_t[_truth]        BarCharts over axle / vehicle number
    /<name>/wim/top_view/vehicle_<i>          top-view sketch with wheel loads and CoG
    /<name>/log                               TextLog of results and flags
    /<name>/report                            TextDocument (markdown) of summaries and truth

Station, passage info and provenance are recording properties
(``/__properties/<name>/...``) and static ``AnyValues`` on ``/<name>``. The
default blueprint is saved in the file: one tab per passage, signal plots on
top, spectrograms and results below.

Long records are decimated for display (min/max per bucket, so peaks stay),
keeping full resolution in a window around every detected axle.
"""

from __future__ import annotations

import json
import logging
import os
import re
import uuid
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from railrec.jsonutil import to_jsonable
from railrec.errors import RailrecError
from railrec.passage import Passage, Signal

logger = logging.getLogger("railrec")

#: display unit and factor from SI, per sensor kind
DISPLAY_UNIT: dict[str, tuple[str, float]] = {
    "load_cell": ("kN", 1e-3),
    "strain_gauge": ("ustrain", 1e6),
    "fbg": ("pm", 1e12),
}

#: thesis Tab. 2.1: speed (m/s) -> low-pass cut-off (Hz) used by TDA
TDA_CUTOFF_TABLE = np.array(
    [[2, 27], [10, 35], [20, 45], [30, 55], [40, 65], [50, 75], [60, 85], [70, 95], [80, 105]],
    dtype=float,
)

_RAIL_COLOR = {"left": (31, 119, 180), "right": (255, 127, 14)}
_RAIL_COLOR_FILT = {"left": (20, 60, 110), "right": (160, 70, 0)}
_EST_COLOR = (214, 39, 40)
_TRUTH_COLOR = (44, 160, 44)

# viridis anchors (9 points) for the spectrogram colour map
_VIRIDIS = np.array(
    [
        [68, 1, 84],
        [71, 44, 122],
        [59, 81, 139],
        [44, 113, 142],
        [33, 144, 141],
        [39, 173, 129],
        [92, 200, 99],
        [170, 220, 50],
        [253, 231, 37],
    ],
    dtype=float,
)


class ViewerError(RailrecError):
    """Invalid viewer export request (bad decimation, empty passage list, unwritable output)."""


# ----------------------------------------------------------------------------
# pure numpy kernels
# ----------------------------------------------------------------------------


def auto_decimation(n: int, max_points: int) -> int:
    """Decimation factor q so that min/max decimation of n samples keeps ≤ max_points points.

    Parameters
    ----------
    n : int — number of samples
    max_points : int — display budget in points per channel (≥ 2)

    Returns
    -------
    int — q ≥ 1 (1 means full resolution); min/max keeps 2 points per bucket of q samples
    """
    if max_points < 2:
        raise ViewerError(f"{max_points=} must be >= 2")
    if n <= max_points:
        return 1
    return int(np.ceil(2 * n / max_points))


def minmax_indices(x: np.ndarray, q: int, keep: np.ndarray | None = None) -> np.ndarray:
    """Indices of the samples kept by min/max decimation with factor q.

    Each bucket of q consecutive samples keeps its minimum and maximum, so that
    peaks survive decimation; samples where ``keep`` is true are all kept; the
    first and last sample are always kept.

    Parameters
    ----------
    x : numpy.ndarray — samples (1-D)
    q : int — bucket length in samples (1: keep everything)
    keep : numpy.ndarray of bool or None — samples to keep at full resolution

    Returns
    -------
    numpy.ndarray of int64 — sorted unique sample indices
    """
    n = len(x)
    if q < 1:
        raise ViewerError(f"decimation {q=} must be >= 1")
    if q == 1 or n <= 2:
        return np.arange(n, dtype=np.int64)
    nb = -(-n // q)
    pad = nb * q - n
    xp = np.pad(x, (0, pad), mode="edge") if pad else x
    b = xp.reshape(nb, q)
    base = np.arange(nb, dtype=np.int64) * q
    imin = np.minimum(base + np.argmin(b, axis=1), n - 1)
    imax = np.minimum(base + np.argmax(b, axis=1), n - 1)
    parts = [imin, imax, np.array([0, n - 1], dtype=np.int64)]
    if keep is not None:
        parts.append(np.flatnonzero(keep).astype(np.int64))
    return np.unique(np.concatenate(parts))


def window_mask(times_s: np.ndarray, centres_s: Iterable[float], half_width_s: float) -> np.ndarray:
    """Boolean mask of the samples within ±half_width_s of any centre.

    Parameters
    ----------
    times_s : numpy.ndarray — sorted sample times in s
    centres_s : iterable of float — window centres in s (e.g. axle crossing times)
    half_width_s : float — half width of each window in s
    """
    c = np.asarray(list(centres_s), dtype=float)
    mask = np.zeros(len(times_s), dtype=bool)
    if c.size == 0 or half_width_s <= 0:
        return mask
    lo = np.searchsorted(times_s, c - half_width_s, side="left")
    hi = np.searchsorted(times_s, c + half_width_s, side="right")
    delta = np.zeros(len(times_s) + 1, dtype=np.int64)
    np.add.at(delta, lo, 1)
    np.add.at(delta, hi, -1)
    return np.cumsum(delta[:-1]) > 0


def tda_cutoff_hz(speed_mps: float) -> float:
    """Low-pass cut-off in Hz for a speed in m/s (thesis Tab. 2.1, linear, clamped)."""
    return float(np.interp(abs(speed_mps), TDA_CUTOFF_TABLE[:, 0], TDA_CUTOFF_TABLE[:, 1]))


@dataclass(frozen=True)
class Spectrogram:
    """A spectrogram in dB with its axes.

    Attributes
    ----------
    db : numpy.ndarray — (n_freq, n_time) PSD in dB relative to its maximum (≤ 0)
    t_s : numpy.ndarray — window centre times in s from the first sample
    f_hz : numpy.ndarray — bin frequencies in Hz
    """

    db: np.ndarray
    t_s: np.ndarray
    f_hz: np.ndarray

    @property
    def dt_s(self) -> float:
        return float(self.t_s[1] - self.t_s[0]) if len(self.t_s) > 1 else 0.0

    @property
    def df_hz(self) -> float:
        return float(self.f_hz[1] - self.f_hz[0]) if len(self.f_hz) > 1 else 0.0


def spectrogram_db(
    x: np.ndarray,
    fs: float,
    *,
    window_s: float = 0.040,
    overlap: float = 0.4,
    sll_db: float = 50.0,
    fmax_hz: float = 500.0,
    max_freq_bins: int = 128,
    max_columns: int = 2000,
    floor_db: float = -80.0,
) -> Spectrogram:
    """Spectrogram of a normalised signal (Taylor window, as FDA), in dB re its maximum.

    Parameters
    ----------
    x : numpy.ndarray — samples (any unit; normalised to unit peak)
    fs : float — sampling rate in Hz
    window_s : float — window length in s (thesis Tab. 2.5: 40 samples at 1 kHz)
    overlap : float — window overlap in [0, 1)
    sll_db : float — Taylor side-lobe level in dB (positive)
    fmax_hz : float — highest frequency shown in Hz (clipped to Nyquist)
    max_freq_bins : int — at most this many frequency rows up to fmax_hz (zero padding otherwise)
    max_columns : int — adjacent windows are max-pooled to keep at most this many columns
    floor_db : float — lowest dB value kept

    Returns
    -------
    Spectrogram — dB image (frequency × time) with window-centre times (s) and frequencies (Hz)
    """
    from scipy.signal import ShortTimeFFT
    from scipy.signal.windows import taylor

    if not (0 <= overlap < 1):
        raise ViewerError(f"{overlap=} must be in [0, 1)")
    m = max(8, int(round(window_s * fs)))
    hop = max(1, int(round(m * (1 - overlap))))
    fmax = min(fmax_hz, fs / 2)
    # zero padding: fine enough to show ~max_freq_bins rows below fmax, at least the window length
    mfft = 1 << int(np.ceil(np.log2(max(m, 1))))
    while mfft < 8 * m and (mfft * fmax / fs) * 2 <= max_freq_bins:
        mfft *= 2
    # phase_shift=None: no per-slice roll (|S|² does not depend on the phase convention)
    sft = ShortTimeFFT(
        taylor(m, nbar=4, sll=sll_db, norm=True),
        hop,
        fs,
        mfft=mfft,
        scale_to="psd",
        phase_shift=None,
    )
    peak = np.max(np.abs(x)) if len(x) else 0.0
    xn = x / peak if peak > 0 else np.asarray(x, dtype=float)
    p = sft.spectrogram(xn, p0=0, p1=sft.p_max(len(x)))
    t = sft.t(len(x), p0=0, p1=sft.p_max(len(x)))
    f = sft.f
    nf = int(np.searchsorted(f, fmax, side="right"))
    p, f = p[:nf], f[:nf]
    pool = -(-p.shape[1] // max_columns) if p.shape[1] > max_columns else 1
    if pool > 1:
        nt = p.shape[1] // pool
        p = p[:, : nt * pool].reshape(nf, nt, pool).max(axis=2)
        t = t[: nt * pool].reshape(nt, pool).mean(axis=1)
    pmax = p.max() if p.size else 0.0
    with np.errstate(divide="ignore"):
        db = 10 * np.log10(p / pmax) if pmax > 0 else np.full_like(p, floor_db)
    return Spectrogram(np.maximum(db, floor_db), np.asarray(t, float), np.asarray(f, float))


def colorize(db: np.ndarray, lo_db: float = -60.0, hi_db: float = 0.0) -> np.ndarray:
    """Map dB values to RGB uint8 with a viridis colour map (lo_db → dark, hi_db → yellow)."""
    u = np.clip((db - lo_db) / (hi_db - lo_db), 0.0, 1.0) * (len(_VIRIDIS) - 1)
    i = np.minimum(u.astype(np.int64), len(_VIRIDIS) - 2)
    w = (u - i)[..., None]
    rgb = _VIRIDIS[i] * (1 - w) + _VIRIDIS[i + 1] * w
    return np.round(rgb).astype(np.uint8)


#: number of dB levels of the spectrogram image (class ids 1..DB_LEVELS; 0 is rerun's background)
DB_LEVELS = 240


def quantize_db(
    db: np.ndarray, lo_db: float = -60.0, hi_db: float = 0.0, levels: int = DB_LEVELS
) -> np.ndarray:
    """Quantize dB values to class ids 1..levels (uint8), lo_db → 1, hi_db → levels."""
    u = np.clip((db - lo_db) / (hi_db - lo_db), 0.0, 1.0)
    return (1 + np.round(u * (levels - 1))).astype(np.uint8)


def level_db(
    class_id: np.ndarray | int, lo_db: float = -60.0, hi_db: float = 0.0, levels: int = DB_LEVELS
) -> np.ndarray:
    """dB value of a class id of :func:`quantize_db`."""
    return lo_db + (np.asarray(class_id, dtype=float) - 1) / (levels - 1) * (hi_db - lo_db)


# ----------------------------------------------------------------------------
# Passage layer
# ----------------------------------------------------------------------------


@dataclass
class ExportResult:
    """What :func:`export` wrote.

    Attributes
    ----------
    path : Path — the .rrd file
    roots : list[str] — entity path root of each passage, in input order
    n_scalars : int — scalar rows logged (all passages, all series)
    bytes : int — file size in bytes
    """

    path: Path
    roots: list[str] = field(default_factory=list)
    n_scalars: int = 0
    bytes: int = 0


def _safe(name: str) -> str:
    s = re.sub(r"[^A-Za-z0-9_.\-]", "_", name).strip("._") or "passage"
    return s


def _arr(v: Any) -> np.ndarray:
    return np.asarray(v, dtype=float).ravel()


def _jsonable(v: Any) -> Any:
    return to_jsonable(v)


def _signal_entity(root: str, sig: Signal) -> str:
    unit = DISPLAY_UNIT[sig.sensor.kind][0]
    return f"{root}/signals/x_{sig.sensor.position_m:.2f}m/{sig.sensor.rail}/{sig.sensor.id}_{unit}"


def _group_entity(root: str, position_m: float) -> str:
    return f"{root}/signals/x_{position_m:.2f}m"


def _speed_of(p: Passage) -> float | None:
    for name in ("fda", "tda"):
        est = p.estimates.get(name, {})
        v = est.get("speed_mps")
        if v is None and isinstance(est.get("summary"), Mapping):
            v = est["summary"].get("speed_mps")
        a = _finite(v)
        if a is not None and a != 0:
            return a
    return None


def _finite(v: Any) -> float | None:
    """First value of a scalar/array estimate as float, or None if missing, empty or not finite."""
    if v is None:
        return None
    try:
        a = np.asarray(v, dtype=float).ravel()
    except (TypeError, ValueError):
        return None
    return float(a[0]) if a.size and np.isfinite(a[0]) else None


def _axle_times(p: Passage, sensor_id: str) -> np.ndarray | None:
    fda = p.estimates.get("fda", {})
    v = fda.get(f"axle_times_s/{sensor_id}")
    if v is None and isinstance(fda.get("summary"), Mapping):
        v = (fda["summary"].get("axle_times_s") or {}).get(sensor_id)
    return None if v is None else _arr(v)


class _Exporter:
    def __init__(
        self,
        rec: Any,
        decimate: int | str,
        max_points: int,
        axle_window_s: float | None,
        spectrogram: bool,
        filtered: bool,
        spec_kwargs: Mapping[str, Any],
    ):
        import rerun as rr

        self.rr = rr
        self.rec = rec
        self.decimate = decimate
        self.max_points = max_points
        self.axle_window_s = axle_window_s
        self.spectrogram = spectrogram
        self.filtered = filtered
        self.spec_kwargs = dict(spec_kwargs)
        self.n_scalars = 0
        self._log: list[tuple[float, str, str]] = []

    # -- low level --------------------------------------------------------
    def scalars(self, entity: str, t_s: np.ndarray, values: np.ndarray) -> None:
        rr = self.rr
        self.rec.send_columns(
            entity,
            indexes=[rr.TimeColumn("time", duration=np.asarray(t_s, float))],
            columns=rr.Scalars.columns(scalars=np.asarray(values, float)),
        )
        self.n_scalars += len(t_s)

    def static(self, entity: str, *archetypes: Any) -> None:
        for a in archetypes:
            self.rec.log(entity, a, static=True)

    # -- one passage ---------------------------------------------------------
    def passage(self, p: Passage, root: str, title: str) -> dict[str, Any]:
        """Log one passage under ``root``; returns the layout facts for the blueprint."""
        rr = self.rr
        t_ref = min(s.t0_ns for s in p.signals) if p.signals else p.start_time_ns
        layout: dict[str, Any] = {
            "root": root,
            "title": title,
            "groups": [],
            "spectrograms": [],
            "fda_curves": False,
            "axle_log": False,
            "tda": [],
            "wim_bars": [],
            "top_view": False,
        }
        speed = _speed_of(p)
        half = self.axle_window_s
        if half is None:
            half = float(np.clip(0.6 / abs(speed), 0.005, 0.1)) if speed else 0.05
        tda_est = p.estimates.get("tda", {})
        tda_cut = _finite(tda_est.get("cutoff_hz"))
        if tda_cut is not None and tda_cut > 0:
            cutoff = tda_cut  # the cut-off TDA used
        else:
            cutoff = tda_cutoff_hz(speed if speed else (p.truth or {}).get("speed_mps", 20.0))
        tda_ref = tda_est.get("reference") if isinstance(tda_est.get("reference"), str) else None

        self._metadata(p, root, title, t_ref)
        truth = p.truth or {}
        truth_times = truth.get("axle_times_s") or {}
        groups: dict[float, str] = {}
        if self.spectrogram:
            self.static(f"{root}/fda/spectrogram", _db_annotation(rr))
        for sig in p.signals:
            unit, factor = DISPLAY_UNIT[sig.sensor.kind]
            ent = _signal_entity(root, sig)
            groups.setdefault(sig.sensor.position_m, _group_entity(root, sig.sensor.position_m))
            t = (sig.t0_ns - t_ref) / 1e9 + sig.times()
            x = sig.samples * factor
            est_t = _axle_times(p, sig.sensor.id)
            if self.decimate == "auto":
                q = auto_decimation(len(x), self.max_points)
            else:
                q = int(self.decimate)
            keep = window_mask(t, est_t, half) if (q > 1 and est_t is not None) else None
            idx = minmax_indices(x, q, keep)
            self.static(
                f"{ent}/raw",
                rr.SeriesLines(
                    colors=[_RAIL_COLOR[sig.sensor.rail]],
                    widths=[1.0],
                    names=[f"{sig.sensor.id} raw [{unit}]"],
                ),
                rr.AnyValues(
                    sensor_id=sig.sensor.id,
                    kind=sig.sensor.kind,
                    rail=sig.sensor.rail,
                    position_m=sig.sensor.position_m,
                    unit=unit,
                    fs_hz=sig.fs,
                    n_samples=len(x),
                    decimation=q,
                    n_shown=len(idx),
                ),
            )
            self.scalars(f"{ent}/raw", t[idx], x[idx])
            if self.filtered and len(x) > 27:
                from scipy.signal import butter, sosfiltfilt

                fc = min(cutoff, 0.45 * sig.fs)
                sos = butter(4, fc, fs=sig.fs, output="sos")
                xf = sosfiltfilt(sos, x)
                # the low-passed signal needs ~10 samples per cut-off period, not the raw decimation
                stride = max(1, int(sig.fs // (10 * fc)))
                fidx = np.union1d(idx[::stride], [len(x) - 1]) if stride > 1 else idx
                self.static(
                    f"{ent}/filtered",
                    rr.SeriesLines(
                        colors=[_RAIL_COLOR_FILT[sig.sensor.rail]],
                        widths=[1.5],
                        names=[f"{sig.sensor.id} low-pass {fc:.0f} Hz [{unit}]"],
                    ),
                )
                self.scalars(f"{ent}/filtered", t[fidx], xf[fidx])
            if est_t is not None and est_t.size:
                self.static(
                    f"{ent}/axles_fda",
                    rr.SeriesPoints(
                        colors=[_EST_COLOR],
                        markers=["cross"],
                        marker_sizes=[6.0],
                        names=[f"{sig.sensor.id} FDA axles"],
                    ),
                )
                self.scalars(f"{ent}/axles_fda", est_t, np.interp(est_t, t, x))
            if tda_ref == sig.sensor.id and tda_est.get("axle_times_s") is not None:
                ta = _arr(tda_est["axle_times_s"])
                if ta.size:
                    self.static(
                        f"{ent}/axles_tda",
                        rr.SeriesPoints(
                            colors=[(148, 103, 189)],
                            markers=["diamond"],
                            marker_sizes=[5.0],
                            names=[f"{sig.sensor.id} TDA axles"],
                        ),
                    )
                    self.scalars(f"{ent}/axles_tda", ta, np.interp(ta, t, x))
            tt = truth_times.get(sig.sensor.id)
            if tt is not None and len(tt):
                tt = _arr(tt)
                self.static(
                    f"{ent}/axles_truth",
                    rr.SeriesPoints(
                        colors=[_TRUTH_COLOR],
                        markers=["circle"],
                        marker_sizes=[4.0],
                        names=[f"{sig.sensor.id} true axles"],
                    ),
                )
                self.scalars(f"{ent}/axles_truth", tt, np.interp(tt, t, x))
            if self.spectrogram and len(x) >= 16:
                ext = self._spectrogram(root, sig, x, t[0], est_t)
                layout["spectrograms"].append(sig.sensor.id)
                layout.setdefault("spectrogram_extents", []).append(ext)
        layout["groups"] = [(pos, ent) for pos, ent in sorted(groups.items())]
        self._fda(p, root, layout, truth)
        self._tda(p, root, layout, truth)
        self._wim(p, root, layout, truth)
        self._health_log(p, root)
        self._report(p, root, title)
        self.flush_log(root)
        return layout

    def _spectrogram(
        self, root: str, sig: Signal, x: np.ndarray, t0: float, axle_t: np.ndarray | None
    ) -> tuple[tuple[float, float], tuple[float, float]]:
        """Log the spectrogram image of one signal with axis labels; return its scene extent
        ((x0, x1), (y0, y1)) including the labels, for the view's visual bounds."""
        rr = self.rr
        sp = spectrogram_db(x, sig.fs, **self.spec_kwargs)
        ent = f"{root}/fda/spectrogram/{sig.sensor.id}"
        dt, df = sp.dt_s, sp.df_hz
        # image row 0 = highest frequency; scene units: x = time in ms, y = -frequency in Hz.
        # One byte per pixel: dB level as class id, coloured and labelled by the annotation context.
        img = quantize_db(sp.db[::-1])
        f_top = float(sp.f_hz[-1])
        t_left = (t0 + float(sp.t_s[0]) - dt / 2) * 1e3
        self.rec.log(
            f"{ent}/db",
            rr.Transform3D(translation=[t_left, -(f_top + df / 2), 0.0], scale=[dt * 1e3, df, 1.0]),
            static=True,
        )
        self.rec.log(f"{ent}/db", rr.SegmentationImage(img, opacity=1.0), static=True)
        self.static(
            f"{ent}/db",
            rr.AnyValues(
                x_axis="time in ms from the first sample",
                y_axis="minus frequency in Hz (higher frequencies drawn higher)",
                time_start_s=t0 + float(sp.t_s[0]),
                time_step_s=dt,
                n_time=int(sp.db.shape[1]),
                frequency_start_hz=float(sp.f_hz[0]),
                frequency_step_hz=df,
                n_frequency=int(sp.db.shape[0]),
                db_range=[-60.0, 0.0],
                db_levels=DB_LEVELS,
            ),
        )
        if axle_t is not None and axle_t.size:
            strips = [[[ta * 1e3, 0.0], [ta * 1e3, -(f_top + df / 2)]] for ta in axle_t]
            self.static(
                f"{ent}/axles",
                rr.LineStrips2D(
                    strips,
                    colors=[_EST_COLOR],
                    radii=[0.5 * dt * 1e3 / 4],
                    labels=[f"axle {i + 1}" for i in range(len(strips))],
                    show_labels=False,
                    draw_order=10.0,
                ),
            )
        # axis labels in the scene (a 2D view draws no axes): frequency ticks left of the image,
        # time ticks below it, at round values
        t_right = t_left + dt * 1e3 * sp.db.shape[1]
        f_step = _nice_step(f_top, 5)
        f_ticks = np.arange(f_step, f_top + 1e-9, f_step)  # 0 Hz would crowd the time labels
        t_lo, t_hi = t_left / 1e3, t_right / 1e3
        t_step = _nice_step(t_hi - t_lo, 8)
        t_ticks = np.arange(np.ceil(t_lo / t_step) * t_step, t_hi + 1e-9, t_step)
        pad = 0.09 * (t_right - t_left)
        fmt_t = "{:.0f} s" if t_step >= 1 else ("{:.1f} s" if t_step >= 0.1 else "{:.2f} s")
        self.static(
            f"{ent}/axis",
            rr.Points2D(
                [[t_left - pad / 2, -f] for f in f_ticks] + [[tt * 1e3, df * 3] for tt in t_ticks],
                radii=[0.5],
                colors=[(200, 200, 200)],
                labels=[f"{f:.0f} Hz" for f in f_ticks]
                + [fmt_t.format(tt + 0.0) for tt in t_ticks],  # + 0.0: no "-0.0 s"
                show_labels=True,
                draw_order=20.0,
            ),
        )
        return ((t_left - 1.1 * pad, t_right + pad / 4), (-(f_top + df / 2) - 0.05 * f_top,
                                                          0.12 * f_top))

    def _fda(self, p: Passage, root: str, layout: dict, truth: Mapping) -> None:
        rr = self.rr
        fda = p.estimates.get("fda")
        if not fda:
            return
        summ = fda.get("summary") if isinstance(fda.get("summary"), Mapping) else {}
        tmin, tmax = np.inf, -np.inf
        curves = [
            (k, f"max_psd_t_s/{k.split('/', 1)[1]}", k.split("/", 1)[1])
            for k in fda
            if k.startswith("max_psd_db/")
        ]
        curves.append(("combined_psd_db", "combined_psd_t_s", "all_sensors"))
        for key, tk, sid in curves:
            if key in fda and tk in fda:
                tt, vv = _arr(fda[tk]), _arr(fda[key])
                if tt.size != vv.size or tt.size == 0:
                    logger.warning("fda: %s and %s differ in length; not shown", key, tk)
                    continue
                style = dict(widths=[2.5], colors=[_EST_COLOR]) if sid == "all_sensors" else {}
                self.static(
                    f"{root}/fda/max_psd_db/{sid}",
                    rr.SeriesLines(names=[f"{sid} max PSD [dB]"], **style),
                )
                self.scalars(f"{root}/fda/max_psd_db/{sid}", tt, vv)
                tmin, tmax = min(tmin, tt[0]), max(tmax, tt[-1])
                layout["fda_curves"] = True
        if layout["fda_curves"]:
            thr = _finite(fda.get("threshold_db"))
            thr = -24.0 if thr is None else thr
            self.static(
                f"{root}/fda/max_psd_db/threshold",
                rr.SeriesLines(colors=[(0, 0, 0)], widths=[2.0], names=[f"threshold {thr:g} dB"]),
            )
            self.scalars(
                f"{root}/fda/max_psd_db/threshold", np.array([tmin, tmax]), np.array([thr, thr])
            )
        # one text-log line per axle
        times = [(_arr(fda[k]), k.split("/", 1)[1]) for k in fda if k.startswith("axle_times_s/")]
        if not times and isinstance(summ.get("axle_times_s"), Mapping):
            times = [(_arr(v), k) for k, v in summ["axle_times_s"].items()]
        speed = fda.get("speed_mps", summ.get("speed_mps"))
        axle_speeds = fda.get("axle_speeds_mps", summ.get("axle_speeds_mps"))
        axle_speeds = None if axle_speeds is None else _arr(axle_speeds)
        n = max((len(a) for a, _ in times), default=0)
        if n:
            tmat = np.full((len(times), n), np.nan)
            for i, (a, _) in enumerate(times):
                tmat[i, : len(a)] = a
            tmean = np.nanmean(tmat, axis=0)
            lines, when = [], []
            tt_truth = truth.get("axle_times_s") or {}
            for j in range(n):
                v = axle_speeds[j] if axle_speeds is not None and j < len(axle_speeds) else speed
                n_sens = int(np.sum(np.isfinite(tmat[:, j])))
                msg = f"axle {j + 1}: t = {tmean[j]:.4f} s (mean of {n_sens} sensors)"
                if _finite(v) is not None:
                    msg += f", v = {_finite(v):.2f} m/s"
                tj = [tt_truth[s][j] for _, s in times if s in tt_truth and j < len(tt_truth[s])]
                if tj:
                    msg += f"; truth t = {np.mean(tj):.4f} s"
                lines.append(msg)
                when.append(tmean[j])
            order = np.argsort(when)
            self.rec.send_columns(
                f"{root}/fda/axles",
                indexes=[rr.TimeColumn("time", duration=np.asarray(when)[order])],
                columns=rr.TextLog.columns(
                    text=[lines[i] for i in order], level=["INFO"] * len(lines)
                ),
            )
            layout["axle_log"] = True

    def _tda(self, p: Passage, root: str, layout: dict, truth: Mapping) -> None:
        rr = self.rr
        tda = p.estimates.get("tda")
        if not tda:
            return
        curves: list[tuple[str, np.ndarray, np.ndarray, np.ndarray | None]] = []
        if "autocorr/lag_s" in tda and "autocorr/value" in tda:
            pk = _arr(tda["peaks/lag_s"]) if "peaks/lag_s" in tda else None
            curves.append(
                ("autocorr", _arr(tda["autocorr/lag_s"]), _arr(tda["autocorr/value"]), pk)
            )
        for key in sorted(tda):
            m = re.fullmatch(r"xcorr/(.+)/lag_s", key)
            if m and f"xcorr/{m.group(1)}/value" in tda:
                lag, val = _arr(tda[key]), _arr(tda[f"xcorr/{m.group(1)}/value"])
                pk = lag[[int(np.argmax(val))]] if val.size else None
                curves.append((f"xcorr/{_safe(m.group(1))}", lag, val, pk))
        for name, lag, val, pk in curves:
            if lag.size != val.size or lag.size < 2:
                logger.warning("tda: %s lag and value differ in length; not shown", name)
                continue
            idx = minmax_indices(val, auto_decimation(len(val), self.max_points))
            w = float(np.median(np.diff(lag)))
            ent = f"{root}/tda/{name}"
            self.static(
                ent,
                rr.BarChart(
                    val[idx].astype(np.float32),
                    abscissa=lag[idx].astype(np.float32),
                    widths=np.full(len(idx), w, dtype=np.float32),
                    color=(100, 100, 100),
                ),
            )
            if pk is not None and pk.size:
                self.static(
                    f"{ent}/peaks",
                    rr.BarChart(
                        np.interp(pk, lag, val),
                        abscissa=pk,
                        widths=np.full(len(pk), 4 * w),
                        color=_EST_COLOR,
                    ),
                )
            layout["tda"].append(ent)
        summ = tda.get("summary") if isinstance(tda.get("summary"), Mapping) else {}
        speed = tda.get("speed_mps", summ.get("speed_mps"))
        if speed is not None:
            sp = _finite(speed)
            msg = f"TDA: speed {sp:.3f} m/s" if sp is not None else "TDA: no speed"
            for k, label in (("direction", "direction"), ("axle_count", "axles")):
                v = _finite(tda.get(k, summ.get(k)))
                if v is not None:
                    msg += f", {label} {int(v):+d}" if k == "direction" else f", {label} {int(v)}"
            if "pair_speeds_mps" in tda:
                msg += (
                    " (pairs: "
                    + ", ".join(f"{v:.2f}" for v in _arr(tda["pair_speeds_mps"]))
                    + " m/s)"
                )
            if truth.get("speed_mps") is not None:
                msg += f"; truth {float(truth['speed_mps']):.3f} m/s"
            self.log_line(root, msg)

    def _health_log(self, p: Passage, root: str) -> None:
        """The signal-health decisions and quality verdicts (docs/health.md) in the log."""
        from railrec.health import report_lines

        rep = {n: e.get("summary") for n, e in p.estimates.items() if isinstance(e, Mapping)}
        for line in report_lines(rep):
            ok = line.split("quality: ", 1)[-1].startswith("ok")
            self.log_line(root, line.strip(), level="INFO" if ok else "WARN")

    def log_line(self, root: str, msg: str, level: str = "INFO", t: float = 0.0) -> None:
        self._log.append((t, msg, level))

    def flush_log(self, root: str) -> None:
        rr = self.rr
        if self._log:
            t, text, level = zip(*self._log)
            self.rec.send_columns(
                f"{root}/log",
                indexes=[rr.TimeColumn("time", duration=list(t))],
                columns=rr.TextLog.columns(text=list(text), level=list(level)),
            )
        self._log = []

    def _bars(
        self, ent: str, values: np.ndarray, x: np.ndarray, width: float, color: tuple
    ) -> None:
        self.static(
            ent,
            self.rr.BarChart(values, abscissa=x, widths=np.full(len(values), width), color=color),
        )

    def _wim(self, p: Passage, root: str, layout: dict, truth: Mapping) -> None:
        wim = p.estimates.get("wim")
        truth_loads = truth.get("static_wheel_loads_N") or {}
        if not wim:
            return
        rails = [("left", -0.3, (31, 119, 180)), ("right", 0.1, (255, 127, 14))]
        loads: dict[str, np.ndarray] = {}
        for rail, off, color in rails:
            key = f"wheel_loads_N/{rail}"
            if key in wim:
                v = _arr(wim[key]) / 1e3
                loads[rail] = v
                self._bars(
                    f"{root}/wim/wheel_loads_kN/{rail}",
                    v,
                    np.arange(1, len(v) + 1) + off,
                    0.18,
                    color,
                )
            if rail in truth_loads:
                v = _arr(truth_loads[rail]) / 1e3
                self._bars(
                    f"{root}/wim/wheel_loads_kN/{rail}_truth",
                    v,
                    np.arange(1, len(v) + 1) + off + 0.2,
                    0.18,
                    _TRUTH_COLOR,
                )
        if loads:
            layout["wim_bars"].append(f"{root}/wim/wheel_loads_kN")
        axle = wim.get("axle_loads_N")
        if axle is None and len(loads) == 2 and len(loads["left"]) == len(loads["right"]):
            axle = (loads["left"] + loads["right"]) * 1e3
        if axle is not None:
            a = _arr(axle) / 1e3
            self._bars(
                f"{root}/wim/axle_loads_kN/estimate",
                a,
                np.arange(1, len(a) + 1) - 0.2,
                0.35,
                _EST_COLOR,
            )
            if "left" in truth_loads and "right" in truth_loads:
                ta = (_arr(truth_loads["left"]) + _arr(truth_loads["right"])) / 1e3
                self._bars(
                    f"{root}/wim/axle_loads_kN/truth",
                    ta,
                    np.arange(1, len(ta) + 1) + 0.2,
                    0.35,
                    _TRUTH_COLOR,
                )
            layout["wim_bars"].append(f"{root}/wim/axle_loads_kN")
        vehicles = wim.get("vehicles")
        if vehicles is None and isinstance(wim.get("summary"), Mapping):
            vehicles = wim["summary"].get("vehicles")
        truth_veh = truth.get("vehicles") or []
        if vehicles:
            mass = np.array([float(v.get("mass_t", np.nan)) for v in vehicles])
            self._bars(
                f"{root}/wim/vehicle_mass_t/estimate",
                mass,
                np.arange(1, len(mass) + 1) - 0.2,
                0.35,
                _EST_COLOR,
            )
            if truth_veh:
                tm = np.array([float(v.get("mass_t", np.nan)) for v in truth_veh])
                self._bars(
                    f"{root}/wim/vehicle_mass_t/truth",
                    tm,
                    np.arange(1, len(tm) + 1) + 0.2,
                    0.35,
                    _TRUTH_COLOR,
                )
            layout["wim_bars"].append(f"{root}/wim/vehicle_mass_t")
            self._top_view(p, root, vehicles, truth_veh, loads)
            layout["top_view"] = True
        flags = wim.get("flags")
        if flags:
            for msg in _flag_lines(flags):
                self.log_line(root, f"WIM flag: {msg}", level="WARN")
        cond = _finite(wim.get("condition_number"))
        if cond is not None:
            self.log_line(root, f"WIM: condition number {cond:.3g}")

    def _top_view(
        self,
        p: Passage,
        root: str,
        vehicles: Sequence[Mapping],
        truth_veh: Sequence[Mapping],
        loads: Mapping[str, np.ndarray],
    ) -> None:
        """Top view per vehicle: x along the vehicle in m (+ towards the first axle), up = left."""
        rr = self.rr
        fda = p.estimates.get("fda", {})
        spacing = fda.get("axle_spacing_m")
        if spacing is None and isinstance(fda.get("summary"), Mapping):
            spacing = fda["summary"].get("axle_spacing_m")
        truth_pos = (p.truth or {}).get("axle_positions_m")
        if spacing is not None:
            behind = np.concatenate([[0.0], np.cumsum(_arr(spacing))])
        elif truth_pos is not None:
            behind = _arr(truth_pos) - _arr(truth_pos)[0]
        else:
            behind = None
        s = 1.5  # m between wheel contact points (SPEC default)
        for i, v in enumerate(vehicles):
            ent = f"{root}/wim/top_view/vehicle_{i + 1}"
            first = int(v.get("first_axle", 1)) - 1
            n = int(v.get("axle_count", 0))
            if behind is not None and first + n <= len(behind) and n > 0:
                d = behind[first : first + n] - behind[first]
            else:
                d = np.arange(n) * 2.0
            length = float(d[-1]) if n else 0.0
            ax_x = length / 2 - d  # from the midpoint, + towards the first axle
            over = 1.5
            self.static(
                f"{ent}/body",
                rr.Boxes2D(
                    mins=[[-length / 2 - over, -1.6]],
                    sizes=[[length + 2 * over, 3.2]],
                    colors=[(150, 150, 150)],
                    labels=[f"vehicle {i + 1}: {v.get('mass_t', float('nan')):.2f} t"],
                ),
            )
            self.static(
                f"{ent}/axles",
                rr.LineStrips2D(
                    [[[x, -s / 2], [x, s / 2]] for x in ax_x], colors=[(60, 60, 60)], radii=[0.04]
                ),
            )
            wheels, labels, radii = [], [], []
            for rail, ysign in (("left", 1.0), ("right", -1.0)):
                if rail not in loads:
                    continue
                for j, x in enumerate(ax_x):
                    k = first + j
                    if k < len(loads[rail]):
                        wheels.append(
                            [x, -ysign * s / 2]
                        )  # screen y down: left rail (+y) drawn on top
                        labels.append(f"{loads[rail][k]:.1f} kN")
                        radii.append(0.08 + 0.004 * abs(loads[rail][k]))
            if wheels:
                self.static(
                    f"{ent}/wheels",
                    rr.Points2D(wheels, radii=radii, labels=labels, colors=[(31, 119, 180)]),
                )
            cog = v.get("cog_m")
            if isinstance(cog, Mapping):
                cx, cy = float(cog.get("x", 0.0)), float(cog.get("y", 0.0))
                self.static(
                    f"{ent}/cog",
                    rr.Points2D(
                        [[cx, -cy]],
                        radii=[0.25],
                        colors=[_EST_COLOR],
                        labels=[f"CoG x={cx:+.3f} m y={cy:+.3f} m"],
                        draw_order=20.0,
                    ),
                )
            if i < len(truth_veh) and isinstance(truth_veh[i].get("cog_m"), Mapping):
                tc = truth_veh[i]["cog_m"]
                tx, ty = float(tc.get("x", 0.0)), float(tc.get("y", 0.0))
                self.static(
                    f"{ent}/cog_truth",
                    rr.Points2D(
                        [[tx, -ty]],
                        radii=[0.15],
                        colors=[_TRUTH_COLOR],
                        labels=[f"true CoG x={tx:+.3f} y={ty:+.3f}"],
                        draw_order=21.0,
                    ),
                )

    def _metadata(self, p: Passage, root: str, title: str, t_ref: int) -> None:
        rr = self.rr
        st = p.station
        station_kv = dict(
            name=st.name,
            sleeper_pitch_m=st.sleeper_pitch_m,
            sleeper_origin_m=st.sleeper_origin_m,
            sensor_ids=[s.id for s in st.sensors],
            sensor_kinds=[s.kind for s in st.sensors],
            sensor_rails=[s.rail for s in st.sensors],
            sensor_positions_m=[float(s.position_m) for s in st.sensors],
            sensor_units=[s.unit for s in st.sensors],
        )
        info_kv = {
            str(k): (v if isinstance(v, (str, int, float, bool)) else json.dumps(_jsonable(v)))
            for k, v in p.info.items()
        }
        info_kv.update(title=title, first_sample_ns=int(t_ref), duration_s=float(p.duration_s))
        self.rec.send_property(f"{root.strip('/')}.station", rr.AnyValues(**station_kv))
        self.rec.send_property(f"{root.strip('/')}.info", rr.AnyValues(**info_kv))
        self.static(
            root, rr.AnyValues(**{f"station_{k}": v for k, v in station_kv.items()}, **info_kv)
        )
        for name, prov in p.provenance.items():
            kv = {
                str(k): (v if isinstance(v, (str, int, float, bool)) else json.dumps(_jsonable(v)))
                for k, v in (prov or {}).items()
            }
            if kv:
                self.rec.send_property(
                    f"{root.strip('/')}.provenance.{_safe(name)}", rr.AnyValues(**kv)
                )
                self.static(
                    f"{root}/{_safe(name)}",
                    rr.AnyValues(**{f"provenance_{k}": v for k, v in kv.items()}),
                )

    def _report(self, p: Passage, root: str, title: str) -> None:
        rr = self.rr
        lines = [
            f"# {title}",
            "",
            f"station **{p.station.name}**, source {p.info.get('source', '?')}, "
            f"{len(p.signals)} signals, {p.duration_s:.3f} s",
            "",
        ]
        for name in sorted(p.estimates):
            summ = p.estimates[name].get("summary")
            lines += [
                f"## {name}",
                "```json",
                json.dumps(_for_people(_jsonable(summ)), indent=1) if summ is not None
                else "(no summary)",
                "```",
            ]
            prov = p.provenance.get(name)
            if prov:
                lines += [
                    f"provenance: version {prov.get('version', '?')}, "
                    f"input digest {str(prov.get('input_digest', '?'))[:16]}",
                    "",
                ]
        if p.truth:
            lines += ["## ground truth", "```json",
                      json.dumps(_for_people(_jsonable(p.truth)), indent=1), "```"]
        self.static(f"{root}/report", rr.TextDocument("\n".join(lines), media_type="text/markdown"))
        for name in ("fda", "tda", "wim"):
            summ = p.estimates.get(name, {}).get("summary")
            if isinstance(summ, Mapping) and name != "tda":
                parts = [
                    f"{k} {summ[k]:.4g}" if isinstance(summ[k], float) else f"{k} {summ[k]}"
                    for k in ("speed_mps", "direction", "axle_count", "total_mass_t")
                    if k in summ
                ]
                if parts:
                    self.log_line(root, f"{name.upper()}: " + ", ".join(parts))
        if p.truth and p.truth.get("speed_mps") is not None:
            self.log_line(
                root,
                f"truth: speed {float(p.truth['speed_mps']):.3f} m/s, direction "
                f"{p.truth.get('direction', '?')}",
            )


_DB_ANNOTATION: Any = None


def _for_people(v: Any, digits: int = 5) -> Any:
    """JSON value with floats rounded to ``digits`` significant digits (the report is read by
    people; the full values stay in the passage file)."""
    if isinstance(v, float):
        return float(f"{v:.{digits}g}") if np.isfinite(v) else v
    if isinstance(v, list):
        return [_for_people(x, digits) for x in v]
    if isinstance(v, dict):
        return {k: _for_people(x, digits) for k, x in v.items()}
    return v


def _nice_step(span: float, n: int) -> float:
    """A round tick step (1, 2 or 5 × 10^k) giving about ``n`` ticks over ``span``."""
    if not np.isfinite(span) or span <= 0:
        return 1.0
    raw = span / max(n, 1)
    mag = 10.0 ** np.floor(np.log10(raw))
    for m in (1.0, 2.0, 5.0, 10.0):
        if raw <= m * mag:
            return float(m * mag)
    return float(10 * mag)


def _db_annotation(rr: Any) -> Any:
    """AnnotationContext colouring and labelling the dB class ids of the spectrogram images."""
    global _DB_ANNOTATION
    if _DB_ANNOTATION is None:
        ids = np.arange(1, DB_LEVELS + 1)
        colors = colorize(level_db(ids))
        _DB_ANNOTATION = rr.AnnotationContext(
            [
                rr.ClassDescription(
                    info=rr.AnnotationInfo(
                        id=int(i), label=f"{level_db(i):.1f} dB", color=tuple(int(c) for c in col)
                    )
                )
                for i, col in zip(ids, colors)
            ]
        )
    return _DB_ANNOTATION


def _flag_lines(flags: Any) -> list[str]:
    """One line per raised flag: ``{"code", "message"}`` records, strings, or {name: value}."""
    if isinstance(flags, np.ndarray):
        flags = flags.tolist()
    if isinstance(flags, Mapping):
        return [
            f"{k}: {json.dumps(_jsonable(v))}"
            for k, v in flags.items()
            if v not in (False, None, [], {})
        ]
    if isinstance(flags, (list, tuple)):
        out = []
        for f in flags:
            if isinstance(f, Mapping) and ("message" in f or "code" in f):
                code, msg = f.get("code"), f.get("message")
                out.append(f"{code}: {msg}" if code and msg else str(msg or code))
            else:
                out.append(f if isinstance(f, str) else json.dumps(_jsonable(f)))
        return out
    return [str(flags)]


def _blueprint(layouts: list[dict[str, Any]]) -> Any:
    """The default layout: one tab per passage; signals on top; below them, side by side, the
    spectrogram (FDA), the WIM results (wheel loads, top view) and the text results.

    The side panels (blueprint tree, selection, streams) start collapsed so that the first view
    shows the passage itself; the time panel keeps its play/scrub bar.
    """
    import rerun.blueprint as rrb

    tabs = []
    for lay in layouts:
        root = lay["root"]
        top = [
            rrb.TimeSeriesView(origin=ent, name=f"x = {pos:.2f} m", plot_legend=rrb.PlotLegend(
                corner="RightTop"))
            for pos, ent in lay["groups"]
        ]
        spec = [
            rrb.Spatial2DView(
                origin=f"{root}/fda/spectrogram/{sid}",
                name=f"spectrogram {sid}: time →, frequency ↑ (Hz)",
                visual_bounds=rrb.VisualBounds2D(x_range=ext[0], y_range=ext[1]),
            )
            for sid, ext in zip(lay["spectrograms"], lay.get("spectrogram_extents") or
                                [(None, None)] * len(lay["spectrograms"]))
        ]
        fda_views = []
        if spec:
            fda_views.append(rrb.Tabs(*spec, name="spectrograms"))
        if lay["fda_curves"]:
            fda_views.append(
                rrb.TimeSeriesView(origin=f"{root}/fda/max_psd_db", name="FDA max PSD [dB]",
                                   plot_legend=rrb.PlotLegend(corner="RightTop"))
            )
        wim_views = [
            rrb.BarChartView(origin=ent, name=_WIM_VIEW_NAMES.get(ent.rsplit("/", 1)[1],
                                                                   "WIM " + ent.rsplit("/", 1)[1]),
                             plot_legend=rrb.PlotLegend(visible=False))  # named in the title
            for ent in lay["wim_bars"]
        ]
        if lay["top_view"]:
            wim_views.append(
                rrb.Spatial2DView(origin=f"{root}/wim/top_view",
                                  name="WIM top view: wheel loads (kN) and CoG, x along track (m)")
            )
        results = [rrb.TextDocumentView(origin=f"{root}/report", name="report")]
        results.append(rrb.TextLogView(origin=f"{root}/log", name="results"))
        if lay["axle_log"]:
            results.append(rrb.TextLogView(origin=f"{root}/fda/axles", name="FDA axles"))
        results += [
            rrb.BarChartView(origin=ent, name="TDA " + ent.rsplit("/tda/", 1)[1] + " (lag s)")
            for ent in lay["tda"]
        ]
        below: list[Any] = []
        shares: list[float] = []
        if fda_views:
            below.append(rrb.Vertical(*fda_views, row_shares=[3, 2][: len(fda_views)],
                                      name="FDA"))
            shares.append(3.0)
        if wim_views:
            # wheel loads first (the main WIM result), the rest as tabs beside it
            first, rest = wim_views[0], wim_views[1:]
            below.append(rrb.Vertical(first, *([rrb.Tabs(*rest, name="WIM more")] if rest
                                               else []), name="WIM"))
            shares.append(2.0)
        below.append(rrb.Tabs(*results, name="results"))
        shares.append(2.0)
        body = rrb.Vertical(
            rrb.Vertical(*top, name="signals") if len(top) <= 4 else
            rrb.Grid(*top, name="signals"),
            rrb.Horizontal(*below, column_shares=shares, name="analysis"),
            row_shares=[1, 1],
            name=lay["title"],
        )
        tabs.append(body)
    root_container = tabs[0] if len(tabs) == 1 else rrb.Tabs(*tabs, name="passages")
    return rrb.Blueprint(root_container, rrb.BlueprintPanel(state="collapsed"),
                         rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(state="collapsed"))


_WIM_VIEW_NAMES = {
    "wheel_loads_kN": "WIM wheel loads (kN) per axle: left, right, truth green",
    "axle_loads_kN": "WIM axle loads (kN): estimate red, truth green",
    "vehicle_mass_t": "WIM vehicle mass (t): estimate red, truth green",
}


def _free_space(directory: Path) -> str:
    """``" (N kB free on the device)"`` for an error message, or ``""``."""
    try:
        st = os.statvfs(directory)
    except OSError:
        return ""
    free = st.f_bavail * st.f_frsize
    return f"; {free // 1024} kB free on the device{': disk full?' if free < 1 << 20 else ''}"


def export(
    passages: Passage | Sequence[Passage],
    path: str | os.PathLike,
    *,
    names: Sequence[str] | None = None,
    decimate: int | Literal["auto"] = "auto",
    max_points: int = 10_000,
    axle_window_s: float | None = None,
    spectrogram: bool = True,
    filtered: bool = True,
    spectrogram_options: Mapping[str, Any] | None = None,
    application_id: str = "railrec",
) -> ExportResult:
    """Export passages with all their estimates to one rerun recording (.rrd).

    Parameters
    ----------
    passages : Passage or sequence of Passage — what to export, each under its own entity path
    path : path-like — output .rrd file, written atomically (temporary file, then replace)
    names : sequence of str or None — entity path root per passage (default ``passage_<i>``);
        sanitised and made unique
    decimate : int or "auto" — display decimation factor (min/max per bucket of N samples; 1 = full
        resolution); "auto" keeps at most ``max_points`` points per channel
    max_points : int — display budget per channel in points for "auto"
    axle_window_s : float or None — half width in s of the full-resolution window around every
        estimated axle crossing (default 0.6 m / speed, clipped to
        0.005–0.1 s; 0.05 s without a speed estimate)
    spectrogram : bool — compute and log a spectrogram per sensor
    filtered : bool — log the low-pass filtered signal (TDA cut-off for the estimated speed)
    spectrogram_options : mapping or None — keyword arguments of :func:`spectrogram_db`
    application_id : str — rerun application id

    Returns
    -------
    ExportResult — path, entity roots, scalar row count and file size in bytes

    Raises
    ------
    ViewerError — no passages, bad decimation, or the output cannot be written
    """
    import rerun as rr

    if isinstance(passages, Passage):
        passages = [passages]
    passages = list(passages)
    if not passages:
        raise ViewerError("no passages to export")
    if decimate != "auto":
        if (
            isinstance(decimate, bool)
            or not isinstance(decimate, (int, np.integer))
            or decimate < 1
        ):
            raise ViewerError(f"decimate={decimate!r} must be 'auto' or an integer >= 1")
    if names is None:
        names = [f"passage_{i:03d}" for i in range(len(passages))]
    if len(names) != len(passages):
        raise ViewerError(f"{len(names)} names for {len(passages)} passages")
    roots, seen = [], set()
    for nm in names:
        base = _safe(str(nm))
        cand, k = base, 1
        while cand in seen:
            k += 1
            cand = f"{base}_{k}"
        seen.add(cand)
        roots.append(f"/{cand}")
    out = Path(path)
    if not out.parent.is_dir():
        raise ViewerError("output directory does not exist", out.parent)
    tmp = out.with_name(f".{out.name}.tmp{os.getpid()}")
    rec = rr.RecordingStream(application_id, recording_id=uuid.uuid4().hex, send_properties=True)
    exp = _Exporter(
        rec, decimate, max_points, axle_window_s, spectrogram, filtered, spectrogram_options or {}
    )
    done = False
    try:
        # the blueprint depends on what each passage has: it is sent after the data
        rec.save(tmp)
        if len(passages) == 1:
            rec.send_recording_name(names[0])
        else:
            rec.send_recording_name(f"{len(passages)} passages")
        rec.send_recording_start_time_nanos(int(min(p.start_time_ns for p in passages)))
        layouts = [exp.passage(p, root, str(nm)) for p, root, nm in zip(passages, roots, names)]
        rec.send_blueprint(_blueprint(layouts), make_active=True, make_default=True)
        rec.flush()
        rec.disconnect()
        done = True
        os.replace(tmp, out)
    except OSError as err:
        raise ViewerError(f"cannot write recording: {err}", out) from err
    except RuntimeError as err:  # rerun's file writer (disk full, I/O error) says only this
        why = (str(err).splitlines() or [type(err).__name__])[0]
        raise ViewerError(f"cannot write recording (rerun: {why}){_free_space(out.parent)}",
                          out) from None
    finally:
        if not done:
            try:
                rec.disconnect()
            except Exception:  # noqa: BLE001 - the writer already failed; report that
                pass
        if tmp.exists():
            try:
                tmp.unlink()
            except OSError:
                pass
    return ExportResult(path=out, roots=roots, n_scalars=exp.n_scalars, bytes=out.stat().st_size)


def viewer_command(exe: str, path: Path) -> list[str]:
    """The rerun viewer command line: its gRPC server on 127.0.0.1 only (rerun's default is
    0.0.0.0), on a free port (never hand the file to a viewer someone else already runs)."""
    return [exe, "--bind", "127.0.0.1", "--port", "auto", str(path)]


def _rerun_binary() -> str:
    """The rerun executable itself: the ``rerun`` console script of rerun-sdk is a Python
    wrapper that would survive as an orphan-maker (it does not pass signals on)."""
    import importlib.util
    import os
    import shutil
    import sys

    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin:
        exe = Path(spec.origin).with_name("rerun")
        if exe.is_file() and os.access(exe, os.X_OK):
            return str(exe)
    return shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))


def spawn_viewer(path: Path, env: dict[str, str] | None = None) -> None:
    """Show ``path`` in the rerun viewer and wait until its window is closed.

    The viewer runs in the foreground as a child of railrec: it ends when railrec ends
    (Ctrl-C, SIGTERM, SIGKILL via PR_SET_PDEATHSIG on Linux), so no viewer server is left
    behind. It needs a display; if it cannot start, a one-line error with its reason.
    """
    import signal
    import subprocess
    import sys
    import tempfile

    exe = _rerun_binary()
    sys.stdout.flush()

    def die_with_parent() -> None:  # runs in the child between fork and exec
        if sys.platform.startswith("linux"):
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG

    with tempfile.TemporaryFile(mode="w+b") as log:
        try:
            child = subprocess.Popen(viewer_command(exe, path), stdin=subprocess.DEVNULL,
                                     stdout=log, stderr=log, env=env,
                                     preexec_fn=die_with_parent)
        except OSError as err:
            raise ViewerError(f"cannot start the rerun viewer: {err}", path) from err
        try:
            rc = child.wait()
        except BaseException:  # Ctrl-C, SystemExit: take the viewer down with us
            child.terminate()
            try:
                child.wait(5)
            except subprocess.TimeoutExpired:
                child.kill()
            raise
        if rc != 0:
            log.seek(0)
            text = log.read().decode("utf-8", "replace")
            lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
            why = next((ln for ln in reversed(lines) if ln.startswith("Error")),
                       lines[-1] if lines else f"exit code {rc}")
            raise ViewerError(f"the rerun viewer failed: {why[:300]}", path)
