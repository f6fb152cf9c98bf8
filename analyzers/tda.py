"""TDA analyzer plugin: speed, direction and axle count by auto/cross-correlation (thesis §2.1).

The thin layer between a :class:`~railrec.passage.Passage` and the pure kernels of
:mod:`railrec.analyzers.tda_kernels`: it picks the sensors of one kind, averages
the sensors that share a track position (left and right rail), aligns the
records in time, runs :func:`~railrec.analyzers.tda_kernels.tda_core` and turns
the result into estimates and the ``tda`` section of the JSON report.

Estimates (``/estimates/tda/<name>``)
-------------------------------------
``speed_mps`` (array [v], empty when no train), ``direction`` (1, -1 or null),
``axle_count`` (int), ``train_present`` (bool), ``pair_speeds_mps``,
``pair_delays_s`` (arrival at the larger-x position minus the smaller-x one),
``pair_distance_m``, ``pair_coherence``, ``pairs`` (list of [label_a, label_b]),
``positions`` ({label: {"position_m", "sensors"}}), ``cutoff_hz`` (array [fc]),
``axle_times_s`` (axle peaks of the delay-and-sum stack at the reference
position ``reference`` = smallest x, s from the first passage sample),
``autocorr/lag_s`` + ``autocorr/value`` (normalised autocorrelation, positive lags),
``peaks/lag_s`` (its peaks above the threshold), ``xcorr/<a>-<b>/lag_s`` +
``/value`` (normalised cross-correlation over the searched lags). A position's
label is the id of its first sensor in station order. Curves hold at most
``max_curve_points`` points.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Literal, Mapping, get_args

import numpy as np

from railrec.errors import AnalyzerError
from railrec.log import logger
from railrec.passage import Passage, Signal

from railrec.analyzers.tda_kernels import TDAParams, tda_core

try:  # the framework of railrec/analysis.py
    from railrec.analysis import Analyzer, AnalyzerResult
except ImportError:  # pragma: no cover - standalone use before the framework exists
    @dataclass
    class AnalyzerResult:  # type: ignore[no-redef]
        estimates: dict
        summary: dict

    class Analyzer:  # type: ignore[no-redef]
        def __init__(self, config=None, **overrides):
            import dataclasses
            config = config if config is not None else self.Config()
            self.config = dataclasses.replace(config, **overrides) if overrides else config

        def applicable(self, passage):
            return any(s.sensor.kind in self.kinds for s in passage.signals)

Interpolation = Literal["integer", "parabolic", "fourier"]
Combine = Literal["mean", "lsq", "beam"]
CountMethod = Literal["stack", "thesis"]
Rectify = Literal["as_is", "positive"]
Polarity = Literal["auto", "positive", "negative"]
KindChoice = Literal["auto", "load_cell", "strain_gauge", "fbg"]
CutoffMode = Literal["tab2.1", "adaptive"]
AxlePeakTest = Literal["prominence", "height"]

_KIND_PRIORITY = ("load_cell", "strain_gauge", "fbg")


@dataclass(frozen=True)
class TDAConfig:
    """Configuration of the TDA analyzer (defaults = the measured best; thesis variants selectable).

    Parameters
    ----------
    kind : sensor kind to use; ``auto`` = the kind with most sensors (load cells first on ties)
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

    kind: KindChoice = "auto"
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
    presence_sigma: float = 8.0
    min_coherence: float = 0.5
    min_axle_spacing_m: float = 1.2
    section_m: float = 30.0
    max_pair_span: int = 4
    max_curve_points: int = 2000

    def __post_init__(self) -> None:
        for name, tp in (("kind", KindChoice), ("interpolation", Interpolation),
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

    def params(self) -> TDAParams:
        """The kernel parameters (every field except ``kind``)."""
        names = {f.name for f in fields(TDAParams)}
        return TDAParams(**{k: getattr(self, k) for k in names})


@dataclass
class TDAInput:
    """Per-position arrays extracted from a passage (what the kernels consume)."""

    x: np.ndarray              # (n_positions, n_samples) mean signal per position, SI unit
    fs: float                  # Hz
    positions_m: np.ndarray    # (n_positions,) sorted ascending
    labels: list[str]          # position labels (first sensor id)
    sensors: list[list[str]]   # sensor ids per position
    t_offset_s: float          # time of x[:, 0] from the first sample of the passage
    kind: str


def choose_kind(passage: Passage, kind: str) -> str:
    """Sensor kind to analyse: the configured one or the most numerous (load cells on ties)."""
    if kind != "auto":
        return kind
    counts = {k: len(passage.select(kind=k)) for k in _KIND_PRIORITY}
    best = max(counts.values())
    return next(k for k in _KIND_PRIORITY if counts[k] == best)


def extract(passage: Passage, kind: str = "auto", tol_m: float = 1e-3) -> TDAInput:
    """Average the signals of one kind per track position, on a common time base.

    Raises
    ------
    AnalyzerError — no signal of the kind, different sampling rates, no overlap in time.
    """
    k = choose_kind(passage, kind)
    sigs: list[Signal] = passage.select(kind=k)
    if not sigs:
        raise AnalyzerError(f"tda: passage has no {k} signal")
    for s in sigs:
        if not np.all(np.isfinite(s.samples)):
            raise AnalyzerError(f"tda: signal {s.sensor.id!r} contains NaN or inf samples")
    rates = {s.fs for s in sigs}
    if len(rates) != 1:
        raise AnalyzerError(f"tda: {k} signals have different sampling rates {sorted(rates)}")
    fs = rates.pop()
    t_first = min(s.t0_ns for s in passage.signals) if passage.signals else sigs[0].t0_ns
    t0 = max(s.t0_ns for s in sigs)
    starts = [int(round((t0 - s.t0_ns) * fs / 1e9)) for s in sigs]
    n = min(len(s.samples) - a for s, a in zip(sigs, starts))
    if n < 8:
        raise AnalyzerError(f"tda: {k} signals overlap in only {max(n, 0)} samples")
    groups: list[tuple[float, list[int]]] = []
    for i, s in enumerate(sigs):
        x = s.sensor.position_m
        for g in groups:
            if abs(g[0] - x) <= tol_m:
                g[1].append(i)
                break
        else:
            groups.append((x, [i]))
    groups.sort(key=lambda g: g[0])
    x = np.empty((len(groups), n))
    for row, (_, idx) in enumerate(groups):
        x[row] = np.mean([sigs[i].samples[starts[i]:starts[i] + n] for i in idx], axis=0)
    return TDAInput(x=x, fs=float(fs), positions_m=np.array([g[0] for g in groups]),
                    labels=[sigs[g[1][0]].sensor.id for g in groups],
                    sensors=[[sigs[i].sensor.id for i in g[1]] for g in groups],
                    t_offset_s=(t0 - t_first) / 1e9, kind=k)


class TDA(Analyzer):
    """Time-domain approach: speed, direction, axle count from auto/cross-correlations."""

    name = "tda"
    version = "1.2.0"
    requires: tuple[str, ...] = ()
    kinds: tuple[str, ...] = ("load_cell", "strain_gauge", "fbg")
    Config = TDAConfig

    def __init__(self, config: TDAConfig | None = None, **overrides: Any):
        super().__init__(config, **overrides)
        self._params = self.config.params()

    def run(self, passage: Passage, upstream: Mapping[str, Mapping[str, Any]] | None = None
            ) -> AnalyzerResult:
        """Analyse one passage; see the module docstring for the estimates."""
        inp = extract(passage, self.config.kind)
        res = tda_core(inp.x, inp.fs, inp.positions_m, self._params)
        labels = inp.labels
        pair_labels = [[labels[i], labels[j]] for i, j in res.pairs]
        with np.errstate(divide="ignore"):
            pair_speeds = np.where(res.pair_delay_s != 0,
                                   np.abs(res.pair_distance_m / np.where(res.pair_delay_s != 0,
                                                                         res.pair_delay_s, 1.0)),
                                   np.nan)
        est: dict[str, Any] = {
            "speed_mps": np.array([res.speed_mps]) if res.speed_mps is not None else np.zeros(0),
            "direction": res.direction,
            "axle_count": int(res.axle_count),
            "train_present": bool(res.present),
            "kind": inp.kind,
            "positions": {lab: {"position_m": float(x), "sensors": s}
                          for lab, x, s in zip(labels, inp.positions_m, inp.sensors)},
            "reference": labels[0],
            "pairs": pair_labels,
            "pair_distance_m": np.asarray(res.pair_distance_m, float),
            "pair_delays_s": np.asarray(res.pair_delay_s, float),
            "pair_speeds_mps": pair_speeds,
            "pair_coherence": np.asarray(res.pair_coherence, float),
            "cutoff_hz": np.array([res.cutoff_hz]),
        }
        if res.present:
            est["axle_times_s"] = np.asarray(res.axle_times_s, float) + inp.t_offset_s
            est["autocorr/lag_s"] = res.autocorr_lag_s
            est["autocorr/value"] = res.autocorr_value
            est["peaks/lag_s"] = np.asarray(res.autocorr_peak_lag_s, float)
            for (a, b), (lag, val) in zip(pair_labels, res.xcorr_curves):
                est[f"xcorr/{a}-{b}/lag_s"] = lag
                est[f"xcorr/{a}-{b}/value"] = val
        summary = {
            "speed_mps": None if res.speed_mps is None else round(float(res.speed_mps), 6),
            "direction": res.direction,
            "axle_count": int(res.axle_count),
            "pairs": len(res.pairs),
            "cutoff_hz": round(float(res.cutoff_hz), 3),
            "coherence": round(float(res.coherence), 4),
        }
        logger.debug("tda: v=%s dir=%s axles=%d coherence=%.3f stack_snr=%.1f",
                     res.speed_mps, res.direction, res.axle_count, res.coherence, res.stack_snr)
        return AnalyzerResult(estimates=est, summary=summary)
