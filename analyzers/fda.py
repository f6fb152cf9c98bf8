"""FDA — frequency-domain train detection (thesis §2.2 and ch. 4), as a railrec analyzer plugin.

Pipeline (kernels in :mod:`railrec.analyzers.fda_kernels`)
---------------------------------------------------------
1. **Positions.** Signals of the usable kinds are grouped by (position, kind); the signals of one
   position (e.g. left and right load cell of a sleeper) are averaged, as in thesis ch. 3.
2. **Normalisation.** Baseline (median) removed, polarity made positive (``polarity``), positive
   part taken for strain gauges and FBG (ch. 4, ``positive_part``), scaled to a peak of 1.
3. **Coarse speed.** Cross-correlation of the two outermost positions (FFT), used only to choose
   the window sizes of Tab. 2.4 and to align positions.
3b. **Decimation** (``decimate``, v1.2; implementation, not method). Low speeds are heavily
   oversampled (99 % of the energy lies below ~0.5 Hz per m/s). The record bandwidth is measured
   on the power spectra of the coarse-speed correlation (noise floor removed,
   :func:`~railrec.analyzers.fda_kernels.power_bandwidth_hz`) and the signals are decimated by
   block means by ``q = min(fs / (decimate_oversample * bw), Lc / decimate_min_window)``
   (:func:`~railrec.analyzers.fda_kernels.decimation_factor`; Lc = Bartlett length of Tab. 2.4),
   so the decimated rate keeps >= 20x the bandwidth and every window >= 10 samples. Block means
   keep white noise white (variance / q); decimated sample k is the block centre. All window
   lengths stay in seconds; steps 4–5 run at fs / q; the "signal" refinement is then repeated
   on the full-rate signal on short segments around each estimate, so crossing times are those
   of the full-rate computation. Noise-only records have a bandwidth near Nyquist: q = 1.
4. **Axles.** Spectrogram with a Taylor window (−50 dB side lobes, 70 % overlap (thesis 40 %), length from
   Tab. 2.4 at the coarse speed, scaled by fs / 1 kHz); max PSD per window; moving average over
   ``smooth_windows`` windows; with ``combine="aligned"`` the curves of all positions are shifted by
   the coarse delays and averaged (SNR gain, one consistent axle set for all positions); axles =
   runs above ``threshold_db`` (−24 dB, Tab. 2.5) below the peak. Beyond the thesis, a record only
   counts as a train when its peak stands ``presence_db`` above the noise floor (median of the
   curve), and the threshold is never below ``floor + floor_margin_db``: noise-only records give
   zero axles.
4b. **Model-based resolution** (``resolve``, beyond the thesis, v1.1). When the record's bandwidth
   per metre at the coarse speed is below ``resolve_below_per_m`` (a measurement-chain low-pass
   merges the axles of a bogie), axles are counted and timed by greedy superposition fits of a
   one-axle pulse (BOEF shape through a zero-phase 4th-order Butterworth; shape fitted) on the
   delay-aligned mean signal, decimated to ~10 samples per bandwidth period; each position's
   times are then fitted with that shape, and steps 5 are skipped.
5. **Crossing times.** Second spectrogram with a Bartlett window, 90 % overlap (Tab. 2.6); for
   each axle and position the window whose centre has the largest max-PSD (thesis: the window
   centre is the crossing time). Sub-hop refinement (``refine``, beyond the thesis):
   ``"signal"`` (default) — least-squares parabola through the top of the normalised signal
   smoothed by a triangular window of the Bartlett length (at DC the Bartlett max-PSD is the
   square of exactly this smoothing, so this is the same curve evaluated at every sample) over
   ±``refine_halfwidth`` of the window length; ``"parabola"`` — least-squares parabola through
   5 points of the Bartlett max-PSD curve; ``"none"`` — window centres (thesis).
   **Sign check** (``amplitude_margin_db``, v1.2, beyond the thesis): the max PSD is blind to
   sign, and at 2–10 m/s the track *uplift* ~2 m beside a bogie stands near −24 dB and was
   counted as an axle. A candidate is kept only if the triangle-smoothed signal (polarity made
   positive) at its detection peak, averaged over positions, is at least
   ``10^((threshold - margin) / 20)`` of the strongest axle's; uplift lobes are negative there.
5b. **Model-based crossing times** (``crossing_model``, v1.3, beyond the thesis). The peak of a
   sleeper's signal lags the instant the axle is over the sleeper (track damping: ~1.2–1.4 ms
   with the simulator's default track) and is pulled by the neighbouring wheel of the bogie
   (superposition: ±1.3 cm), so step 5 is biased by 1–8 ms. Starting from step 5, each position's
   raw mean signal (block-averaged to ~``model_step_m`` of travel) is fitted near each cluster of
   axles as ``c_j + sum_i a_ij G_j(v_i (t - T_ij))``: ``G_j`` is the station's single-load
   response (the WIM basis of :mod:`railrec.analyzers.wim_basis`: simulator track model from the
   station's ``track`` table, dynamic at the passage speed, blended speed buckets, cached), own
   rail + cross rail, averaged over the position's sensors (exact for the L/R mean under equal
   wheel loads); the times by Gauss–Newton with variable projection
   (:func:`~railrec.analyzers.fda_kernels.fit_crossing_times`; a numba loop over rows, compiled
   once and cached on disk, with the batched numpy version as reference and fallback — same
   results to rounding). Without the simulator, a probe
   model or a buildable basis, the step-5 times are kept; ``crossing_time_method`` /
   ``crossing_time_model`` state what was used. A known chain low-pass (passage info) filters
   the template. Not applied to step 4b (resolved axles).
   **Motion-fitted times** (``crossing_times="fit"``, v1.3): the reported time of axle i at
   position j is the fitted motion's (``tau_i + p x_j``, or constant acceleration), which pools
   the independent noise of all positions; axle speeds use the measured times.
   **Load check** (``min_load_db``, issue #15): with the model in use, the candidates' loads
   (the model's amplitudes at the step-5 times, no time iterations) are compared; a candidate
   below ``min_load_db`` (-24 dB, amplitude ratio) of the strongest axle's is dropped and the
   model refitted without it (``crossing_time_model["rejected_no_load"]``). Root cause it
   removes: a strain gauge / FBG pulse at 40-80 m/s and 1 kHz is 4-6 samples wide, the Taylor
   windows (Tab. 2.4, >= 0.8 m) 11-23, so the max PSD of the axle is diluted while the wide,
   low trailing lobe of the rail bending ~2.5 m behind the second axle of a bogie (-25 dB in
   amplitude) fills its window: at -20 dB it passed the -24 dB threshold and the sign check
   (it is positive) and the 4-axle wagon had 6 axles. Its fitted load is ~0 (< 1 %).
   **marginal_peak** (``marginal_db``): the count is ``uncertain`` when a maximum of the aligned
   detection curve lies within ``marginal_db`` of the height or prominence threshold and the
   later checks would keep it (accepted: still an axle at the end; rejected: passes the sign
   check and, with the model, is not far below the load check), or a candidate lies within
   it of the sign check's or the load check's ratio.
6. **Speed, acceleration, spacing.** ``speed_method="lsq"`` (default): one slowness fitted to all
   crossing times, ``T[i, j] = tau_i + p x_j``; ``"pairs"``: eq. 2.5, mean over axles and sensor
   pairs of ``dS_jk / dT_ijk``. Constant acceleration is fitted (``dir x_j = c + v0 t + a t²/2 −
   d_i``) and used when ``|a| > accel_sigma`` standard errors. Axle spacing from the fitted axle
   offsets; direction from the sign of the slowness.
6a. **Re-alignment when the speed varies** (1.4.2). When the axles' own speeds (a Theil–Sen
   line over time, at least 4 axles) move an axle's pulses at the positions by more than half
   the detection window from the coarse delays, steps 4–5 are repeated (before 5b) on the curve
   aligned with the delays of that line (the chapter-4 train accelerating from 5 m/s merged its
   bogies' axles); ``crossing_time_model["aligned_by_axle_speeds_s"]``.
6b. **Time-varying speed** (issue 15; constant-speed passages unchanged). When the fitted
   (significant) acceleration changes the speed by more than ``SPEED_VARIES_FRACTION`` (5 %)
   over the passage or a stop shows
   (:func:`~railrec.analyzers.fda_kernels.stop_analysis`), each axle's speed is its speed over
   the middle of the layout (:func:`~railrec.analyzers.fda_kernels.axle_middle_speeds`,
   :func:`~railrec.analyzers.fda_kernels.chord_to_middle`), the estimate ``speed_profile``
   lists the (time, speed) points, and with a stop the spacing comes from the profile
   (:func:`~railrec.analyzers.fda_kernels.profile_spacing`) and the measured crossing times are
   reported. Beyond ``PER_POSITION_SPREAD`` (15 %) or with a stop the axles are also found on
   each position's own curve and matched by order; those times replace the aligned ones when
   they are other axles. Quality reasons ``speed_varies``/``stopped``; verdict ``degraded``,
   ``uncertain`` when the positions' own counts disagree (``position_axle_counts``) or a train
   stood loaded on the sensors (``standing_s``, :func:`railrec.analyzers.tda_kernels.standing_intervals`).
   (1.4.3) A train that stood loaded: the coarse speed from the moving stretches
   (:meth:`FDA._moving_lag`), no model-based resolution, and the axles counted on the positions
   free of the standing load (:meth:`FDA._standing_times`). A speed change unseen by the
   kinematics (halves check): a second analysis with the faster half's windows (:meth:`FDA.run`).
   (1.4.4) On the free positions only pulses within ``STANDING_FREE_LEVEL_DB`` (-20 dB) of the
   position's strongest count: weaker ones are the far field of an axle 1-2 m away.
   (1.4.5) Per-position times: an axle whose own speed is off the coarse speed by more than
   ``OWN_SPEED_POLISH`` (25 %; e.g. 2 m/s next to a stand, coarse 6 m/s) is refined again with
   the "signal" windows scaled by ``sqrt(v0 / v)`` (:meth:`FDA._polish_own_speeds`).
   (1.4.6) The faster half's count is kept when every position shows it among the maxima clear
   of the threshold by the prominence (8 dB: noise maxima just above it); a varying-speed count
   resting on a marginal peak while the station model does not fit is analysed again with the
   fastest axle's speed and kept when it counts more and the model fits
   (:meth:`FDA._fastest_axle_rerun`).
7. **Vehicles.** Axles closer than ``bogie_max_m`` form bogies (or bogie blocks), and bogies are
   paired into vehicles by dynamic programming on the gap pattern
   (:func:`~railrec.analyzers.fda_kernels.group_vehicles`).

Estimates (``AnalyzerResult.estimates``; names are channel suffixes under ``/estimates/fda/``)
----------------------------------------------------------------------------------------------
``speed_mps``           float or None — mean speed in m/s (speed at the mean crossing time)
``direction``           int (+1/-1) or None — +1 towards increasing x
``axle_count``          int — number of axles (0 for a record without a train)
``acceleration_mps2``   float or None — along the direction of travel, m/s² (0.0 when not
                        significant; negative = braking)
``axle_times_s/<id>``   float64 array (n_axles,) — crossing time of each axle at sensor ``<id>``
                        in s from the first sample of the passage (axle 1 first); the time of its
                        position (left and right of one sleeper share a time)
``axle_speeds_mps``     float64 array (n_axles,) — each axle's own speed over the layout, m/s
``axle_spacing_m``      float64 array (n_axles-1,) — distance between consecutive axles, m
``vehicles``            JSON list ``[{"first_axle": 1, "axle_count": 4}, ...]`` (1-based axles)
``max_psd_db/<id>``     float64 array — smoothed Taylor max-PSD curve of the sensor's position,
                        dB relative to the peak of the combined curve (for the viewer)
``max_psd_t_s/<id>``    float64 array — centre times of those windows, s from the passage start
``combined_psd_db``, ``combined_psd_t_s`` — the curve on which axles are counted (aligned to the
                        first position), same units
``threshold_db``        float — threshold applied to the curves above, dB
``crossing_time_method`` str — how the crossing times were obtained: ``model:dynamic`` /
                        ``model:quasi_static`` / ``signal`` / ``parabola`` / ``none`` /
                        ``resolve``, with ``+fit`` when motion-fitted (v1.3)
``crossing_time_model`` JSON — details: method, fallback reason (or null), basis digest,
                        decimation, iterations, worst residual ratio, lowpass_hz
``speed_profile``       JSON (only when the speed varies) — ``t_s``, ``v_mps`` (axles over the
                        layout middle, in time order), ``axles``, ``stopped_axles``,
                        ``stops_between_s``, ``speed_spread``; also ``speed_profile/t_s``,
                        ``speed_profile/v_mps`` arrays and the same key in the summary
``standing_s``, ``position_axle_counts`` — JSON, only when a train stood loaded on the sensors /
                        the speed varies (see 6b)
``summary``             the ``fda`` section of the JSON report (SPEC.md): speed_mps, direction,
                        axle_count, axle_times_s {id: [...]}, axle_speeds_mps, axle_spacing_m,
                        vehicles, plus acceleration_mps2
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any, ClassVar, Literal, get_args

import numpy as np
from railrec.analyzers import _fft  # numpy FFT, scipy.fft bits, no scipy import (#17)

from railrec.analyzers import fda_kernels as K
from railrec.analyzers.tda_kernels import clip as _clip, median_last
from railrec.errors import AnalyzerError
from railrec.log import logger
from railrec.analyzers.tda_kernels import standing_intervals
from railrec.analyzers.tda_kernels import standing_loads
from railrec.analyzers.tda_kernels import segment_speed

try:  # the framework (railrec/analysis.py) is written in parallel; keep a compatible fallback
    from railrec.analysis import Analyzer, AnalyzerResult
except ImportError:  # pragma: no cover - only until railrec.analysis exists
    @dataclass
    class AnalyzerResult:  # type: ignore[no-redef]
        """Estimates and report summary of one analyzer run."""

        estimates: dict[str, Any]
        summary: dict[str, Any]

    class Analyzer:  # type: ignore[no-redef]
        """Minimal stand-in for railrec.analysis.Analyzer."""

        name: ClassVar[str]
        version: ClassVar[str]
        requires: ClassVar[tuple[str, ...]] = ()
        kinds: ClassVar[tuple[str, ...]] = ()
        Config: ClassVar[type]

        def __init__(self, config: Any = None, **overrides: Any) -> None:
            if config is None:
                config = self.Config(**overrides)
            elif overrides:
                config = self.Config(**{**asdict(config), **overrides})
            self.config = config

        def applicable(self, passage: Any) -> bool:
            return any(s.sensor.kind in self.kinds for s in passage.signals)


Refine = Literal["signal", "parabola", "none"]
SpeedMethod = Literal["lsq", "pairs"]
Combine = Literal["aligned", "none"]
PositivePart = Literal["auto", "always", "never"]
Polarity = Literal["auto", "positive", "negative"]
Resolve = Literal["auto", "always", "never"]
Decimate = Literal["auto", "never"]
CrossingModel = Literal["auto", "never"]
ModelBasis = Literal["dynamic", "quasi_static"]
CrossingTimes = Literal["fit", "measured"]
ThresholdRef = Literal["peak", "psd"]


def _check_choice(name: str, value: Any, lit: Any) -> None:
    if value not in get_args(lit):
        raise AnalyzerError(f"fda: {name}={value!r} is not one of {get_args(lit)}")


@dataclass(frozen=True)
class FDAConfig:
    """Configuration of the FDA analyzer (validated once; defaults = improved variant).

    ``FDAConfig.thesis()`` gives the thesis variant (window centres, eq. 2.5, per-position
    detection) for comparisons.

    Parameters
    ----------
    threshold_db : float — axle threshold below the peak of the smoothed max-PSD curve, dB (Tab. 2.5)
    threshold_ref : str — what ``threshold_db`` is measured from: "peak" (the peak of the curve)
        or "psd" (the thesis, Tab. 2.5 and Fig. 2.15–2.17: an absolute level of the max-PSD
        curve of the peak-normalised signal in MATLAB's one-sided PSD scaling, dB/Hz; see
        :func:`~railrec.analyzers.fda_kernels.max_psd_db` ``density``). Only the per-position
        detection (``combine="none"``) reads it.
    detect_overlap : float — overlap of the Taylor windows, fraction (Tab. 2.5: 0.4; 0.7 keeps the
        dip between bogie axles resolved at 70–80 m/s on 2-sleeper layouts)
    taylor_sll_db : float — Taylor side-lobe attenuation, dB (Tab. 2.5: 50)
    taylor_nbar : int — Taylor nearly-constant side lobes (8 reaches -50 dB; MATLAB's default 4
        gives only about -44.5 dB with sll 50)
    detect_window_scale : float — factor on the Tab. 2.4 length for the Taylor windows
    detect_window_m : float or None — the Taylor windows span at least this length of track at the
        coarse speed, m (Tab. 2.4 gives only 0.24 m at 2 m/s, which splits noisy peaks); None: table
    smooth_windows : int — moving-average length over the max-PSD curve, windows (odd)
    peak_prominence_db : float or None — every local maximum above the threshold with this
        prominence (dB) is an axle; None: one axle per run above the threshold (thesis)
    cross_overlap : float — overlap of the Bartlett windows, fraction (Tab. 2.6: 0.9)
    window_table : tuple of (speed m/s, samples at 1 kHz) — Tab. 2.4
    fmax_hz : float or None — only frequencies up to this enter the max PSD (None: all)
    refine : str — crossing-time refinement: "signal", "parabola" or "none" (thesis)
    refine_halfwidth : float — half width of the "signal" parabola fit, fraction of the window
    refine_window_m : float or None — the "signal" smoothing window spans at least this length
        of track at the coarse speed, m (None: the Bartlett length of Tab. 2.4)
    speed_method : str — "lsq" (fit over all crossings) or "pairs" (eq. 2.5)
    combine : str — "aligned" (count axles on the delay-aligned mean curve) or "none" (per position)
    positive_part : str — "auto" (strain gauge and FBG), "always" or "never"
    polarity : str — "auto" (largest excursion made positive), "positive" or "negative"
    presence_db : float — peak above the noise floor (median of the curve) needed for a train, dB
    floor_margin_db : float — the axle threshold is at least this far above the noise floor, dB
    min_speed_mps, max_speed_mps : float — admissible speeds for the coarse estimate, m/s
    default_speed_mps : float — speed assumed for window sizes when it cannot be measured, m/s
    accel_sigma : float — acceleration used when |a| exceeds this many standard errors
    bogie_max_m : float — largest axle distance inside a bogie, m
    position_tol_m : float — sensors closer than this along the track share a position, m
    resolve : str — model-based axle resolution (beyond the thesis): "auto" when the signal's
        bandwidth per metre of track (99 % energy, noise floor removed, at the coarse speed) is
        below ``resolve_below_per_m`` (a measurement-chain low-pass merging bogie axles), "always"
        or "never" (thesis)
    resolve_below_per_m : float — bandwidth trigger of "auto", 1/m (unfiltered passages: ~0.5)
    resolve_min_spacing_m : float — two resolved axles are at least this far apart, m
    resolve_beta_per_m : float — initial BOEF wavenumber of the pulse model, 1/m (fitted)
    decimate : str — "auto" (speed-dependent block-mean decimation before the spectrograms, v1.2)
        or "never" (everything at the recorded rate)
    decimate_oversample : float — the decimated rate stays at least this many times the record's
        99 % bandwidth (dimensionless)
    decimate_min_window : int — the Bartlett window keeps at least this many samples
    amplitude_margin_db : float or None — sign check of axle candidates: the smoothed signed
        signal at a candidate must reach (threshold − margin) dB, as an amplitude ratio, of the
        strongest axle's; None disables it (thesis)
    crossing_model : str — model-based crossing times (v1.3, beyond the thesis): "auto" fits
        each position's signal as a superposition of single-load responses of the station's track
        model (simulator basis, as WIM) with the crossing times as nonlinear parameters, when the
        simulator and a probe model for every sensor kind are available (else, and with "never",
        the ``refine`` estimate is kept; the method used is stored in ``crossing_time_method``)
    model_basis : str — "dynamic" (moving-load response at the passage speed: track inertia and
        damping, i.e. the lag of the peak, are modelled) or "quasi_static" (influence lines)
    model_halfwidth_m : float — template support either side of the sensor, m (covers the
        neighbouring axle of a bogie, whose response shifts the peak)
    model_step_m : float — signals are block-averaged to about this travel per sample, m
    model_iterations : int — maximum Gauss–Newton iterations
    model_max_shift_m : float — a fitted time that moves its axle more than this (m) from the
        ``refine`` estimate, or whose amplitude is not positive, is not used (that estimate kept)
    model_max_residual : float — goodness-of-fit gate (v1.4): the model times are used only if
        no fitted window leaves a residual that is both significant against the white noise of
        its signal (chi² per sample above 1 + ``model_chi2_sigma`` · sqrt(2 / n)) and larger
        than this fraction of the signal's range in rms beyond the noise. A station whose track
        model does not describe the site (other track, other sensor response) then keeps the
        signal estimate instead of model-biased times. Matched simulated passages leave
        <= 0.7 % noise-free; the mismatches met in tests leave 2.7-27 %.
    model_chi2_sigma : float — significance of that test in standard deviations of chi²
    model_bucket_ratio : float — ratio of neighbouring speeds of dynamic bases (blended);
        1.2 (v1.3.1; 1.05 in v1.3.0) builds 3.7x fewer bases on a new site at the same
        noise-free timing error (<= 0.0063 ms on L6, 3.3-77.7 m/s, for 1.05 and 1.2 alike)
    model_cache_dir : str or None — basis cache directory (None: WIM's default disk cache,
        ``""``: memory only)
    crossing_times : str — reported crossing times: "fit" (v1.3: the times predicted by the
        fitted motion, constant speed ``T_ij = tau_i + p x_j`` or constant acceleration, which
        pools the independent noise of all positions; needs two distinct positions) or
        "measured" (each position's own estimate, thesis). Axle speeds always come from the
        measured times.
    min_load_db : float or None — load check of the model-based crossing times (1.4.1): with the
        station model in use, an axle candidate whose fitted load (the model's amplitude at its
        step-5 times, mean over positions) is below this fraction of the strongest axle's
        (dB, amplitude ratio) is not an axle: it is the track's response to its neighbours
        (the trailing lobe of the rail bending at strain gauges and FBG, which the max PSD
        sees at about -20 dB at 50-80 m/s). None disables it.
    marginal_db : float or None — quality reason ``marginal_peak`` (verdict ``uncertain``): the
        count rests on a marginal peak when a decision on an axle candidate lies within this
        margin (dB) of its threshold: a maximum of the aligned detection curve within it of
        the height threshold or of ``peak_prominence_db`` (accepted or rejected), a candidate
        within it of the sign check's or the load check's ratio. None disables it. Rejected
        marginal maxima are also tried as axles (1.4.2) when the station model does not fit
        the signals without them: they become axles when it fits with them and the load check
        keeps every one (``crossing_time_model["accepted_marginal"]``; still ``marginal_peak``).
    """

    threshold_db: float = -24.0
    detect_overlap: float = 0.7
    taylor_sll_db: float = 50.0
    taylor_nbar: int = 8
    detect_window_scale: float = 1.0
    detect_window_m: float | None = 0.8
    smooth_windows: int = 3
    peak_prominence_db: float | None = 3.0
    cross_overlap: float = 0.9
    window_table: tuple[tuple[float, int], ...] = K.TAB_2_4
    fmax_hz: float | None = None
    refine: Refine = "signal"
    refine_halfwidth: float = 0.5
    refine_window_m: float | None = 1.0
    speed_method: SpeedMethod = "lsq"
    combine: Combine = "aligned"
    positive_part: PositivePart = "auto"
    polarity: Polarity = "auto"
    presence_db: float = 12.0
    floor_margin_db: float = 8.0
    min_speed_mps: float = 0.5
    max_speed_mps: float = 150.0
    default_speed_mps: float = 20.0
    accel_sigma: float = 4.0
    bogie_max_m: float = 3.5
    position_tol_m: float = 0.01
    resolve: Resolve = "auto"
    resolve_below_per_m: float = 0.33
    resolve_min_spacing_m: float = 1.0
    resolve_beta_per_m: float = 1.25
    decimate: Decimate = "auto"
    decimate_oversample: float = 20.0
    decimate_min_window: int = 10
    amplitude_margin_db: float | None = 6.0
    crossing_model: CrossingModel = "auto"
    model_basis: ModelBasis = "dynamic"
    model_halfwidth_m: float = 4.0
    model_step_m: float = 0.05
    model_iterations: int = 6
    model_max_shift_m: float = 0.3
    model_max_residual: float = 0.015
    model_chi2_sigma: float = 4.0
    model_bucket_ratio: float = 1.2
    model_cache_dir: str | None = None
    crossing_times: CrossingTimes = "fit"
    threshold_ref: ThresholdRef = "peak"
    min_load_db: float | None = -24.0
    marginal_db: float | None = 1.0

    def __post_init__(self) -> None:
        _check_choice("refine", self.refine, Refine)
        _check_choice("speed_method", self.speed_method, SpeedMethod)
        _check_choice("combine", self.combine, Combine)
        _check_choice("positive_part", self.positive_part, PositivePart)
        _check_choice("polarity", self.polarity, Polarity)
        _check_choice("resolve", self.resolve, Resolve)
        _check_choice("decimate", self.decimate, Decimate)
        _check_choice("crossing_model", self.crossing_model, CrossingModel)
        _check_choice("model_basis", self.model_basis, ModelBasis)
        _check_choice("crossing_times", self.crossing_times, CrossingTimes)
        _check_choice("threshold_ref", self.threshold_ref, ThresholdRef)
        if not (isinstance(self.model_iterations, int) and self.model_iterations >= 1):
            raise AnalyzerError(f"fda: model_iterations={self.model_iterations!r} must be an "
                                "integer >= 1")
        if not self.model_bucket_ratio > 1:
            raise AnalyzerError(f"fda: model_bucket_ratio={self.model_bucket_ratio!r} must be > 1")
        if not (isinstance(self.decimate_min_window, int) and self.decimate_min_window >= 5):
            raise AnalyzerError(f"fda: decimate_min_window={self.decimate_min_window!r} must be "
                                "an integer >= 5")
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float) and not math.isfinite(v):
                raise AnalyzerError(f"fda: {f.name}={v!r} must be finite")
        if not (isinstance(self.taylor_nbar, int) and self.taylor_nbar >= 1):
            raise AnalyzerError(f"fda: taylor_nbar={self.taylor_nbar!r} must be an integer >= 1")
        if not self.threshold_db < 0:
            raise AnalyzerError(f"fda: threshold_db={self.threshold_db!r} must be < 0")
        for name in ("detect_overlap", "cross_overlap"):
            v = getattr(self, name)
            if not 0.0 <= v < 1.0:
                raise AnalyzerError(f"fda: {name}={v!r} must be in [0, 1)")
        if not (isinstance(self.smooth_windows, int) and self.smooth_windows >= 1
                and self.smooth_windows % 2 == 1):
            raise AnalyzerError(f"fda: smooth_windows={self.smooth_windows!r} must be an odd integer >= 1")
        for name in ("taylor_sll_db", "detect_window_scale", "min_speed_mps", "max_speed_mps",
                     "default_speed_mps", "accel_sigma", "bogie_max_m", "position_tol_m",
                     "refine_halfwidth", "resolve_below_per_m", "resolve_min_spacing_m",
                     "resolve_beta_per_m", "decimate_oversample", "model_halfwidth_m",
                     "model_step_m", "model_max_shift_m", "model_max_residual",
                     "model_chi2_sigma"):
            if not getattr(self, name) > 0:
                raise AnalyzerError(f"fda: {name}={getattr(self, name)!r} must be > 0")
        if not self.min_speed_mps < self.max_speed_mps:
            raise AnalyzerError(f"fda: min_speed_mps={self.min_speed_mps!r} must be < "
                                f"max_speed_mps={self.max_speed_mps!r}")
        if self.peak_prominence_db is not None and not self.peak_prominence_db > 0:
            raise AnalyzerError(f"fda: peak_prominence_db={self.peak_prominence_db!r} must be > 0 or None")
        if self.amplitude_margin_db is not None and not self.amplitude_margin_db >= 0:
            raise AnalyzerError(f"fda: amplitude_margin_db={self.amplitude_margin_db!r} must be "
                                ">= 0 or None")
        if self.marginal_db is not None and not self.marginal_db > 0:
            raise AnalyzerError(f"fda: marginal_db={self.marginal_db!r} must be > 0 or None")
        if self.min_load_db is not None and not self.min_load_db < 0:
            raise AnalyzerError(f"fda: min_load_db={self.min_load_db!r} must be < 0 or None")
        if self.fmax_hz is not None and not self.fmax_hz > 0:
            raise AnalyzerError(f"fda: fmax_hz={self.fmax_hz!r} must be > 0 or None")
        try:
            tab = tuple((float(s), int(n)) for s, n in self.window_table)
        except (TypeError, ValueError):
            raise AnalyzerError(f"fda: window_table={self.window_table!r} must be pairs "
                                "(speed m/s, samples at 1 kHz)") from None
        sp = [s for s, _ in tab]
        if len(tab) < 1 or any(b <= a for a, b in zip(sp, sp[1:])) or any(n < 2 for _, n in tab):
            raise AnalyzerError(f"fda: window_table={self.window_table!r} needs increasing "
                                "speeds and sizes >= 2")
        object.__setattr__(self, "window_table", tab)

    @classmethod
    def thesis(cls, **overrides: Any) -> "FDAConfig":
        """The thesis variant (§2.2): window-centre times, eq. 2.5 speeds, per-position detection.

        Windows of Tab. 2.4 at the recorded rate (no decimation), Taylor overlap 40 % (Tab. 2.5),
        one axle per run of the max-PSD curve above −24 dB, that level an absolute one of the
        peak-normalised signal in the PSD scaling of MATLAB's ``spectrogram`` (dB/Hz,
        ``threshold_ref="psd"``): the thesis normalises the signal before the spectrogram, which
        only a fixed level needs, and ch. 4 carries the same level to other sensors. Until
        FDA 1.4.0 the level was taken below each curve's peak: at 10 m/s the dip between the two
        axles of a Manchester bogie stays above −24 dB of the peak even without noise (−21.7 dB
        on L3), so bogies merged, counts differed between positions and most noisy 10 m/s
        passages had no speed or a wrong one. The span of the thesis' smoothing is not given;
        a 3-window moving average lowers the 70–80 m/s peaks (about −21 dB/Hz noise-free) below
        −24 dB, so none is applied (``smooth_windows=1``).
        """
        base = dict(refine="none", speed_method="pairs", combine="none", accel_sigma=1e9,
                    peak_prominence_db=None, detect_window_m=None, refine_window_m=None,
                    detect_overlap=0.4, resolve="never", amplitude_margin_db=None,
                    crossing_model="never", crossing_times="measured", decimate="never",
                    threshold_ref="psd", smooth_windows=1)
        base.update(overrides)
        return cls(**base)


#: speed change over the passage (significant fitted acceleration x duration / speed) above
#: which FDA reports a speed profile and ``speed_varies`` (1.5)
SPEED_VARIES_FRACTION = 0.05
#: ... more than this fraction (or a stop): axles found per position, not on the aligned mean
PER_POSITION_SPREAD = 0.15
#: (1.4.5) per-position times of a varying speed are refined again at an axle's own speed when
#: the coarse speed over it is off by more than this fraction (window scale v0 / v)
OWN_SPEED_POLISH = 0.25
#: ... with the window scaled by (v0 / v) ** OWN_SPEED_POWER: the square root, between the
#: noise of a short window and the bias of a long one over a speed that changes within it
OWN_SPEED_POWER = 0.5
#: speed change between the first and second half of the axles (outermost positions' delays)
#: that the kinematics did not see: the count is not trusted (verdict ``uncertain``)
HALVES_UNTRUSTED_FRACTION = 0.25
#: per-axle speeds spreading by more than this fraction of their median, unexplained by the
#: fitted motion: the count is not trusted (verdict ``uncertain``)
AXLE_SPREAD_UNTRUSTED = 0.20
#: a position whose load while the train stands is below this fraction of its range is free of
#: it: it sees every axle once (1.4.3; ``standing_intervals`` calls a row loaded from 0.1)
STANDING_FREE_LOAD = 0.1
#: (1.4.4) a pulse on a free position more than this far (dB, max-PSD power) below that
#: position's strongest is an axle seen from a distance, not crossing it: the far field that
#: makes a position free (load < ``STANDING_FREE_LOAD`` of the range, i.e. an amplitude below
#: 0.1 of a crossing's: -20 dB of power). Measured: an axle's own pulses 0 to -1.4 dB, the far
#: field of an axle 1.2-1.8 m away (before it arrives, after it left) -22.7 to -23.4 dB
STANDING_FREE_LEVEL_DB = 20.0 * math.log10(STANDING_FREE_LOAD)


@dataclass
class _Group:
    x: float
    kind: str
    ids: list[str] = field(default_factory=list)


def _nanmean(T: np.ndarray, axis: int | None = None) -> Any:
    """``np.nanmean(T, axis)``, the same values; without NaNs nanmean's copy and masks are skipped.

    nanmean sums a copy (``np.array(T, copy=True)``, NaNs replaced by 0) and divides by the
    count: without NaNs that is the sum of the same copy divided by the length.
    """
    T = np.asarray(T)
    if T.dtype != np.float64 or T.size == 0 or np.isnan(T).any():
        return np.nanmean(T, axis=axis)
    T = np.array(T, copy=True)
    return T.sum(axis=axis) / (T.size if axis is None else T.shape[axis])


def _line_delays(t: np.ndarray, line: tuple[float, float], delays: np.ndarray,
                 v0: float) -> np.ndarray:
    """Delays (n, n_positions) at row-0 times ``t`` for the speed ``line`` (c0 + c1 t), from the
    one-speed ``delays`` at ``v0``; the speed held within 0.5-2 v0 (step 6a, 1.4.2)."""
    v_t = np.clip(line[0] + line[1] * np.asarray(t, float), 0.5 * v0, 2.0 * v0)
    return delays[None, :] * (v0 / v_t)[:, None]


def _nan_list(a: np.ndarray) -> list[float | None]:
    a = np.asarray(a, float)
    return [v if ok else None for v, ok in zip(a.tolist(), np.isfinite(a).tolist())]


from railrec.analysis import CatalogColumn  # noqa: E402 - the output hooks' column type


class FDA(Analyzer):
    """Frequency-domain approach: axles, crossing times, speed, spacing, vehicles (see module doc).

    Build once with a configuration and apply to many passages; spectrogram plans
    (``scipy.signal.ShortTimeFFT``) are cached per (window, length, fs).
    """

    name: ClassVar[str] = "fda"
    version: ClassVar[str] = "1.4.6"
    requires: ClassVar[tuple[str, ...]] = ()
    kinds: ClassVar[tuple[str, ...]] = ("load_cell", "strain_gauge", "fbg")
    Config: ClassVar[type] = FDAConfig

    # -- outputs (railrec.analysis.Analyzer hooks; the code is in fda_report / fda_view)
    from railrec.analyzers.fda_report import SCHEMA as report_schema  # noqa: E402
    report_order: ClassVar[int] = 20
    catalog_columns: ClassVar[dict[str, Any]] = {
        "speed_mps": CatalogColumn("REAL", 2, "speed_source", "train speed (m/s)"),
        "direction": CatalogColumn("INTEGER", 2, None, "+1 or -1", follows="speed_mps"),
        "axle_count": CatalogColumn("INTEGER", 2, "axle_source", "axles of the train"),
        "vehicle_count": CatalogColumn("INTEGER", 2, None, "vehicles of the train"),
    }

    @classmethod
    def report_lines(cls, section: Any) -> list[str]:
        # lazy: plugin contract: an output hook's code loads when the hook runs
        from railrec.analyzers.fda_report import report_lines

        return report_lines(cls.name, section)

    @classmethod
    def catalog_values(cls, summary: Any) -> dict[str, Any]:
        # lazy: plugin contract: an output hook's code loads when the hook runs
        from railrec.analyzers.fda_report import catalog_values

        return catalog_values(summary)

    @classmethod
    def viewer_hints(cls, estimates: Any) -> dict[str, Any]:
        # lazy: plugin contract: an output hook's code loads when the hook runs
        from railrec.analyzers.fda_view import viewer_hints

        return viewer_hints(estimates)

    @classmethod
    def viewer_panels(cls, panel: Any, estimates: Any) -> list[Any]:
        # lazy: plugin contract: an output hook's code loads when the hook runs
        from railrec.analyzers.fda_view import viewer_panels  # rerun only when viewing

        return viewer_panels(panel, estimates)

    @classmethod
    def compile_pending(cls) -> list[str]:
        return K.kernels_to_compile()

    @classmethod
    def warm_up(cls) -> None:
        # lazy: plugin contract: an output hook's code loads when the hook runs
        from railrec.analyzers.fda_warm import warm_kernel

        warm_kernel()

    #: campaign metrics kept in the count-only iterations (railrec.campaign)
    campaign_count_columns: ClassVar[tuple[str, ...]] = (
        "status", "speed_est_mps", "speed_err_pct", "axle_count", "true_axle_count", "count_ok")

    @classmethod
    def campaign_metrics(cls, summary: dict[str, Any], estimates: dict[str, Any],
                         truth: dict[str, Any]) -> dict[str, Any]:
        """Speed, axle-count and crossing-time errors (analyzers/campaign_metrics.py)."""
        # lazy: plugin contract: an output hook's code loads when the hook runs
        from railrec.analyzers.campaign_metrics import crossing_time_metrics

        return crossing_time_metrics(summary, truth)

    #: configuration fields added after 1.4.0 that leave the configuration digest (provenance,
    #: campaign unit keys) unchanged while they keep their default: existing files stay up to date
    digest_neutral: ClassVar[dict[str, Any]] = {"threshold_ref": "peak", "min_load_db": -24.0,
                                                "marginal_db": 1.0}

    def __init__(self, config: FDAConfig | None = None, **overrides: Any) -> None:
        super().__init__(config, **overrides)
        if not hasattr(self, "config"):  # framework base may store it under another name
            self.config = config or FDAConfig(**overrides)
        self._plans: dict[tuple, Any] = {}
        self._templates: dict[tuple, Any] = {}

    # ------------------------------------------------------------------ plans
    def _plan(self, kind: str, n_win: int, overlap: float, fs: float):
        key = (kind, n_win, overlap, fs)
        plan = self._plans.get(key)
        if plan is None:
            plan = K.make_stft(kind, n_win, overlap, fs, taylor_sll_db=self.config.taylor_sll_db,
                               taylor_nbar=self.config.taylor_nbar)
            if len(self._plans) > 256:
                self._plans.clear()
            self._plans[key] = plan
        return plan

    # ------------------------------------------------------------------ entry point
    def run(self, passage: Any, upstream: dict[str, Any] | None = None) -> AnalyzerResult:
        """Analyse one passage (see :meth:`_run_once`).

        (1.4.3) When the halves check finds that the speed changed by more than
        ``HALVES_UNTRUSTED_FRACTION`` unseen by the kinematics, the windows (Tab. 2.4, from the
        coarse mean speed) may be too long for the fastest axles: a bogie of the 4-axle wagon
        braking from 10 m/s on L7 merged (3 of 4). The passage is analysed once more with the
        windows and delays of the faster half's speed; that result is kept when it counts
        more axles and every position's own curve shows that count
        (``crossing_time_model["fastest_half_speed_mps"]``; quality ``speed_varies``, verdict
        at least ``degraded``).
        """
        self._v0_override = None
        r = self._run_once(passage, upstream)
        v_h = getattr(self, "_halves_v", None)
        if "speed_halves_change" not in r.estimates or v_h is None:
            return self._fastest_axle_rerun(passage, upstream, r)
        self._v0_override = float(max(v_h))
        self._pos_clear = None
        try:
            r2 = self._run_once(passage, upstream)
        finally:
            self._v0_override = None
        n1, n2 = r.summary["axle_count"], r2.summary["axle_count"]
        pc = r2.estimates.get("position_axle_counts")
        logger.debug("fda: fastest half's speed %.2f m/s: %d axles (had %d), positions %s",
                     max(v_h), n2, n1, pc)
        # (1.4.6) at 8 dB a position's curve also has noise maxima just above the threshold
        # (-22.9 dB at -24 dB; the axles' within -1.5 dB of the top): the check counts the
        # maxima clear of the threshold by the prominence (``_position_clear_counts``)
        pcc = getattr(self, "_pos_clear", None)
        if not (n2 > n1 and pc is not None and (all(c == n2 for c in pc)
                                                or (pcc is not None and all(c == n2 for c in pcc)))):
            return r
        # lazy: health is only needed once a passage ran
        from railrec.health import worst

        r2.estimates["crossing_time_model"]["fastest_half_speed_mps"] = round(float(max(v_h)), 6)
        quality = list(r2.quality) + ([] if "speed_varies" in r2.quality else ["speed_varies"])
        return AnalyzerResult(estimates=r2.estimates, summary=r2.summary, quality=quality,
                              verdict=worst([r2.verdict, "degraded"]))

    def _fastest_axle_rerun(self, passage: Any, upstream: dict[str, Any] | None,
                            r: AnalyzerResult) -> AnalyzerResult:
        """(1.4.6) A varying speed whose count rests on a marginal peak while the station model
        does not fit the signals: the windows from the coarse speed may merge the fastest
        axles where noise fills the dip between them (chapter-4 train, +1 m/s² from 15 m/s on
        L7 at 8 dB: coarse 16.8 m/s, the last two bogie pairs at 17.6 and 18.6 m/s merged, 10
        of 12). The passage is analysed once more with the windows and delays of the fastest
        axle's own speed; that result is kept when it counts more axles and the station model
        fits the signals with them (``crossing_time_model["fastest_axle_speed_mps"]``).
        """
        model = r.estimates.get("crossing_time_model") or {}
        if not ("speed_varies" in r.quality and "marginal_peak" in r.quality
                and model.get("fallback")):
            return r
        v = np.array([np.nan if x is None else x for x in r.summary.get("axle_speeds_mps") or []],
                     float)
        v0 = float(getattr(self, "_v0", 0.0) or 0.0)
        if not (v0 > 0 and np.isfinite(v).any()):
            return r
        v_fast = float(np.nanmax(v))
        if not v_fast > (1.0 + SPEED_VARIES_FRACTION) * v0:
            return r
        self._v0_override = v_fast
        try:
            r2 = self._run_once(passage, upstream)
        finally:
            self._v0_override = None
        m2 = r2.estimates.get("crossing_time_model") or {}
        logger.debug("fda: fastest axle's speed %.2f m/s: %d axles (had %d), model %s",
                     v_fast, r2.summary["axle_count"], r.summary["axle_count"], m2.get("method"))
        if not (r2.summary["axle_count"] > r.summary["axle_count"] and not m2.get("fallback")
                and str(m2.get("method", "")).startswith("model")):
            return r
        # lazy: health is only needed once a passage ran
        from railrec.health import worst

        m2["fastest_axle_speed_mps"] = round(v_fast, 6)
        quality = list(r2.quality) + ([] if "speed_varies" in r2.quality else ["speed_varies"])
        return AnalyzerResult(estimates=r2.estimates, summary=r2.summary, quality=quality,
                              verdict=worst([r2.verdict, "degraded"]))

    def _run_once(self, passage: Any, upstream: dict[str, Any] | None = None) -> AnalyzerResult:
        """Analyse one passage.

        Parameters
        ----------
        passage : railrec.Passage — signals in SI units
        upstream : dict — unused (FDA requires no other analyzer)

        Returns
        -------
        AnalyzerResult — estimates and the ``fda`` report section (see module docstring)
        """
        cfg = self.config
        self._profile = None
        self._raw = None
        self._stood: list = []
        self._halves_v: list[float] | None = None
        self._marginal: list[str] = []
        self._aligned_mis: float | None = None
        self._marg_acc: list[tuple[float, str]] = []     # accepted marginal maxima (time, why)
        self._marg_rej: list[tuple[np.ndarray, str]] = []  # rejected ones (times per position)
        sigs = [s for s in passage.signals if s.sensor.kind in self.kinds]
        if not sigs:
            raise AnalyzerError(f"fda: passage has no signal of kinds {self.kinds}")
        rates = {s.fs for s in sigs}
        if len(rates) != 1:
            raise AnalyzerError(f"fda: signals have different sampling rates {sorted(rates)} Hz")
        fs = float(rates.pop())
        t_pass0 = min(s.t0_ns for s in passage.signals)
        t_start = max(s.t0_ns for s in sigs)
        offs = [int(round((t_start - s.t0_ns) * fs / 1e9)) for s in sigs]
        n = min(len(s.samples) - o for s, o in zip(sigs, offs))
        t_off = (t_start - t_pass0) / 1e9
        ids_all = [s.sensor.id for s in sigs]
        if n < 16:
            return self._empty(ids_all, "record too short")

        # 1. positions
        groups: list[_Group] = []
        rows: list[np.ndarray] = []
        order = sorted(range(len(sigs)), key=lambda k: (sigs[k].sensor.position_m, sigs[k].sensor.kind))
        for k in order:
            s = sigs[k]
            g = next((g for g in groups if g.kind == s.sensor.kind
                      and abs(g.x - s.sensor.position_m) <= cfg.position_tol_m), None)
            if g is None:
                g = _Group(x=s.sensor.position_m, kind=s.sensor.kind)
                groups.append(g)
                rows.append(np.zeros(n))
            gi = groups.index(g)
            rows[gi] = rows[gi] + s.samples[offs[k]: offs[k] + n]
            g.ids.append(s.sensor.id)
        X = np.vstack([r / len(g.ids) for r, g in zip(rows, groups)])
        if not np.isfinite(X).all():   # NaN/inf propagate through the sums: name the first one
            bad = next(sigs[k] for k in order
                       if not np.all(np.isfinite(sigs[k].samples[offs[k]: offs[k] + n])))
            raise AnalyzerError(f"fda: signal {bad.sensor.id!r} contains NaN or inf")
        xs = np.array([g.x for g in groups])
        # lazy: start-up (railrec.health)
        from railrec.health import few_sensors

        self._quality = ["few_sensors"] if few_sensors(passage, {g.kind for g in groups}, xs) \
            else []
        X_raw = X
        self._raw = (X_raw, fs, t_off)
        self._time_info = {"method": cfg.refine}

        # 2. normalisation
        X = self._condition(X, [g.kind for g in groups])
        if not np.any(X):
            return self._empty(ids_all, "flat signals")

        # 3. coarse speed and direction (full rate); record bandwidth from the same spectra
        npos = len(groups)
        distinct = npos >= 2 and (xs.max() - xs.min()) > cfg.position_tol_m
        if distinct:
            d = xs[-1] - xs[0]
            lag_lo = int(d / cfg.max_speed_mps * fs)
            lag_hi = int(math.ceil(d / cfg.min_speed_mps * fs))
            X_ends, n_ends = X[[0, -1]], n
            stood = standing_intervals(X_raw, fs) if n >= 16 else []
            self._stood = stood
            L = K.xcorr_fft_len(n_ends, lag_hi)
            A, Bs = _fft.rfft(X_ends, L, axis=-1)
            lag, _ = K.xcorr_lag_spectra(A, Bs, L, n_ends, lag_lo, lag_hi)
            if stood:
                # (1.4.3) the train stood loaded on the site: the plateaus of the stand dominate
                # the correlation (speeds of 0.5-20 m/s were found for trains at 1-7 m/s);
                # the coarse speed from the moving stretch before or after the stand whose
                # outermost positions correlate best (normalised)
                lag = self._moving_lag(X, xs, fs, stood, lag)
            if lag == 0:
                lag = 1.0
            v0 = d * fs / abs(lag)
            if getattr(self, "_v0_override", None):
                v0 = float(self._v0_override)     # (1.4.3) see run(): the faster half's speed
            dir0 = 1 if lag > 0 else -1
            delays = dir0 * (xs - xs[0]) / v0
            S = np.abs(A) ** 2 + np.abs(Bs) ** 2
        else:
            stood = []
            v0, dir0 = cfg.default_speed_mps, 0
            delays = np.zeros(npos)
            L = n
            S = np.abs(_fft.rfft(X[0])) ** 2
        self._v0 = v0

        # 3b. decimation: speed-dependent factor from the record bandwidth and Tab. 2.4
        Lc_full = K.window_samples(v0, fs, cfg.window_table)
        Ld_full = K.window_samples(v0, fs, cfg.window_table, cfg.detect_window_scale)
        if cfg.detect_window_m is not None:
            Ld_full = max(Ld_full, int(round(cfg.detect_window_m / v0 * fs)))
        q = 1
        if cfg.decimate == "auto":
            bw = K.power_bandwidth_hz(S, _fft.rfftfreq(L, 1.0 / fs))
            q = K.decimation_factor(bw, fs, Lc_full, cfg.decimate_oversample,
                                    cfg.decimate_min_window)
        self._q = q
        Xd = K.block_mean(X, q)
        fsd = fs / q
        t_dec = (q - 1) / (2.0 * fs)       # time of decimated sample 0 (centre of block 0), s
        Ld = max(5, int(round(Ld_full / q)))
        Lc = max(5, int(round(Lc_full / q)))

        # 4. detection spectrogram (Taylor)
        pd = self._plan("taylor", Ld, cfg.detect_overlap, fsd)
        psd_ref = cfg.threshold_ref == "psd" and not (cfg.combine == "aligned" and npos > 1)
        C = K.moving_average(K.max_psd_db(pd, Xd, cfg.fmax_hz, density=psd_ref),
                             cfg.smooth_windows)
        hop_d = pd.hop / fsd
        if cfg.combine == "aligned" and npos > 1:
            comb = K.align_mean_db(C, hop_d, delays)
        else:
            comb = C[0]
        floor = float(median_last(comb))
        peak = float(comb.max())
        thr_rel = max(cfg.threshold_db, floor + cfg.floor_margin_db - peak)
        t_curve = np.arange(C.shape[1]) * hop_d + t_dec
        curves = {"C": C, "comb": comb, "peak": peak, "thr_rel": thr_rel, "t": t_curve + t_off}
        if peak - floor < cfg.presence_db:
            logger.debug("fda: no train (peak %.1f dB above floor)", peak - floor)
            return self._empty(ids_all, "no train", curves, groups)

        # 4b. model-based resolution of merged axles (low-bandwidth measurement chains)
        # (1.4.3) not when the train stood loaded on the site: the stand's plateau, not the
        # measurement chain, makes the aligned mean's bandwidth low
        if cfg.resolve != "never" and distinct and not stood:
            T = self._resolve(Xd, delays, fsd, v0)
            if T is not None:
                T = T[np.argsort(_nanmean(T, axis=1))] + t_dec
                self._time_info = {"method": "resolve"}
                kin = self._kinematics(T, xs, distinct)
                return self._result(T + t_off, kin, groups, curves)

        # 5. crossing times (Bartlett)
        pc = self._plan("bartlett", Lc, cfg.cross_overlap, fsd)
        aligned = cfg.combine == "aligned" or npos == 1
        # aligned detection with the "signal"/"none" refinement reads the Bartlett curve only
        # near each axle: evaluated there (same values), not over the whole record
        B = None if aligned and cfg.refine != "parabola" else K.max_psd_db(pc, Xd)
        if aligned:
            T = self._cross_aligned(comb, peak + thr_rel, hop_d, delays, B, pc, Lc, Xd, fsd)
        else:
            T = self._cross_per_position(C, cfg.threshold_db, hop_d, B, pc.hop, Lc, Xd, fsd,
                                         absolute=psd_ref)
        T = T + t_dec
        if cfg.refine == "signal" and q > 1 and T.size:
            T = self._polish_full_rate(X, T, Lc_full, pc.hop * q, fs)
        if T.shape[0] == 0:
            return self._empty(ids_all, "no axle above threshold", curves, groups)
        # order axles by passage (mean time over positions)
        T = T[np.argsort(_nanmean(T, axis=1))]

        # 6. kinematics
        kin = self._kinematics(T, xs, distinct)
        # 6a. (1.4.2) delays of the axles' own speeds: step 4 aligns the positions with one
        # speed; when the speed varies an axle's pulses at the positions then lie up to
        # |delay| * |v0 / v_axle - 1| apart on the combined curve. When that reaches half the
        # detection window (they no longer overlap in one window: a bogie's two axles merge,
        # e.g. the chapter-4 train accelerating from 5 m/s) the curve is re-aligned with the
        # delays of the speed at each time (a robust straight line through the axles' own
        # speeds over time) and the axles found again. (Per-axle speed noise is a few % at
        # 8 dB: far from half a window.)
        for _pass in range(3):   # again with the new axles' speeds while the count grows
            v_own = np.asarray(kin["axle_speeds"], float)
            t_own = _nanmean(T, axis=1) - t_dec
            ok_own = np.isfinite(v_own) & np.isfinite(t_own) & (v_own > 0)
            if aligned and npos > 1 and kin["direction"] is not None and ok_own.sum() >= 4 \
                    and np.all((v_own[ok_own] > 0.5 * v0) & (v_own[ok_own] < 2.0 * v0)):
                # (a stop, or speeds off by more than 2x, is left to 6b's per-position curves;
                # at least 4 axles, so that one merged axle's speed cannot move the line: the
                # Theil-Sen breakdown point is 29 %)
                o = np.argsort(t_own[ok_own])
                t_k, v_k = t_own[ok_own][o], v_own[ok_own][o]
                line = K.theil_sen(t_k, v_k)     # robust: a merged axle's own speed is off
                mis = float(np.max(np.abs(_line_delays(t_k, line, delays, v0) - delays)))
                logger.debug("fda: 6a pass %d: axle speeds %s, misalignment %.1f ms "
                             "(window %.1f ms)", _pass, np.round(v_k, 2).tolist(), 1e3 * mis,
                             1e3 * Ld / fsd)
                if mis > 0.5 * Ld / fsd:
                    t_sl = np.arange(C.shape[1]) * hop_d
                    comb_tv = K.align_mean_db(C, hop_d, _line_delays(t_sl, line, delays, v0).T)
                    floor_tv, peak_tv = float(median_last(comb_tv)), float(comb_tv.max())
                    thr_tv = max(cfg.threshold_db, floor_tv + cfg.floor_margin_db - peak_tv)
                    saved = (self._marginal, self._marg_acc, self._marg_rej)
                    self._marginal, self._marg_acc, self._marg_rej = [], [], []
                    T_tv = self._cross_aligned(
                        comb_tv, peak_tv + thr_tv, hop_d, delays, B, pc, Lc, Xd, fsd,
                        delay_fn=lambda t, ln=line: _line_delays(t, ln, delays, v0)) + t_dec
                    if cfg.refine == "signal" and q > 1 and T_tv.size:
                        T_tv = self._polish_full_rate(X, T_tv, Lc_full, pc.hop * q, fs)
                    if T_tv.shape[0]:
                        grew = T_tv.shape[0] > T.shape[0]
                        T = T_tv[np.argsort(_nanmean(T_tv, axis=1))]
                        kin = self._kinematics(T, xs, distinct)
                        curves.update(comb=comb_tv, peak=peak_tv, thr_rel=thr_tv)
                        self._aligned_mis = round(mis, 6)
                        if grew:
                            continue
                    else:
                        self._marginal, self._marg_acc, self._marg_rej = saved
            break
        # 5b. model-based crossing times (v1.3)
        if cfg.crossing_model != "never" and kin["direction"] is not None:
            T2 = self._model_times(passage, sigs, groups, X_raw, fs, T, kin, t_start - t_pass0)
            if T2 is not None:
                T = T2
                kin = self._kinematics(T, xs, distinct)
        # 6b. time-varying speed (1.5): a speed profile where one motion does not describe it
        self._profile = prof = self._speed_profile(T, xs, kin) if distinct else None
        per_position = False
        if prof is not None and aligned and npos > 1 and \
                (prof["stopped"] or prof["spread"] > PER_POSITION_SPREAD):
            # one delay per position does not hold: axles found on each position's own curve,
            # matched by order (kept when every position sees the same number of axles)
            Bf = B if B is not None else K.max_psd_db(pc, Xd)
            Tp = self._cross_per_position(C, cfg.threshold_db, hop_d, Bf, pc.hop, Lc, Xd, fsd)
            if Tp.shape[0] >= 1 and np.isfinite(Tp).all():
                Tp = Tp + t_dec
                if cfg.refine == "signal" and q > 1:
                    Tp = self._polish_full_rate(X, Tp, Lc_full, pc.hop * q, fs)
                Tp = Tp[np.argsort(_nanmean(Tp, axis=1))]
                # the aligned (model-refined) times stand when they are the same axles
                gap = np.diff(np.sort(T, axis=0), axis=0)
                tol = 0.3 * float(np.nanmin(gap)) if gap.size else np.inf
                same = Tp.shape == T.shape and bool(np.all(np.abs(Tp - T) <= tol))
                if not same:
                    T = Tp
                    kin = self._kinematics(T, xs, distinct)
                    self._time_info = {"method": f"{cfg.refine}:per_position", "fallback": None}
                    per_position = True
                    self._profile = prof = self._speed_profile(T, xs, kin)
        # 6c. (1.4.3) the train stood loaded on the site: a position carrying load while it
        # stands sees the load's arrival and departure as extra pulses on its own curve (and
        # the aligned curve mixes them in); the positions free of load count the axles
        if aligned and npos > 1 and (prof is not None or T.shape[0] <= 2 or stood):
            Ts = self._standing_times(C, hop_d, B, pc, Lc, Xd, fsd, X_raw, fs, xs, T - t_dec)
            if Ts is not None:
                Ts = Ts + t_dec
                if cfg.refine == "signal" and q > 1:
                    Ts = self._polish_full_rate(X, Ts, Lc_full, pc.hop * q, fs)
                T = Ts[np.argsort(_nanmean(Ts, axis=1))]
                kin = self._kinematics(T, xs, distinct)
                self._time_info = {"method": f"{cfg.refine}:standing_free_positions",
                                   "fallback": None}
                per_position = True
                self._profile = prof = self._speed_profile(T, xs, kin)
        # 6d. (1.4.5) per-position times of a varying speed: the "signal" refinement at each
        # axle's own speed (the smoothing and fit width span the same length of track as at the
        # coarse speed; an axle crossing at 2 m/s after a stand at v0 6 m/s had a third of it)
        if per_position and prof is not None and cfg.refine == "signal" \
                and cfg.refine_window_m is not None:
            Tn = self._polish_own_speeds(X, T, np.asarray(prof["axle_speeds"], float),
                                         Lc_full, pc.hop * q, fs)
            if Tn is not None:
                T = Tn
                kin = self._kinematics(T, xs, distinct)
                self._profile = prof = self._speed_profile(T, xs, kin)
        if prof is not None and prof["replace"]:
            kin = dict(kin, axle_speeds=prof["axle_speeds"], speed=prof["speed"])
            if prof["spacing"] is not None:
                kin["spacing"] = prof["spacing"]
        if cfg.crossing_times == "fit" and kin.get("T_fit") is not None and not per_position \
                and not (prof is not None and prof["stopped"]):
            ok = np.isfinite(kin["T_fit"])
            T = np.where(ok, kin["T_fit"], T)
            self._time_info["method"] = str(self._time_info["method"]) + "+fit"
        T = T + t_off
        if prof is not None:
            prof["t_c"] = prof["t_c"] + t_off
        return self._result(T, kin, groups, curves)

    # ------------------------------------------------------------------ steps
    def _provider(self):
        prov = getattr(self, "_basis_provider", None)
        if prov is None:
            # lazy: start-up (tempfile)
            from railrec.analyzers.wim_basis import (BasisProvider, default_cache_dir,
                                                     shared_cache)
            cfg = self.config
            if cfg.model_cache_dir is None:
                cache = shared_cache(default_cache_dir())
            elif cfg.model_cache_dir == "":
                cache = shared_cache(None)
            else:
                cache = shared_cache(cfg.model_cache_dir)
            prov = BasisProvider(method=cfg.model_basis, quasi_static_max_speed_mps=0.0,
                                 bucket_ratio=cfg.model_bucket_ratio,
                                 half_width_m=cfg.model_halfwidth_m, dxi=0.005, cache=cache)
            self._basis_provider = prov
        return prov

    def _position_templates(self, passage: Any, sigs: list, groups: list[_Group], direction: int,
                            speed: float, lowpass_hz: float | None
                            ) -> tuple[float, float, np.ndarray, str]:
        """Single-load template of every position (mean of its sensors, equal wheel loads).

        For a sensor on one rail the response to equal loads on both rails is own-rail plus
        cross-rail basis; the mean over the left and right sensors of a sleeper is then exactly
        ``(W_left + W_right) / 2`` times the mean template. Returns ``(xi0, dxi, G, digest)``,
        G of shape (n_positions, m), each row scaled to a peak of 1.
        """
        # lazy: start-up (tempfile)
        from railrec.analyzers.wim_basis import SensorGeometry, model_shift

        st = passage.station
        track = dict(st.track or {})
        if abs(st.sleeper_pitch_m - 0.6) > 1e-12 and "pitch" not in track:
            track["pitch"] = st.sleeper_pitch_m
        shift = model_shift(st.sleeper_origin_m, st.sleeper_pitch_m)
        by_id = {s.sensor.id: s.sensor for s in sigs}
        ids = [sid for g in groups for sid in g.ids]
        geoms = [SensorGeometry.from_sensor(by_id[sid]) for sid in ids]
        basis = self._provider().basis(geoms, track, direction, max(speed, 0.5), shift)
        vals = basis.values.sum(axis=1)                               # (n_sensors, m)
        G = np.zeros((len(groups), vals.shape[-1]))
        k = 0
        for j, g in enumerate(groups):
            G[j] = vals[k: k + len(g.ids)].mean(axis=0)
            k += len(g.ids)
        if lowpass_hz:
            # lazy: start-up (scipy.signal)
            from scipy.signal import butter, sosfiltfilt

            fs_grid = speed / basis.dxi        # the grid in time at the passage speed, Hz
            if lowpass_hz < 0.45 * fs_grid:
                sos = butter(4, lowpass_hz, fs=fs_grid, output="sos")
                G = sosfiltfilt(sos, G, axis=-1)
        peak = np.abs(G).max(axis=1, keepdims=True)
        peak[peak == 0] = 1.0
        return basis.xi0, basis.dxi, G / peak, basis.digest

    def _model_times(self, passage: Any, sigs: list, groups: list[_Group], X_raw: np.ndarray,
                     fs: float, T: np.ndarray, kin: dict[str, Any], t_a0: float
                     ) -> np.ndarray | None:
        """Crossing times from superposition fits of single-load responses, or None (fallback).

        ``T`` (n_axles, n_positions) are the ``refine`` estimates in s from the analysed start;
        the returned times use the same origin. Falls back (None, reason in
        ``crossing_time_model``) when the simulator or a probe model for a sensor kind is missing
        or the basis cannot be built.
        """
        cfg = self.config
        info = {"method": cfg.refine, "fallback": None}
        self._time_info = info
        # lazy: start-up (tempfile)
        from railrec.analyzers import wim_basis as WB

        if not WB.simulator_available():
            info["fallback"] = "simulator not available"
            return None
        kinds = sorted({g.kind for g in groups} - set(WB.PROBE_KIND))
        if kinds:
            info["fallback"] = f"no probe model for sensor kind(s) {kinds}"
            return None
        if not np.isfinite(T).all():
            info["fallback"] = "missing crossing times"
            return None
        speed = float(kin["speed"])
        v_ax = np.asarray(kin["axle_speeds"], float)
        v_ax = np.where(np.isfinite(v_ax) & (v_ax > 0), v_ax, speed)
        # lazy: start-up (tempfile)
        from railrec.analyzers.wim_basis import chain_lowpass_hz

        lowpass = chain_lowpass_hz(passage)
        # templates change by far less than the noise over 0.1 % of speed: cached per step
        st = passage.station
        key = (st.name, tuple((g.kind, g.x, tuple(g.ids)) for g in groups),
               tuple(sorted((st.track or {}).items())), st.sleeper_pitch_m, st.sleeper_origin_m,
               int(kin["direction"]), lowpass, int(round(math.log(speed) / math.log(1.001))))
        tpl = self._templates.get(key)
        if tpl is None:
            sp_key = 1.001 ** key[-1]
            try:
                xi0, dxi, G, digest = self._position_templates(passage, sigs, groups,
                                                               int(kin["direction"]), sp_key,
                                                               lowpass)
            except Exception as err:  # a station the track model cannot describe: keep estimate
                info["fallback"] = f"no station model ({type(err).__name__}: {err})"[:200]
                logger.debug("fda: %s", info["fallback"])
                return None
            tpl = (xi0, dxi, G, np.gradient(G, dxi, axis=-1), digest)
            if len(self._templates) > 256:
                self._templates.clear()
            self._templates[key] = tpl
        xi0, dxi, G, dG, digest = tpl
        q = max(1, int(fs * cfg.model_step_m / speed))
        Y = K.block_mean(X_raw, q)
        # rows scaled to O(1) (the fitted times do not depend on it: free offset and amplitudes)
        scale = (Y.max(axis=1) - Y.min(axis=1))[:, None]
        scale[scale == 0] = 1.0
        Y = Y / scale
        t0 = (q - 1) / (2.0 * fs)
        # white-noise variance of each row (robust, from first differences)
        noise_var = (1.4826 * median_last(np.abs(np.diff(Y, axis=1)))) ** 2 / 2.0
        out = T.copy()
        its, rss_ratio, rel_rms, chi2, misfit = 0, [], [], [], []
        npos = T.shape[1]
        clusters = K.axle_clusters(T, v_ax, cfg.model_halfwidth_m)
        # independent clusters of equal size are batched: rows = (cluster, position)
        for size in sorted({len(c) for c in clusters}):
            cls = [c for c in clusters if len(c) == size]
            idx = np.stack(cls)                                        # (n_cl, size)
            T0 = np.concatenate([T[c] for c in cls], axis=1)           # (size, n_cl * npos)
            V = np.repeat(v_ax[idx].T, npos, axis=1)                   # (size, n_cl * npos)
            Yb = np.tile(Y, (len(cls), 1))
            Tc, fi = K.fit_crossing_times(Yb, t0, q / fs, T0, V, xi0, dxi, G, dG,
                                          cfg.model_halfwidth_m, iterations=cfg.model_iterations,
                                          tol_s=1e-3 / float(np.max(V)),
                                          template_rows=np.tile(np.arange(npos), len(cls)))
            ok = (np.abs(Tc - T0) * V <= cfg.model_max_shift_m) & (fi["amplitudes"] > 0) \
                & np.isfinite(Tc)
            Tn = np.where(ok, Tc, T0)
            for k, c in enumerate(cls):
                out[c] = Tn[:, k * npos:(k + 1) * npos]
            its = max(its, fi["iterations"])
            rss_ratio.extend((fi["rss"] / np.where(fi["rss0"] > 0, fi["rss0"], 1.0)).tolist())
            nw = fi.get("window_samples")
            if nw is None:
                nw = K.fit_windows(Yb, t0, q / fs, T0, V, cfg.model_halfwidth_m)[0].shape[1]
            var_row = np.tile(noise_var, len(cls))
            ms = fi["rss"] / nw                                   # residual mean square per row
            c2 = ms / np.maximum(var_row, 1e-30)
            excess = np.sqrt(np.maximum(ms - var_row, 0.0))        # beyond the noise, / range
            bad = (c2 > 1.0 + cfg.model_chi2_sigma * math.sqrt(2.0 / nw)) \
                & (excess > cfg.model_max_residual)
            rel_rms.extend(np.sqrt(ms).tolist())
            chi2.extend(c2.tolist())
            misfit.extend(excess[bad].tolist())
            if not ok.all():
                logger.debug("fda: %d model crossing time(s) rejected", int((~ok).sum()))
        if misfit:
            info.update(fallback=f"the station model does not fit the signals ({len(misfit)} "
                                 f"window(s), residual up to {100 * max(misfit):.1f} % of the "
                                 "signal range beyond the noise)",
                        basis=digest, residual_chi2=float(np.max(chi2)))
            logger.debug("fda: %s", info["fallback"])
            if self._marg_rej and not getattr(self, "_marg_retry", False):
                # (1.4.2) the curve's rejected marginal maxima (within marginal_db of a threshold,
                # passing the sign check) tried as axles: when the station model fits the signals
                # with them and not without them, they are axles (a bogie whose dip fell just under
                # peak_prominence_db; the count stays marginal_peak), provided the load check keeps
                # every candidate (a duplicate of an axle takes its load away). Else nothing changes.
                cand = np.stack([r for r, _ in self._marg_rej])
                # each candidate's delays from its nearest axle (the curve's alignment assumes one
                # speed for the whole record)
                near = np.argmin(np.abs(T[:, :1] - cand[:, 0][None, :]), axis=0)
                cand = cand[:, :1] + (T[near] - T[near, :1])
                Tc = np.vstack([T, cand])
                order = np.argsort(_nanmean(Tc, axis=1))
                vc = np.concatenate([v_ax, np.full(len(cand), float(np.median(v_ax)))])
                saved, self._marg_rej, self._marg_retry = self._marg_rej, [], True
                try:
                    out2 = self._model_times(passage, sigs, groups, X_raw, fs, Tc[order],
                                             dict(kin, axle_speeds=vc[order]), t_a0)
                finally:
                    self._marg_retry = False
                if out2 is not None and out2.shape[0] == Tc.shape[0]:
                    self._marginal += [f"{why}: taken as an axle (the station model fits the "
                                       "signals with it, not without it)" for _, why in saved]
                    self._time_info["accepted_marginal"] = len(saved)
                    return out2
                self._marg_rej = saved
                self._time_info = info
            return None
        if cfg.min_load_db is not None and T.shape[0] >= 2:
            # load check (1.4.1): every axle must carry load. The loads of the candidates at
            # their step-5 times (linear fit of the same model, no time iterations): a candidate
            # whose load is below min_load_db (amplitude ratio) of the strongest axle's is the
            # track's own response to its neighbours (the trailing lobe of rail bending at strain
            # gauges / FBG stands at -20 dB in the max PSD at 50-80 m/s), not an axle
            loads = np.zeros(T.shape[0])
            for size in sorted({len(c) for c in clusters}):
                cls = [c for c in clusters if len(c) == size]
                T0 = np.concatenate([T[c] for c in cls], axis=1)
                V = np.repeat(v_ax[np.stack(cls)].T, npos, axis=1)
                _, fl = K.fit_crossing_times(np.tile(Y, (len(cls), 1)), t0, q / fs, T0, V, xi0,
                                             dxi, G, dG, cfg.model_halfwidth_m, iterations=0,
                                             template_rows=np.tile(np.arange(npos), len(cls)))
                for k, c in enumerate(cls):
                    loads[c] = fl["amplitudes"][:, k * npos:(k + 1) * npos].mean(axis=1)
            top = float(loads.max())
            keep = loads >= 10.0 ** (cfg.min_load_db / 20.0) * top
            if cfg.marginal_db is not None and top > 0:
                with np.errstate(divide="ignore", invalid="ignore"):
                    d = 20.0 * np.log10(np.maximum(loads, 0.0) / top) - cfg.min_load_db
                for i in np.flatnonzero(np.abs(d) < cfg.marginal_db):
                    self._marginal.append(f"axle {i + 1}: load {d[i]:+.2f} dB from the load check")
            if top > 0 and not keep.all():
                logger.debug("fda: %d candidate(s) without load rejected (loads %s)",
                             int((~keep).sum()), np.round(loads / top, 3).tolist())
                kin_k = dict(kin, axle_speeds=np.asarray(kin["axle_speeds"], float)[keep])
                out = self._model_times(passage, sigs, groups, X_raw, fs, T[keep], kin_k, t_a0)
                self._time_info["rejected_no_load"] = int((~keep).sum()) \
                    + int(self._time_info.get("rejected_no_load", 0))
                if out is None:     # the model without them does not fit: step-5 times, kept
                    out = T[keep]
                return out
        if self._marg_rej and cfg.min_load_db is not None and T.shape[0] >= 1:
            # rejected marginal maxima: would the load check keep them? (loads of the axles and
            # those candidates together, at fixed times; only for the quality reason)
            Tc = np.vstack([T, np.stack([r for r, _ in self._marg_rej])])
            order = np.argsort(Tc[:, 0])
            vc = np.concatenate([v_ax, np.full(len(self._marg_rej), float(np.median(v_ax)))])
            lc = np.zeros(len(Tc))
            for cl in K.axle_clusters(Tc[order], vc[order], cfg.model_halfwidth_m):
                rows_c = order[cl]
                _, fl = K.fit_crossing_times(Y, t0, q / fs, Tc[rows_c], vc[rows_c], xi0, dxi, G,
                                             dG, cfg.model_halfwidth_m, iterations=0)
                lc[rows_c] = fl["amplitudes"].mean(axis=1)
            top = float(lc[:T.shape[0]].max())
            lim = 10.0 ** ((cfg.min_load_db - (cfg.marginal_db or 0.0)) / 20.0) * top
            self._marg_rej = [m for m, ld in zip(self._marg_rej, lc[T.shape[0]:])
                              if top > 0 and ld >= lim]
        info.update(method=f"model:{cfg.model_basis}", basis=digest, decimation=q,
                    iterations=its, residual_ratio=float(np.max(rss_ratio)) if rss_ratio else 1.0,
                    residual_rms=float(np.max(rel_rms)) if rel_rms else 0.0,
                    residual_chi2=float(np.max(chi2)) if chi2 else 0.0,
                    lowpass_hz=lowpass)
        return out

    def _resolve(self, X: np.ndarray, delays: np.ndarray, fs: float, v0: float) -> np.ndarray | None:
        """Crossing times (s, from the analysed start) by superposition fits, or None if not triggered.

        The positions are aligned by the coarse delays and averaged; the pulse count and shape
        (BOEF shape through a zero-phase Butterworth at the observed bandwidth, both fitted) come
        from :func:`~railrec.analyzers.fda_kernels.resolve_pulses` on that mean; each position's
        times are then fitted with the shape fixed.
        """
        cfg = self.config
        n = X.shape[1]
        tt = np.arange(n) / fs
        Y = np.mean([np.interp(tt + d, tt, x) for d, x in zip(delays, X)], axis=0)
        bw = K.signal_bandwidth_hz(Y, fs)
        self._bw_per_m = bw / v0
        if cfg.resolve == "auto" and not bw / v0 < cfg.resolve_below_per_m:
            return None
        if bw <= 0:
            return None
        fc0 = bw if bw < 0.4 * fs else None
        w0 = 1.0 / (cfg.resolve_beta_per_m * v0)
        noise_var = (1.4826 * float(median_last(np.abs(np.diff(Y))))) ** 2 / 2.0
        big = np.flatnonzero(Y > 0.1 * Y.max())
        margin = int(round((3.0 / bw + 6.0 * w0) * fs))
        a, b = max(big[0] - margin, 0), min(big[-1] + margin + 1, n)
        min_sep = cfg.resolve_min_spacing_m / v0
        max_pulses = int((b - a) / fs / min_sep) + 1
        # decimate (zero-phase polyphase FIR) to about 10 samples per period of the bandwidth
        q = max(1, int(fs / (10.0 * bw)))
        fsd = fs / q
        # lazy: start-up (scipy.signal)
        from scipy.signal import resample_poly

        def dec(v):
            return resample_poly(v, 1, q) if q > 1 else v
        Yd = dec(Y[a:b])
        ttd = tt[a] + np.arange(len(Yd)) / fsd
        noise_var = noise_var / q
        tau, w, fc = K.resolve_pulses(Yd, ttd, w0, fc0, fsd, noise_var, max_pulses,
                                      min_sep_s=min_sep)
        T = np.empty((len(tau), X.shape[0]))
        for j in range(X.shape[0]):
            tj, *_ = K.fit_pulse_train(dec(X[j, a:b]), ttd, tau + delays[j], w, fc, fsd,
                                       fit_shape=False, max_shift_s=0.25 * min_sep)
            T[:, j] = tj
        logger.debug("fda: resolved %d axles (bandwidth %.3g /m, w %.3g s, fc %s Hz)",
                     len(tau), bw / v0, w, fc)
        return T

    def _polish_full_rate(self, X: np.ndarray, T: np.ndarray, Lc_full: int, hop_full: int,
                          fs: float) -> np.ndarray:
        """Repeat the "signal" refinement on the full-rate signal near each decimated estimate.

        Same smoothing length and fit width as without decimation (window lengths in samples of
        the full rate, no rounding at the coarse rate), evaluated on short segments only.
        """
        cfg = self.config
        Lr = Lc_full
        if cfg.refine_window_m is not None:
            Lr = max(Lc_full, int(round(cfg.refine_window_m / self._v0 * fs)))
        m = max(1, (Lr + 1) // 2)
        h = max(1, int(round(cfg.refine_halfwidth * Lr)))
        ok = np.isfinite(T)
        rows = np.nonzero(ok)[1]
        i_c = np.rint(T[ok] * fs).astype(int)
        out = T.copy()
        out[ok] = K.local_triangle_peak(X, rows, i_c, m, h, hop_full) / fs
        return out

    def _polish_own_speeds(self, X: np.ndarray, T: np.ndarray, v_axle: np.ndarray, Lc_full: int,
                           hop_full: int, fs: float) -> np.ndarray | None:
        """(1.4.5) :meth:`_polish_full_rate` again for each axle whose own speed ``v`` is off the
        coarse speed ``v0`` by more than ``OWN_SPEED_POLISH`` (``|v0 / v - 1|``), its smoothing,
        fit and search widths scaled by ``(v0 / v) ** OWN_SPEED_POWER`` (``v0 / v`` bounded to
        1/4..8); None when there is no such axle."""
        cfg = self.config
        v0 = float(self._v0)
        Lr0 = max(Lc_full, int(round(cfg.refine_window_m / v0 * fs)))
        ok_v = np.isfinite(v_axle) & (v_axle > 0)
        ratio = np.ones(T.shape[0])
        ratio[ok_v] = v0 / v_axle[ok_v]
        todo = np.flatnonzero(np.abs(ratio - 1.0) > OWN_SPEED_POLISH)
        if not todo.size:
            return None
        scale = np.clip(ratio, 0.25, 8.0) ** OWN_SPEED_POWER
        out = T.copy()
        for i in todo:
            ok = np.flatnonzero(np.isfinite(T[i]))
            if not ok.size:
                continue
            Lr = max(5, int(round(Lr0 * scale[i])))
            m = max(1, (Lr + 1) // 2)
            h = max(1, int(round(cfg.refine_halfwidth * Lr)))
            search = max(1, int(round(hop_full * scale[i])))
            i_c = np.rint(T[i, ok] * fs).astype(int)
            out[i, ok] = K.local_triangle_peak(X, ok, i_c, m, h, search) / fs
        return out

    def _condition(self, X: np.ndarray, kinds: list[str]) -> np.ndarray:
        cfg = self.config
        # baseline: median of at most ~8192 evenly spaced samples per row (the full median of long
        # low-speed records is the costliest step left; the standard error of the subsampled
        # median is ~1 % of the noise standard deviation)
        step = max(1, X.shape[1] // 8192)
        X = X - median_last(X[:, ::step], keepdims=True)
        # row-wise operations on all rows at once (each row independent: the same values)
        if cfg.polarity == "negative":
            np.negative(X, out=X)
        elif cfg.polarity == "auto":
            flip = -X.min(axis=1) > X.max(axis=1)
            if flip.any():
                X[flip] = -X[flip]
        pos = [cfg.positive_part == "always" or (cfg.positive_part == "auto"
                                                 and kind in ("strain_gauge", "fbg"))
               for kind in kinds]
        if all(pos):
            np.maximum(X, 0.0, out=X)
        elif any(pos):
            X[pos] = np.maximum(X[pos], 0.0)
        m = np.abs(X).max(axis=1)
        if (m > 0).all():
            X /= m[:, None]
        else:
            for j in np.flatnonzero(m > 0):
                X[j] /= m[j]
        return X

    def _refine(self, B: np.ndarray, hop: int, Lc: int, X: np.ndarray, rows: np.ndarray,
                pidx: np.ndarray, fs: float) -> np.ndarray:
        """Crossing times in s (from the analysed start) from best Bartlett windows pidx of rows."""
        cfg = self.config
        if cfg.refine == "none" or len(pidx) == 0:
            return pidx * hop / fs
        if cfg.refine == "parabola":
            P = 10.0 ** (B[rows] / 10.0)
            return K.parabola_vertex(P, pidx, 2) * hop / fs
        # "signal": triangular smoothing (same length as the Bartlett window), top-of-peak fit
        F = self._F
        n = F.shape[1]
        s0 = _clip(pidx * hop, 0, n - 1)
        w = np.arange(-hop, hop + 1)
        idx = _clip(s0[:, None] + w[None, :], 0, n - 1)
        seg = F[rows[:, None], idx]
        i0 = idx[np.arange(len(s0)), np.argmax(seg, axis=1)]
        h = max(1, int(round(cfg.refine_halfwidth * self._Lr)))
        return K.parabola_vertex_rows(F, rows, i0, h) / fs

    def _prepare_F(self, X: np.ndarray, Lc: int, fs: float, need: bool = False) -> None:
        cfg = self.config
        self._Lr = Lc
        if cfg.refine == "signal" or need:
            if cfg.refine_window_m is not None:
                self._Lr = max(Lc, int(round(cfg.refine_window_m / self._v0 * fs)))
            self._F = K.triangle_filter(X, max(1, (self._Lr + 1) // 2))

    def _cross_aligned(self, comb, thr, hop_d, delays, B, pc, Lc, X, fs,
                       delay_fn=None) -> np.ndarray:
        """Axles from the combined curve; per position the best Bartlett window near its delay.

        ``B`` is the Bartlett max-PSD curve (n_positions, n_slices) of plan ``pc``, or None:
        then it is evaluated only on the searched slices (:func:`K.max_psd_db_at`).
        ``delay_fn(t)`` (1.4.2), when given, gives the delays (n, n_positions) of events at
        row-0 times ``t`` (the fitted motion) instead of the one-speed ``delays``.
        """
        hop_c = pc.hop
        cfg = self.config
        peaks, _, _ = K.detect_peaks(comb, thr, cfg.peak_prominence_db)
        near_t = np.zeros(0)
        if cfg.marginal_db is not None:
            # maxima of the curve within marginal_db of a decision (accepted or rejected); they
            # make the count marginal only if the later checks (sign, load) would keep them
            pk, above, prom = K.peak_decisions(comb, thr, cfg.peak_prominence_db, cfg.marginal_db)
            near = K.marginal_decisions(above, prom, cfg.peak_prominence_db, cfg.marginal_db)
            near_t = pk[near] * hop_d
            near_acc = above[near] >= 0
            near_acc &= prom[near] >= (cfg.peak_prominence_db or -np.inf)
            near_desc = [f"curve max at {pk[i] * hop_d:.3f} s {above[i]:+.2f} dB from the "
                         f"threshold, prominence {prom[i]:.2f} dB" for i in np.flatnonzero(near)]
            self._marg_tol = max(Lc / fs, 1.5 * hop_d)
        if len(peaks) == 0:
            return np.zeros((0, X.shape[0]))
        Tref = peaks * hop_d
        na, npos = len(Tref), X.shape[0]
        gaps = np.diff(Tref)
        win_s = Lc / fs
        left = np.concatenate([[win_s], gaps / 2])
        right = np.concatenate([gaps / 2, [win_s]])
        left = np.minimum(left, np.maximum(win_s, hop_d * 1.5))
        right = np.minimum(right, np.maximum(win_s, hop_d * 1.5))
        nB = -(-X.shape[1] // hop_c)            # number of Bartlett slices (max_psd_db)
        rows = np.repeat(np.arange(npos)[None, :], na, axis=0).ravel()
        c = Tref[:, None] + (delays[None, :] if delay_fn is None else delay_fn(Tref))
        lo = _clip(np.floor((c - left[:, None]) * fs / hop_c).astype(int), 0, nB - 1).ravel()
        hi = _clip(np.ceil((c + right[:, None]) * fs / hop_c).astype(int) + 1, 1, nB).ravel()
        hi = np.maximum(hi, lo + 1)
        # best window of each (axle, position) in [lo, hi): first maximum, as np.argmax
        off = np.arange(int((hi - lo).max()))
        sl = lo[:, None] + off[None, :]
        valid = sl < hi[:, None]
        sl = np.where(valid, sl, lo[:, None])
        rr = np.broadcast_to(rows[:, None], sl.shape)
        vals = K.max_psd_db_at(pc, X, rr, sl) if B is None else B[rr, sl]
        pidx = lo + np.argmax(np.where(valid, vals, -np.inf), axis=1)
        self._prepare_F(X, Lc, fs, need=self.config.amplitude_margin_db is not None
                        or cfg.marginal_db is not None)
        T = self._refine(B, hop_c, Lc, X, rows, pidx, fs).reshape(na, npos)
        margin = self.config.amplitude_margin_db
        if margin is not None and na > 0:
            # an axle presses the rail: its smoothed signed signal (polarity made positive) at the
            # detection peak (shifted by each position's delay), averaged over positions, must
            # reach the detection threshold as an amplitude ratio (less a margin) of the
            # strongest axle. Rejects the uplift lobes of the track deflection ~2 m beside a
            # bogie, which stand near -24 dB in the (sign-blind) max PSD at low speeds, and noise
            # peaks of the wrong sign. (Not at the refined times: a lobe's best Bartlett window
            # slides onto the flank of the neighbouring axle.)
            F = self._F
            idx = _clip(np.rint(c * fs).astype(int), 0, F.shape[1] - 1)
            amp = F[np.arange(npos)[None, :], idx].mean(axis=1)
            thr_rel = thr - float(comb.max())
            keep = amp > 10.0 ** ((thr_rel - margin) / 20.0) * amp.max()
            if cfg.marginal_db is not None and amp.max() > 0:
                with np.errstate(divide="ignore", invalid="ignore"):
                    d = 20.0 * np.log10(np.maximum(amp, 0.0) / amp.max()) - (thr_rel - margin)
                for i in np.flatnonzero(np.abs(d) < cfg.marginal_db):
                    self._marginal.append(f"candidate at {Tref[i]:.3f} s: sign check "
                                          f"{d[i]:+.2f} dB from its ratio")
            if not keep.all():
                logger.debug("fda: %d candidate(s) rejected by sign/amplitude", int((~keep).sum()))
            T = T[keep]
        if len(near_t):
            # the curve's marginal maxima that pass the sign check: accepted ones are marginal
            # if they are still axles at the end (_result), rejected ones if the load check
            # (when the model is used) would not reject them either (_model_times)
            F = self._F
            cn = near_t[:, None] + (delays[None, :] if delay_fn is None else delay_fn(near_t))
            idx = _clip(np.rint(cn * fs).astype(int), 0, F.shape[1] - 1)
            a_n = F[np.arange(npos)[None, :], idx].mean(axis=1)
            ok = np.ones(len(near_t), bool)
            if margin is not None:
                ref = F[np.arange(npos)[None, :],
                        _clip(np.rint(c * fs).astype(int), 0, F.shape[1] - 1)].mean(axis=1).max()
                ok = a_n > 10.0 ** ((thr - float(comb.max()) - margin) / 20.0) * ref
            for i in np.flatnonzero(ok):
                if near_acc[i]:
                    self._marg_acc.append((float(near_t[i]), near_desc[i]))
                else:
                    self._marg_rej.append((cn[i], near_desc[i]))
        return T

    def _cross_per_position(self, C, thr_db, hop_d, B, hop_c, Lc, X, fs,
                            absolute: bool = False) -> np.ndarray:
        """Thesis variant: axles detected on each position's own curve; modal count kept.

        ``absolute``: ``thr_db`` is a level of the curves (PSD scaling), else below each peak.
        """
        npos = X.shape[0]
        found = []
        for j in range(npos):
            _, starts, stops = K.detect_peaks(C[j], thr_db if absolute else C[j].max() + thr_db,
                                              self.config.peak_prominence_db)
            found.append((starts, stops))
        counts = [len(s) for s, _ in found]
        vals, cnt = np.unique(counts, return_counts=True)
        na = int(vals[np.argmax(cnt)])
        if na == 0:
            return np.zeros((0, npos))
        T = np.full((na, npos), np.nan)
        self._prepare_F(X, Lc, fs)
        nB = B.shape[1]
        for j, (starts, stops) in enumerate(found):
            if len(starts) != na:
                continue
            lo = _clip(np.floor(starts * hop_d * fs / hop_c).astype(int), 0, nB - 1)
            hi = _clip(np.ceil(stops * hop_d * fs / hop_c).astype(int), 1, nB)
            hi = np.maximum(hi, lo + 1)
            pidx = np.array([a + int(np.argmax(B[j, a:b])) for a, b in zip(lo, hi)])
            T[:, j] = self._refine(B, hop_c, Lc, X, np.full(na, j), pidx, fs)
        return T

    def _moving_lag(self, X: np.ndarray, xs: np.ndarray, fs: float, stood: list,
                    lag: float) -> float:
        """The outermost positions' lag (samples) from the moving stretches around the stands
        (1.4.3): the correlation of the signals' differences over 50 ms (a band-limited
        derivative: the plateaus of the stand carry none), the stretches joined; ``lag`` when
        too little moves."""
        cfg = self.config
        n = X.shape[1]
        d = float(xs[-1] - xs[0])
        k = max(1, int(0.05 * fs))
        edges = [0] + [int(e * fs) for ab in stood for e in ab] + [n]
        parts = []
        for s0, s1 in zip(edges[::2], edges[1::2]):
            s0, s1 = max(0, s0), min(n, s1)
            if s1 - s0 > k:
                parts.append(X[[0, -1], s0 + k:s1] - X[[0, -1], s0:s1 - k])
        if not parts:
            return lag
        seg = np.concatenate(parts, axis=1)
        m = seg.shape[1]
        if m < 16:
            return lag
        lag_lo = int(d / cfg.max_speed_mps * fs)
        hi = int(min(math.ceil(d / cfg.min_speed_mps * fs), m - 1))
        L = K.xcorr_fft_len(m, hi)
        A, Bs = _fft.rfft(seg, L, axis=-1)
        lg, val = K.xcorr_lag_spectra(A, Bs, L, m, min(lag_lo, hi), hi)
        logger.debug("fda: stood: lag %.1f from %d moving samples (was %.1f)", lg, m, lag)
        return lg if lg != 0 else lag

    def _position_pulses(self, C, hop_d, B, pc, Lc, X, fs
                         ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Each position's pulses on its own max-PSD curve: crossing times (s, sorted) of the
        peaks above ``threshold_db`` below that curve's maximum, and each one's level (dB below
        that maximum, same order)."""
        cfg = self.config
        self._prepare_F(X, Lc, fs)
        Bf = B if B is not None else K.max_psd_db(pc, X)
        nB = Bf.shape[1]
        times, levels = [], []
        for j in range(X.shape[0]):
            peaks, starts, stops = K.detect_peaks(C[j], C[j].max() + cfg.threshold_db,
                                                  cfg.peak_prominence_db)
            if len(starts) == 0:
                times.append(np.zeros(0))
                levels.append(np.zeros(0))
                continue
            lo = _clip(np.floor(starts * hop_d * fs / pc.hop).astype(int), 0, nB - 1)
            hi = _clip(np.ceil(stops * hop_d * fs / pc.hop).astype(int), 1, nB)
            hi = np.maximum(hi, lo + 1)
            pidx = np.array([a + int(np.argmax(Bf[j, a:b])) for a, b in zip(lo, hi)])
            t = self._refine(Bf, pc.hop, Lc, X, np.full(len(pidx), j), pidx, fs)
            o = np.argsort(t, kind="stable")
            times.append(t[o])
            levels.append((C[j][peaks] - C[j].max())[o])
        return times, levels

    def _standing_times(self, C, hop_d, B, pc, Lc, X, fs, X_raw, fs_raw, xs, T_cur
                        ) -> np.ndarray | None:
        """Axles of a train that stood loaded on the site (1.4.3), or None (nothing to change).

        The positions that carry no load while the train stands (``standing_loads`` below
        ``STANDING_FREE_LOAD``) see every axle once, before or after the stand, as a pulse on
        their own curve; when they all show the same count and it differs from ``T_cur``'s,
        that count stands. Their crossing times come from their curves; a loaded position's
        time of an axle is its own curve's pulse nearest to the time predicted from the free
        positions (interpolated in x between the nearest free positions on either side, else
        from the nearest one at the passage speed, plus the standing time when the stand lies
        between), within 0.3 of the gap to the neighbouring axles; NaN when there is none or
        the prediction falls in a stand (an axle that stood there). (1.4.4) A free position's
        pulses more than ``STANDING_FREE_LEVEL_DB`` below its strongest are not counted (the
        far field of an axle that arrives, stands or leaves 1-2 m away)."""
        cfg = self.config
        stands = standing_intervals(X_raw, fs_raw) if X_raw.shape[1] >= 16 else []
        if not stands:
            return None
        load = standing_loads(X_raw, fs_raw, stands)
        free = np.flatnonzero(load < STANDING_FREE_LOAD)
        npos = X.shape[0]
        if free.size == 0 or free.size == npos:
            return None
        times, levels = self._position_pulses(C, hop_d, B, pc, Lc, X, fs)
        for j in free:
            # (1.4.4) the free positions count crossings only: not the far field of an axle
            # that stands, arrives or leaves 1-2 m away (STANDING_FREE_LEVEL_DB)
            times[j] = times[j][levels[j] >= STANDING_FREE_LEVEL_DB]
        counts = {len(times[j]) for j in free}
        na = counts.pop() if len(counts) == 1 else 0
        if na == 0 or na == T_cur.shape[0]:
            return None
        T = np.full((na, npos), np.nan)
        for j in free:
            T[:, j] = times[j]
        order = free[np.argsort(xs[free])]
        v_ref = float(getattr(self, "_v0", 0.0) or 0.0)
        st = [(a, b) for a, b in stands]
        for j in range(npos):
            if j in free or not len(times[j]):
                continue
            left = order[xs[order] < xs[j]]
            right = order[xs[order] > xs[j]]
            if left.size and right.size:
                fl, fr = left[-1], right[0]
                w = (xs[j] - xs[fl]) / (xs[fr] - xs[fl])
                pred = T[:, fl] + w * (T[:, fr] - T[:, fl])
            else:
                f = (left[-1] if left.size else right[0])
                if not v_ref > 0:
                    continue
                # the direction: the free positions' order of the first axle, else the aligned
                # delays' (the nearest free position and this one, 1 axle time apart)
                fpos = order
                dirn = 1.0
                if fpos.size >= 2:
                    dirn = 1.0 if T[0, fpos[-1]] >= T[0, fpos[0]] else -1.0
                elif np.isfinite(T_cur).all() and T_cur.shape[0]:
                    dirn = 1.0 if float(np.mean(T_cur[:, j] - T_cur[:, f])) * (xs[j] - xs[f]) >= 0 \
                        else -1.0
                dt = dirn * (xs[j] - xs[f]) / v_ref
                pred = T[:, f] + dt
                for a, b in st:   # the stand lies between the two crossings: add its duration
                    lo_t, hi_t = np.minimum(T[:, f], pred), np.maximum(T[:, f], pred)
                    pred = pred + np.sign(dt) * (b - a) * ((lo_t <= a) & (hi_t >= a))
            tf = T[:, order[0]]
            gaps = np.diff(tf)
            gap = np.minimum(np.r_[np.inf, gaps], np.r_[gaps, np.inf])
            tol = 0.3 * np.where(np.isfinite(gap), gap, np.inf)
            cand = times[j]
            for i in range(na):
                if not np.isfinite(pred[i]) or any(a <= pred[i] <= b for a, b in st):
                    continue
                k = int(np.argmin(np.abs(cand - pred[i])))
                if abs(cand[k] - pred[i]) <= tol[i]:
                    T[i, j] = cand[k]
        logger.debug("fda: stood loaded %s: free positions %s count %d (was %d)", st,
                     free.tolist(), na, T_cur.shape[0])
        return T

    def _kinematics(self, T: np.ndarray, xs: np.ndarray, distinct: bool) -> dict[str, Any]:
        cfg = self.config
        na = T.shape[0]
        out: dict[str, Any] = {"speed": None, "direction": None, "accel": None,
                               "axle_speeds": np.full(na, np.nan), "spacing": np.full(max(na - 1, 0), np.nan)}
        if not distinct:
            return out
        p, tau, _ = K.fit_constant_speed(T, xs)
        if not np.isfinite(p) or p == 0:
            return out
        direction = 1 if p > 0 else -1
        # per-axle own speed
        if cfg.speed_method == "pairs":
            for i in range(na):
                ok = np.flatnonzero(np.isfinite(T[i]))
                v = [(xs[k] - xs[j]) / (T[i, k] - T[i, j]) for a, j in enumerate(ok) for k in ok[a + 1:]
                     if T[i, k] != T[i, j]]
                out["axle_speeds"][i] = abs(np.mean(v)) if v else np.nan
        else:
            pa = K.axle_slownesses(T, xs)
            good = np.isfinite(pa) & (pa != 0)
            with np.errstate(divide="ignore"):
                out["axle_speeds"] = np.where(good, 1.0 / np.abs(np.where(good, pa, 1.0)), np.nan)
        if cfg.speed_method == "pairs":
            ok = np.isfinite(out["axle_speeds"])
            speed = float(np.mean(out["axle_speeds"][ok])) if ok.any() else 1.0 / abs(p)
        else:
            speed = 1.0 / abs(p)
        spacing = np.abs(np.diff(tau)) * speed
        accel = 0.0
        n_obs = int(np.isfinite(T).sum())
        if na >= 2 and n_obs - (na + 2) >= 2 and cfg.accel_sigma < 1e8:
            v0, a, a_se, dpos, _ = K.fit_accelerating(T, xs, direction)
            if np.isfinite(a_se) and abs(a) > cfg.accel_sigma * a_se:
                accel = a
                t_mid = float(_nanmean(T))
                speed = v0 + a * t_mid
                spacing = np.diff(dpos)
        out.update(speed=float(speed), direction=direction, accel=float(accel),
                   spacing=np.asarray(spacing, float))
        # crossing times predicted by the fitted motion (pools the positions; v1.3)
        if accel != 0.0:
            out["T_fit"] = K.accelerating_times(T, xs, direction, v0, accel)
        else:
            out["T_fit"] = tau[:, None] + p * np.asarray(xs, float)[None, :]
        return out

    def _speed_profile(self, T: np.ndarray, xs: np.ndarray, kin: dict[str, Any]
                       ) -> dict[str, Any] | None:
        """Time-varying speed (1.5): None when one speed (or one constant acceleration) holds.

        The speed *varies* when the significant constant acceleration of the kinematics changes
        it by more than ``SPEED_VARIES_FRACTION`` over the passage (the per-axle speeds alone
        scatter by several % at 8 dB on short layouts); a *stop* is found by :func:`~railrec.analyzers.fda_kernels.stop_analysis`. Then each axle's speed is
        its speed over the middle of the layout
        (:func:`~railrec.analyzers.fda_kernels.axle_middle_speeds`), the profile is the
        (time, speed) points of the axles, and with a stop the spacing comes from that profile
        and the crossing times are the measured ones (no single motion fits them).
        """
        v = np.asarray(kin["axle_speeds"], float)
        if kin["direction"] is None or T.shape[0] < 1 or not np.isfinite(v).any():
            return None
        # the speed change over the passage by the fitted (significant, accel_sigma) constant
        # acceleration: per-axle speeds alone scatter by several % at SNR 8 dB on short layouts
        tm = _nanmean(T, axis=1)
        ok_t = np.isfinite(tm)
        dur = float(np.ptp(tm[ok_t])) if ok_t.any() else 0.0
        speed = float(kin["speed"] or 0.0)
        spread = abs(float(kin["accel"] or 0.0)) * dur / speed if speed > 0 else 0.0
        st0 = K.stop_analysis(tm, v)
        if spread <= SPEED_VARIES_FRACTION and not st0["stops"] and not st0["stood"].any():
            return None      # one speed (the common case: nothing more to compute)
        t_c, v_c = K.axle_middle_speeds(T, xs)
        st = K.stop_analysis(t_c, v_c)
        stopped = bool(st["stops"]) or bool(st["stood"].any())
        if spread <= SPEED_VARIES_FRACTION and not stopped:
            return None
        n_pos = len(np.unique(np.round(xs, 9)))
        if n_pos == 2 and (stopped or spread > PER_POSITION_SPREAD):
            # chord speeds -> speed over the middle with the profile's acceleration (the chord's
            # error a² h² / v⁴ matters only near a stop: 1e-5 % at 15 m/s and -0.8 m/s²)
            t_c, v_c = K.chord_to_middle(T, xs, t_c, v_c, st["stood"], st["stops"])
            speeds = np.where(np.isfinite(v_c), v_c, v)
        elif n_pos == 2:
            speeds = v       # the chord: the per-axle slowness fit already gives it, bit for bit
        else:
            speeds = np.where(np.isfinite(v_c), v_c, v)
        spacing = None
        if stopped:
            spacing = K.profile_spacing(t_c, v_c, st["stood"], st["stops"])
        moving = ~st["stood"] & np.isfinite(speeds)
        speed = float(np.mean(speeds[moving])) if stopped and moving.any() else kin["speed"]
        return {"replace": True, "stopped": stopped, "spread": spread,
                "axle_speeds": speeds, "speed": speed, "spacing": spacing, "t_c": t_c,
                "stood": st["stood"], "stops": st["interval_s"]}

    def _speed_quality(self, est: dict[str, Any], summary: dict[str, Any], curves,
                       na: int) -> tuple[list[str], str | None]:
        """Quality of a passage with a time-varying speed (1.5): reasons and verdict.

        ``speed_varies`` (and ``stopped``) from the speed profile; ``stopped`` also when the
        train stood loaded on the site (:func:`tda_kernels.standing_intervals`). The count is
        ``uncertain`` when the speed varies and the positions' own curves do not each show
        ``na`` axles (the delay-aligned count assumes one delay per position), or when the train
        stood loaded on the sensors (an axle standing on or next to a sensor); otherwise
        ``degraded``.
        """
        prof = getattr(self, "_profile", None)
        raw = getattr(self, "_raw", None)
        stands = []
        if raw is not None and (prof is not None or na <= 2) and raw[0].shape[1] >= 16:
            stands = standing_intervals(raw[0], raw[1])
        elif getattr(self, "_stood", None):
            stands = self._stood     # (1.4.3) found in step 3: a stood train is never ok
        if prof is None and not stands:
            # the speed may still vary so much that the detection merged axles and the
            # kinematics see none of it: the outermost positions' delay over the first and the
            # second half of the axles (independent of the axle association) decides
            change = self._halves_change(T_axles=getattr(self, "_T_final", None))
            if change is not None and change > HALVES_UNTRUSTED_FRACTION:
                est["speed_halves_change"] = change
                summary["speed_halves_change"] = round(change, 6)
                return ["speed_varies"], "uncertain"
            # per-axle speeds spread far more than noise (5 % at 8 dB on L5) while the fitted
            # motion explains less than half of it: the axles do not fit one motion (an axle
            # merged or missed at a strongly varying speed)
            v = np.asarray(est.get("axle_speeds_mps", []), float)
            v = v[np.isfinite(v)]
            T_f = getattr(self, "_T_final", None)
            if len(v) >= 3 and T_f is not None and est.get("speed_mps"):
                sp = float(np.ptp(v) / np.median(v))
                tm = _nanmean(T_f, axis=1)
                dur = float(np.ptp(tm[np.isfinite(tm)])) if np.isfinite(tm).any() else 0.0
                explained = abs(float(est.get("acceleration_mps2") or 0.0)) * dur / float(est["speed_mps"])
                if sp > AXLE_SPREAD_UNTRUSTED and explained < 0.5 * sp:
                    est["axle_speed_spread"] = sp
                    summary["axle_speed_spread"] = round(sp, 6)
                    return ["speed_varies"], "uncertain"
            return [], None
        quality = self._profile_outputs(est, summary) if prof is not None else ["speed_varies"]
        verdict = "degraded"
        if stands:
            est["standing_s"] = [[a + raw[2], b + raw[2]] for a, b in stands]
            summary["standing_s"] = [[round(a + raw[2], 3), round(b + raw[2], 3)] for a, b in stands]
            if "stopped" not in quality:
                quality.append("stopped")
            # axles standing on (or next to) sensors: their pulses are plateaus that neither
            # the spectrogram nor the order matching separates reliably (measured: wrong counts)
            verdict = "uncertain"
        if curves is not None and np.ndim(curves["C"]) == 2 and curves["C"].shape[0] > 1:
            C = curves["C"]
            counts = [len(K.detect_peaks(C[j], C[j].max() + self.config.threshold_db,
                                         self.config.peak_prominence_db)[1])
                      for j in range(C.shape[0])]
            est["position_axle_counts"] = counts
            # (1.4.6) the maxima clear of the threshold by the prominence (see run())
            self._pos_clear = [len(K.detect_peaks(C[j], C[j].max() + self.config.threshold_db
                                                  + (self.config.peak_prominence_db or 0.0),
                                                  self.config.peak_prominence_db)[1])
                               for j in range(C.shape[0])]
            if any(c != na for c in counts):
                verdict = "uncertain"
                summary["position_axle_counts"] = counts
        return quality, verdict

    def _halves_change(self, T_axles: np.ndarray | None) -> float | None:
        """Relative speed change between the first and the second half of the axles, from the
        outermost positions' signals (:func:`tda_kernels.segment_speed`), or None."""
        raw = getattr(self, "_raw", None)
        xs = getattr(self, "_xs", None)
        if raw is None or T_axles is None or xs is None or T_axles.shape[0] < 2 or len(xs) < 2:
            return None
        X, fs, t_off = raw
        D = float(xs[-1] - xs[0])
        tm = np.sort(_nanmean(T_axles, axis=1) - t_off)
        if D <= 0 or not np.isfinite(tm).all():
            return None
        v_mean = float(getattr(self, "_v0", 0.0) or 0.0)
        if not v_mean > 0:
            return None
        max_lag = int(min(X.shape[1] // 2, 4 * D / v_mean * fs))
        w = int(0.5 * fs * max(float(np.median(np.diff(tm))), D / v_mean))
        half = len(tm) // 2
        v = [segment_speed(X[0], X[-1], fs, D, int(seg[0] * fs) - w, int(seg[-1] * fs) + w, max_lag)
             for seg in (tm[:half], tm[half:])]
        if not (np.isfinite(v).all() and v[0] + v[1] > 0):
            return None
        self._halves_v = [float(v[0]), float(v[1])]
        return float(abs(v[1] - v[0]) / (0.5 * (v[0] + v[1])))

    def _profile_outputs(self, est: dict[str, Any], summary: dict[str, Any]) -> list[str]:
        """Add the speed profile to estimates and summary; the quality reasons."""
        prof = getattr(self, "_profile", None)
        if prof is None:
            return []
        v = np.asarray(prof["axle_speeds"], float)
        ok = np.isfinite(prof["t_c"]) & np.isfinite(v) & ~prof["stood"]
        order = np.argsort(prof["t_c"][ok])
        t_s = prof["t_c"][ok][order]
        v_s = v[ok][order]
        sp = {"t_s": _nan_list(t_s), "v_mps": _nan_list(v_s),
              "axles": [int(i) + 1 for i in np.flatnonzero(ok)[order]],
              "stopped_axles": [int(i) + 1 for i in np.flatnonzero(prof["stood"])],
              "stops_between_s": [list(map(float, ab)) for ab in prof["stops"]],
              "speed_spread": round(prof["spread"], 6)}
        est["speed_profile"] = sp
        est["speed_profile/t_s"] = np.asarray(t_s, float)
        est["speed_profile/v_mps"] = np.asarray(v_s, float)
        summary["speed_profile"] = sp
        return ["speed_varies"] + (["stopped"] if prof["stopped"] else [])

    # ------------------------------------------------------------------ results
    def _curves_estimates(self, curves, groups) -> dict[str, Any]:
        est: dict[str, Any] = {}
        if curves is None:
            return est
        ref = curves["peak"]
        t = np.asarray(curves["t"], float)
        for j, g in enumerate(groups):
            for sid in g.ids:
                est[f"max_psd_db/{sid}"] = np.asarray(curves["C"][j] - ref, float)
                est[f"max_psd_t_s/{sid}"] = t
        est["combined_psd_db"] = np.asarray(curves["comb"] - ref, float)
        est["combined_psd_t_s"] = t
        est["threshold_db"] = float(curves["thr_rel"])
        return est

    def _empty(self, ids: list[str], why: str, curves=None, groups=None) -> AnalyzerResult:
        logger.debug("fda: %s", why)
        est: dict[str, Any] = {"speed_mps": None, "direction": None, "axle_count": 0,
                               "acceleration_mps2": None,
                               "axle_speeds_mps": np.zeros(0), "axle_spacing_m": np.zeros(0),
                               "vehicles": []}
        for sid in ids:
            est[f"axle_times_s/{sid}"] = np.zeros(0)
        est.update(self._curves_estimates(curves, groups))
        est.setdefault("threshold_db", float(self.config.threshold_db))
        summary = {"speed_mps": None, "direction": None, "axle_count": 0,
                   "axle_times_s": {sid: [] for sid in ids}, "axle_speeds_mps": [],
                   "axle_spacing_m": [], "vehicles": [], "acceleration_mps2": None}
        return AnalyzerResult(estimates=est, summary=summary,
                              quality=list(getattr(self, "_quality", [])), verdict="failed")

    def _result(self, T: np.ndarray, kin: dict[str, Any], groups: list[_Group], curves) -> AnalyzerResult:
        na = T.shape[0]
        self._T_final = T
        self._xs = np.array([g.x for g in groups])
        est: dict[str, Any] = {}
        times: dict[str, list] = {}
        for j, g in enumerate(groups):
            for sid in g.ids:
                est[f"axle_times_s/{sid}"] = np.asarray(T[:, j], float)
                times[sid] = _nan_list(T[:, j])
        if kin["speed"] is not None and na >= 1:
            veh = [{"first_axle": f + 1, "axle_count": c}
                   for f, c in K.group_vehicles(kin["spacing"], self.config.bogie_max_m)]
        else:
            veh = []
        ti = dict(getattr(self, "_time_info", {"method": self.config.refine}))
        if getattr(self, "_aligned_mis", None) is not None:
            ti["aligned_by_axle_speeds_s"] = self._aligned_mis   # 1.4.2, step 6a
        est["crossing_time_method"] = str(ti.get("method"))
        est["crossing_time_model"] = ti
        est.update({"speed_mps": kin["speed"], "direction": kin["direction"], "axle_count": na,
                    "acceleration_mps2": kin["accel"],
                    "axle_speeds_mps": np.asarray(kin["axle_speeds"], float),
                    "axle_spacing_m": np.asarray(kin["spacing"], float), "vehicles": veh})
        est.update(self._curves_estimates(curves, groups))
        summary = {"speed_mps": kin["speed"], "direction": kin["direction"], "axle_count": na,
                   "axle_times_s": times, "axle_speeds_mps": _nan_list(kin["axle_speeds"]),
                   "axle_spacing_m": _nan_list(kin["spacing"]), "vehicles": veh,
                   "acceleration_mps2": kin["accel"]}
        quality, verdict = self._speed_quality(est, summary, curves, na)
        marg = list(getattr(self, "_marginal", []))
        if na and getattr(self, "_marg_acc", None):
            t_axles = T[:, 0] - self._raw[2] if self._raw is not None else T[:, 0]
            marg += [why for t, why in self._marg_acc
                     if np.any(np.abs(t_axles - t) <= self._marg_tol)]
        marg += [why for _, why in getattr(self, "_marg_rej", [])]
        if marg:
            logger.debug("fda: marginal_peak: %s", "; ".join(marg))
            quality = quality + ["marginal_peak"]
        from railrec.health import worst  # lazy: health is only needed once a passage ran

        quality = list(getattr(self, "_quality", [])) + [q for q in quality
                                                         if q not in getattr(self, "_quality", [])]
        verdict = worst([verdict, None if kin["speed"] is not None and na else "failed"])
        return AnalyzerResult(estimates=est, summary=summary, quality=quality, verdict=verdict)
