"""WIM site calibration: fit the track model (and sensor gains) to reference passages.

A real site does not match the textbook track: pads, ballast and sensor gains differ. From
passages of reference vehicles with *known* static wheel loads (``KNOWN.toml``, SPEC.md
"Calibration") this module fits

* track parameters of the simulator model (default ``pad_k`` and the sleeper roll stiffness
  ``ballast_roll_k``; ``ballast_k`` and any other TrackParams field on request — the vertical
  response sees pads and ballast nearly in series, so fitting both costs ~4× more evaluations
  for little gain; fitted in log space with ``scipy.optimize.least_squares``), and
* one multiplicative gain per sensor (closed form inside every evaluation: variable projection),

by minimising the rms difference between the measured signals and the signals the WIM model
predicts for the known loads (the same design matrix, chain filter and weights as the analyzer).
The roll stiffness sets the cross-rail coupling, which is only identifiable when a reference
vehicle has a left/right unbalance: the fit warns when none has.

Calibration file (TOML, written by ``railrec calibrate``)::

    format = "railrec-wim-calibration"
    version = 1
    station = "site-a"
    [track]            # simulator TrackParams overrides used to build the bases
    pad_k = 1.26e8
    [gain]             # per-sensor factors on the basis functions
    s64l = 1.003
    [fit]              # diagnostics only (ignored when reading)
    ...

Its SHA-256 digest enters the WIM provenance (``railrec.analysis.Pipeline``).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from railrec.digest import bytes_digest
from railrec.errors import ConfigError
from railrec.options import (check_bool, check_choice, check_keys, check_number, check_string,
                             check_table, fail, read_toml)

logger = logging.getLogger("railrec")

#: track parameters that act only on the antisymmetric (left minus right) response of a
#: sleeper: they set how much of a load on one rail the other rail's sensors see (the cross-rail
#: coupling that separates the two rails' bases) and are invisible to balanced references
ROLL_PARAMETERS = ("ballast_roll_k", "ballast_roll_c", "sleeper_roll_inertia")
#: a reference "has a left/right unbalance" when an axle's known loads differ by this fraction
UNBALANCE_MIN = 0.02
#: a fitted track parameter counts as identified when its standard error is below this (log
#: scale, i.e. about this fraction of its value)
IDENTIFIED_SE = 0.10
#: fewest references for judging a calibration on held-out references (leave-one-out)
LOO_MIN_REFERENCES = 3

FORMAT = "railrec-wim-calibration"
VERSION = 1
DEFAULT_PARAMETERS = ("pad_k", "ballast_roll_k")
_TOP_KEYS = ("format", "version", "station", "track", "gain", "fit")


@dataclass(frozen=True)
class Calibration:
    """A site calibration.

    Parameters
    ----------
    station : str or None — station name it was fitted for
    track : dict — track-parameter overrides (TrackParams field -> value)
    gains : dict — sensor id -> multiplicative gain on its basis functions
    fit : dict — diagnostics of the fit (JSON-able)
    digest : str — SHA-256 (first 32 hex digits) of the file content
    """

    station: str | None
    track: dict[str, Any]
    gains: dict[str, float]
    fit: dict[str, Any] = field(default_factory=dict)
    digest: str = ""

    def to_toml(self) -> str:
        lines = [f"# railrec WIM calibration (railrec calibrate)",
                 f'format = "{FORMAT}"', f"version = {VERSION}"]
        if self.station is not None:
            lines.append(f"station = {_toml(self.station)}")
        lines += ["", "[track]"] + [f"{k} = {_toml(v)}" for k, v in sorted(self.track.items())]
        lines += ["", "[gain]"] + [f"{_key(k)} = {_toml(float(v))}" for k, v in self.gains.items()]
        if self.fit:
            lines += ["", "[fit]"] + [f"{_key(k)} = {_toml(v)}" for k, v in self.fit.items()
                                      if v is not None]
        return "\n".join(lines) + "\n"


def _key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() else _toml(k)


def _toml(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return '"nan"'
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    if isinstance(v, np.generic):
        return _toml(v.item())
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def file_digest(data: bytes) -> str:
    """Digest of a calibration file (same as ``railrec.analysis.Pipeline.calibration_digest``)."""
    return bytes_digest(data)  # railrec.digest: the one definition


def write_calibration(cal: Calibration, path: str | Path) -> str:
    """Write a calibration file atomically (temp file, fsync, rename); returns its digest."""
    # lazy: start-up (mcap.records)
    from railrec.mcapio import atomic_output

    data = cal.to_toml().encode()
    with atomic_output(Path(path)) as fh:
        fh.write(data)
    return file_digest(data)


def load_calibration(path: str | Path) -> Calibration:
    """Read and validate a calibration file.

    Raises
    ------
    ConfigError — missing/unreadable file, invalid TOML, unknown key or bad value (names the key)
    """
    p = Path(path)
    doc, data = read_toml(p, "calibration file")
    check_keys(doc, _TOP_KEYS, path=p)
    check_choice(doc.get("format"), "format", (FORMAT,), path=p)
    check_choice(doc.get("version"), "version", (VERSION,), path=p)
    track = check_table(doc.get("track", {}), "track", path=p)
    try:
        # lazy: optional dependency
        from railrec.simulate.params import TRACK_PARAMETER_NAMES
    except ImportError:  # pragma: no cover - simulator always installed with railrec
        TRACK_PARAMETER_NAMES = None
    for k, v in track.items():
        if TRACK_PARAMETER_NAMES is not None and k not in TRACK_PARAMETER_NAMES:
            check_keys(track, TRACK_PARAMETER_NAMES, where="track", path=p)
        if isinstance(v, bool) or not isinstance(v, (int, float, str)):
            fail(f"track.{k}", f"{v!r} is not a number", "a number", path=p)
    gains = check_table(doc.get("gain", {}), "gain", path=p)
    for k, v in gains.items():
        check_number(v, f"gain.{k}", lo=0.0, path=p)
    station = doc.get("station")
    if station is not None:
        check_string(station, "station", path=p)
    return Calibration(station=station, track=dict(track), gains={k: float(v) for k, v in gains.items()},
                       fit=dict(doc.get("fit", {})), digest=file_digest(data))


# --------------------------------------------------------------------------- KNOWN.toml
@dataclass(frozen=True)
class Reference:
    """One reference passage: file and known static wheel loads in N (axles in passage order)."""

    file: Path
    left_N: np.ndarray
    right_N: np.ndarray

    @property
    def loads(self) -> np.ndarray:
        """(2, n_axles) N, row 0 left."""
        return np.vstack([self.left_N, self.right_N])


def load_known(path: str | Path) -> tuple[list[Reference], dict[str, Any]]:
    """Read ``KNOWN.toml``: ``[[reference]]`` tables with ``file``, ``left_kN``, ``right_kN``.

    Optional top-level keys: ``parameters`` (list of TrackParams names to fit, default
    ``pad_k, ballast_roll_k``), ``gains`` (bool, fit per-sensor gains, default true).

    Returns
    -------
    (references, options)
    """
    p = Path(path)
    doc, _ = read_toml(p, "known-loads file")
    check_keys(doc, ("reference", "parameters", "gains"), required=("reference",), path=p)
    refs_raw = doc.get("reference")
    if not isinstance(refs_raw, list) or not refs_raw:
        fail("reference", f"{refs_raw!r} is not valid", "at least one [[reference]] table", path=p)
    refs = []
    for i, r in enumerate(refs_raw, start=1):
        where = f"reference #{i}"
        check_table(r, where, path=p)
        check_keys(r, ("file", "left_kN", "right_kN"), required=("file", "left_kN", "right_kN"),
                   where=where, path=p)
        check_string(r["file"], f"{where}: key 'file'", expected="a path", nonempty=True, path=p)
        arrs = []
        for k in ("left_kN", "right_kN"):
            v = r[k]
            if not isinstance(v, list) or not v or not all(
                    isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                    and x > 0 for x in v):
                fail(f"{where}: key {k!r}", f"{v!r} is not valid", "a non-empty list of positive kN",
                     path=p)
            arrs.append(np.asarray(v, float) * 1e3)
        if len(arrs[0]) != len(arrs[1]):
            fail(where, "left_kN and right_kN have different lengths", path=p)
        refs.append(Reference(file=(p.parent / r["file"]), left_N=arrs[0], right_N=arrs[1]))
    opts: dict[str, Any] = {}
    if "parameters" in doc:
        par = doc["parameters"]
        if not isinstance(par, list) or not all(isinstance(x, str) for x in par):
            fail("parameters", f"{par!r} is not valid", "a list of track parameter names", path=p)
        opts["parameters"] = tuple(par)
    if "gains" in doc:
        opts["gains"] = check_bool(doc["gains"], "gains", path=p)
    return refs, opts


# --------------------------------------------------------------------------- identifiability
class CalibrationError(ConfigError):
    """A calibration the references cannot determine, or one that would make WIM worse."""


def reference_unbalance(loads: np.ndarray) -> float:
    """Largest left/right difference of one axle's known loads, as a fraction of their mean."""
    L, R = np.asarray(loads, float)
    return float(np.max(np.abs(L - R) / (0.5 * (L + R))))


def check_identifiable(parameters: Sequence[str], loads: Sequence[np.ndarray],
                       fit_gains: bool = True) -> None:
    """Refuse, before any fitting, a calibration the references cannot determine.

    What the references identify: the per-sensor gains and the parameters that shape the
    symmetric response (``pad_k``, ``ballast_k``, ...) from any reference with known loads; the
    :data:`ROLL_PARAMETERS` (the cross-rail coupling) only from a reference whose known loads
    differ between the rails: under balanced loads both sleeper ends move together and no roll
    parameter changes any signal.

    Raises
    ------
    CalibrationError — nothing to fit, or a roll parameter without an unbalanced reference
    (the message names the reference that is missing)
    """
    if not parameters and not fit_gains:
        raise CalibrationError("nothing to fit: no track parameters and --no-gains")
    roll = [p for p in parameters if p in ROLL_PARAMETERS]
    worst = max((reference_unbalance(ld) for ld in loads), default=0.0)
    if roll and worst < UNBALANCE_MIN:
        rest = ",".join(p for p in parameters if p not in ROLL_PARAMETERS)
        raise CalibrationError(
            f"cannot fit {', '.join(roll)}: it sets how much of a load on one rail the other "
            f"rail's sensors see (what separates the two rails' bases), and every reference is "
            f"balanced (left/right known loads differ by at most {100 * worst:.1f} %); add a "
            f"reference with a known left/right unbalance of at least {100 * UNBALANCE_MIN:g} % "
            f"(e.g. a wagon loaded off-centre) or fit without it (--parameters '{rest}')")


def parameter_standard_errors(jac: np.ndarray, residuals: np.ndarray) -> np.ndarray:
    """Standard errors of log-scale parameters from the Jacobian at the optimum (Gauss–Newton).

    ``sigma^2 (J^T J)^-1`` with ``sigma`` the rms residual (dof-corrected); inf for a direction
    the residuals do not depend on.
    """
    J = np.asarray(jac, float)
    n, k = J.shape
    if k == 0:
        return np.zeros(0)
    sigma2 = float(residuals @ residuals) / max(n - k, 1)
    nrm = np.sqrt((J * J).sum(0))
    se = np.full(k, np.inf)
    ok = nrm > 0
    if not ok.any():
        return se
    Js = J[:, ok] / nrm[ok]                       # unit columns: conditioning, not scale
    w, V = np.linalg.eigh(Js.T @ Js)
    null = w <= 1e-12 * w.max()
    inv = (V[:, ~null] / w[~null]) @ V[:, ~null].T
    s_ok = np.sqrt(sigma2 * np.diag(inv)) / nrm[ok]
    s_ok[np.abs(V[:, null]).max(axis=1, initial=0.0) > 1e-3] = np.inf  # in a null direction
    se[ok] = s_ok
    return se


# --------------------------------------------------------------------------- fitting
@dataclass
class RefProblem:
    """A reference passage prepared for the fit (see :meth:`WIM.prepare`)."""

    prep: dict[str, Any]
    loads: np.ndarray  # (2, n_axles) N
    name: str = ""


def _predict(wim: Any, prep: Mapping[str, Any], track: Mapping[str, Any]):
    """Unit-gain design of a reference with ``track``: (kin, A, X, weights) as the analyzer sees it."""
    p = dict(prep)
    p["track"] = dict(track)
    p["gains"] = np.ones(len(prep["geoms"]))
    d = wim.design(p)
    return d["kin"], d["A"], d["X"], d["weights"]


def _residuals(problems: Sequence[RefProblem], wim: Any, track: Mapping[str, Any],
               fit_gains: bool, ids: Sequence[str]) -> tuple[np.ndarray, dict[str, float]]:
    """Weighted residuals of all references with gains and offsets profiled out."""
    per_sensor: dict[str, list[tuple[np.ndarray, np.ndarray, float]]] = {i: [] for i in ids}
    for pr in problems:
        kin, A, X, weights = _predict(wim, pr.prep, track)
        n_s = len(pr.prep["geoms"])
        if pr.loads.shape[1] != kin.n_axles:
            raise ConfigError(f"reference {pr.name}: {pr.loads.shape[1]} known axles but fda found "
                              f"{kin.n_axles}")
        pred = (A @ pr.loads.reshape(-1)).reshape(n_s, -1)
        for k, g in enumerate(pr.prep["geoms"]):
            per_sensor[g.id].append((pred[k], X[k], weights[k]))
    gains: dict[str, float] = {}
    res = []
    for sid, items in per_sensor.items():
        if not items:
            continue
        # unknowns: gain (shared) + one offset per reference passage
        n_ref = len(items)
        rows = sum(len(p) for p, _, _ in items)
        M = np.zeros((rows, 1 + n_ref))
        y = np.zeros(rows)
        r0 = 0
        for j, (p, x, w) in enumerate(items):
            m = len(p)
            M[r0:r0 + m, 0] = p * w
            M[r0:r0 + m, 1 + j] = w
            y[r0:r0 + m] = x * w
            r0 += m
        if not fit_gains:
            y = y - M[:, 0]
            sol, *_ = np.linalg.lstsq(M[:, 1:], y, rcond=None)
            r = y - M[:, 1:] @ sol
            gains[sid] = 1.0
        else:
            sol, *_ = np.linalg.lstsq(M, y, rcond=None)
            r = y - M @ sol
            gains[sid] = float(sol[0])
        res.append(r)
    return np.concatenate(res), gains


def wheel_load_errors(problems: Sequence[RefProblem], wim: Any) -> np.ndarray:
    """Relative wheel-load errors (estimate / known − 1) of the analyzer on the references."""
    errs = []
    for pr in problems:
        sol, _, _ = wim.solve(pr.prep)
        errs.append((sol.wheel_loads / pr.loads - 1.0).ravel())
    return np.concatenate(errs) if errs else np.zeros(0)


def fit_calibration(problems: Sequence[RefProblem], wim: Any, *,
                    parameters: Sequence[str] = DEFAULT_PARAMETERS, fit_gains: bool = True,
                    station: str | None = None, base_track: Mapping[str, Any] | None = None,
                    max_nfev: int = 60, references: Sequence[str] = (),
                    z0: np.ndarray | None = None) -> Calibration:
    """Fit track parameters and sensor gains to reference passages with known wheel loads.

    Parameters
    ----------
    problems : sequence of RefProblem — prepared references (same station)
    wim : WIM — an analyzer instance without calibration (its basis method/cache are used)
    parameters : sequence of str — TrackParams fields to fit (positive, fitted in log space)
    fit_gains : bool — fit one gain per sensor as well
    station : str or None — station name recorded in the file
    base_track : mapping or None — the station's own track overrides (starting point)
    max_nfev : int — maximum residual evaluations of the optimiser
    z0 : ndarray or None — starting point (log factors on the start values; None: zeros)

    Returns
    -------
    Calibration — with ``fit`` diagnostics (rms before/after, wheel-load errors before/after)
    """
    # lazy: start-up (scipy.optimize)
    from scipy.optimize import least_squares

    from railrec.simulate.params import TrackParams

    if not problems:
        raise ConfigError("no reference passages to calibrate from")
    base = dict(base_track or {})
    defaults = TrackParams()
    for name in parameters:
        if not hasattr(defaults, name):
            raise ConfigError(f"calibration parameter {name!r} is not a track parameter")
    x0 = np.array([float(base.get(n, getattr(defaults, n))) for n in parameters])
    ids = list(dict.fromkeys(g.id for pr in problems for g in pr.prep["geoms"]))
    check_identifiable(parameters, [pr.loads for pr in problems], fit_gains)
    unbalanced = max(reference_unbalance(pr.loads) for pr in problems) >= UNBALANCE_MIN

    def track_of(z: np.ndarray) -> dict[str, Any]:
        return {**base, **{n: float(v) for n, v in zip(parameters, x0 * np.exp(z))}}

    n_eval = 0

    def fun(z: np.ndarray) -> np.ndarray:
        nonlocal n_eval
        n_eval += 1
        r, _ = _residuals(problems, wim, track_of(z), fit_gains, ids)
        return r

    r_before, _ = _residuals(problems, wim, base, False, ids)
    saved_track = {**base}
    err_before = _errors_with(problems, wim, saved_track, {})
    se = np.zeros(0)
    if parameters:
        start = np.zeros(len(parameters)) if z0 is None else np.clip(z0, -2.999, 2.999)
        opt = least_squares(fun, start, method="trf", x_scale=0.3,
                            diff_step=1e-3, max_nfev=max_nfev, bounds=(-3.0, 3.0))
        z = opt.x
        se = parameter_standard_errors(opt.jac, opt.fun)
    else:
        z = np.zeros(0)
    track = track_of(z)
    r_after, gains = _residuals(problems, wim, track, fit_gains, ids)
    err_after = _errors_with(problems, wim, track, gains)
    rms = lambda r: float(np.sqrt(np.mean(r**2)))  # noqa: E731
    fit = {
        "references": [str(x) for x in references],
        "parameters": list(parameters),
        "gains_fitted": bool(fit_gains),
        "unbalanced_reference": bool(unbalanced),
        "evaluations": n_eval,
        "residual_rms_before_N": rms(r_before),
        "residual_rms_after_N": rms(r_after),
        "max_wheel_load_error_before_pct": float(100 * np.max(np.abs(err_before))),
        "max_wheel_load_error_after_pct": float(100 * np.max(np.abs(err_after))),
        "start": [float(v) for v in x0],
        "fitted_log_factor": [float(v) for v in z],
        "standard_error_pct": [float(100 * v) if np.isfinite(v) else "inf" for v in se],
        "identified": [bool(v < IDENTIFIED_SE) for v in se],
    }
    cal = Calibration(station=station, track={k: v for k, v in track.items()}, gains=gains, fit=fit)
    return cal


def _errors_with(problems: Sequence[RefProblem], wim: Any, track: Mapping[str, Any],
                 gains: Mapping[str, float]) -> np.ndarray:
    """Wheel-load errors of the analyzer when using ``track`` and ``gains``."""
    errs = []
    for pr in problems:
        prep = dict(pr.prep)
        prep["track"] = dict(track)
        prep["gains"] = np.array([gains.get(g.id, 1.0) for g in prep["geoms"]])
        sol, _, _ = wim.solve(prep)
        errs.append((sol.wheel_loads / pr.loads - 1.0).ravel())
    return np.concatenate(errs)


def calibrate_passages(passages: Sequence[Any], loads: Sequence[np.ndarray], *,
                       wim_settings: Mapping[str, Any] | None = None,
                       parameters: Sequence[str] = DEFAULT_PARAMETERS, fit_gains: bool = True,
                       names: Sequence[str] = (),
                       basis_override: Callable[[Mapping[str, Any]], Any] | None = None,
                       leave_one_out: bool | None = None) -> Calibration:
    """Calibrate from in-memory passages that carry ``fda`` estimates.

    Parameters
    ----------
    passages : sequence of Passage — reference passages (same station), with ``estimates["fda"]``
    loads : sequence of numpy.ndarray — known static wheel loads (2, n_axles) in N per passage
    wim_settings : mapping or None — WIM configuration overrides (method, cache_dir, lowpass_hz, ...)
    parameters, fit_gains : see :func:`fit_calibration`
    names : sequence of str — reference names for the diagnostics
    leave_one_out : bool or None — see :func:`judge_calibration`

    Returns
    -------
    Calibration — judged: ``fit`` holds the before/after errors per reference, the verdict
    ``improves`` and, per track parameter, its standard error and whether it is identified

    Raises
    ------
    CalibrationError — the references cannot determine the requested fit
    """
    check_identifiable(parameters, [np.asarray(ld, float) for ld in loads], fit_gains)
    # lazy: start-up (tempfile)
    from railrec.analyzers.wim import WIM

    settings = {k: v for k, v in dict(wim_settings or {}).items() if k != "calibration"}
    wim = WIM.from_settings(settings)
    problems = []
    station = None
    base_track: dict[str, Any] = {}
    for j, (p, ld) in enumerate(zip(passages, loads)):
        if "fda" not in p.estimates:
            raise ConfigError(f"reference {names[j] if j < len(names) else j + 1}: no fda estimates")
        prep = wim.prepare(p, p.estimates["fda"])
        name = names[j] if j < len(names) else f"#{j + 1}"
        problems.append(RefProblem(prep=prep, loads=np.asarray(ld, float), name=name))
        if station is None:
            station = p.station.name
            base_track = dict(p.station.track or {})
        elif p.station.name != station:
            raise ConfigError(f"reference {name}: station {p.station.name!r} differs from {station!r}")
    names = [pr.name for pr in problems]
    cal = fit_calibration(problems, wim, parameters=parameters, fit_gains=fit_gains,
                          station=station, base_track=base_track, references=names)
    return judge_calibration(problems, wim, cal, parameters=parameters, fit_gains=fit_gains,
                             base_track=base_track, leave_one_out=leave_one_out)


def _ref_errors(problems: Sequence[RefProblem], wim: Any, track: Mapping[str, Any],
                gains: Mapping[str, float]) -> list[np.ndarray]:
    """Relative wheel-load errors per reference (one array of 2 x n_axles values each)."""
    return [_errors_with([pr], wim, track, gains) for pr in problems]


def judge_calibration(problems: Sequence[RefProblem], wim: Any, cal: Calibration, *,
                      parameters: Sequence[str], fit_gains: bool,
                      base_track: Mapping[str, Any], leave_one_out: bool | None = None
                      ) -> Calibration:
    """Judge a calibration by the wheel loads of the references: does it improve them?

    With at least :data:`LOO_MIN_REFERENCES` references (and every leave-one-out subset still
    determining the fit, see :func:`check_identifiable`) each reference is judged by a
    calibration fitted *without* it (leave-one-out: a calibration that only fits the references'
    noise or an inconsistent reference shows up as worse); otherwise on the references it was
    fitted to (in-sample). The verdict is ``fit["improves"]``: the rms wheel-load error over all
    wheels of all references is lower with the calibration than without.

    Parameters
    ----------
    leave_one_out : bool or None — force (True) or forbid (False) leave-one-out; None: when
        there are enough references
    """
    n = len(problems)
    loads = [pr.loads for pr in problems]
    folds_ok = n >= LOO_MIN_REFERENCES
    if folds_ok:
        try:
            for j in range(n):
                check_identifiable(parameters, loads[:j] + loads[j + 1:], fit_gains)
        except CalibrationError:
            folds_ok = False
    loo = folds_ok if leave_one_out is None else (leave_one_out and folds_ok)
    before = _ref_errors(problems, wim, base_track, {})
    insample = _ref_errors(problems, wim, cal.track, cal.gains)
    z_full = np.asarray(cal.fit.get("fitted_log_factor", []), float)
    judged = insample
    if loo:
        judged = []
        for j in range(n):
            rest = [pr for k, pr in enumerate(problems) if k != j]
            fold = fit_calibration(rest, wim, parameters=parameters, fit_gains=fit_gains,
                                   station=cal.station, base_track=base_track,
                                   z0=z_full if len(z_full) else None)
            judged.extend(_ref_errors([problems[j]], wim, fold.track, fold.gains))
    rms = lambda es: float(100 * np.sqrt(np.mean(np.concatenate(es) ** 2)))  # noqa: E731
    mx = lambda e: float(100 * np.max(np.abs(e)))  # noqa: E731
    fit = dict(cal.fit)
    fit.update({
        "judged_on": "leave-one-out" if loo else "in-sample",
        "reference_unbalance_pct": [100 * reference_unbalance(ld) for ld in loads],
        "reference_error_before_pct": [mx(e) for e in before],
        "reference_error_after_pct": [mx(e) for e in insample],
        "reference_error_judged_pct": [mx(e) for e in judged],
        "rms_wheel_load_error_before_pct": rms(before),
        "rms_wheel_load_error_judged_pct": rms(judged),
    })
    fit["improves"] = bool(fit["rms_wheel_load_error_judged_pct"]
                           < fit["rms_wheel_load_error_before_pct"])
    return Calibration(station=cal.station, track=cal.track, gains=cal.gains, fit=fit)


def format_table(cal: Calibration) -> str:
    """The before/after table of a judged calibration (parameters, then references)."""
    f = cal.fit
    lines = []
    params = f.get("parameters", [])
    if params:
        lines.append(f"{'parameter':<22}{'start':>12}{'fitted':>12}{'std err':>10}  identified")
        for k, name in enumerate(params):
            se = f["standard_error_pct"][k]
            ses = "inf" if se == "inf" else f"{se:.2g} %"
            lines.append(f"{name:<22}{f['start'][k]:>12.4g}{cal.track[name]:>12.4g}{ses:>10}  "
                         f"{'yes' if f['identified'][k] else 'NO'}")
    if f.get("gains_fitted"):
        g = np.array(list(cal.gains.values()))
        lines.append(f"sensor gains: {len(g)} fitted, {g.min():.4f} .. {g.max():.4f}")
    held = f.get("judged_on") == "leave-one-out"
    names = list(f.get("references", []))
    w = max([len("rms over all wheels"), *map(len, names)])
    lines.append(f"{'':<{w}}  {'L/R':>9}  {'max wheel-load error':^30}")
    lines.append(f"{'reference':<{w}}  {'unbalance':>9}  {'before':>12}  "
                 f"{'after (held out)' if held else 'after':>16}")
    for k, name in enumerate(names):
        lines.append(f"{name:<{w}}  {f['reference_unbalance_pct'][k]:>7.1f} %  "
                     f"{f['reference_error_before_pct'][k]:>10.3f} %  "
                     f"{f['reference_error_judged_pct'][k]:>14.3f} %")
    lines.append(f"{'rms over all wheels':<{w}}  {'':>9}  "
                 f"{f['rms_wheel_load_error_before_pct']:>10.3f} %  "
                 f"{f['rms_wheel_load_error_judged_pct']:>14.3f} %")
    lines.append("judged on held-out references (leave-one-out)" if held else
                 f"judged on the references themselves (in-sample): leave-one-out needs "
                 f"{LOO_MIN_REFERENCES} or more references that still determine the fit")
    return "\n".join(ln.rstrip() for ln in lines)
