"""Single-load responses of the track (the WIM basis functions) and influence lines.

* :func:`single_load_response` — every probe's response to ONE fictitious constant load
  moving on one rail at constant speed (no vehicle dynamics), either by time integration of
  the track model (``method="dynamic"``, same integrator as a passage) or from the static
  influence lines (``method="quasi_static"``).
* :func:`influence_lines` — static response per N of each probe to a unit load at x, by
  reciprocity: for a probe value r·u the influence line is (K⁻¹ rᵀ)·N(x), one sparse solve
  per probe and track system instead of one per load position.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from railrec.errors import SimulationError
from railrec.simulate.engine import (Probe, TrackSolver, axle_vectors as _axle_vectors,
                                     integrate as _integrate, sparse_probes as _sparse_probes,
                                     choose_dt, probe_rows, RUN_IN_M, strain_corrections)
from railrec.simulate.params import TrackParams
from railrec.simulate.track import TrackModel, build_track, load_moment_correction


@dataclass
class LoadResponse:
    """Response of the probes to one moving load.

    Attributes
    ----------
    t : ndarray (n,) — time from record start in s
    probes : ndarray (n_probes, n) — probe signals in SI for the load ``load_N``
    load_x : ndarray (n,) — load position in m (track coordinates)
    load_times : ndarray (n_probes,) — time the load is exactly above each probe in s
    info : dict — method, dt, track range, wall time, ...
    """

    t: np.ndarray
    probes: np.ndarray
    load_x: np.ndarray
    load_times: np.ndarray
    info: dict = field(default_factory=dict)


def _check_rail(rail: str) -> float:
    if rail not in ("left", "right"):
        raise SimulationError(f"rail={rail!r} must be left or right")
    return 1.0 if rail == "left" else -1.0


def _influence(tm: TrackModel, ts: TrackSolver, probes: list[Probe], sgn: float,
               x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, float)
    if x.size and (x.min() < tm.x0 - 1e-9 or x.max() > tm.x_end + 1e-9):
        raise SimulationError("load position outside the modelled track")
    s = (x - tm.x0) / tm.h
    e = np.clip(np.floor(s).astype(np.int64), 0, tm.n_nodes - 2)
    xi = np.clip(s - e, 0.0, 1.0)
    shp = np.stack([1 - 3 * xi ** 2 + 2 * xi ** 3, tm.h * (xi - 2 * xi ** 2 + xi ** 3),
                    3 * xi ** 2 - 2 * xi ** 3, tm.h * (-xi ** 2 + xi ** 3)])  # (4, len(x))
    dofs = np.stack([tm.w_idx[e], tm.th_idx[e], tm.w_idx[e + 1], tm.th_idx[e + 1]])
    out = np.zeros((len(probes), len(x)))
    for i, p in enumerate(probes):
        cq, _ = probe_rows(tm, p)
        g = 0.5 * ts.static(0, cq[0]) + 0.5 * sgn * ts.static(1, cq[1])
        out[i] = np.sum(shp * g[dofs], axis=0)
        if p.kind == "strain" and (p.rail == "left") == (sgn > 0):
            t = tm.params
            for ep, xip, w in tm.moment_parts(p.x_m):
                for k in np.nonzero(e == ep)[0]:
                    out[i, k] += (-t.h_foot / (t.E * t.I)) * w * load_moment_correction(
                        tm.h, xip, float(xi[k]))
    return out


def influence_lines(track: TrackParams, probes: list[Probe], rail: str,
                    x: np.ndarray) -> np.ndarray:
    """Quasi-static response per N of a static unit load at each x on ``rail``.

    Parameters
    ----------
    track : TrackParams
    probes : list of Probe
    rail : {"left", "right"} — rail carrying the load
    x : ndarray — load positions in m (track coordinates)

    Returns
    -------
    ndarray (n_probes, len(x)) — N/N for pad forces, strain/N, m/N.
    """
    sgn = _check_rail(rail)
    x = np.atleast_1d(np.asarray(x, float))
    px = [p.x_m for p in probes]
    tm = build_track(track, float(min(x.min(), *px)), float(max(x.max(), *px)))
    return _influence(tm, TrackSolver(tm), probes, sgn, x)


def single_load_response(track: TrackParams, probes: list[Probe], rail: str, speed_mps: float,
                         *, fs_out: float = 1000.0, load_N: float = 1e5, margin_m: float = 10.0,
                         direction: int = 1,
                         method: Literal["dynamic", "quasi_static"] = "dynamic",
                         dt: float | None = None) -> LoadResponse:
    """Response of every probe to one constant load moving on ``rail``.

    The record starts with the load ``margin_m`` before the first probe and ends with it
    ``margin_m`` past the last probe (in the direction of travel).

    Parameters
    ----------
    track : TrackParams
    probes : list of Probe
    rail : {"left", "right"}
    speed_mps : float — constant speed in m/s
    fs_out : float — output sampling rate in Hz
    load_N : float — load in N
    margin_m : float — record margin in m
    direction : {1, -1}
    method : {"dynamic", "quasi_static"} — time integration (moving load, inertia and damping of
        the track) or static influence lines evaluated at the load positions
    dt : float, optional — integration step (dynamic), rounded as in ``run_passage``

    Returns
    -------
    LoadResponse
    """
    t_wall = time.perf_counter()
    sgn = _check_rail(rail)
    if not probes:
        raise SimulationError("single_load_response: no probes")
    if not speed_mps > 0:
        raise SimulationError(f"speed={speed_mps} m/s must be > 0")
    if direction not in (1, -1):
        raise SimulationError(f"direction={direction} must be 1 or -1")
    if method not in ("dynamic", "quasi_static"):
        raise SimulationError(f"method={method!r} must be 'dynamic' or 'quasi_static'")
    d = float(direction)
    px = np.array([p.x_m for p in probes], float)
    x_first = px.min() if d > 0 else px.max()
    x_last = px.max() if d > 0 else px.min()
    dist = abs(x_last - x_first) + 2 * margin_m
    n_out = int(np.floor(dist / speed_mps * fs_out + 1e-9)) + 1
    t = np.arange(n_out) / fs_out
    x0 = x_first - d * margin_m
    load_x = x0 + d * speed_mps * t
    load_times = d * (px - x0) / speed_mps
    n_run_out = max(1, int(np.ceil(RUN_IN_M / speed_mps * fs_out)))
    t_begin = -n_run_out / fs_out
    x_begin = x0 + d * speed_mps * t_begin
    lo = float(min(px.min(), x_begin, load_x.min()))
    hi = float(max(px.max(), x_begin, load_x.max()))
    tm = build_track(track, lo, hi)
    ts = TrackSolver(tm)
    info: dict = {"method": method, "track_x_range_m": (tm.x0, tm.x_end),
                  "track_sleepers": (tm.p_first, tm.p_last), "load_N": load_N, "rail": rail}
    if method == "quasi_static":
        out = load_N * _influence(tm, ts, probes, sgn, load_x)
        info["wall_time_s"] = time.perf_counter() - t_wall
        return LoadResponse(t, out, load_x, load_times, info)
    dt_, n_sub = choose_dt(speed_mps, tm.h, fs_out, dt)
    n_runin = n_run_out * n_sub
    n_steps = n_runin + (n_out - 1) * n_sub
    f_pres = np.array([load_N, 0.0]) if sgn > 0 else np.array([0.0, load_N])
    nvec = _axle_vectors(tm, np.array([x_begin]))
    dvec = _axle_vectors(tm, np.array([x_begin]), deriv=True)
    q = np.zeros((2, tm.n_dof))
    v = np.zeros((2, tm.n_dof))
    a = np.zeros((2, tm.n_dof))
    for sy in range(2):
        fs = 0.5 * load_N * (1.0 if sy == 0 else sgn)
        q[sy] = ts.static(sy, nvec[0] * fs)
        v[sy] = ts.static(sy, dvec[0] * fs) * d * speed_mps
        a[sy] = ts.mass_solve(sy, -(tm.C[sy] @ v[sy]))
    ut, dinv, md, cd = ts.newmark(dt_)
    pr = _sparse_probes([probe_rows(tm, p) for p in probes]) + strain_corrections(tm, probes) + (
        tm.params.beta, np.zeros((2, len(probes))))
    out_pr = np.full((len(probes), n_out), np.nan)
    out_f = np.zeros((2, n_out))
    out_x = np.zeros((1, n_out))
    e0, e1 = np.zeros((0, 0)), np.zeros(0)
    c = dict(n_runin=n_runin, out_every=n_sub, dt=dt_, t_begin=t_begin, v0=float(speed_mps),
             acc=0.0, direction=d, xa0=np.array([x_begin]), x0=tm.x0, h=tm.h,
             w_idx=tm.w_idx.astype(np.int64), th_idx=tm.th_idx.astype(np.int64),
             tmpl=np.zeros((0, 2, 2, 1)), tnode=np.zeros(0, np.int64), pdofs=0)
    t_loop = time.perf_counter()
    _integrate(c, n_steps, ut, dinv, md, cd, q, v, a, True, f_pres, e0, e0, e0, e1,
               np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((2, 2)), e1, e1, e1,
               np.ones(2), f_pres.copy(), np.zeros(0), np.zeros((2, 0)), np.zeros(2),
               np.ones(2), np.zeros(2), np.ones(2), pr, np.full(1, -1, np.int64),
               np.full(tm.n_nodes, -1, np.int64), np.zeros((1, 2, 2, 1)),
               np.zeros((1, 2, 2, 2), np.int64), out_pr, out_f,
               out_x, np.zeros(3), None)
    info.update(dt=dt_, n_steps=n_steps, n_sub=n_sub, wall_loop_s=time.perf_counter() - t_loop,
                wall_time_s=time.perf_counter() - t_wall, run_in_s=-t_begin)
    return LoadResponse(t, out_pr, out_x[0], load_times, info)
