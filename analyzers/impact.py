"""Wheel impact analyzer plugin ``impact`` (WILD: wheel impact load detection).

Inputs: the passage's signals (load cells, strain gauges, FBGs; both rails), the FDA axle
crossing times per sensor, speed and direction, and WIM's static wheel loads. Built only on the
public plugin contract (:class:`railrec.analysis.Analyzer`), as a third-party plugin would be.

Per wheel (axles numbered as everywhere else, rails ``left``/``right``): the peak dynamic load
(kN), the dynamic factor (peak / WIM's static load), the dynamic increment (the sleeper load
above its quasi-static response, per unit static load: the detector), an impact flag against
configurable limits,
and — where two or more instrumented sleepers of the wheel's rail lie within one wheel
circumference — the repetition distance of the impacts and an estimate of the flat length.
Method, limits, validation: docs/impact.md. Kernels: :mod:`railrec.analyzers.impact_kernels`.

Estimates (``/estimates/impact/...``): ``dynamic_factor/left|right``,
``dynamic_increment/left|right``, ``peak_N/left|right``,
``flag/left|right`` (0/1), ``impact_rail`` (per axle, 0 left / 1 right: the rail an impact of
that axle is attributed to), ``flat_length_m/left|right`` and ``repetition_m/left|right`` (NaN:
none), ``impacts`` (JSON: per flagged wheel the station positions of the impacts seen),
``sensor_gains`` (JSON: sensor id -> signal units per N), ``limits`` (JSON), ``spike_samples``
(JSON: sensor id -> samples repaired as electrical spikes, none seen by another sensor).
The summary is the ``impact`` section of the report (SPEC.md "Wheel impact").
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar, Mapping

import numpy as np

from railrec.analysis import Analyzer, AnalyzerResult, CatalogColumn
from railrec.analyzers import impact_kernels as K
from railrec.errors import AnalyzerError

USABLE_KINDS = ("load_cell", "strain_gauge", "fbg")
RAILS = ("left", "right")

#: flat length power law L = a (DF - 1)^b v^c (m, m/s), fitted on the simulator's flats
#: (bench/bench_impact.py --fit, calibration seeds disjoint from the benchmark's; docs/impact.md)
LENGTH_MODEL = (0.0321, 0.423, 0.197)
#: default limit of the dynamic increment (detector ``increment``; docs/impact.md "Limits")
INCREMENT_LIMIT = 0.15
#: flat length power law of the increment mode, L = a · increment^b · v^c (m, m/s), fitted the
#: same way (bench/bench_impact.py --fit)
INCREMENT_LENGTH_MODEL = (0.0309, 0.591, 0.181)
DETECTORS = ("increment", "peak")
#: default limit of the dip + impact swing (version 1.4; docs/impact.md "impact8"): twice the
#: increment limit, a rise from a trough being two noise extremes where there is no flat
SWING_LIMIT = 0.30
#: default half-width cap of the residual windows (version 1.5): half a nominal circumference
RESIDUAL_WINDOW_M = round(math.pi * 0.92 / 2, 3)
#: residual peaks this close in time to a larger one of another axle are that axle's impact (s;
#: 1.2: 4 ms — far from an impact the sleepers see its later part, docs/impact.md "impact7")
ECHO_TOL_S = 0.012
#: residuals of two sensors this close in time are one event (the spike repair, s)
SPIKE_TOL_S = 0.004
#: passes of the electrical-spike repair (a pass repairs the largest lone spikes; their
#: filter ringing, which could hide smaller ones, is gone in the next)
SPIKE_PASSES = 3


@dataclass(frozen=True)
class ImpactConfig:
    """Configuration of the wheel impact analyzer.

    Parameters
    ----------
    dynamic_factor_limit : float — flag a wheel whose dynamic factor (peak / static load)
        exceeds it (> 1)
    peak_limit_kN : float or None — flag a wheel whose peak dynamic load exceeds it (kN);
        None = off. Default 400 kN: the AAR's 90 kip condemning limit for wheel impact loads
    window_m : float — at most this much travel either side of a wheel's crossing time is that
        wheel's window at a sensor (m; also at most half the distance to the next axle)
    residual_window_m : float or None — the same for the windows of the residual (dynamic
        increment, swing): default half a nominal wheel circumference (π · 0.92 / 2 m), so that
        the windows of neighbouring axles meet; None: ``window_m`` (version 1.4)
    one_wheel_per_axle : bool — flag at most one wheel per axle when either is over a limit: the
        wheel whose rail peaks first at the sleepers of the largest increments (the rigid
        wheelset carries a flat's impact to the other rail a few ms later, docs/impact.md)
    event_fraction : float — a sensor places an impact of a flagged wheel when its dynamic
        increment is at least this fraction of the wheel's largest (0..1); the same fraction
        selects the sleepers that vote for the rail
    merge_m : float — impacts placed closer than this are one impact (m)
    wheel_diameter_m : float — nominal wheel diameter (m): its circumference decides whether
        two instrumented sleepers lie within one revolution when no repetition is measured
    wheel_diameter_range_m : tuple — plausible wheel diameters (m) for the repetition distance
    length_model : tuple — (a, b, c) of the flat length law ``L = a (DF − 1)^b v^c`` (m, m/s)
    detector : str — ``increment`` (default): flag on the dynamic increment, the largest part of
        the sleeper load above its quasi-static response (the signal high-passed at
        ``speed / highpass_m``) over the static load; ``peak``: only the dynamic factor and the
        peak (version 1.0 behaviour; the increment is still reported)
    increment_limit : float — flag a wheel whose dynamic increment exceeds it (increment mode)
    highpass_m : float — wavelength (m) of the high-pass that removes the quasi-static response:
        cut frequency ``speed / highpass_m`` (at most 0.4 of the sampling rate)
    noise_z : float — an increment counts for the flag only where the residual is above this
        many robust standard deviations of the sensor's high-passed record (its noise)
    increment_length_model : tuple — (a, b, c) of the flat length law of the increment mode,
        ``L = a · increment^b · v^c`` (m, m/s)
    rail_dominance : float or None — increment mode: a wheel whose dynamic increment is more
        than this many times its partner's is the axle's impact rail whatever the timing vote
        (None: the vote alone, version 1.2)
    swing_limit : float or None — increment mode: also flag a wheel whose swing (the largest
        rise of the residual from a trough at most ``highpass_m / 2`` of travel before it:
        a flat's unloading dip, then its impact) over the static load exceeds it, where the
        rise is above 2 · ``noise_z`` robust sigmas and not an echo of another axle
        (None: off, version 1.3)
    echo_ms : float — a residual peak within this many ms of a larger one of another axle
        (or of it shifted by whole revolutions) is that axle's impact (the echo mask)
    despike : bool — repair electrical spikes first: residual samples above ``noise_z`` that no
        other sensor corroborates (within 4 ms, at least ``spike_fraction`` of it and above its
        own ``spike_corr_z`` robust sigmas), on sensors that have such samples also where no
        wheel is (an impact is seen by the sensors near it, while a wheel is there)
    spike_fraction : float — the corroborating residual's least share of the candidate's (0..1]
    spike_corr_z : float — a corroborating residual is above this many robust noise sigmas
    """

    dynamic_factor_limit: float = 2.0
    peak_limit_kN: float | None = 400.0
    window_m: float = 0.75
    residual_window_m: float | None = RESIDUAL_WINDOW_M
    one_wheel_per_axle: bool = True
    event_fraction: float = 0.5
    merge_m: float = 0.4
    wheel_diameter_m: float = 0.92
    wheel_diameter_range_m: tuple[float, float] = (0.6, 1.3)
    length_model: tuple[float, float, float] = LENGTH_MODEL
    detector: str = "increment"
    increment_limit: float = INCREMENT_LIMIT
    highpass_m: float = 0.33
    noise_z: float = 6.0
    increment_length_model: tuple[float, float, float] = INCREMENT_LENGTH_MODEL
    echo_ms: float = 12.0  # ECHO_TOL_S in ms
    rail_dominance: float | None = 2.0
    swing_limit: float | None = SWING_LIMIT
    despike: bool = True
    spike_fraction: float = 0.25
    spike_corr_z: float = 4.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.dynamic_factor_limit) and self.dynamic_factor_limit > 1.0):
            raise ValueError(f"dynamic_factor_limit={self.dynamic_factor_limit!r} must be > 1")
        if self.peak_limit_kN is not None and not (math.isfinite(self.peak_limit_kN)
                                                   and self.peak_limit_kN > 0):
            raise ValueError(f"peak_limit_kN={self.peak_limit_kN!r} must be > 0 (or none)")
        if self.detector not in DETECTORS:
            raise ValueError(f"detector={self.detector!r} must be one of {', '.join(DETECTORS)}")
        for name in ("window_m", "merge_m", "wheel_diameter_m", "increment_limit", "highpass_m",
                     "noise_z", "echo_ms"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}={v!r} must be > 0")
        if not (math.isfinite(self.spike_corr_z) and self.spike_corr_z > 0):
            raise ValueError(f"spike_corr_z={self.spike_corr_z!r} must be > 0")
        if not 0.0 < self.spike_fraction <= 1.0:
            raise ValueError(f"spike_fraction={self.spike_fraction!r} must be in (0, 1]")
        if self.residual_window_m is not None and not (math.isfinite(self.residual_window_m)
                                                       and self.residual_window_m > 0):
            raise ValueError(f"residual_window_m={self.residual_window_m!r} must be > 0 (or none)")
        if self.swing_limit is not None and not (math.isfinite(self.swing_limit)
                                                 and self.swing_limit > 0):
            raise ValueError(f"swing_limit={self.swing_limit!r} must be > 0 (or none)")
        if self.rail_dominance is not None and not (math.isfinite(self.rail_dominance)
                                                    and self.rail_dominance >= 1.0):
            raise ValueError(f"rail_dominance={self.rail_dominance!r} must be >= 1 (or none)")
        if not 0.0 < self.event_fraction <= 1.0:
            raise ValueError(f"event_fraction={self.event_fraction!r} must be in (0, 1]")
        lo, hi = self.wheel_diameter_range_m
        if not (0 < lo < hi and math.isfinite(hi)):
            raise ValueError(f"wheel_diameter_range_m={self.wheel_diameter_range_m!r} must be "
                             "0 < low < high")
        for name in ("length_model", "increment_length_model"):
            m = getattr(self, name)
            if len(m) != 3 or not all(math.isfinite(v) for v in m) or not m[0] > 0:
                raise ValueError(f"{name}={m!r} must be three numbers, a > 0")


_WHEEL_SCHEMA = {
    "type": "object",
    "required": ["axle", "rail", "peak_kN", "dynamic_factor", "flag", "flat_length_mm"],
    "properties": {
        "axle": {"type": "integer", "minimum": 1},
        "rail": {"enum": list(RAILS)},
        "peak_kN": {"type": ["number", "null"]},
        "dynamic_factor": {"type": ["number", "null"]},
        "flag": {"type": "boolean"},
        "flat_length_mm": {"type": ["number", "null"], "minimum": 0},
        "dynamic_increment": {"type": ["number", "null"]},
    },
    "additionalProperties": False,
}


class Impact(Analyzer):
    """Wheel impact load detection: peak dynamic load, dynamic factor, flags, flat length."""

    name = "impact"
    version = "1.5.0"
    requires = ("fda", "wim")
    kinds = USABLE_KINDS
    Config = ImpactConfig
    #: a flat's impact is an impulse: the signal-health ``spikes`` repair removed it from the
    #: flat wheel's rail (and left the partner's smaller response), so sensors whose only
    #: reason is ``spikes`` reach this analyzer as recorded (docs/impact.md "Which rail");
    #: ``gain_mismatch`` too (1.5): every sensor's gain is calibrated on the passage itself,
    #: and the impact near a sensor is what lifts its amplitude (docs/impact.md "impact9")
    health_keeps = ("spikes", "gain_mismatch")

    report_schema: ClassVar[Mapping[str, Any]] = {
        "type": "object",
        "required": ["wheels"],
        "properties": {"wheels": {"type": "array", "items": _WHEEL_SCHEMA}},
    }
    catalog_columns: ClassVar[Mapping[str, CatalogColumn]] = {
        "max_dynamic_factor": CatalogColumn("REAL", 0, None,
                                            "largest wheel dynamic factor (peak / static load)"),
        "impact_flags": CatalogColumn("INTEGER", 0, None,
                                      "number of wheels flagged for impact loads"),
    }

    # ------------------------------------------------------------------ applicability
    def applicable(self, passage: Any) -> bool:
        """Sensors it can use on both rails, at two or more positions (FDA and WIM need them)."""
        sens = [s.sensor for s in passage.signals if s.sensor.kind in self.kinds]
        rails = {s.rail for s in sens}
        return {"left", "right"} <= rails and len({round(s.position_m, 6) for s in sens}) >= 2

    # ------------------------------------------------------------------ run
    def run(self, passage: Any, upstream: Mapping[str, Mapping[str, Any]]) -> AnalyzerResult:
        c = self.config
        fda, wim = upstream.get("fda"), upstream.get("wim")
        if fda is None or wim is None:
            raise AnalyzerError("impact needs the fda and wim estimates")
        W = np.stack([np.asarray(wim.get(f"wheel_loads_N/{r}", []), dtype=np.float64).ravel()
                      for r in RAILS])
        fsum = fda.get("summary") or {}
        n_ax = W.shape[1]
        relative = n_ax == 0  # WIM weighed nothing (e.g. not_weighable): loads from the signals
        if relative:
            n_fda = _scalar(fda.get("axle_count", fsum.get("axle_count")))
            n_ax = int(n_fda) if np.isfinite(n_fda) else 0
        if n_ax == 0:
            return _empty_result(c)
        speed = abs(_scalar(fda.get("speed_mps", fsum.get("speed_mps"))))
        direction = int(np.sign(_scalar(fda.get("direction", fsum.get("direction", 1))))) or 1
        if not (np.isfinite(speed) and speed > 0):
            raise AnalyzerError("impact: fda gave no speed for this passage")
        sigs = [s for s in passage.signals if s.sensor.kind in self.kinds
                and s.sensor.rail in RAILS]
        if not sigs:
            raise AnalyzerError("impact: no load cell, strain gauge or FBG signal on a rail")
        t_first = min(s.t0_ns for s in passage.signals)
        ts = [(s.t0_ns - t_first) / 1e9 + np.arange(len(s.samples)) / s.fs for s in sigs]
        ys = [np.asarray(s.samples, dtype=np.float64) for s in sigs]
        T = np.full((len(sigs), n_ax), np.nan)
        for k, s in enumerate(sigs):
            at = fda.get(f"axle_times_s/{s.sensor.id}")
            if at is None:
                at = (fsum.get("axle_times_s") or {}).get(s.sensor.id)
            if at is None:
                continue
            at = np.asarray([np.nan if v is None else v for v in np.ravel(at)], dtype=np.float64)
            m = min(len(at), n_ax)
            T[k, :m] = at[:m]
        if not np.isfinite(T).any():
            raise AnalyzerError("impact: fda estimates hold no axle crossing times")
        # a sensor FDA did not time (the health stage excluded it from FDA's view, e.g. as
        # gain_mismatch) but that reaches this analyzer: crossing times from its neighbours
        T = K.fill_crossing_times(T, np.array([s.sensor.position_m for s in sigs]), speed,
                                  direction)
        axle_x = _axle_positions(wim, T, speed, n_ax)
        half = K.half_widths_s(axle_x, speed, c.window_m)
        # the residual windows reach the midpoint between axles (at most half a circumference:
        # one impact of a wheel per window): an impact up to ~1.3 m from a sleeper still
        # reaches it above the noise, though outside the ±window_m of the load peaks
        half_r = half if c.residual_window_m is None else \
            K.half_widths_s(axle_x, speed, c.residual_window_m)
        rail_idx = np.array([RAILS.index(s.sensor.rail) for s in sigs])
        polarity = np.array([_polarity(y, t, T[k]) for k, (y, t) in enumerate(zip(ys, ts))])
        spikes: dict[str, int] = {}
        spiky = None
        for attempt in range(SPIKE_PASSES + 1):
            wp = _window_peaks(ys, ts, T, half, polarity)
            if relative:
                W = K.relative_loads(wp.peak, rail_idx)
            static = W[rail_idx]  # (n_sensors, n_axles): the wheel of each sensor's rail
            gains = K.sensor_gains(wp.peak, static)
            resid, sigma = _residuals(sigs, ys, speed, c.highpass_m)
            if attempt == SPIKE_PASSES or not c.despike:
                break
            # electrical spikes: residual samples no other sensor sees (an impact is seen by
            # every sensor near it, on both rails); repaired in the signal, then all again
            # (an impact can be anywhere in a residual window: not "outside every wheel")
            bad, spiky = _lone_spikes(resid, ts, T, half_r, gains, W, rail_idx, sigma, speed, c,
                                      spiky)
            if not any(b.any() for b in bad):
                break
            for s, b in zip(sigs, bad):
                if b.any():
                    spikes[s.sensor.id] = spikes.get(s.sensor.id, 0) + int(b.sum())
            ys = [K.fill_masked(y, b) if b.any() else y for y, b in zip(ys, bad)]
        df = K.dynamic_factors(wp.peak, gains, static)
        factor = K.wheel_factors(df, rail_idx)
        peak_N = factor * W if not relative else np.full_like(factor, np.nan)
        x_sensor = np.array([s.sensor.position_m for s in sigs], dtype=np.float64)
        rp = _window_peaks(resid, ts, T, half_r, polarity)
        res = rp.peak
        inc = K.dynamic_factors(res, gains, static)  # residual / (gain · static load)
        increment = K.wheel_factors(inc, rail_idx)
        with np.errstate(invalid="ignore"):  # only residuals clear of the sensor's noise flag
            own = K.mask_echoes(inc, rp.time_s, c.echo_ms / 1e3,  # not another axle's impact
                                math.pi * c.wheel_diameter_m / speed)
            significant = K.wheel_factors(np.where(res > c.noise_z * sigma[:, None], own, 0.0),
                                          rail_idx)
        use_inc = c.detector == "increment"
        # the dip + impact swing (version 1.4): at 40 m/s a flat's largest residual is the
        # unloading dip just before its impact; rough track and noise give no such pair
        sw = np.full(T.shape, np.nan)
        sw_t = np.full(T.shape, np.nan)
        dp = np.full(T.shape, np.nan)
        lag_s = 0.5 * c.highpass_m / speed
        for k in range(T.shape[0]):
            a_, b_, d_ = K.window_swings(resid[k][None, :], ts[k], T[k:k + 1], half_r,
                                         polarity[k:k + 1], lag_s)
            sw[k], sw_t[k], dp[k] = a_[0], b_[0], d_[0]
        sw_n = K.dynamic_factors(sw, gains, static)
        swing = K.wheel_factors(sw_n, rail_idx)
        dip = K.wheel_factors(K.dynamic_factors(dp, gains, static), rail_idx)
        with np.errstate(invalid="ignore"):
            # a swing spans up to its lag before its top: two overlap within echo_ms + lag
            sw_own = K.mask_echoes(sw_n, sw_t, c.echo_ms / 1e3 + lag_s,
                                   math.pi * c.wheel_diameter_m / speed)
            sw_own = np.where(own < inc, 0.0, sw_own)  # the window's peak is another axle's
            sw_sig = K.wheel_factors(np.where(sw > 2.0 * c.noise_z * sigma[:, None],
                                              sw_own, 0.0), rail_idx)
        rail = None
        if c.one_wheel_per_axle:
            pairs = _rail_pairs(x_sensor, rail_idx)
            # increment mode: the rail whose residual (the impact) peaks first at the sleepers
            # of the largest increments; the partner wheel follows 1-3 ms later
            if use_inc:
                rail = K.impact_rail(inc + 1.0, rp.time_s, pairs, increment, c.event_fraction,
                                     c.rail_dominance)
            else:
                rail = K.impact_rail(df, wp.time_s, pairs, factor, c.event_fraction)
        if use_inc and c.swing_limit is not None:  # either over its own limit
            significant = np.fmax(significant, sw_sig * (c.increment_limit / c.swing_limit))
        flags = K.flag_wheels(factor, peak_N / 1e3, c.dynamic_factor_limit, c.peak_limit_kN,
                              rail, significant if use_inc else None, c.increment_limit)
        lo, hi = (math.pi * d for d in c.wheel_diameter_range_m)
        length = np.full((2, n_ax), np.nan)
        rep = np.full((2, n_ax), np.nan)
        impacts = []
        for r in (0, 1):
            rows = rail_idx == r
            xr = np.unique(np.round(x_sensor[rows], 6))
            for i in range(n_ax):
                if not flags[r, i]:
                    continue
                ev, ev_t = (inc + 1.0, rp.time_s) if use_inc else (df, wp.time_s)
                pos = K.impact_positions(ev[rows, i], ev_t[rows, i], T[rows, i],
                                         x_sensor[rows], direction, speed, c.event_fraction,
                                         c.merge_m)
                d_rep = K.repetition_distance(pos, (lo, hi))
                circ = d_rep if d_rep is not None else math.pi * c.wheel_diameter_m
                impacts.append({"axle": i + 1, "rail": RAILS[r],
                                "x_m": [round(float(v), 4) for v in pos]})
                if d_rep is not None:
                    rep[r, i] = d_rep
                if len(xr) >= 2 and float(np.min(np.diff(xr))) <= circ:
                    est = K.flat_length_m(1.0 + float(increment[r, i]), speed,
                                          c.increment_length_model) if use_inc else \
                        K.flat_length_m(float(factor[r, i]), speed, c.length_model)
                    if est is not None:
                        length[r, i] = est
        wheels = []
        for i in range(n_ax):
            for r in (0, 1):
                wheels.append({
                    "axle": i + 1, "rail": RAILS[r],
                    "peak_kN": _round(peak_N[r, i] / 1e3, 3),
                    "dynamic_factor": _round(factor[r, i], 4),
                    "flag": bool(flags[r, i]),
                    "flat_length_mm": _round(length[r, i] * 1e3, 1),
                    "dynamic_increment": _round(increment[r, i], 4),
                })
        estimates: dict[str, Any] = {}
        for r, name in enumerate(RAILS):
            estimates[f"dynamic_factor/{name}"] = factor[r].copy()
            estimates[f"peak_N/{name}"] = peak_N[r].copy()
            estimates[f"flag/{name}"] = flags[r].astype(np.int64)
            estimates[f"flat_length_m/{name}"] = length[r].copy()
            estimates[f"repetition_m/{name}"] = rep[r].copy()
            estimates[f"dynamic_increment/{name}"] = increment[r].copy()
            estimates[f"swing/{name}"] = swing[r].copy()  # dip + impact, per static load
            estimates[f"dip/{name}"] = dip[r].copy()  # deepest unloading, per static load
        if rail is not None:
            estimates["impact_rail"] = rail.astype(np.int64)  # per axle: 0 left, 1 right
        estimates["impacts"] = impacts
        estimates["sensor_gains"] = {s.sensor.id: _round(g, 9) for s, g in zip(sigs, gains)}
        estimates["limits"] = _limits(c)
        estimates["spike_samples"] = spikes  # sensor id -> samples repaired as lone spikes
        quality = [] if np.isfinite(factor).all() else ["few_sensors"]  # a wheel no sensor saw
        return AnalyzerResult(estimates=estimates, summary={"wheels": wheels}, quality=quality)

    # ------------------------------------------------------------------ owned outputs
    @classmethod
    def report_lines(cls, section: Mapping[str, Any]) -> list[str]:
        wheels = list(section.get("wheels") or [])
        if not wheels:
            return ["impact: no wheels"]
        flagged = [w for w in wheels if w.get("flag")]
        dfs = [w["dynamic_factor"] for w in wheels if w.get("dynamic_factor") is not None]
        head = (f"impact: {len(wheels)} wheels, max dynamic factor "
                f"{max(dfs):.2f}" if dfs else f"impact: {len(wheels)} wheels")
        lines = [head + (f", {len(flagged)} flagged" if flagged else ", none flagged")]
        for w in flagged:
            flat = w.get("flat_length_mm")
            lines.append(f"  axle {w['axle']} {w['rail']}: peak {w['peak_kN']:.1f} kN, "
                         f"dynamic factor {w['dynamic_factor']:.2f}"
                         + (f", flat ~{flat:.0f} mm" if flat is not None else ""))
        return lines

    @classmethod
    def catalog_values(cls, summary: Mapping[str, Any]) -> dict[str, Any]:
        wheels = list(summary.get("wheels") or [])
        dfs = [w["dynamic_factor"] for w in wheels if w.get("dynamic_factor") is not None]
        return {"max_dynamic_factor": max(dfs) if dfs else None,
                "impact_flags": sum(1 for w in wheels if w.get("flag")) if wheels else None}

    @classmethod
    def campaign_metrics(cls, summary: Mapping[str, Any], estimates: Mapping[str, Any],
                         truth: Mapping[str, Any]) -> dict[str, Any]:
        """Detection against the simulator's flats: a flat wheel counts as detected only when
        that wheel (axle and rail) is flagged; every other flagged wheel is a false flag."""
        return score(summary, truth)

    @classmethod
    def viewer_panels(cls, panel: Any, estimates: Mapping[str, Any]) -> list[Any]:
        """A bar chart of the dynamic factor per wheel (at axle − 0.2 left, axle + 0.2 right;
        flagged wheels in their own series) beside bars at the limit, and a log line naming
        the flagged wheels. ``panel`` is a ``railrec.viewer.PanelContext``."""
        summary = (estimates or {}).get("summary") or {}
        wheels = [w for w in (summary.get("wheels") or []) if w.get("dynamic_factor") is not None]
        if not wheels:
            return []
        limit = float((estimates.get("limits") or {}).get("dynamic_factor_limit", 2.0))
        x = np.array([w["axle"] + (-0.2 if w["rail"] == "left" else 0.2) for w in wheels])
        df = np.array([w["dynamic_factor"] for w in wheels], dtype=np.float64)
        flag = np.array([bool(w.get("flag")) for w in wheels])
        base = f"{panel.root}/impact"
        panel.bars(f"{base}/limit", np.full(len(x), limit), x, 0.38, (150, 150, 150, 90))
        if (~flag).any():
            panel.bars(f"{base}/dynamic_factor", df[~flag], x[~flag], 0.3, panel.EST_COLOR)
        if flag.any():
            panel.bars(f"{base}/flagged", df[flag], x[flag], 0.3, (230, 60, 40, 255))
        names = [f"axle {w['axle']} {w['rail']} ({w['dynamic_factor']:.2f})"
                 for w in wheels if w.get("flag")]
        panel.log_line(f"impact: limit {limit:g}; " + ("flagged " + ", ".join(names) if names
                                                       else "no wheel flagged"),
                       level="WARN" if names else "INFO", after_panels=True)
        view = panel.rrb.BarChartView(origin=base, name="impact: dynamic factor per wheel")
        return [panel.column(view, share=1.0)]


# --------------------------------------------------------------------------- scoring
def score(summary: Mapping[str, Any], truth: Mapping[str, Any] | None) -> dict[str, Any]:
    """Per-passage detection figures against ``truth["wheel_flats"]`` (absent: no flat)."""
    wheels = list((summary or {}).get("wheels") or [])
    flats = list(((truth or {}).get("wheel_flats")) or [])
    bad = {(int(f["axle"]), f["rail"]): f for f in flats}
    detected, false_flags, errors = 0, 0, []
    flagged = {(int(w["axle"]), w["rail"]): w for w in wheels if w.get("flag")}
    for key, f in bad.items():
        w = flagged.get(key)
        if w is not None:
            detected += 1
            if w.get("flat_length_mm") is not None:
                true_mm = 1e3 * float(f["length_m"])
                errors.append((w["flat_length_mm"] - true_mm) / true_mm)
    false_flags = sum(1 for key in flagged if key not in bad)
    healthy = sum(1 for w in wheels if (int(w["axle"]), w["rail"]) not in bad)
    return {"impact_flat_wheels": len(bad), "impact_detected": detected,
            "impact_healthy_wheels": healthy, "impact_false_flags": false_flags,
            "impact_flat_length_rel_error": float(np.mean(errors)) if errors else None}


# --------------------------------------------------------------------------- helpers
def _window_peaks(ys, ts, T, half, polarity) -> K.WindowPeaks:
    peak = np.full(T.shape, np.nan)
    when = np.full(T.shape, np.nan)
    for k in range(T.shape[0]):
        wp = K.window_peaks(ys[k][None, :], ts[k], T[k:k + 1], half, polarity[k:k + 1])
        peak[k], when[k] = wp.peak[0], wp.time_s[0]
    return K.WindowPeaks(peak, when)


def _residuals(sigs, ys, speed: float, highpass_m: float) -> tuple[list[np.ndarray], np.ndarray]:
    """Every sensor's signal high-passed at ``speed / highpass_m`` (the quasi-static response
    removed), and (n_sensors,) the robust noise level of each high-passed signal."""
    r = []
    sigma = np.full(len(sigs), np.nan)
    for k, (s, y) in enumerate(zip(sigs, ys)):
        fc = min(speed / highpass_m, 0.4 * float(s.fs))
        r.append(K.highpass(y, float(s.fs), fc))
        sigma[k] = K.noise_sigma(r[-1])
    return r, sigma


def _lone_spikes(resid, ts, T, half, gains, W, rail_idx, sigma, speed: float, c: ImpactConfig,
                 spiky):
    """Per sensor the residual samples that are electrical spikes, and the spiky sensors
    (K.lone_spikes), with every residual in units of the static load of its rail's median
    wheel; a sensor's wheel windows are its crossing times ± ``half``."""
    inside = []
    for k, t in enumerate(ts):
        m = np.zeros(len(t), bool)
        for ti, h in zip(T[k], half):
            if np.isfinite(ti):
                m[np.searchsorted(t, ti - h):np.searchsorted(t, ti + h, side="right")] = True
        inside.append(m)
    with np.errstate(invalid="ignore", divide="ignore"):
        w_med = np.array([np.nanmedian(W[r]) if np.isfinite(W[r]).any() else np.nan
                          for r in (0, 1)])
        scale = gains * w_med[rail_idx]
        scale = np.where(np.isfinite(scale) & (scale > 0), scale, np.nan)
        U = [r / scale[k] for k, r in enumerate(resid)]
        unit_sigma = sigma / scale
    # the high-pass rings for about two periods of its cut frequency around a large spike
    return K.lone_spikes(U, ts, c.noise_z * unit_sigma, c.spike_corr_z * unit_sigma,
                         SPIKE_TOL_S, c.spike_fraction, 2.0 * c.highpass_m / speed, inside,
                         spiky)


def _rail_pairs(x: np.ndarray, rail_idx: np.ndarray) -> list[tuple[int, int]]:
    """(left row, right row) of every sensor position instrumented on both rails."""
    pairs = []
    for k in np.flatnonzero(rail_idx == 0):
        m = np.flatnonzero((rail_idx == 1) & (np.abs(x - x[k]) < 1e-6))
        if m.size:
            pairs.append((int(k), int(m[0])))
    return pairs


def _polarity(y: np.ndarray, t: np.ndarray, T_row: np.ndarray) -> float:
    """Sign of a wheel load in the signal: the median sample at the crossing times."""
    ok = np.isfinite(T_row)
    if not ok.any() or len(t) == 0:
        return 1.0
    idx = np.clip(np.searchsorted(t, T_row[ok]), 0, len(t) - 1)
    v = np.nanmedian(y[idx]) if np.isfinite(y[idx]).any() else 0.0
    return -1.0 if v < 0 else 1.0


def _axle_positions(wim: Mapping[str, Any], T: np.ndarray, speed: float, n_ax: int) -> np.ndarray:
    """Axle positions behind axle 1 (m): WIM's refined kinematics, else crossing times × speed."""
    kin = ((wim.get("basis") or {}).get("kinematics") or {}) if isinstance(wim.get("basis"), dict) else {}
    x = kin.get("axle_positions_m")
    if x is not None and len(x) == n_ax:
        return np.asarray(x, dtype=np.float64)
    d = T - T[:, :1]
    with np.errstate(invalid="ignore"):
        med = np.nanmedian(d, axis=0) if np.isfinite(d).any() else np.zeros(n_ax)
    return np.nan_to_num(med) * speed


def _limits(c: ImpactConfig) -> dict[str, Any]:
    return {"dynamic_factor_limit": c.dynamic_factor_limit, "peak_limit_kN": c.peak_limit_kN,
            "detector": c.detector, "increment_limit": c.increment_limit,
            "swing_limit": c.swing_limit, "residual_window_m": c.residual_window_m}


def _empty_result(c: ImpactConfig) -> AnalyzerResult:
    z = np.zeros(0)
    est: dict[str, Any] = {}
    for r in RAILS:
        for k in ("dynamic_factor", "peak_N", "flat_length_m", "repetition_m", "dynamic_increment",
                  "swing", "dip"):
            est[f"{k}/{r}"] = z.copy()
        est[f"flag/{r}"] = np.zeros(0, np.int64)
    est.update({"impacts": [], "sensor_gains": {}, "limits": _limits(c), "spike_samples": {}})
    return AnalyzerResult(estimates=est, summary={"wheels": []})


def _scalar(v: Any) -> float:
    if v is None:
        return float("nan")
    a = np.asarray(v, dtype=np.float64).ravel()
    return float(a[0]) if a.size else float("nan")


def _round(v: float, nd: int) -> float | None:
    v = float(v)
    return round(v, nd) if math.isfinite(v) else None
