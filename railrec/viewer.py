"""Export passages and their estimates to a rerun recording (.rrd) for visual review.

One recording holds any number of passages, each under its own entity path
``/<name>`` (``name`` from the file stem, made unique). The core logs::

    /<name>/signals/x_<pos>m/<rail>/<sensor>_<unit>/raw          Scalars on timeline "time" (s)
    /<name>/signals/x_<pos>m/<rail>/<sensor>_<unit>/filtered     low-pass (cut-off: an
                                              analyzer's ``lowpass_hz`` hint, else Tab. 2.1)
    /<name>/signals/x_<pos>m/<rail>/<sensor>_<unit>/axles_truth  SeriesPoints at true crossings
    /<name>/log                               TextLog of results and flags
    /<name>/report                            TextDocument (markdown) of summaries and truth

and every installed analyzer adds its own entities and blueprint views through
:meth:`railrec.analysis.Analyzer.viewer_panels` with a :class:`PanelContext` (the built-in
analyzers' panels are described in ``analyzers/*_view.py``).

Station, passage info and provenance are recording properties
(``/__properties/<name>/...``) and static ``AnyValues`` on ``/<name>``. The
default blueprint is saved in the file: one tab per passage, signal plots on
top; below them the analyzers' columns side by side and the results tabs.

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
import ctypes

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

#: thesis Tab. 2.1: speed (m/s) -> low-pass cut-off (Hz) of the filtered trace (when no
#: analyzer gives a ``lowpass_hz`` hint)
LOWPASS_CUTOFF_TABLE = np.array(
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


def lowpass_cutoff_hz(speed_mps: float) -> float:
    """Low-pass cut-off in Hz for a speed in m/s (thesis Tab. 2.1, linear, clamped)."""
    return float(np.interp(abs(speed_mps), LOWPASS_CUTOFF_TABLE[:, 0],
                           LOWPASS_CUTOFF_TABLE[:, 1]))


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
    """Spectrogram of a normalised signal (Taylor window), in dB re its maximum.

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
    # lazy: start-up (scipy.signal)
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


def _finite(v: Any) -> float | None:
    """First value of a scalar/array estimate as float, or None if missing, empty or not finite."""
    if v is None:
        return None
    try:
        a = np.asarray(v, dtype=float).ravel()
    except (TypeError, ValueError):
        return None
    return float(a[0]) if a.size and np.isfinite(a[0]) else None


@dataclass
class SignalView:
    """A signal as the recording shows it (what panels draw on top of).

    Attributes
    ----------
    signal : Signal — the passage's signal (``.sensor``, ``.fs``, ``.samples`` in SI units)
    entity : str — its entity path; ``<entity>/raw`` and ``<entity>/filtered`` are the core's,
        panels add markers as further children (e.g. ``<entity>/axles_<analyzer>``)
    t : numpy.ndarray — sample times in s from the passage's first sample (timeline "time")
    x : numpy.ndarray — samples in the display unit (every sample, not decimated)
    unit : str — the display unit (``DISPLAY_UNIT``)
    """

    signal: Signal
    entity: str
    t: np.ndarray
    x: np.ndarray
    unit: str

    @property
    def sensor(self) -> Any:
        return self.signal.sensor


@dataclass(frozen=True)
class ViewOptions:
    """The export options a panel may follow (see :func:`export`)."""

    spectrogram: bool = True
    max_points: int = 10_000
    spectrogram_options: Mapping[str, Any] = field(default_factory=dict)


class PanelContext:
    """What an analyzer's :meth:`~railrec.analysis.Analyzer.viewer_panels` gets for one passage.

    Logging (entity paths are absolute; put yours under ``f"{panel.root}/<analyzer>/..."``):
    :meth:`scalars` (a series on the "time" timeline), :meth:`static` (static archetypes),
    :meth:`bars` (a static bar chart), :meth:`text_log` (a text log on "time"),
    :meth:`log_line` (a line of the passage's ``/log``), :meth:`log_summary`,
    :meth:`spectrogram` (a signal's spectrogram image with axis labels).

    Layout: ``viewer_panels`` returns the columns it adds to the passage's "analysis" row
    (rerun blueprint views or containers; :meth:`column` sets a column's width share, default
    2); :meth:`result` adds a view to the "results" tabs (after the report and the log).
    Analyzers are called in name order, every installed one for every passage (``estimates``
    is {} when it has not run: a panel may still show something, or return []).

    Attributes: ``rr`` and ``rrb`` (the ``rerun`` and ``rerun.blueprint`` modules), ``root``
    (the passage's entity path), ``title``, ``passage``, ``truth`` (the simulator's ground
    truth, {} without), ``t_ref`` (ns of the first sample: time 0 of the timeline),
    ``signals`` (:class:`SignalView` per signal, in passage order), ``options``
    (:class:`ViewOptions`), colours ``EST_COLOR``, ``TRUTH_COLOR``, ``RAIL_COLOR``.
    """

    EST_COLOR = _EST_COLOR
    TRUTH_COLOR = _TRUTH_COLOR
    RAIL_COLOR = _RAIL_COLOR

    def __init__(self, exporter: "_Exporter", passage: Passage, root: str, title: str,
                 t_ref: int):
        # lazy: start-up (rerun.blueprint)
        import rerun.blueprint as rrb

        self._exp = exporter
        self.rr = exporter.rr
        self.rrb = rrb
        self.root = root
        self.title = title
        self.passage = passage
        self.truth: Mapping[str, Any] = passage.truth or {}
        self.t_ref = int(t_ref)
        self.signals: list[SignalView] = []
        self.options = ViewOptions(exporter.spectrogram, exporter.max_points,
                                   dict(exporter.spec_kwargs))
        self._shares: dict[int, float] = {}
        self._results: list[Any] = []
        self._late: list[tuple[float, str, str]] = []

    # -- logging ---------------------------------------------------------------
    def scalars(self, entity: str, t_s: np.ndarray, values: np.ndarray) -> None:
        """A series of scalars on the "time" timeline (t in s from the first sample)."""
        self._exp.scalars(entity, t_s, values)

    def static(self, entity: str, *archetypes: Any) -> None:
        """Static archetypes (styles, bar charts, images, text) at ``entity``."""
        self._exp.static(entity, *archetypes)

    def bars(self, entity: str, values: np.ndarray, x: np.ndarray, width: float,
             color: tuple) -> None:
        """A static bar chart: ``values`` at abscissae ``x``, bars ``width`` wide."""
        self._exp.static(entity, self.rr.BarChart(values, abscissa=x,
                                                  widths=np.full(len(values), width),
                                                  color=color))

    def text_log(self, entity: str, t_s: Sequence[float], lines: Sequence[str],
                 level: str = "INFO") -> None:
        """A text log at ``entity``: ``lines[i]`` at time ``t_s[i]`` (s)."""
        rr = self.rr
        self._exp.rec.send_columns(
            entity, indexes=[rr.TimeColumn("time", duration=np.asarray(t_s, float))],
            columns=rr.TextLog.columns(text=list(lines), level=[level] * len(lines)))

    def log_line(self, msg: str, level: str = "INFO", t: float = 0.0,
                 after_panels: bool = False) -> None:
        """A line of the passage's results log (``<root>/log``). Lines come in the order of
        the calls; ``after_panels`` lines follow those of every panel (summaries)."""
        (self._late if after_panels else self._exp._log).append((t, msg, level))

    def log_summary(self, label: str, summary: Mapping[str, Any],
                    keys: Sequence[str] = ("speed_mps", "direction", "axle_count",
                                           "total_mass_t")) -> None:
        """``LABEL: key value, ...`` of the headline keys a summary has (after the panels)."""
        parts = [f"{k} {summary[k]:.4g}" if isinstance(summary[k], float) else f"{k} {summary[k]}"
                 for k in keys if k in summary]
        if parts:
            self.log_line(f"{label}: " + ", ".join(parts), after_panels=True)

    def spectrogram(self, entity: str, sv: SignalView,
                    marks_s: np.ndarray | None = None) -> tuple[tuple[float, float],
                                                                tuple[float, float]]:
        """Log the spectrogram image of a signal at ``<entity>/db`` with axis labels
        (``<entity>/axis``) and, at the times ``marks_s``, vertical lines (``<entity>/axles``);
        return its scene extent ((x0, x1), (y0, y1)) for the view's visual bounds. The dB
        levels are class ids: log :meth:`db_annotation` at a parent of ``entity``."""
        return self._exp._spectrogram(entity, sv.signal, sv.x, float(sv.t[0]), marks_s)

    def db_annotation(self) -> Any:
        """The AnnotationContext colouring and labelling the spectrogram's dB class ids."""
        return _db_annotation(self.rr)

    # -- helpers -----------------------------------------------------------------
    def signal(self, sensor_id: str) -> SignalView | None:
        """The :class:`SignalView` of a sensor (None: the passage has no such signal)."""
        return next((sv for sv in self.signals if sv.sensor.id == sensor_id), None)

    def decimated(self, values: np.ndarray) -> np.ndarray:
        """Indices of ``values`` kept for display (min/max within the point budget)."""
        return minmax_indices(values, auto_decimation(len(values), self.options.max_points))

    @staticmethod
    def flag_lines(flags: Any) -> list[str]:
        """One line per raised flag: ``{"code", "message"}`` records, strings, {name: value}."""
        return _flag_lines(flags)

    @staticmethod
    def safe(name: str) -> str:
        """``name`` as one entity path part (other characters become ``_``)."""
        return _safe(name)

    # -- layout ------------------------------------------------------------------
    def column(self, view: Any, share: float = 2.0) -> Any:
        """Mark ``view`` (returned by ``viewer_panels``) as a column of width ``share``."""
        self._shares[id(view)] = float(share)
        return view

    def result(self, view: Any) -> None:
        """Add ``view`` to the passage's "results" tabs."""
        self._results.append(view)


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
        # lazy: start-up (rerun)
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
        # lazy: start-up (railrec.plugins, railrec.analysis, railrec.digest and 1 more)
        from railrec.plugins import classes, viewer_hints

        rr = self.rr
        t_ref = min(s.t0_ns for s in p.signals) if p.signals else p.start_time_ns
        layout: dict[str, Any] = {"root": root, "title": title, "groups": [], "columns": [],
                                  "results": []}
        hints = viewer_hints(p.estimates)
        speed = _finite(hints.get("speed_mps"))
        speed = speed if speed else None
        half = self.axle_window_s
        if half is None:
            half = float(np.clip(0.6 / abs(speed), 0.005, 0.1)) if speed else 0.05
        cut = _finite(hints.get("lowpass_hz"))
        if cut is not None and cut > 0:
            cutoff = cut  # the cut-off the analyzer used
        else:
            cutoff = lowpass_cutoff_hz(speed if speed else (p.truth or {}).get("speed_mps", 20.0))
        axle_hint = hints.get("axle_times_s") or {}

        self._metadata(p, root, title, t_ref)
        panel = PanelContext(self, p, root, title, t_ref)
        truth = p.truth or {}
        truth_times = truth.get("axle_times_s") or {}
        groups: dict[float, str] = {}
        for sig in p.signals:
            unit, factor = DISPLAY_UNIT[sig.sensor.kind]
            ent = _signal_entity(root, sig)
            groups.setdefault(sig.sensor.position_m, _group_entity(root, sig.sensor.position_m))
            t = (sig.t0_ns - t_ref) / 1e9 + sig.times()
            x = sig.samples * factor
            est_t = axle_hint.get(sig.sensor.id)
            est_t = None if est_t is None else _arr(est_t)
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
                # lazy: start-up (scipy.signal)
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
            panel.signals.append(SignalView(sig, ent, t, x, unit))
        layout["groups"] = [(pos, ent) for pos, ent in sorted(groups.items())]
        for name, cls in classes().items():
            try:
                views = cls.viewer_panels(panel, p.estimates.get(name) or {}) or []
            except Exception as err:  # noqa: BLE001 - one plugin's bug must not stop the review
                logger.warning("%s: the viewer panel of analyzer %r failed: %s: %s", title, name,
                               type(err).__name__, err)
                continue
            layout["columns"] += [(v, panel._shares.get(id(v), 2.0)) for v in views]
        layout["results"] = list(panel._results)
        self._health_log(p, root)
        self._report(p, root, title, panel._late)
        self.flush_log(root)
        return layout

    def _spectrogram(
        self, ent: str, sig: Signal, x: np.ndarray, t0: float, axle_t: np.ndarray | None
    ) -> tuple[tuple[float, float], tuple[float, float]]:
        """Log the spectrogram image of one signal with axis labels; return its scene extent
        ((x0, x1), (y0, y1)) including the labels, for the view's visual bounds.

        The image shows the band that holds the passage (:func:`shown_band_hz`, unless
        ``fmax_hz`` was given) and is stretched vertically to the shape of its panel
        (height ``SPECTROGRAM_ASPECT`` × width), so that it fills the panel instead of a
        flat strip: scene x = time in ms, scene y = −frequency × ``y_scene_per_hz``.
        """
        rr = self.rr
        sp = spectrogram_db(x, sig.fs, **self.spec_kwargs)
        dt, df = sp.dt_s, sp.df_hz
        if "fmax_hz" not in self.spec_kwargs and sp.db.size:
            nf = int(np.searchsorted(sp.f_hz, shown_band_hz(sp), side="right"))
            sp = Spectrogram(sp.db[:nf], sp.t_s, sp.f_hz[:nf])
        # image row 0 = highest frequency; one byte per pixel: dB level as class id, coloured
        # and labelled by the annotation context.
        img = quantize_db(sp.db[::-1])
        f_top = float(sp.f_hz[-1])
        t_left = (t0 + float(sp.t_s[0]) - dt / 2) * 1e3
        t_right = t_left + dt * 1e3 * sp.db.shape[1]
        f_span = f_top + df / 2
        ky = SPECTROGRAM_ASPECT * (t_right - t_left) / f_span if f_span > 0 else 1.0
        self.rec.log(
            f"{ent}/db",
            rr.Transform3D(translation=[t_left, -f_span * ky, 0.0], scale=[dt * 1e3, df * ky, 1.0]),
            static=True,
        )
        self.rec.log(f"{ent}/db", rr.SegmentationImage(img, opacity=1.0), static=True)
        self.static(
            f"{ent}/db",
            rr.AnyValues(
                x_axis="time in ms from the first sample",
                y_axis="minus frequency in Hz times y_scene_per_hz (higher frequencies higher)",
                y_scene_per_hz=ky,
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
        height = f_span * ky
        if axle_t is not None and axle_t.size:
            strips = [[[ta * 1e3, 0.0], [ta * 1e3, -height]] for ta in axle_t]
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
                [[t_left - pad / 2, -f * ky] for f in f_ticks]
                + [[tt * 1e3, 0.07 * height] for tt in t_ticks],
                radii=[0.5],
                colors=[(200, 200, 200)],
                labels=[f"{f:.0f} Hz" for f in f_ticks]
                + [fmt_t.format(tt + 0.0) for tt in t_ticks],  # + 0.0: no "-0.0 s"
                show_labels=True,
                draw_order=20.0,
            ),
        )
        return ((t_left - 1.1 * pad, t_right + pad / 4), (-height * 1.05, 0.16 * height))

    def _health_log(self, p: Passage, root: str) -> None:
        """The signal-health decisions and quality verdicts (docs/health.md) in the log."""
        # lazy: start-up (railrec.health)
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

    def _report(self, p: Passage, root: str, title: str,
                late: Sequence[tuple[float, str, str]] = ()) -> None:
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
        self._log.extend(late)  # the panels' summary lines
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


#: height / width of the spectrogram image in the scene (about the shape of its panel in the
#: default layout, so the image fills it)
SPECTROGRAM_ASPECT = 0.42


def shown_band_hz(sp: Spectrogram, margin: float = 2.0, min_hz: float = 50.0) -> float:
    """The top frequency of the spectrogram band worth showing: ``margin`` × the highest
    frequency whose loudest column is ≥ 10 dB above the noise floor (the median over the
    frequency rows of each row's loudest value) and above −30 dB, rounded up to a round value,
    at least ``min_hz``, at most the spectrogram's top. A passage's energy sits below a few
    tens of Hz at low speed: the full band to 500 Hz would show it as a thin line."""
    if not sp.db.size:
        return float(sp.f_hz[-1]) if len(sp.f_hz) else min_hz
    loud = sp.db.max(axis=1)
    floor = float(np.median(loud))
    above = np.nonzero(loud >= max(floor + 10.0, -30.0))[0]
    f_sig = float(sp.f_hz[above[-1]]) if above.size else float(sp.f_hz[-1])
    step = _nice_step(margin * f_sig, 4)
    top = step * np.ceil(margin * f_sig / step)
    return float(min(max(top, min_hz), sp.f_hz[-1]))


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
    analyzers' columns (in analyzer name order) and the results tabs (report, log, then the
    analyzers' result views).

    The side panels (blueprint tree, selection, streams) start collapsed so that the first view
    shows the passage itself; the time panel keeps its play/scrub bar.
    """
    # lazy: start-up (rerun.blueprint)
    import rerun.blueprint as rrb

    tabs = []
    for lay in layouts:
        root = lay["root"]
        top = [
            rrb.TimeSeriesView(origin=ent, name=f"x = {pos:.2f} m", plot_legend=rrb.PlotLegend(
                corner="RightTop"))
            for pos, ent in lay["groups"]
        ]
        results = [rrb.TextDocumentView(origin=f"{root}/report", name="report")]
        results.append(rrb.TextLogView(origin=f"{root}/log", name="results"))
        results += lay["results"]
        below: list[Any] = [view for view, _ in lay["columns"]]
        shares: list[float] = [share for _, share in lay["columns"]]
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
    filtered : bool — log the low-pass filtered signal (an analyzer's ``lowpass_hz`` hint, else
        the thesis' Tab. 2.1 cut-off for the estimated speed)
    spectrogram_options : mapping or None — keyword arguments of :func:`spectrogram_db`
    application_id : str — rerun application id

    Returns
    -------
    ExportResult — path, entity roots, scalar row count and file size in bytes

    Raises
    ------
    ViewerError — no passages, bad decimation, or the output cannot be written
    """
    # lazy: start-up (rerun)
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
    # lazy: start-up (shutil, bz2, lzma and 1 more)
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
    # lazy: start-up (signal, subprocess, tempfile and 9 more)
    import signal
    import subprocess
    import sys
    import tempfile

    exe = _rerun_binary()
    sys.stdout.flush()

    def die_with_parent() -> None:  # runs in the child between fork and exec
        if sys.platform.startswith("linux"):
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

#: public names of the exporter and the entity-name helper (the live view of `railrec record`)
Exporter = _Exporter
safe = _safe
