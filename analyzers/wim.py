"""Weigh-in-motion analyzer plugin ``wim`` (thesis ch. 5): wheel loads, mass, CoG, flags.

Inputs: the passage's signals (load cells, strain gauges, FBGs; both rails) and the FDA
estimates (``axle_times_s/<sensor>``, ``speed_mps``, ``acceleration_mps2``, ``direction``,
``vehicles``). The axle trajectories are re-fitted from the FDA crossing times with a
constant acceleration (:func:`~railrec.analyzers.wim_kernels.fit_kinematics`); every basis
function is placed where its axle is at each sample, then passed through the measurement
chain's low-pass, and the stacked least-squares problem over all sensors and both rails
(with cross-rail coupling) gives the wheel loads.

Estimates (``/estimates/wim/...``):

* ``wheel_loads_N/left``, ``wheel_loads_N/right`` — (n_axles,) N, rails track-fixed
* ``axle_loads_N`` — (n_axles,) N
* ``vehicles`` — JSON list: first_axle, axle_count, mass_t, cog_m {x, y} (SPEC conventions),
  left_right_ratio, left_right_difference, front_rear_ratio
* ``axle_left_right_difference`` — (n_axles,) ``(L - R) / ((L + R) / 2)``
* ``condition_number`` — of the column-scaled load block of the design matrix
* ``residual_rms`` — rms residual over rms signal (dimensionless)
* ``flags`` — JSON list of ``{"code", "message", ...}``: ``unbalance``, ``vehicle_unbalance``,
  ``axle_overload``, ``bogie_ratio``, ``ill_conditioned``, ``poor_fit``, ``basis_mismatch``
* ``basis`` — JSON: method, speed, digest of the basis used

The summary is the ``wim`` section of the report (SPEC.md "Report") plus ``flags`` and
``condition_number``.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Literal, Mapping, get_args

import numpy as np

from railrec.jsonutil import to_jsonable
from railrec.analysis import Analyzer, AnalyzerResult
from railrec.analyzers import wim_kernels as K
from railrec.analyzers.wim_basis import (
    Basis,
    BasisCache,
    BasisProvider,
    SensorGeometry,
    chain_lowpass_hz,
    default_cache_dir,
    model_shift,
    shared_cache,
)
from railrec.errors import AnalyzerError
from railrec.passage import Passage

logger = logging.getLogger("railrec")

Method = Literal["auto", "dynamic", "quasi_static"]
Solver = Literal["qr", "lstsq"]
AccSelection = Literal["bic", "always"]
USABLE_KINDS = ("load_cell", "strain_gauge", "fbg")


@dataclass(frozen=True)
class WIMConfig:
    """Configuration of the WIM analyzer.

    Parameters
    ----------
    method : str — basis functions: ``auto`` (quasi-static up to
        ``quasi_static_max_speed_mps``, dynamic above), ``dynamic`` or ``quasi_static``
    quasi_static_max_speed_mps : float — m/s, see ``method``
    speed_bucket_ratio : float — ratio between neighbouring dynamic-basis speeds (> 1)
    basis_half_width_m : float — m of track either side of a sensor covered by a basis
    basis_step_m : float — basis grid step in m
    lowpass_hz : float or None — cut frequency f_n of the measurement chain in Hz (zero-phase
        Butterworth); None = read it from the passage info (simulated passages), 0 = no filter
    lowpass_order : int — Butterworth design order (applied forward and backward)
    fit_acceleration : bool — fit a constant acceleration to the FDA crossing times
    refine_timing : bool — refine the axle positions (and speed) jointly with the loads by
        Gauss–Newton on the WIM residual (FDA crossing times can be biased by centimetres);
        False = the thesis (positions from the crossing times only)
    refine_passes : int — refinement passes at most; after each pass the per-axle bases are
        rebuilt at the refined axle speeds (the filtered and the dynamic basis depend on speed)
    acceleration_selection : str — with ``fit_acceleration``: ``bic`` (default) keeps the fitted
        acceleration only if it lowers the WIM residual by more than the Bayesian information
        criterion asks for one parameter (else the constant-speed trajectory; a short layout
        hardly sees an acceleration, and fitting an insignificant one costs CoG-x accuracy
        in noise); ``always`` keeps it
    basis_speed_rtol : float — stop the passes when the axle speeds the bases were built for
        agree with the refined ones to this relative tolerance (within a pass the speed
        dependence of the filtered basis is modelled to first order, so the model error of a
        relative speed change δ is O(δ²): 2e-3 leaves ~1e-5)
    refine_step_m : float — the refinement runs on samples decimated to about this spacing of
        travel (m); the final solve always uses every sample
    decimate : bool — solve on anti-alias filtered, decimated samples: signal and design matrix
        pass through the same zero-phase Butterworth (cut at fs_dec/2.5) before decimation, so
        the model stays exact and only out-of-band noise is discarded (much faster)
    prefilter_basis : bool — filter the basis once per axle on a grid of step v_i/fs (exact at
        constant speed, fast); False = filter every design-matrix column in time (reference)
    min_wavelength_m : float — shortest wavelength of travel kept by the decimation (m); the kept
        band is ``min(f_n, v / min_wavelength_m)``
    offsets : bool — fit a zero-load offset per sensor
    solver : str — ``qr`` (Householder QR) or ``lstsq`` (SVD); never normal equations
    contact_distance_m : float — lateral distance s between wheel contact points in m
    gravity_mps2 : float — local gravity in m/s² (mass = Σ wheel loads / g; the simulator uses 9.81)
    unbalance_limit : float — flag a wheelset / vehicle whose ``|L − R| / ((L + R)/2)`` exceeds it
    axle_load_limit_kN : float or None — flag axles heavier than this (kN); None = off
    bogie_ratio_limit : float or None — flag vehicles with ``|front/rear − 1|`` above it
    condition_limit : float — flag ``ill_conditioned`` above this condition number
    residual_limit : float — flag ``poor_fit`` above this relative rms residual
    consist : tuple of int or None — axle counts per vehicle (``--set wim.consist=4,2,4``);
        None = the vehicles FDA identified
    calibration : str or None — calibration TOML (``railrec calibrate``)
    cache_dir : str or None — basis cache directory; None = ``$XDG_CACHE_HOME/railrec/wim-basis``;
        ``""`` = memory only
    """

    method: Method = "dynamic"
    quasi_static_max_speed_mps: float = 5.0
    speed_bucket_ratio: float = 1.05
    basis_half_width_m: float = 8.0
    basis_step_m: float = 0.005
    lowpass_hz: float | None = None
    lowpass_order: int = 4
    fit_acceleration: bool = True
    refine_timing: bool = True
    refine_step_m: float = 0.05
    refine_passes: int = 4
    acceleration_selection: AccSelection = "bic"
    basis_speed_rtol: float = 2e-3
    decimate: bool = True
    prefilter_basis: bool = True
    min_wavelength_m: float = 0.15
    offsets: bool = True
    solver: Solver = "qr"
    contact_distance_m: float = 1.5
    gravity_mps2: float = 9.81
    unbalance_limit: float = 0.05
    axle_load_limit_kN: float | None = 220.65
    bogie_ratio_limit: float | None = None
    condition_limit: float = 1e3
    residual_limit: float = 0.25
    consist: tuple[int, ...] | None = None
    calibration: str | None = None
    cache_dir: str | None = None

    def __post_init__(self) -> None:
        if self.method not in get_args(Method):
            raise ValueError(f"method={self.method!r} must be one of {get_args(Method)}")
        if self.solver not in get_args(Solver):
            raise ValueError(f"solver={self.solver!r} must be one of {get_args(Solver)}")
        if not (self.speed_bucket_ratio > 1.0):
            raise ValueError(f"speed_bucket_ratio={self.speed_bucket_ratio!r} must be > 1")
        if not (self.basis_half_width_m > 0 and self.basis_step_m > 0):
            raise ValueError("basis_half_width_m and basis_step_m must be > 0")
        if self.lowpass_hz is not None and self.lowpass_hz < 0:
            raise ValueError(f"lowpass_hz={self.lowpass_hz!r} must be >= 0")
        if not (self.min_wavelength_m > 0):
            raise ValueError(f"min_wavelength_m={self.min_wavelength_m!r} must be > 0")
        if self.acceleration_selection not in get_args(AccSelection):
            raise ValueError(f"acceleration_selection={self.acceleration_selection!r} must be one "
                             f"of {get_args(AccSelection)}")
        if not (self.refine_passes >= 1):
            raise ValueError(f"refine_passes={self.refine_passes!r} must be >= 1")
        if not (self.basis_speed_rtol > 0):
            raise ValueError(f"basis_speed_rtol={self.basis_speed_rtol!r} must be > 0")
        if not (self.refine_step_m > 0):
            raise ValueError(f"refine_step_m={self.refine_step_m!r} must be > 0")
        if not (self.contact_distance_m > 0):
            raise ValueError(f"contact_distance_m={self.contact_distance_m!r} must be > 0")
        if not (9.7 < self.gravity_mps2 < 9.9):
            raise ValueError(f"gravity_mps2={self.gravity_mps2!r} must be in (9.7, 9.9) m/s²")
        if not (self.unbalance_limit >= 0):
            raise ValueError(f"unbalance_limit={self.unbalance_limit!r} must be >= 0")
        if self.consist is not None:
            c = tuple(int(n) for n in self.consist)
            if not c or any(n < 1 for n in c):
                raise ValueError(f"consist={self.consist!r} must list axle counts >= 1")
            object.__setattr__(self, "consist", c)


from railrec.analysis import CatalogColumn  # noqa: E402 - the output hooks' column type


class WIM(Analyzer):
    """Weigh-in-motion: wheel loads, axle loads, vehicle mass and CoG (thesis ch. 5)."""

    name = "wim"
    version = "1.1.0"
    requires = ("fda",)
    kinds = USABLE_KINDS
    Config = WIMConfig

    # -- outputs (railrec.analysis.Analyzer hooks; the code is in wim_report / wim_view)
    from railrec.analyzers.wim_report import SCHEMA as report_schema  # noqa: E402
    report_order = 30
    catalog_columns = {
        "vehicle_count": CatalogColumn("INTEGER", 1, None, "vehicles of the train"),
        "total_mass_t": CatalogColumn("REAL", 1, None, "train mass (t)"),
        "max_wheel_load_kN": CatalogColumn("REAL", 1, None, "largest wheel load (kN)"),
    }

    @classmethod
    def report_lines(cls, section: Mapping[str, Any]) -> list[str]:
        # lazy: plugin contract: an output hook's code loads when the hook runs
        from railrec.analyzers.wim_report import report_lines

        return report_lines(cls.name, section)

    @classmethod
    def catalog_values(cls, summary: Mapping[str, Any]) -> dict[str, Any]:
        # lazy: plugin contract: an output hook's code loads when the hook runs
        from railrec.analyzers.wim_report import catalog_values

        return catalog_values(summary)

    @classmethod
    def flag_help(cls, code: str) -> str | None:
        # lazy: plugin contract: an output hook's code loads when the hook runs
        from railrec.analyzers.wim_report import flag_help

        return flag_help(code)

    @classmethod
    def viewer_panels(cls, panel: Any, estimates: Mapping[str, Any]) -> list[Any]:
        # lazy: plugin contract: an output hook's code loads when the hook runs
        from railrec.analyzers.wim_view import viewer_panels  # rerun only when viewing

        return viewer_panels(panel, estimates)

    @classmethod
    def campaign_metrics(cls, summary: Mapping[str, Any], estimates: Mapping[str, Any],
                         truth: Mapping[str, Any]) -> dict[str, Any]:
        """Wheel-load, mass and CoG errors (analyzers/campaign_metrics.py)."""
        # lazy: plugin contract: an output hook's code loads when the hook runs
        from railrec.analyzers.campaign_metrics import weighing_metrics

        return weighing_metrics(summary, truth)

    def __init__(self, config: WIMConfig | None = None, **overrides: Any):
        super().__init__(config, **overrides)
        c = self.config
        self._calibration = None
        if c.calibration:
            # lazy: start-up (railrec.analyzers.wim_calibration)
            from railrec.analyzers.wim_calibration import load_calibration

            self._calibration = load_calibration(c.calibration)
        if c.cache_dir is None:
            cache = shared_cache(default_cache_dir())
        elif c.cache_dir == "":
            cache = shared_cache(None)
        else:
            cache = shared_cache(Path(c.cache_dir))
        self.provider = BasisProvider(method=c.method,
                                      quasi_static_max_speed_mps=c.quasi_static_max_speed_mps,
                                      bucket_ratio=c.speed_bucket_ratio,
                                      half_width_m=c.basis_half_width_m, dxi=c.basis_step_m,
                                      cache=cache)
        self._basis_override: Basis | None = None
        self.last_refinement: dict | None = None
        self.last_decimation = 1

    # ------------------------------------------------------------------ hooks for tests/bench
    def use_basis(self, basis: Basis | None) -> "WIM":
        """Use a fixed basis (synthetic tests) instead of simulator bases."""
        self._basis_override = basis
        return self

    @property
    def cache(self) -> BasisCache:
        return self.provider.cache

    # ------------------------------------------------------------------ run
    def run(self, passage: Passage, upstream: Mapping[str, Mapping[str, Any]]) -> AnalyzerResult:
        fda = upstream.get("fda")
        if fda is None:
            raise AnalyzerError("wim needs the fda estimates")
        summary = fda.get("summary") or {}
        if int(_scalar(summary.get("axle_count", fda.get("axle_count", -1)))) == 0:
            res = _empty_result()  # a record without a train: no loads to report
            res.verdict = "failed"
            return res
        for key in ("direction", "speed_mps"):
            value = fda.get(key)
            v = _scalar(summary.get(key) if value is None else value)
            if not np.isfinite(v) or v == 0:
                raise AnalyzerError(f"wim: fda gave no {key.split('_')[0]} for this passage "
                                    "(WIM needs sensors at two or more distinct positions)")
        why = not_weighable_reason(fda.get("speed_profile") or summary.get("speed_profile"))
        if why is None and summary.get("standing_s"):
            why = "the train stood on the site (fda standing_s)"
        if why is None and summary.get("speed_halves_change"):
            why = (f"the speed changed by {100 * float(summary['speed_halves_change']):.0f} % "
                   "over the passage and fda's axle count is uncertain")
        if why is None and summary.get("axle_speed_spread"):
            why = ("fda's per-axle speeds do not fit one motion (spread "
                   f"{100 * float(summary['axle_speed_spread']):.0f} %): the axle count is uncertain")
        if why is None and summary.get("position_axle_counts"):
            why = ("the axle count is uncertain with this speed profile (fda positions see "
                   f"{summary['position_axle_counts']} axles)")
        if why is not None:
            return _not_weighable_result(why)
        prep = self.prepare(passage, fda)
        sol, kin, basis = self.solve(prep)
        res = self.results(prep, sol, kin, basis, fda)
        # lazy: start-up (railrec.health)
        from railrec.health import few_sensors

        used = [s.sensor.position_m for s in passage.signals if s.sensor.kind in USABLE_KINDS]
        if few_sensors(passage, USABLE_KINDS, used):
            res.quality.append("few_sensors")
        return res

    def prepare(self, passage: Passage, fda: Mapping[str, Any]) -> dict[str, Any]:
        """Gather signals, geometry and FDA timing into plain arrays."""
        c = self.config
        sigs = [s for s in passage.signals if s.sensor.kind in USABLE_KINDS]
        if not sigs:
            raise AnalyzerError("wim: no load cell, strain gauge or FBG signal in the passage")
        fs_set = {s.fs for s in sigs}
        if len(fs_set) != 1:
            raise AnalyzerError(f"wim: signals have different sampling rates {sorted(fs_set)}")
        fs = fs_set.pop()
        t_first = min(s.t0_ns for s in passage.signals)
        starts = [(s.t0_ns - t_first) / 1e9 for s in sigs]
        # common time window
        t_lo = max(starts)
        t_hi = min(st + len(s.samples) / fs for st, s in zip(starts, sigs))
        i0 = [int(round((t_lo - st) * fs)) for st in starts]
        n = int(np.floor((t_hi - t_lo) * fs + 1e-6))
        if n < 8:
            raise AnalyzerError("wim: signals do not overlap in time")
        X = np.stack([s.samples[a:a + n] for s, a in zip(sigs, i0)])
        t = t_lo + np.arange(n) / fs
        direction = int(np.sign(_scalar(fda.get("direction", 1)))) or 1
        geoms = [SensorGeometry.from_sensor(s.sensor) for s in sigs]
        u = np.array([direction * g.position_m for g in geoms])
        summary = fda.get("summary") or {}
        n_ax = _axle_count(fda, summary, [g.id for g in geoms])
        T = np.full((len(geoms), n_ax), np.nan)
        for k, g in enumerate(geoms):
            at = fda.get(f"axle_times_s/{g.id}")
            if at is None:
                at = (summary.get("axle_times_s") or {}).get(g.id)
            if at is None:
                continue
            at = np.asarray(at, float).ravel()
            m = min(len(at), n_ax)
            T[k, :m] = at[:m]
        if not np.isfinite(T).any():
            raise AnalyzerError("wim: fda estimates hold no axle crossing times")
        speed = abs(_scalar(fda.get("speed_mps", summary.get("speed_mps", np.nan))))
        acc = _scalar(fda.get("acceleration_mps2", 0.0))
        if not np.isfinite(acc):
            acc = 0.0
        if c.consist is not None:
            if sum(c.consist) != n_ax:
                raise AnalyzerError(f"wim.consist={list(c.consist)} has {sum(c.consist)} axles "
                                    f"but fda found {n_ax}")
            vehicles = []
            first = 1
            for cnt in c.consist:
                vehicles.append({"first_axle": first, "axle_count": cnt})
                first += cnt
        else:
            vehicles = _vehicles(fda, summary, n_ax)
        lowpass = c.lowpass_hz
        if lowpass is None:
            lowpass = chain_lowpass_hz(passage)
        track = dict(passage.station.track or {})
        if abs(passage.station.sleeper_pitch_m - 0.6) > 1e-12 and "pitch" not in track:
            track["pitch"] = passage.station.sleeper_pitch_m
        shift = model_shift(passage.station.sleeper_origin_m, passage.station.sleeper_pitch_m)
        gains = np.ones(len(geoms))
        if self._calibration is not None:
            cal = self._calibration
            if cal.station and cal.station != passage.station.name:
                logger.warning("wim: calibration is for station %r, passage is from %r",
                               cal.station, passage.station.name)
            track.update(cal.track)
            gains = np.array([cal.gains.get(g.id, 1.0) for g in geoms])
        return {"X": X, "t": t, "fs": fs, "geoms": geoms, "u": u, "T": T, "speed": speed,
                "acc": acc, "direction": direction, "vehicles": vehicles, "lowpass": lowpass,
                "track": track, "gains": gains, "shift": shift}

    def get_basis(self, geoms: list[SensorGeometry], track: Mapping[str, Any], direction: int,
                  speed: float, gains: np.ndarray, shift: float = 0.0) -> Basis:
        """The (cached) basis for these sensors at ``speed`` with calibration gains applied."""
        if self._basis_override is not None:
            b = self._basis_override.select([g.id for g in geoms])
        else:
            b = self.provider.basis(geoms, track, direction, speed, shift)
        if np.any(gains != 1.0):
            b = b.scaled(gains)
        return b

    def design(self, prep: Mapping[str, Any]) -> dict[str, Any]:
        """Kinematics (refined), basis, filtered and decimated design matrix and signals.

        Returns a dict with ``A`` (n_rows, 2 n_axles), ``X`` (n_sensors, n) signals matching
        its rows, ``kin``, ``basis``, ``weights`` (per sensor) and ``n_sensors``.
        """
        c = self.config
        try:
            kin = K.fit_kinematics(prep["T"], prep["u"], speed_hint=prep["speed"],
                                   acceleration_hint=prep["acc"],
                                   fit_acceleration=c.fit_acceleration)
        except ValueError as err:
            raise AnalyzerError(f"wim: cannot fit axle kinematics: {err}") from None
        t = prep["t"]
        v_mid = float(kin.speed_at(0.5 * (t[0] + t[-1])))
        basis = self.get_basis(prep["geoms"], prep["track"], prep["direction"], max(v_mid, 0.5),
                               prep["gains"], prep.get("shift", 0.0))
        n_s = len(prep["geoms"])
        X = prep["X"]
        fs = prep["fs"]
        peaks = np.array([np.max(np.abs(basis.values[k, 0 if g.rail == "left" else 1]))
                          for k, g in enumerate(prep["geoms"])])
        peaks[peaks == 0] = 1.0
        self.last_refinement = None
        sos = chain_sos(prep["lowpass"], fs, c.lowpass_order)
        q = decimation_factor(fs, prep["lowpass"], v_mid, c.min_wavelength_m) if c.decimate else 1
        f_cut = [f for f in (prep["lowpass"], fs / (2.5 * q) if q > 1 else None) if f]
        pad_s = 5.0 / min(f_cut) if f_cut else 0.0  # filtfilt impulse response has died out
        if q > 1:
            # lazy: start-up (scipy.signal)
            from scipy.signal import sosfiltfilt

            sos_aa = _butter_sos(fs / (2.5 * q), fs, 4).copy()
            sos = sos_aa if sos is None else np.vstack([sos, sos_aa])
            X = np.ascontiguousarray(sosfiltfilt(sos_aa, X, axis=1)[:, ::q])
            t = t[::q]
        self.last_decimation = q
        n_pos = len(np.unique(np.round(prep["u"], 6)))
        w = 1.0 / peaks
        if c.prefilter_basis:
            u_mid = float(np.mean(prep["u"]))
            speeds = _axle_speeds(kin, u_mid)
            bases = K.axle_bases(basis.values, basis.xi0, basis.dxi, speeds, fs, sos, pad_s,
                                 c.basis_speed_rtol)
            if c.refine_timing:
                kin, basis, bases = self._refine_prefiltered(
                    prep, kin, basis, bases, t, X, w, sos, pad_s, n_pos)
            A, _ = K.design_matrix_axles(kin, t, prep["u"], bases, u_ref=u_mid)
        else:
            # reference path: filter every design-matrix column at the full rate
            tf = prep["t"]
            if c.refine_timing:
                qr_ = max(1, int(fs * c.refine_step_m / max(v_mid, 0.5)))
                if prep["lowpass"]:
                    qr_ = max(1, min(qr_, int(fs / (8.0 * prep["lowpass"]))))
                sos_d = chain_sos(prep["lowpass"], fs / qr_, c.lowpass_order)
                try:
                    kin, info = K.refine_kinematics(
                        kin, tf[::qr_], np.ascontiguousarray(prep["X"][:, ::qr_]).reshape(-1),
                        prep["u"], basis.xi0, basis.dxi, basis.values, sos=sos_d, row_weights=w,
                        offsets=c.offsets, fit_speed=n_pos >= 2,
                        fit_acc=c.fit_acceleration and n_pos >= 2)
                    self.last_refinement = info
                except (ValueError, np.linalg.LinAlgError) as err:
                    logger.warning("wim: timing refinement failed (%s); using FDA timing", err)
            A = K.design_matrix(kin, tf, prep["u"], basis.xi0, basis.dxi, basis.values)
            A = K.apply_chain_filter(A, n_s, sos)
            if q > 1:
                A = np.ascontiguousarray(A.reshape(n_s, len(tf), -1)[:, ::q])
                A = A.reshape(-1, A.shape[-1])
        return {"A": A, "X": X, "kin": kin, "basis": basis, "weights": 1.0 / peaks,
                "n_sensors": n_s}

    def _refine_prefiltered(self, prep: Mapping[str, Any], kin: K.Kinematics, basis: Basis,
                            bases: list[K.AxleBasis], t: np.ndarray, X: np.ndarray,
                            w: np.ndarray, sos: np.ndarray | None, pad_s: float,
                            n_pos: int) -> tuple[K.Kinematics, Basis, list[K.AxleBasis]]:
        """Timing refinement with the per-axle bases rebuilt at the refined speeds.

        The filtered basis of an axle depends on its speed (the chain low-pass acts in time),
        and so does the dynamic basis. With noisy FDA speeds (errors of 1–2 % at f_n 10 Hz,
        40 m/s, SNR 20 dB) a basis built at the FDA speed is the wrong shape for the refined
        trajectory. Within a pass the speed dependence is modelled to first order
        (:func:`~railrec.analyzers.wim_kernels.design_matrix_axles` with ``u_ref``); between
        passes the bases are rebuilt until the axle speeds they were built for agree with the
        refined ones to ``basis_speed_rtol`` (at most ``refine_passes`` passes).

        With ``acceleration_selection="bic"`` the constant-speed trajectory (``a = 0``) is
        refined as well and kept unless the fitted acceleration lowers the residual by more
        than the Bayesian information criterion asks for one more parameter,
        ``N ln(RSS_0 / RSS_a) > ln N`` (N residual samples, RSS the residual sum of squares).
        The refinement is rejected (``basis_mismatch``) if an axle moved by more than 0.5 m
        from the FDA kinematics where it crosses the middle of the layout.
        """
        c = self.config
        kin0, basis0, bases0 = kin, basis, bases
        fit_acc = c.fit_acceleration and n_pos >= 2
        try:
            kin, basis, bases, info = self._refine_passes(prep, kin, basis, bases, t, X, w, sos,
                                                          pad_s, n_pos >= 2, fit_acc)
            if fit_acc and c.acceleration_selection == "bic":
                u_mid = float(np.mean(prep["u"]))
                tc = kin.crossing_times(u_mid)
                vc = float(np.mean(_axle_speeds(kin, u_mid)))
                kin_c = K.Kinematics(v0=vc, a=0.0, offsets=u_mid - vc * tc, rms_s=kin.rms_s)
                kc, bc_, bsc, infc = self._refine_passes(prep, kin_c, basis, bases, t, X, w, sos,
                                                         pad_s, True, False)
                n_rows = X.size
                ra, rc = info["residual"], infc["residual"]
                keep_a = rc > 0 and ra > 0 and n_rows * 2.0 * np.log(rc / ra) > np.log(n_rows)
                if not keep_a:
                    kin, basis, bases = kc, bc_, bsc
                    infc["iterations"] += info["iterations"]
                    info = infc
                info["acceleration_kept"] = bool(keep_a)
        except (ValueError, np.linalg.LinAlgError) as err:
            logger.warning("wim: timing refinement failed (%s); using FDA timing", err)
            self.last_refinement = None
            return kin0, basis0, bases0
        u_mid = float(np.mean(prep["u"]))
        t_c = kin0.crossing_times(u_mid)
        moved = np.diagonal(kin.position(t_c)) - u_mid  # m, where each axle crosses u_mid
        rejected = bool(np.any(np.abs(moved) > 0.5))
        info = {**info, "offset_change_m": (kin.offsets - kin0.offsets).tolist(),
                "position_change_m": moved.tolist(),
                "v0_change_mps": kin.v0 - kin0.v0, "a_change_mps2": kin.a - kin0.a,
                "rejected": rejected}
        self.last_refinement = info
        if rejected:
            return kin0, basis0, bases0
        return kin, basis, bases

    def _refine_passes(self, prep: Mapping[str, Any], kin: K.Kinematics, basis: Basis,
                       bases: list[K.AxleBasis], t: np.ndarray, X: np.ndarray, w: np.ndarray,
                       sos: np.ndarray | None, pad_s: float, fit_speed: bool, fit_acc: bool
                       ) -> tuple[K.Kinematics, Basis, list[K.AxleBasis], dict[str, Any]]:
        """Refinement passes with bases rebuilt at the refined speeds (see above)."""
        c = self.config
        u_mid = float(np.mean(prep["u"]))
        total_it = 0
        info: dict[str, Any] = {}
        passes = 0
        for passes in range(1, c.refine_passes + 1):
            kin, _, info = K.refine_kinematics_axles(
                kin, t, X.reshape(-1), prep["u"], bases, row_weights=w, offsets=c.offsets,
                fit_speed=fit_speed, fit_acc=fit_acc, max_total_m=np.inf, u_ref=u_mid)
            total_it += int(info["iterations"])
            speeds = _axle_speeds(kin, u_mid)
            built = np.array([b.speed for b in bases[:kin.n_axles]])
            if not np.all(np.isfinite(built)) \
                    or np.max(np.abs(speeds / built - 1.0)) <= c.basis_speed_rtol \
                    or passes == c.refine_passes:
                break
            v_mid = float(kin.speed_at(0.5 * (prep["t"][0] + prep["t"][-1])))
            basis = self.get_basis(prep["geoms"], prep["track"], prep["direction"],
                                   max(v_mid, 0.5), prep["gains"], prep.get("shift", 0.0))
            bases = K.axle_bases(basis.values, basis.xi0, basis.dxi, speeds, fs=prep["fs"],
                                 sos=sos, pad_s=pad_s, speed_rtol=c.basis_speed_rtol)
        return kin, basis, bases, {**info, "iterations": total_it, "passes": passes}

    def solve(self, prep: Mapping[str, Any]) -> tuple[K.LoadSolution, K.Kinematics, Basis]:
        """Kinematics, basis, design matrix, chain filter and least squares."""
        c = self.config
        d = self.design(prep)
        A, X, kin, basis, n_s = d["A"], d["X"], d["kin"], d["basis"], d["n_sensors"]
        peaks = 1.0 / d["weights"]
        try:
            sol = K.solve_loads(A, X.reshape(-1), n_s, kin.n_axles, row_weights=1.0 / peaks,
                                offsets=c.offsets, method=c.solver)
        except (ValueError, np.linalg.LinAlgError) as err:
            raise AnalyzerError(f"wim: least squares failed: {err}") from None
        return sol, kin, basis

    def results(self, prep: Mapping[str, Any], sol: K.LoadSolution, kin: K.Kinematics,
                basis: Basis, fda: Mapping[str, Any]) -> AnalyzerResult:
        c = self.config
        W = sol.wheel_loads
        axle = sol.axle_loads
        veh = K.vehicle_results(W, kin.axle_positions_m, prep["vehicles"], c.contact_distance_m,
                                c.gravity_mps2)
        diff = K.axle_unbalance(W)
        flags = make_flags(c, W, diff, veh, sol)
        if self.last_refinement is not None and self.last_refinement.get("rejected"):
            flags.append({"code": "basis_mismatch",
                          "message": "timing refinement rejected (axles would move > 0.5 m): "
                                     "the basis does not describe this site; calibrate it"})
        vehicles_est = [{
            "first_axle": v.first_axle, "axle_count": v.axle_count, "mass_t": v.mass_t,
            "cog_m": {"x": v.cog_x_m, "y": v.cog_y_m}, "left_right_ratio": v.left_right_ratio,
            "left_right_difference": v.left_right_difference,
            "front_rear_ratio": v.front_rear_ratio} for v in veh]
        estimates: dict[str, Any] = {
            "wheel_loads_N/left": W[0].copy(),
            "wheel_loads_N/right": W[1].copy(),
            "axle_loads_N": axle.copy(),
            "axle_left_right_difference": diff,
            "vehicles": _jsonable(vehicles_est),
            "condition_number": float(sol.condition_number),
            "residual_rms": float(sol.residual_rms),
            "flags": _jsonable(flags),
            "basis": {"method": basis.method, "speed_mps": _finite_or_none(basis.speed_mps),
                      "digest": basis.digest, "lowpass_hz": prep["lowpass"] or None,
                      "kinematics": {"v0_mps": kin.v0, "acceleration_mps2": kin.a,
                                     "timing_rms_s": _finite_or_none(kin.rms_s),
                                     "axle_positions_m": kin.axle_positions_m.tolist(),
                                     "refinement": self.last_refinement}},
        }
        if self._calibration is not None:
            estimates["calibration_digest"] = self._calibration.digest
        summary = {
            "wheel_loads_kN": {"left": _r(W[0] / 1e3, 4), "right": _r(W[1] / 1e3, 4)},
            "axle_loads_kN": _r(axle / 1e3, 4),
            "total_mass_t": round(float(axle.sum() / c.gravity_mps2 / 1e3), 5),
            "vehicles": [{"first_axle": v.first_axle, "axle_count": v.axle_count,
                          "mass_t": round(v.mass_t, 5),
                          "cog_m": {"x": round(v.cog_x_m, 5), "y": round(v.cog_y_m, 5)}}
                         for v in veh],
            "flags": [f["code"] for f in flags],
            "condition_number": round(float(sol.condition_number), 3),
        }
        return AnalyzerResult(estimates=estimates, summary=_jsonable(summary))


# --------------------------------------------------------------------------- helpers
def _empty_result() -> AnalyzerResult:
    """Estimates of a record without axles."""
    z = np.zeros(0)
    est = {"wheel_loads_N/left": z, "wheel_loads_N/right": z.copy(), "axle_loads_N": z.copy(),
           "axle_left_right_difference": z.copy(), "vehicles": [], "condition_number": None,
           "residual_rms": None, "flags": []}
    summary = {"wheel_loads_kN": {"left": [], "right": []}, "axle_loads_kN": [],
               "total_mass_t": None, "vehicles": [], "flags": [], "condition_number": None}
    return AnalyzerResult(estimates=est, summary=summary)


#: largest deviation of FDA's per-axle speeds from one constant acceleration (fraction of the
#: speed) that WIM's motion model (constant acceleration) is trusted with
PROFILE_TOLERANCE = 0.02


def not_weighable_reason(profile: Mapping[str, Any] | None) -> str | None:
    """Why a passage with a time-varying speed cannot be weighed, or None.

    WIM places every axle's basis function along a motion of constant acceleration fitted to
    FDA's crossing times. That holds for braking and accelerating trains (FDA's speed profile
    lies on one line), not for a train that stood on the site or whose speed profile bends:
    FDA's ``speed_profile`` (time, speed points of the axles) decides.
    """
    if not profile:
        return None
    if profile.get("stopped_axles") or profile.get("stops_between_s"):
        return "the train stopped on the site (speed profile with a stop)"
    t = np.asarray(profile.get("t_s") or [], float)
    v = np.asarray(profile.get("v_mps") or [], float)
    ok = np.isfinite(t) & np.isfinite(v)
    t, v = t[ok], v[ok]
    if len(t) >= 3 and np.ptp(t) > 0:
        coef = np.polyfit(t, v, 1)
        dev = float(np.max(np.abs(np.polyval(coef, t) - v) / np.maximum(v, 1e-9)))
        if dev > PROFILE_TOLERANCE:
            return (f"the speed does not follow one constant acceleration (per-axle speeds "
                    f"{100 * dev:.1f} % off the best line, limit {100 * PROFILE_TOLERANCE:g} %)")
    return None


def _not_weighable_result(why: str) -> AnalyzerResult:
    """A passage WIM refuses to weigh: no loads, the ``not_weighable`` flag and reason."""
    res = _empty_result()
    flag = {"code": "not_weighable", "message": why}
    res.estimates["flags"] = [flag]
    res.summary["flags"] = ["not_weighable"]
    res.summary["not_weighable"] = why
    res.quality = ["not_weighable"]
    res.verdict = "failed"
    return res


def _axle_speeds(kin: K.Kinematics, u: float) -> np.ndarray:
    """Speed of every axle when it passes the along-travel position ``u`` (m/s, >= 0.5)."""
    return np.maximum(np.asarray(kin.speed_at(kin.crossing_times(u)), float), 0.5)


def decimation_factor(fs: float, lowpass_hz: float | None, speed_mps: float,
                      min_wavelength_m: float) -> int:
    """Decimation keeping 5 samples per period of the highest frequency of interest.

    The band of interest is ``min(f_n, v / min_wavelength_m)`` Hz (the chain low-pass and the
    shortest wavelength of travel that matters for the basis functions).
    """
    f = max(speed_mps, 0.5) / min_wavelength_m
    if lowpass_hz:
        f = min(f, float(lowpass_hz))
    return max(1, int(fs // (5.0 * f)))


def chain_sos(lowpass_hz: float | None, fs: float, order: int) -> np.ndarray | None:
    """Second-order sections of the measurement chain's Butterworth low-pass (None = no filter)."""
    if not lowpass_hz:
        return None
    if not (0 < lowpass_hz < fs / 2):
        raise AnalyzerError(f"wim.lowpass_hz={lowpass_hz!r} must be in (0, fs/2={fs / 2:g}) Hz")
    return _butter_sos(float(lowpass_hz), float(fs), int(order)).copy()


@lru_cache(maxsize=64)
def _butter_sos(lowpass_hz: float, fs: float, order: int) -> np.ndarray:
    # lazy: start-up (scipy.signal)
    from scipy.signal import butter

    return butter(order, lowpass_hz, btype="low", fs=fs, output="sos")


def make_flags(c: WIMConfig, W: np.ndarray, diff: np.ndarray, veh: list[K.VehicleResult],
               sol: K.LoadSolution) -> list[dict[str, Any]]:
    """Flags for unbalance, overload, bogie ratio, conditioning and fit quality."""
    flags: list[dict[str, Any]] = []
    for i, d in enumerate(diff):
        if np.isfinite(d) and abs(d) > c.unbalance_limit:
            flags.append({"code": "unbalance", "axle": i + 1, "value": float(d),
                          "limit": c.unbalance_limit,
                          "message": f"axle {i + 1}: left/right difference {100 * d:+.1f} % "
                                     f"exceeds {100 * c.unbalance_limit:.1f} %"})
    if c.axle_load_limit_kN is not None:
        for i, a in enumerate(W.sum(axis=0) / 1e3):
            if a > c.axle_load_limit_kN:
                flags.append({"code": "axle_overload", "axle": i + 1, "value": float(a),
                              "limit": c.axle_load_limit_kN,
                              "message": f"axle {i + 1}: load {a:.1f} kN exceeds "
                                         f"{c.axle_load_limit_kN:g} kN"})
    for j, v in enumerate(veh, start=1):
        lrd = v.left_right_difference
        if np.isfinite(lrd) and abs(lrd) > c.unbalance_limit:
            flags.append({"code": "vehicle_unbalance", "vehicle": j,
                          "value": v.left_right_difference, "limit": c.unbalance_limit,
                          "message": f"vehicle {j}: left/right difference "
                                     f"{100 * v.left_right_difference:+.1f} %"})
        if c.bogie_ratio_limit is not None and np.isfinite(v.front_rear_ratio) \
                and abs(v.front_rear_ratio - 1) > c.bogie_ratio_limit:
            flags.append({"code": "bogie_ratio", "vehicle": j, "value": v.front_rear_ratio,
                          "limit": c.bogie_ratio_limit,
                          "message": f"vehicle {j}: front/rear ratio {v.front_rear_ratio:.3f}"})
    if not (sol.condition_number <= c.condition_limit):
        flags.append({"code": "ill_conditioned", "value": sol.condition_number,
                      "limit": c.condition_limit,
                      "message": f"condition number {sol.condition_number:.3g} exceeds "
                                 f"{c.condition_limit:g}"})
    if not (sol.residual_rms <= c.residual_limit):
        flags.append({"code": "poor_fit", "value": sol.residual_rms, "limit": c.residual_limit,
                      "message": f"relative rms residual {sol.residual_rms:.3g} exceeds "
                                 f"{c.residual_limit:g} (quasi-linearity or timing violated)"})
    return flags


def _scalar(v: Any) -> float:
    a = np.asarray(v, float).ravel()
    return float(a[0]) if a.size else float("nan")


def _axle_count(fda: Mapping[str, Any], summary: Mapping[str, Any], ids: list[str]) -> int:
    if "axle_count" in summary:
        return int(summary["axle_count"])
    if "axle_count" in fda:
        return int(_scalar(fda["axle_count"]))
    counts = [len(np.asarray(fda[f"axle_times_s/{i}"]).ravel()) for i in ids
              if f"axle_times_s/{i}" in fda]
    if not counts:
        raise AnalyzerError("wim: fda estimates hold no axle count or axle times")
    return max(counts)


def _vehicles(fda: Mapping[str, Any], summary: Mapping[str, Any], n_ax: int) -> list[dict]:
    v = fda.get("vehicles", summary.get("vehicles"))
    if isinstance(v, str):
        v = json.loads(v)
    if not v:
        return [{"first_axle": 1, "axle_count": n_ax}]
    out = [{"first_axle": int(x["first_axle"]), "axle_count": int(x["axle_count"])} for x in v]
    if out[-1]["first_axle"] + out[-1]["axle_count"] - 1 > n_ax:
        logger.warning("wim: fda vehicles exceed the axle count; using one vehicle")
        return [{"first_axle": 1, "axle_count": n_ax}]
    return out


def _r(a: np.ndarray, nd: int) -> list[float]:
    return [round(float(x), nd) for x in np.asarray(a).ravel()]


def _finite_or_none(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def _jsonable(v: Any) -> Any:
    return to_jsonable(v, nonfinite_to_none=True)
