"""Scenario layer: one call from "vehicle, speed, layout, noise" to a simulated :class:`Passage`.

:func:`simulate` resolves the vehicle or train (catalogue, TOML or dataclass), the station
(thesis layout, sleeper/position list, Station or station file), the track parameters (defaults,
the station's ``track`` table, the ``track`` argument), runs the vehicle–track engine
(:func:`railrec.simulate.engine.run_passage`) once and passes the probe responses through the
measurement chain (:mod:`railrec.simulate.sensors`). The noise-free passage can be re-noised
cheaply with :func:`add_noise` (Monte Carlo campaigns simulate once, add noise per iteration).

Coordinates
-----------
The model track has sleeper ``p`` (1-based) at ``x = (p-1)·pitch`` (72 m, 121 sleepers by
default). A station whose sensors already lie well inside that track on the model's sleeper grid
(all thesis layouts) keeps its coordinates. Any other station (any origin) is shifted so that
the sleeper nearest the middle of its sensors sits on the middle sleeper of the model track;
sensor positions in the returned passage stay in station coordinates, and
``info["simulation"]["model_offset_m"]`` gives ``x_model − x_station``.

Conventions (SPEC.md): axles in order of passage (axle 1 crosses first), rails track-fixed,
``yb`` positive towards the left rail, ``xb`` positive towards the axle that passes first,
CoG ``x`` from the midpoint between the first and last axle of the vehicle.
"""

from __future__ import annotations

import copy
import dataclasses
import logging
import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from railrec.jsonutil import to_jsonable
from railrec.errors import SimulationError
from railrec.passage import Passage, Signal
from railrec.station import KINDS, Station
from railrec.simulate import sensors as chain
from railrec.simulate.layouts import LayoutSpec, layout_station

logger = logging.getLogger("railrec")

#: start time of simulated passages: 2024-01-01T00:00:00Z + seed hours (deterministic).
START_TIME_NS = 1_704_067_200 * 10**9
_SEED_STEP_NS = 3600 * 10**9
#: streams of the scenario seed: irregularity phases and measurement noise are independent.
_STREAM_IRREGULARITY = 1
_STREAM_NOISE = 2
_PROBE_KIND = {"load_cell": "pad_force", "strain_gauge": "strain", "fbg": "strain"}
_G_FALLBACK = 9.81
_ON_SLEEPER_TOL_M = 1e-3


def _gravity() -> float:
    # lazy: start-up (railrec.simulate.params)
    from railrec.simulate import params

    for name in ("G", "GRAVITY", "g", "GRAVITY_MPS2"):
        v = getattr(params, name, None)
        if isinstance(v, (int, float)):
            return float(v)
    return _G_FALLBACK


def _jsonable(obj: Any) -> Any:
    """Convert dataclasses, tuples, numpy values and Paths to JSON-able values (NaN -> None)."""
    return to_jsonable(obj, nonfinite_to_none=True, fallback_repr=True)


def _noise_rng(seed: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), _STREAM_NOISE])


def _check_seed(seed: Any) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise SimulationError(f"seed={seed!r} must be an integer >= 0")
    return int(seed)


def _finite(name: str, value: Any, *, positive: bool = False, nonneg: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise SimulationError(f"{name}={value!r} must be a number")
    v = float(value)
    if not math.isfinite(v):
        raise SimulationError(f"{name}={value!r} must be finite")
    if positive and not v > 0:
        raise SimulationError(f"{name}={value!r} must be > 0")
    if nonneg and v < 0:
        raise SimulationError(f"{name}={value!r} must be >= 0")
    return v


# -- inputs ---------------------------------------------------------------------------------

def _resolve_train(vehicle: Any, train: Any, carbody_mass_t: float | None, xb: float | None,
                   yb: float | None):
    # lazy: start-up (railrec.simulate.catalog, railrec.simulate.params, bisect and 7 more)
    from railrec.simulate.catalog import load_train, load_vehicle
    from railrec.simulate.params import TrainModel, VehicleParams

    if train is not None:
        if carbody_mass_t is not None or xb or yb:
            raise SimulationError("carbody_mass_t, xb and yb apply to a single vehicle; "
                                  "set them per vehicle in the train file")
        tm = train if isinstance(train, TrainModel) else load_train(train)
        return tm, _jsonable(train) if not isinstance(train, TrainModel) else "TrainModel"
    if isinstance(vehicle, VehicleParams):
        v, label = vehicle, getattr(vehicle, "name", "VehicleParams")
    elif isinstance(vehicle, (str, Path)):
        v, label = load_vehicle(vehicle), str(vehicle)
    else:
        raise SimulationError(f"vehicle={vehicle!r} must be a catalogue name, a TOML path or VehicleParams")
    changes: dict[str, Any] = {}
    if carbody_mass_t is not None:
        changes["carbody_mass"] = _finite("carbody_mass_t", carbody_mass_t, positive=True) * 1000.0
    if xb is not None:
        changes["xb"] = _finite("xb", xb)
    if yb is not None:
        changes["yb"] = _finite("yb", yb)
    if changes:
        try:
            v = dataclasses.replace(v, **changes)
        except (TypeError, ValueError) as err:
            raise SimulationError(f"vehicle {label}: {err}") from None
    return TrainModel(vehicles=[v], gaps_m=[]), label


def _resolve_track(station: Station, track: Mapping[str, Any] | None, damping: str | None):
    # lazy: start-up (railrec.simulate.params)
    from railrec.simulate.params import TRACK_PARAMETER_NAMES, TrackParams

    overrides: dict[str, Any] = {}
    for source, table in (("station track table", station.track), ("track", track or {})):
        if not isinstance(table, Mapping):
            raise SimulationError(f"{source} must be a mapping of track parameters")
        for key, value in table.items():
            if key not in TRACK_PARAMETER_NAMES:
                raise SimulationError(f"{source}: unknown key {key!r} "
                                      f"(allowed: {', '.join(sorted(TRACK_PARAMETER_NAMES))})")
            overrides[key] = value
    if damping is not None:
        overrides["damping"] = damping
    if "pitch" in TRACK_PARAMETER_NAMES and "pitch" not in overrides \
            and abs(station.sleeper_pitch_m - TrackParams().pitch) > 1e-12:
        overrides["pitch"] = station.sleeper_pitch_m
    try:
        tp = TrackParams(**overrides)
    except SimulationError:
        raise
    except (TypeError, ValueError) as err:
        raise SimulationError(f"invalid track parameters: {err}") from None
    if "pitch" in TRACK_PARAMETER_NAMES and abs(tp.pitch - station.sleeper_pitch_m) > 1e-9:
        raise SimulationError(f"track pitch {tp.pitch} m differs from the station's sleeper_pitch_m "
                              f"{station.sleeper_pitch_m} m")
    return tp


def _model_offset(station: Station, pitch: float, length: float, clearance: float) -> float:
    """Offset ``x_model - x_station`` placing the sensors on the model track (see module doc)."""
    xs = np.array([s.position_m for s in station.sensors])
    k_origin = station.sleeper_origin_m / pitch
    on_grid = abs(k_origin - round(k_origin)) * pitch < 1e-9
    if on_grid and xs.min() >= clearance and xs.max() <= length - clearance:
        return 0.0
    centre = 0.5 * (xs.min() + xs.max())
    k0 = round((centre - station.sleeper_origin_m) / pitch)
    x_station = station.sleeper_origin_m + k0 * pitch
    x_model = round(0.5 * length / pitch) * pitch
    return float(x_model - x_station)


def _flats(flat: Any, n_axles: int) -> list[tuple[int, str, float]]:
    if flat is None:
        return []
    items = [flat] if (isinstance(flat, (tuple, list)) and len(flat) >= 2
                       and isinstance(flat[1], str)) else list(flat)
    out = []
    for item in items:
        try:
            axle, rail, length, *rest = item
        except (TypeError, ValueError):
            raise SimulationError(f"flat={item!r} must be (axle, rail, length_m)") from None
        if len(rest) > 1:
            raise SimulationError(f"flat={item!r} must be (axle, rail, length_m[, impact_x_m])")
        if isinstance(axle, bool) or not isinstance(axle, (int, np.integer)) or not 1 <= axle <= n_axles:
            raise SimulationError(
                f"flat axle={axle!r} must be an axle number 1..{n_axles} (order of passage)")
        if rail not in ("left", "right"):
            raise SimulationError(f"flat rail={rail!r} must be left or right")
        length = _finite("flat length_m", length, positive=True)
        if length > 0.2:
            raise SimulationError(f"flat length_m={length} is longer than 0.2 m (give the length in m)")
        if rest and rest[0] is not None:
            out.append((int(axle) - 1, rail, length, _finite("flat impact_x_m", rest[0])))
        else:
            out.append((int(axle) - 1, rail, length))
    return out


def _flat_truth(train, flats: list[tuple], res: Any, offset: float) -> list[dict[str, Any]]:
    """Ground truth of the wheel flats: per flat wheel its length, depth, circumference and the
    impacts inside the record (station x in m where the flat's middle touches the rail, time in s
    from the first sample)."""
    axle_vehicle = []
    for v, rng_ in zip(train.vehicles, train.vehicle_axle_ranges()):
        axle_vehicle += [v] * (int(rng_[1]) - int(rng_[0]))
    out = []
    for item in flats:
        ax_i, rail, length = item[:3]
        radius = float(axle_vehicle[ax_i].wheelset.wheel_radius)
        circ = 2 * np.pi * radius
        x_imp = float(item[3])  # model coordinates
        xa = np.asarray(res.axle_x[ax_i], dtype=np.float64)
        t = np.asarray(res.t, dtype=np.float64)
        lo, hi = float(xa.min()), float(xa.max())
        k0, k1 = int(np.ceil((lo - x_imp) / circ)), int(np.floor((hi - x_imp) / circ))
        impacts = []
        for k in range(k0, k1 + 1):
            xi = x_imp + k * circ
            order = np.argsort(xa)
            ti = float(np.interp(xi, xa[order], t[order]))
            impacts.append({"x_m": round(xi - offset, 9), "t_s": round(ti, 9)})
        impacts.sort(key=lambda d: d["t_s"])
        out.append({"axle": int(ax_i) + 1, "rail": rail, "length_m": float(length),
                    "depth_m": float(length) ** 2 / (16 * radius),
                    "circumference_m": float(circ), "impacts": impacts})
    return out


def _irregularity(irregularity: Any, x0: float, x1: float, seed: int, offset: float):
    if irregularity is None:
        return None, None
    if isinstance(irregularity, str):
        # lazy: start-up (railrec.simulate.irregularity)
        from railrec.simulate.irregularity import track_irregularity

        rng = np.random.default_rng([seed, _STREAM_IRREGULARITY])
        return track_irregularity(x0, x1, irregularity, seed=rng), irregularity
    try:
        x, zl, zr = (np.asarray(a, dtype=np.float64) for a in irregularity)
    except (TypeError, ValueError):
        raise SimulationError("irregularity must be a spectrum name ('ore-low', 'ore-high') or "
                              "(x_m, z_left_m, z_right_m) arrays in station coordinates") from None
    if not (x.ndim == 1 and x.shape == zl.shape == zr.shape and len(x) >= 2 and np.all(np.diff(x) > 0)):
        raise SimulationError("irregularity arrays must be 1-D, equally long, x strictly increasing")
    return (x + offset, zl, zr), "custom"


# -- public API -----------------------------------------------------------------------------

def simulate(vehicle: Any = "manchester", *, train: Any = None, carbody_mass_t: float | None = None,
             speed_mps: float = 20.0, layout: LayoutSpec = "L1", kind: str = "load_cell",
             fs: float = 1000.0, lowpass_hz: float | None = None, snr_db: float | None = None,
             direction: int = 1, xb: float | None = None, yb: float | None = None,
             acceleration_mps2: float = 0.0, irregularity: Any = None, flat: Any = None,
             seed: int = 0, track: Mapping[str, Any] | None = None, damping: str | None = None,
             margin_m: float = 10.0, progress: Callable[[float], None] | None = None,
             start_time_ns: int | None = None, profile: Any = None) -> Passage:
    """Simulate one passage of a vehicle or train over a measurement station.

    Parameters
    ----------
    vehicle : str, Path or VehicleParams — catalogue name (``manchester``, ``locomotive_bbb``,
        ``wagon_2axle``, ``wagon_4axle``), vehicle TOML path or parameters; ignored with ``train``
    train : str, Path or TrainModel, optional — a train (catalogue name ``chapter4`` or TOML path)
    carbody_mass_t : float, optional — car-body mass in t (single vehicle only)
    speed_mps : float — speed in m/s when the record starts (> 0)
    layout : str, list, Station or Path — ``"L1"``…``"L16"``, sleeper ids (ints), positions in m
        (floats), a Station or a station TOML path (see :func:`layout_station`)
    kind : str — sensor kind of generated layouts: ``load_cell`` (rail-pad force, N),
        ``strain_gauge`` (rail-foot strain) or ``fbg`` (wavelength shift, m); a station keeps its own
    fs : float — sampling rate in Hz
    lowpass_hz : float, optional — cut frequency f_n in Hz of the zero-phase low-pass
    snr_db : float, optional — white noise at this SNR in dB (None: noise-free)
    direction : int — +1 towards increasing x, −1 the opposite
    xb, yb : float, optional — car-body CoG offsets in m (``xb`` towards the axle that passes
        first, ``yb`` towards the left rail); None keeps the vehicle's values
    acceleration_mps2 : float — constant acceleration in m/s² (negative: braking)
    irregularity : str or tuple, optional — ``"ore-low"``/``"ore-high"`` (seeded by ``seed``) or
        ``(x_m, z_left_m, z_right_m)`` arrays in station coordinates
    flat : tuple or list of tuples, optional — wheel flats ``(axle, rail, length_m)`` or
        ``(axle, rail, length_m, impact_x_m)``, axle numbered in order of passage (1-based), rail
        ``left``/``right``; the flat hits the rail with the wheel over ``impact_x_m`` (station
        coordinates; default the middle of the sensors) and every wheel circumference 2πR before
        and after (``truth["wheel_flats"]`` lists the impacts inside the record)
    seed : int — seed of irregularity and noise (independent streams); also sets the start time
    track : mapping, optional — TrackParams overrides (applied after the station's ``track`` table)
    damping : str, optional — ``"physical"`` (default of TrackParams) or ``"thesis"``
    margin_m : float — record from the first axle ``margin_m`` before the first sensor to the last
        axle ``margin_m`` past the last (SPEC standard record)
    progress : callable, optional — called with the completed fraction (0…1)
    start_time_ns : int, optional — absolute start time; default ``START_TIME_NS + seed`` hours
    profile : str, dict or SpeedProfile, optional — a time-varying speed (``--profile``): a speed
        table ``"t_s:v_mps,..."`` (t from the record start), ``"stop-and-go[:key=value,...]"``
        (:func:`railrec.simulate.profile.parse_profile`; ``speed_mps`` is the cruising speed) or a
        :class:`~railrec.simulate.profile.SpeedProfile` (first axle at s = 0 at the record
        start). Replaces ``speed_mps``/``acceleration_mps2`` as the motion. A profile of one
        constant acceleration with the speed > 0 over the whole record runs on the dynamic
        engine; any other (stops, several phases) on the quasi-static path of
        :mod:`railrec.simulate.profile` (docs/simulator.md). The truth gains ``speed_profile``,
        ``physics``, ``axle_crossing_speeds_mps`` and ``axle_speeds_mps``.

    Returns
    -------
    Passage — signals in SI units, ``info["source"] == "simulated"``, ``info["simulation"]`` (all
    parameters) and ``truth`` (see :func:`_truth`).

    Raises
    ------
    SimulationError — any invalid input (one-line message naming the parameter, key or file).
    """
    speed = _finite("speed_mps", speed_mps, positive=True)
    fs = _finite("fs", fs, positive=True)
    accel = _finite("acceleration_mps2", acceleration_mps2)
    margin = _finite("margin_m", margin_m, nonneg=True)
    seed = _check_seed(seed)
    if direction not in (1, -1):
        raise SimulationError(f"direction={direction!r} must be 1 or -1")
    if lowpass_hz is not None:
        f_n = _finite("lowpass_hz", lowpass_hz, positive=True)
        if f_n >= fs / 2:
            raise SimulationError(f"lowpass_hz={lowpass_hz!r} must be below fs/2 = {fs / 2:g} Hz")
    if snr_db is not None:
        _finite("snr_db", snr_db)
    if kind not in KINDS:
        raise SimulationError(f"kind={kind!r} is not one of {', '.join(KINDS)}")
    if damping is not None and damping not in ("physical", "thesis"):
        raise SimulationError(f"damping={damping!r} must be 'physical' or 'thesis'")

    station = layout_station(layout, kind)
    train_model, vehicle_label = _resolve_train(vehicle, train, carbody_mass_t, xb, yb)
    tp = _resolve_track(station, track, damping)
    pitch = float(tp.pitch)
    length = (int(tp.n_sleepers) - 1) * pitch
    offset = _model_offset(station, pitch, length, clearance=min(margin + 5.0, 0.25 * length))
    xs_station = np.array([s.position_m for s in station.sensors])
    xs_model = xs_station + offset  # the engine extends the track by whole sleepers if needed

    axle_offsets = np.asarray(train_model.axle_offsets(), dtype=np.float64)
    n_axles = len(axle_offsets)
    travel = (xs_model.max() - xs_model.min()) + 2 * margin + float(axle_offsets[-1])
    prof_info: dict[str, Any] | None = None
    if profile is not None:
        prof, prof_info = _resolve_profile(profile, speed, axle_offsets,
                                           float(xs_model.max() - xs_model.min()), margin, travel)
        t_end = prof.time_at(travel)
        if not math.isfinite(t_end):
            raise SimulationError(f"--profile: the train stops before leaving the record "
                                  f"({travel:.1f} m)")
        ph = prof.phases
        seg_acc = {round(p["a_mps2"], 12) for p in ph[:-1] if p["t_s"] < t_end} or {0.0}
        dynamic = len(seg_acc) == 1 and prof.v0 > 0 and float(prof.speed(t_end)) > 0
        speed, accel = float(prof.v0), float(ph[0]["a_mps2"]) if len(ph) > 1 else 0.0
        if len(seg_acc) == 1 and seg_acc == {0.0}:
            accel = 0.0
        prof_info.update(physics="dynamic" if dynamic else "quasi_static", t_end_s=float(t_end))
        prof_info["profile"] = prof
    if prof_info is None and accel < 0 and speed**2 + 2 * accel * travel <= 0:
        raise SimulationError(f"with acceleration_mps2={accel} the train stops before leaving the "
                              f"record ({travel:.1f} m at {speed} m/s)")

    # lazy: start-up (scipy.linalg, scipy.sparse, scipy.sparse.linalg)
    from railrec.simulate.engine import Probe, run_passage

    probes = []
    for s, x in zip(station.sensors, xs_model):
        if s.kind == "load_cell":
            k = round(x / pitch)
            if abs(x - k * pitch) > _ON_SLEEPER_TOL_M:
                logger.warning("load cell %s at %.4f m is not on a sleeper; using the sleeper at %.4f m",
                               s.id, s.position_m, k * pitch - offset)
            x = k * pitch
        probes.append(Probe(kind=_PROBE_KIND[s.kind], x_m=float(x), rail=s.rail))

    reach = float(axle_offsets[-1]) + margin + 50.0
    irr, irr_label = _irregularity(irregularity, -reach, length + reach, seed, offset)
    flats = _flats(flat, n_axles)
    x_probe_mid = 0.5 * (min(p.x_m for p in probes) + max(p.x_m for p in probes))
    # the engine's default impact position is the middle of the probes: made explicit here
    flats = [(a, r, ln, x_probe_mid if not rest else rest[0] + offset)
             for a, r, ln, *rest in flats]

    kwargs: dict[str, Any] = dict(fs_out=fs, direction=direction, acceleration_mps2=accel,
                                  margin_m=margin, irregularity=irr, wheel_flats=flats,
                                  progress=progress)
    try:
        if prof_info is not None and prof_info["physics"] == "quasi_static":
            res = _run_quasi_static(tp, train_model, probes, prof_info["profile"], fs, direction,
                                    margin, prof_info["t_end_s"], progress)
        else:
            res = run_passage(tp, train_model, probes, speed, **kwargs)
    except SimulationError:
        raise
    except ValueError as err:
        raise SimulationError(f"simulation failed: {err}") from None

    t0_ns = int(START_TIME_NS + seed * _SEED_STEP_NS) if start_time_ns is None else int(start_time_ns)
    raw = np.asarray(res.probes, dtype=np.float64)
    signals = []
    for i, s in enumerate(station.sensors):
        x = raw[i]
        if s.kind == "fbg":
            x = chain.fbg_shift(x, s.fbg_wavelength_nm, s.fbg_strain_optic)
        if lowpass_hz is not None:
            x = chain.lowpass(x, fs, float(lowpass_hz))
        signals.append(Signal(sensor=s, fs=fs, t0_ns=t0_ns, samples=x))

    truth = _truth(train_model, station, res, xs_model, offset, speed, direction, accel, seed,
                   lowpass_hz, pitch)
    if prof_info is not None:
        truth.update(_profile_truth(prof_info, station, res, axle_offsets, margin))

    if flats:  # only passages with a flat carry the key (the others stay byte-identical)
        truth["wheel_flats"] = _flat_truth(train_model, flats, res, offset)
    sim_info = {
        "vehicle": None if train is not None else vehicle_label,
        "train": vehicle_label if train is not None else None,
        "carbody_mass_t": carbody_mass_t, "speed_mps": speed, "layout": _jsonable(
            layout.name if isinstance(layout, Station) else layout),
        "kind": kind, "fs": fs, "lowpass_hz": lowpass_hz,
        "lowpass": None if lowpass_hz is None else {
            "type": "butterworth", "order": chain.LOWPASS_ORDER, "zero_phase": True},
        "snr_db": None, "direction": direction, "xb": xb, "yb": yb,
        "acceleration_mps2": accel, "irregularity": irr_label, "flat": _jsonable(flat),
        "seed": seed, "track_overrides": _jsonable({**dict(station.track), **dict(track or {})}),
        "damping": tp.damping if hasattr(tp, "damping") else damping, "margin_m": margin,
        "model_offset_m": offset, "track_params": _jsonable(tp),
        "vehicles": _jsonable(train_model.vehicles), "gaps_m": _jsonable(train_model.gaps_m),
        # wall-clock times are left out so that the same inputs give byte-identical files
        "engine": _jsonable({k: v for k, v in (getattr(res, "info", {}) or {}).items()
                             if not str(k).startswith("wall_")}),
    }
    if prof_info is not None:
        sim_info["profile"] = _jsonable({k: v for k, v in prof_info.items() if k != "profile"})
        sim_info["physics"] = prof_info["physics"]
    # lazy: start-up (railrec loads these names' modules on first use)
    from railrec import __version__

    info = {"source": "simulated", "start_time_ns": t0_ns, "railrec_version": __version__,
            "simulation": sim_info}
    clean = Passage(station=station, signals=signals, info=info, truth=truth)
    if snr_db is None:
        return clean
    return add_noise(clean, snr_db, seed)


def _truth(train, station: Station, res: Any, xs_model: np.ndarray, offset: float, speed: float,
           direction: int, accel: float, seed: int, lowpass_hz: float | None,
           pitch: float) -> dict[str, Any]:
    """Ground truth of a simulated passage, JSON-able, SI units, small.

    Keys: ``speed_mps``, ``direction``, ``acceleration_mps2``, ``axle_positions_m`` (offsets
    behind axle 1), ``axle_count``, ``static_wheel_loads_N`` ``{"left": [...], "right": [...]}``,
    ``dynamic_wheel_loads_N`` (per rail: ``mean``/``min``/``max`` of the contact force of each
    wheel while its axle is over the instrumented zone ``zone_m``, station coordinates: first to
    last sensor ± half a pitch), ``vehicles`` (``first_axle``, ``axle_count``, ``mass_t`` from the
    body masses, ``cog_m`` from the static wheel loads by moment equilibrium, which equals the CoG
    of the vehicle at rest; ``name``), ``axle_times_s`` (sensor id → time of each axle over the
    sensor, s from the first sample), ``snr_db``, ``noise_seed``, ``lowpass_hz``, ``seed``.
    """
    g = _gravity()
    offsets = np.asarray(train.axle_offsets(), dtype=np.float64)
    static = np.asarray(train.static_wheel_loads(), dtype=np.float64)
    cf = np.asarray(res.contact_force, dtype=np.float64)
    ax = np.asarray(res.axle_x, dtype=np.float64)
    lo, hi = xs_model.min() - 0.5 * pitch, xs_model.max() + 0.5 * pitch
    dyn: dict[str, dict[str, list[float | None]]] = {r: {"mean": [], "min": [], "max": []}
                                                      for r in ("left", "right")}
    for i in range(len(offsets)):
        inside = (ax[i] >= lo) & (ax[i] <= hi)
        for j, r in enumerate(("left", "right")):
            if inside.any():
                f = cf[i, j, inside]
                dyn[r]["mean"].append(float(f.mean()))
                dyn[r]["min"].append(float(f.min()))
                dyn[r]["max"].append(float(f.max()))
            else:
                for k in ("mean", "min", "max"):
                    dyn[r][k].append(None)
    vehicles = []
    ranges = list(train.vehicle_axle_ranges())
    for v, rng_ in zip(train.vehicles, ranges):
        a0, a1 = int(rng_[0]), int(rng_[1])
        w = static[a0:a1]
        total = float(w.sum())
        d = offsets[a0:a1]
        x_mid = 0.5 * (d[0] + d[-1])
        # positive towards the axle that passed first (smaller offset)
        cog_x = float(((x_mid - d) * w.sum(axis=1)).sum() / total)
        s_contact = float(getattr(v, "contact_distance", 1.5))
        cog_y = float(0.5 * s_contact * (w[:, 0].sum() - w[:, 1].sum()) / total)
        vehicles.append({"name": getattr(v, "name", None), "first_axle": a0 + 1,
                         "axle_count": a1 - a0, "mass_t": _vehicle_mass_kg(v) / 1000.0,
                         "cog_m": {"x": round(cog_x, 9), "y": round(cog_y, 9)}})
    times = np.asarray(res.axle_times, dtype=np.float64)
    axle_times = {s.id: [float(t) if math.isfinite(t) else None for t in times[:, k]]
                  for k, s in enumerate(station.sensors)}
    return {
        "speed_mps": speed, "direction": int(direction), "acceleration_mps2": accel,
        "axle_positions_m": [round(float(v), 9) for v in offsets], "axle_count": int(len(offsets)),
        "static_wheel_loads_N": {"left": static[:, 0].tolist(), "right": static[:, 1].tolist()},
        "dynamic_wheel_loads_N": {**dyn, "zone_m": [float(lo - offset), float(hi - offset)]},
        "vehicles": vehicles, "axle_times_s": axle_times,
        "snr_db": None, "noise_seed": None, "lowpass_hz": lowpass_hz, "seed": seed,
        "gravity_mps2": g,
    }


def _resolve_profile(profile: Any, speed: float, offsets: np.ndarray, span: float,
                     margin: float, travel: float) -> tuple[Any, dict[str, Any]]:
    """The :class:`SpeedProfile` of a ``profile`` argument (first axle at s = 0 at the record
    start) and a JSON-able description."""
    # lazy: start-up (scipy.linalg, scipy.sparse, scipy.sparse.linalg)
    from railrec.simulate.profile import (SpeedProfile, parse_profile, profile_from_table,
                                          stop_and_go_for)

    if isinstance(profile, SpeedProfile):
        return profile, {"spec": "SpeedProfile", "phases": profile.phases}
    spec = parse_profile(profile) if isinstance(profile, str) else dict(profile)
    if spec.get("kind") == "table":
        prof = profile_from_table([(float(t), float(v)) for t, v in spec["points"]])
        return prof, {"spec": profile if isinstance(profile, str) else "table",
                      "phases": prof.phases}
    if spec.get("kind") != "stop-and-go":
        raise SimulationError(f"profile={profile!r} must be a speed table, stop-and-go or a "
                              "SpeedProfile")
    # the middle of the train comes to rest `stop` m past the middle of the layout
    to_mid = margin + 0.5 * span + 0.5 * float(offsets[-1])
    leave = speed if spec.get("leave") is None else float(spec["leave"])
    prof, extra = stop_and_go_for(speed, to_mid + float(spec["stop"]), dwell=float(spec["dwell"]),
                                  decel=float(spec["decel"]), accel=float(spec["accel"]),
                                  leave=leave)
    return prof, {"spec": profile if isinstance(profile, str) else "stop-and-go",
                  "stop_and_go": {k: spec[k] for k in ("stop", "dwell", "decel", "accel")}
                  | {"leave": leave, "cruise_mps": speed, **extra},
                  "phases": prof.phases}


def _run_quasi_static(tp: Any, train: Any, probes: list, prof: Any, fs: float, direction: int,
                      margin: float, t_end: float, progress: Callable[[float], None] | None):
    """Quasi-static passage along a speed profile (:class:`railrec.simulate.profile.InfluenceTable`
    with the static wheel loads): the same result object as the dynamic engine."""
    # lazy: start-up (scipy.linalg, scipy.sparse, scipy.sparse.linalg)
    from railrec.simulate.engine import SimResult
    from railrec.simulate.profile import InfluenceTable

    d = float(direction)
    offsets = np.asarray(train.axle_offsets(), dtype=np.float64)
    loads = np.asarray(train.static_wheel_loads(), dtype=np.float64)
    px = np.array([p.x_m for p in probes], float)
    x_first = px.min() if d > 0 else px.max()
    n_out = int(np.floor(t_end * fs + 1e-9)) + 1
    t = np.arange(n_out) / fs
    s = prof.position(t)
    xf0 = x_first - d * margin
    axle_x = xf0 + d * (s[None, :] - offsets[:, None])
    table = InfluenceTable(tp, probes)
    out = np.zeros((len(probes), n_out))
    step = 200_000
    for a in range(0, n_out, step):
        b = min(n_out, a + step)
        out[:, a:b] = table.response(axle_x[:, a:b], loads)
        if progress is not None:
            progress(b / n_out)
    # crossing times: the first time each axle is over each probe
    times = np.full((len(offsets), len(probes)), np.nan)
    for i, off in enumerate(offsets):
        for k, x in enumerate(px):
            tt = prof.time_at(d * (x - xf0) + off)
            if 0 <= tt <= t[-1] + 1e-12:
                times[i, k] = tt
    cf = np.repeat(loads[:, :, None], n_out, axis=2)
    info = {"physics": "quasi_static", "fs_out": fs, "direction": direction,
            "speed_mps": float(prof.v0), "influence_dx_m": table.dx,
            "static_contact_force": loads, "rigid_static_wheel_loads": loads}
    return SimResult(t, out, cf, axle_x, times, info)


def _profile_truth(prof_info: dict[str, Any], station: Station, res: Any, offsets: np.ndarray,
                   margin: float) -> dict[str, Any]:
    """Truth keys of a passage with a speed profile: the profile (phases from the record start,
    ``s_m`` of the first axle), the physics used, the speed of each axle at each sensor crossing
    and ``axle_speeds_mps`` — each axle's speed when it is over the middle of the layout (the
    point halfway between the outermost sensors), the quantity the analyzers' per-axle speeds
    estimate; ``axle_stopped_on_layout`` marks axles that stand between the outermost sensors."""
    prof = prof_info["profile"]
    times = np.asarray(res.axle_times, dtype=np.float64)
    cross = {}
    for k, s in enumerate(station.sensors):
        tk = times[:, k]
        cross[s.id] = [float(v) if math.isfinite(t) else None
                       for t, v in zip(tk, prof.speed(np.nan_to_num(tk)))]
    xs = np.array([s.position_m for s in station.sensors])
    span = float(xs.max() - xs.min())
    mid, last = [], []
    stopped = []
    stops = [(p["t_s"], q["t_s"]) for p, q in zip(prof.phases, prof.phases[1:])
             if p["v_mps"] == 0 and p["a_mps2"] == 0]
    for off in offsets:
        t_in = prof.time_at(margin + off)
        t_mid = prof.time_at(margin + 0.5 * span + off)
        t_out = prof.time_at(margin + span + off)
        mid.append(float(prof.speed(t_mid)))
        last.append(t_mid)
        stopped.append(any(t_in < b and a < t_out for a, b in stops))
    return {"physics": prof_info["physics"], "speed_profile": prof.phases,
            "profile_spec": prof_info.get("spec"),
            **({"stop_and_go": prof_info["stop_and_go"]} if "stop_and_go" in prof_info else {}),
            "axle_crossing_speeds_mps": cross, "axle_speeds_mps": mid,
            "axle_times_layout_middle_s": last, "axle_stopped_on_layout": stopped,
            "stopped": bool(stops)}


def _vehicle_mass_kg(v: Any) -> float:
    """Total mass of a vehicle in kg: car body + bogies + wheelsets."""
    return float(v.total_mass)


def add_noise(passage: Passage, snr_db: float | None, seed: int = 0) -> Passage:
    """Return a copy of a noise-free passage with white noise at ``snr_db`` on every signal.

    Cheap (no re-simulation): Monte Carlo campaigns simulate once with ``snr_db=None`` and call
    this per iteration. ``simulate(..., snr_db=s, seed=k)`` equals
    ``add_noise(simulate(..., seed=k), s, k)`` exactly.

    Parameters
    ----------
    passage : Passage — noise-free passage (``truth["snr_db"]`` is None) or a measured one
    snr_db : float or None — SNR in dB per signal, ``10·log10(mean(x²)/σ²)`` over the whole record
        (see :mod:`railrec.simulate.sensors`); None returns an unchanged copy
    seed : int — noise seed; same seed ⇒ identical noise

    Returns
    -------
    Passage — new object; the input is not modified.
    """
    seed = _check_seed(seed)
    truth = copy.deepcopy(passage.truth) if passage.truth is not None else None
    if truth is not None and truth.get("snr_db") is not None:
        raise SimulationError("passage already has noise (truth snr_db="
                              f"{truth['snr_db']}); add noise to the noise-free passage")
    info = copy.deepcopy(passage.info)
    if snr_db is None:
        signals = [Signal(sensor=s.sensor, fs=s.fs, t0_ns=s.t0_ns, samples=s.samples.copy())
                   for s in passage.signals]
    else:
        snr = _finite("snr_db", snr_db)
        rng = _noise_rng(seed)
        signals = [Signal(sensor=s.sensor, fs=s.fs, t0_ns=s.t0_ns,
                          samples=chain.add_white_noise(s.samples, snr, rng))
                   for s in passage.signals]
        if truth is not None:
            truth["snr_db"] = snr
            truth["noise_seed"] = seed
        if isinstance(info.get("simulation"), dict):
            info["simulation"]["snr_db"] = snr
            info["simulation"]["noise_seed"] = seed
    return Passage(station=passage.station, signals=signals, info=info, truth=truth,
                   estimates=copy.deepcopy(passage.estimates),
                   provenance=copy.deepcopy(passage.provenance))


#: alias of :func:`add_noise` (re-noise a noise-free passage with another seed or SNR).
renoise = add_noise

#: public names of the scenario helpers (the stream's `sim` source)
PROBE_KIND = _PROBE_KIND
model_offset = _model_offset
resolve_track = _resolve_track
