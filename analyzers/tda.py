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
from typing import Any, ClassVar, Literal, Mapping, get_args
import dataclasses

import numpy as np

from railrec.errors import AnalyzerError
from railrec.log import logger
from railrec.passage import Passage, Signal

from railrec.analyzers.tda_kernels import TDAParams, tda_core
from railrec.analyzers.tda_kernels import segment_speed, standing_intervals
from railrec.analyzers.tda_kernels import axle_speeds, theil_sen_slope, standing_loads
from railrec.analyzers.tda_kernels import crossings_ordered, outside_intervals

try:  # the framework of railrec/analysis.py
    from railrec.analysis import Analyzer, AnalyzerResult
except ImportError:  # pragma: no cover - standalone use before the framework exists
    @dataclass
    class AnalyzerResult:  # type: ignore[no-redef]
        estimates: dict
        summary: dict

    class Analyzer:  # type: ignore[no-redef]
        def __init__(self, config=None, **overrides):
            config = config if config is not None else self.Config()
            self.config = dataclasses.replace(config, **overrides) if overrides else config

        def applicable(self, passage):
            return any(s.sensor.kind in self.kinds for s in passage.signals)

KindChoice = Literal["auto", "load_cell", "strain_gauge", "fbg"]

_KIND_PRIORITY = ("load_cell", "strain_gauge", "fbg")


@dataclass(frozen=True)
class TDAConfig(TDAParams):
    """Configuration of the TDA analyzer: the kernel parameters (:class:`TDAParams`, documented
    there) plus

    Parameters
    ----------
    kind : sensor kind to use; ``auto`` = the kind with most sensors (load cells first on ties)
    """

    kind: KindChoice = "auto"
    #: quality reason ``marginal_peak`` (verdict ``uncertain``, ``count_method="stack"``): an
    #: accepted axle pulse of the delay-and-sum stack less than this many noise sigmas of the
    #: stack above its threshold (noise of that size could remove it); None disables it
    marginal_sigma: float | None = 3.0
    #: ... also when the count changes with the threshold lowered by this many noise sigmas (a
    #: rejected pulse that misses it by less); None (default): not tested. Noise maxima of the
    #: stack reach the 6-sigma floor often: 3 sigma flagged 5 of 40 healthy passages
    miss_sigma: float | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.kind not in get_args(KindChoice):
            raise ValueError(f"kind={self.kind!r} must be one of {get_args(KindChoice)}")
        for name in ("marginal_sigma", "miss_sigma"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise ValueError(f"{name}={v!r} must be > 0 or None")

    @classmethod
    def thesis(cls, **overrides: Any) -> "TDAConfig":
        """The thesis variant (§2.1): integer-lag correlation peaks (eq. 2.2–2.3), the mean of
        the pair speeds over the pairs of Tab. 2.2 (1, 3, 6, 9 pairs for 2–5 sleepers: pairs
        up to 3 positions apart), the low-pass of Tab. 2.1 (``v + 25`` Hz) and the axle count
        from the autocorrelation peaks above 0.12 (Tab. 2.3)."""
        base: dict[str, Any] = dict(interpolation="integer", combine="mean",
                                    count_method="thesis", cutoff_mode="tab2.1",
                                    max_pair_span=3)
        base.update(overrides)
        return cls(**base)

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
    kinds = [s.sensor.kind for s in passage.signals]
    counts = {k: kinds.count(k) for k in _KIND_PRIORITY}   # = len(passage.select(kind=k))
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
        if not np.isfinite(s.samples).all():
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
        segs = [sigs[i].samples[starts[i]:starts[i] + n] for i in idx]
        if all(seg.dtype == np.float64 for seg in segs):
            # np.mean(segs, axis=0) without stacking them: numpy reduces along axis 0 from the
            # identity, row after row, ((0.0 + s0) + s1) + ..., then / k: exactly these
            # operations (bit-identical, also for signed zeros)
            out = x[row]
            np.add(0.0, segs[0], out=out)
            for seg in segs[1:]:
                out += seg
            out /= len(segs)
        else:
            x[row] = np.mean(segs, axis=0)
    return TDAInput(x=x, fs=float(fs), positions_m=np.array([g[0] for g in groups]),
                    labels=[sigs[g[1][0]].sensor.id for g in groups],
                    sensors=[[sigs[i].sensor.id for i in g[1]] for g in groups],
                    t_offset_s=(t0 - t_first) / 1e9, kind=k)


from railrec.analysis import CatalogColumn  # noqa: E402 - the output hooks' column type


class TDA(Analyzer):
    """Time-domain approach: speed, direction, axle count from auto/cross-correlations."""

    name = "tda"
    version = "1.2.3"
    requires: tuple[str, ...] = ()
    kinds: tuple[str, ...] = ("load_cell", "strain_gauge", "fbg")
    Config = TDAConfig

    # -- outputs (railrec.analysis.Analyzer hooks; the code is in tda_report / tda_view)
    from railrec.analyzers.tda_report import SCHEMA as report_schema  # noqa: E402
    report_order = 10
    catalog_columns = {
        "speed_mps": CatalogColumn("REAL", 1, "speed_source", "train speed (m/s)"),
        "direction": CatalogColumn("INTEGER", 1, None, "+1 or -1", follows="speed_mps"),
        "axle_count": CatalogColumn("INTEGER", 1, "axle_source", "axles of the train"),
    }

    @classmethod
    def report_lines(cls, section: Mapping[str, Any]) -> list[str]:
        # lazy: plugin contract: an output hook's code loads when the hook runs
        from railrec.analyzers.tda_report import report_lines

        return report_lines(cls.name, section)

    @classmethod
    def catalog_values(cls, summary: Mapping[str, Any]) -> dict[str, Any]:
        # lazy: plugin contract: an output hook's code loads when the hook runs
        from railrec.analyzers.tda_report import catalog_values

        return catalog_values(summary)

    @classmethod
    def viewer_hints(cls, estimates: Mapping[str, Any]) -> dict[str, Any]:
        # lazy: plugin contract: an output hook's code loads when the hook runs
        from railrec.analyzers.tda_view import viewer_hints

        return viewer_hints(estimates)

    @classmethod
    def viewer_panels(cls, panel: Any, estimates: Mapping[str, Any]) -> list[Any]:
        # lazy: plugin contract: an output hook's code loads when the hook runs
        from railrec.analyzers.tda_view import viewer_panels  # rerun only when viewing

        return viewer_panels(panel, estimates)

    #: campaign metrics kept in the count-only iterations (railrec.campaign)
    campaign_count_columns = ("status", "speed_est_mps", "speed_err_pct", "axle_count",
                              "true_axle_count", "count_ok")

    @classmethod
    def campaign_metrics(cls, summary: Mapping[str, Any], estimates: Mapping[str, Any],
                         truth: Mapping[str, Any]) -> dict[str, Any]:
        """Speed and axle-count errors (analyzers/campaign_metrics.py)."""
        # lazy: plugin contract: an output hook's code loads when the hook runs
        from railrec.analyzers.campaign_metrics import count_metrics

        return count_metrics(summary, truth)

    #: configuration fields added after 1.2.0 that leave the configuration digest (provenance)
    #: unchanged while they keep their default
    digest_neutral: ClassVar[dict[str, Any]] = {"marginal_sigma": 3.0, "miss_sigma": None,
                                                "all_positions_test": True}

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
        # lazy: start-up (railrec.health)
        from railrec.health import few_sensors, worst

        quality, verdict = speed_check(inp, res, est, summary)
        if "speed_halves_mps" in est and verdict == "uncertain" and "stopped" not in quality:
            self._varying_count(inp, res, est, summary)
            self._positions_count(inp, est, summary)
        if "standing_s" in est:
            self._standing_count(inp, res, est, summary)
        if few_sensors(passage, [inp.kind], inp.positions_m):
            quality.append("few_sensors")
        ms, miss = self.config.marginal_sigma, self.config.miss_sigma
        if self.config.count_method == "stack" and res.present and (
                (ms is not None and res.count_margin_sigma < ms)
                or (miss is not None and res.near_miss_count(miss) != res.stack_count)):
            quality.append("marginal_peak")
        verdict = worst([verdict, "failed" if res.speed_mps is None else None])
        return AnalyzerResult(estimates=est, summary=summary, quality=quality, verdict=verdict)


    def _varying_count(self, inp: TDAInput, res: Any, est: dict[str, Any],
                       summary: dict[str, Any]) -> None:
        """(1.2.2) The speed varies beyond ``SPEED_UNTRUSTED_FRACTION``: the one-delay stack
        misaligns an axle's pulses by up to ``|delay| · |v/v_axle − 1|`` and its low-pass
        (from the mean speed) merges the fastest bogies (the chapter-4 train accelerating at
        +1 m/s² from 5 m/s: 10-11 of 12). The stack is formed again with the delays of one
        constant acceleration (:func:`tda_kernels.varying_delays`): the robust line
        (Theil–Sen) through the axles' own speeds (:func:`tda_kernels.axle_speeds`: each
        pulse's peak at the first and at the last position) over time, and the low-pass of the
        fastest axle; repeated with the new axles while the count grows (at most 3 passes). A
        larger count replaces the axle count and times (summary ``count_method``
        ``varying_delays``, estimate ``varying_delays_line`` = [t_s, v_mps, a_mps2])."""
        best = res
        line = None
        D = float(inp.positions_m[-1] - inp.positions_m[0])
        for _ in range(3):
            times = np.sort(np.asarray(best.axle_times_s, float))
            if len(times) < 4 or not best.speed_mps or D <= 0:
                break
            v = axle_speeds(inp.x[0], inp.x[-1], inp.fs, D, times, float(best.speed_mps),
                            int(best.direction or 1))
            ok = np.isfinite(v)
            if ok.sum() < 4:
                break
            t_k, v_k = times[ok], v[ok]
            a = theil_sen_slope(t_k, v_k)
            t_c = float(np.median(t_k))
            v_c = float(np.median(v_k - a * (t_k - t_c)))
            if not v_c > 0:
                break
            cand_line = (t_c, v_c, a)
            # the low-pass of the fastest axle (the cut-off follows the speed)
            v_hi = max(v_c + a * (float(times[-1]) - t_c), v_c + a * (float(times[0]) - t_c))
            prm = dataclasses.replace(self._params, cutoff_hz=_cutoff_for(self._params, v_hi)) \
                if self._params.cutoff_hz is None else self._params
            cand = tda_core(inp.x, inp.fs, inp.positions_m, prm, speed_line=cand_line)
            logger.debug("tda: varying delays %s, cut-off %.1f Hz: %d axles (had %d)", cand_line,
                         prm.cutoff_hz or 0.0, cand.stack_count, best.stack_count)
            if not cand.present or cand.stack_count <= best.stack_count:
                break
            best, line = cand, cand_line
        if line is None:
            return
        est["axle_count"] = summary["axle_count"] = int(best.stack_count)
        est["axle_times_s"] = np.asarray(best.axle_times_s, float) + inp.t_offset_s
        est["varying_delays_line"] = np.array(line)
        summary["count_method"] = "varying_delays"


    def _positions_count(self, inp: TDAInput, est: dict[str, Any],
                         summary: dict[str, Any]) -> None:
        """(1.2.3) The speed varies beyond ``SPEED_UNTRUSTED_FRACTION`` and the train did not
        stand loaded: each position's own pulses (:func:`tda_kernels.tda_core` on that position
        alone, as for a stood train) need no delay at all. When every position counts the same
        number of axles, other than the stack (a misaligned stack merges pulses, or splits one:
        the 2-axle wagon stopping 30 s with its middle over L13, 3 of 2, ``marginal_peak``), and
        the pulses are the same axles in order
        (:func:`tda_kernels.crossings_ordered`), that count replaces it (summary
        ``count_method`` ``single_positions``; axle times of the reference position). Pulses
        inside a still stretch do not count, and the low-pass follows twice the faster half's
        speed. The chapter-4 train stopping with its middle over L3 or L7 (no axle on a sensor,
        1-7 m/s): 10-11 of 12 in the stack, 12 at every position."""
        if inp.x.shape[0] < 2 or inp.x.shape[1] < 16:
            return
        # the train may still have stood, with too little load on the sensors for a stand
        # (the chapter-4 train's middle over L7: 0.0x of the range): every run of still blocks
        # that stands off the idle level; no axle crosses a position while no row moves
        stills = standing_intervals(inp.x, inp.fs, load_fraction=0.0)
        # the low-pass of the fastest axle: a train that starts from (or stops to) rest within
        # a half reaches twice that half's mean speed (uniform acceleration from 0); one
        # position alone has no speed of its own (tda_core would take 105 Hz: noise bumps on
        # the flanks of slow pulses count)
        v_hi = 2.0 * float(np.max(est["speed_halves_mps"]))
        prm = dataclasses.replace(self._params, cutoff_hz=_cutoff_for(self._params, v_hi)) \
            if self._params.cutoff_hz is None and v_hi > 0 else self._params
        found = []
        for j in range(inp.x.shape[0]):
            r1 = tda_core(inp.x[j:j + 1], inp.fs, inp.positions_m[j:j + 1], prm)
            t1 = np.asarray(r1.axle_times_s, float) if r1.present else np.zeros(0)
            found.append(t1[outside_intervals(t1, stills)])
        counts = {t.size for t in found}
        n = counts.pop() if len(counts) == 1 else 0
        logger.debug("tda: single positions count %s (was %d)", [t.size for t in found],
                     int(est["axle_count"]))
        if n == 0 or n == est["axle_count"] or not crossings_ordered(found):
            return
        est["axle_count"] = summary["axle_count"] = int(n)
        est["axle_times_s"] = np.sort(found[0]) + inp.t_offset_s
        summary["count_method"] = "single_positions"

    def _standing_count(self, inp: TDAInput, res: Any, est: dict[str, Any],
                        summary: dict[str, Any]) -> None:
        """(1.2.2) The train stood loaded on the site: the correlations and the stack mix the
        standing load into every lag (0-11 of 2-12 axles counted with an axle standing on a
        sensor). The positions free of load while it stands
        (:func:`tda_kernels.standing_loads` below ``STANDING_FREE_LOAD``) see every axle once:
        each one's own pulses (:func:`tda_kernels.tda_core` on that position alone: the same
        low-pass, thresholds and prominence test). When they all count the same, non-zero,
        number of axles and it differs, it replaces the count, and the axle times are those of
        the free position with the smallest x (``reference`` then names it; summary
        ``count_method`` ``standing_free_positions``). (1.2.3) Pulses inside a stand do not count
        there, and the free positions' pulses must be the same axles in order
        (:func:`tda_kernels.crossings_ordered`)."""
        stands = standing_intervals(inp.x, inp.fs)
        if not stands or inp.x.shape[0] < 2:
            return
        load = standing_loads(inp.x, inp.fs, stands)
        free = np.flatnonzero(load < STANDING_FREE_LOAD)
        if free.size == 0 or free.size == len(load):
            return
        found = []
        for j in free:
            r1 = tda_core(inp.x[j:j + 1], inp.fs, inp.positions_m[j:j + 1], self._params)
            t1 = np.asarray(r1.axle_times_s, float) if r1.present else np.zeros(0)
            # (1.2.3) no axle crosses a free position while the train stands: a pulse there is
            # the noise on the small standing load (it lifts the noise above the height
            # threshold; the prominence test then measures it against the stand's deepest
            # noise valley): 10-15 such pulses each at L13's free positions
            t1 = t1[outside_intervals(t1, stands)]
            found.append((t1.size, t1))
        counts = {c for c, _ in found}
        n = counts.pop() if len(counts) == 1 else 0
        logger.debug("tda: stood %s: free positions %s count %s (was %d)", stands,
                     free.tolist(), [c for c, _ in found], int(est["axle_count"]))
        if n == 0 or n == est["axle_count"] or not crossings_ordered([t for _, t in found]):
            return
        est["axle_count"] = summary["axle_count"] = int(n)
        est["axle_times_s"] = np.asarray(found[0][1], float) + inp.t_offset_s
        est["reference"] = inp.labels[int(free[0])]
        summary["count_method"] = "standing_free_positions"


#: a position whose load while the train stands is below this fraction of its range sees every
#: axle once (``standing_intervals`` calls a row loaded from 0.1)
STANDING_FREE_LOAD = 0.1


def _cutoff_for(params: TDAParams, speed: float) -> float:
    """The final pass's low-pass cut-off (Hz) of :func:`tda_core` at ``speed``."""
    # lazy: only for a varying speed
    from railrec.analyzers.tda_kernels import adaptive_cutoff, cutoff_for_speed

    return cutoff_for_speed(speed) if params.cutoff_mode == "tab2.1" else \
        adaptive_cutoff(speed, params.cutoff_per_mps)


#: speed change between the first and the second half of the axles (fraction of their mean)
#: above which TDA says ``speed_varies`` (verdict ``degraded``) and above which its
#: constant-speed stack is not trusted with the axle count (verdict ``uncertain``)
SPEED_VARIES_FRACTION = 0.05
SPEED_UNTRUSTED_FRACTION = 0.10


def speed_check(inp: TDAInput, res: Any, est: dict[str, Any], summary: dict[str, Any],
                min_spread: float = SPEED_VARIES_FRACTION) -> tuple[list[str], str | None]:
    """Does the constant speed TDA assumes hold? (time-varying speed, issue 15)

    * ``stopped``: the train stood loaded on the site (:func:`tda_kernels.standing_intervals`);
      the correlations and the delay-and-sum stack then mix the standing load into every lag,
      so neither the speed nor the axle count (0 when the stack failed) is trusted: verdict
      ``uncertain``.
    * ``speed_varies``: the speed from the outermost positions' delay over the first half of
      the axles and over the second half differ by more than ``SPEED_VARIES_FRACTION``
      (``degraded``), or by more than ``SPEED_UNTRUSTED_FRACTION`` (``uncertain``).

    Adds ``speed_halves_mps`` / ``standing_s`` to estimates and summary only when it flags.
    """
    fs = inp.fs
    quality: list[str] = []
    verdict = None
    stands = standing_intervals(inp.x, fs) if inp.x.shape[1] >= 16 else []
    if stands:
        quality += ["speed_varies", "stopped"]
        verdict = "uncertain"
        est["standing_s"] = [[a + inp.t_offset_s, b + inp.t_offset_s] for a, b in stands]
        summary["standing_s"] = [[round(a + inp.t_offset_s, 3), round(b + inp.t_offset_s, 3)]
                                 for a, b in stands]
    times = np.sort(np.asarray(res.axle_times_s, float)) if res.present else np.zeros(0)
    D = float(inp.positions_m[-1] - inp.positions_m[0])
    if len(times) >= 2 and D > 0 and res.speed_mps:
        n = inp.x.shape[1]
        max_lag = int(min(n // 2, 4 * D / float(res.speed_mps) * fs))
        half = len(times) // 2
        w = int(0.5 * fs * max(np.median(np.diff(times)), D / float(res.speed_mps)))
        halves = []
        for seg in (times[:half], times[half:]):
            a = int(seg[0] * fs) - w
            b = int(seg[-1] * fs) + w
            halves.append(segment_speed(inp.x[0], inp.x[-1], fs, D, a, b, max_lag))
        v1, v2 = halves
        if np.isfinite(v1) and np.isfinite(v2) and v1 + v2 > 0:
            spread = abs(v2 - v1) / (0.5 * (v1 + v2))
            if spread > min_spread:
                if "speed_varies" not in quality:
                    quality.append("speed_varies")
                if spread > SPEED_UNTRUSTED_FRACTION:
                    verdict = "uncertain"
                elif verdict is None:
                    verdict = "degraded"
                est["speed_halves_mps"] = np.array([v1, v2])
                summary["speed_halves_mps"] = [round(float(v1), 6), round(float(v2), 6)]
    return quality, verdict
