"""Vehicle–track time integration: one train passage over the instrumented track.

The track (two FE rails, sleepers, pads, ballast; :mod:`railrec.simulate.track`) and the
linear multibody vehicles (:mod:`railrec.simulate.vehicle`) are coupled by nonlinear Hertz
contact at every wheel. Time integration is Newmark's constant average acceleration with a
constant step on both subsystems; the constant track matrices are factorised once and the
contact forces come from a small Schur system per step (see :mod:`railrec.simulate._kernel`).

The simulation starts from the static equilibrium of the train on the track (nonlinear,
solved by Newton) with the quasi-static track velocity field, a short run-in before the
record window, and a track extended by whole sleepers so that every wheel stays at least
``end_buffer_m`` from the rail ends throughout (no end impacts, no start-up transient).

Outputs are sampled at ``fs_out`` by decimation: the step is chosen as ``1 / (fs_out * n_sub)``
so every output sample is an integration step (instantaneous values, no anti-alias filter;
the sensor chain of the scenario layer applies its own low-pass).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Literal

import numpy as np
import scipy.linalg as sla
import scipy.sparse.linalg as spla

from railrec.errors import SimulationError
from railrec.log import logger
from railrec.simulate.params import TrackParams, TrainModel, jenkins_hertz_constant
from railrec.simulate.track import (TrackModel, build_track, half_bandwidth, hermite,
                                    to_dia, to_upper_banded)
from railrec.simulate.vehicle import VehicleModel, build_train

ProbeKind = Literal["pad_force", "strain", "deflection"]
RUN_IN_M = 2.0  #: run-in distance before the record window (m)


@dataclass
class Probe:
    """A virtual sensor on the track model.

    Parameters
    ----------
    kind : {"pad_force", "strain", "deflection"} — rail-pad force in N (positive in
        compression) of the sleeper nearest ``x_m``; bending strain at the rail foot
        (positive in tension, i.e. positive with a wheel right above); rail deflection in m
        (positive downwards)
    x_m : float — position in track-model coordinates (sleeper p at (p-1)*pitch) in m
    rail : {"left", "right"}
    """

    kind: ProbeKind
    x_m: float
    rail: Literal["left", "right"]

    def __post_init__(self) -> None:
        if self.kind not in ("pad_force", "strain", "deflection"):
            raise SimulationError(f"probe: kind={self.kind!r} must be pad_force, strain or "
                                  "deflection")
        if self.rail not in ("left", "right"):
            raise SimulationError(f"probe: rail={self.rail!r} must be left or right")


@dataclass
class SimResult:
    """Result of a simulated passage.

    Attributes
    ----------
    t : ndarray (n,) — time from record start in s
    probes : ndarray (n_probes, n) — probe signals in SI (N, strain, m)
    contact_force : ndarray (n_axles, 2, n) — wheel–rail contact forces [left, right] in N
    axle_x : ndarray (n_axles, n) — axle positions in m (track coordinates)
    axle_times : ndarray (n_axles, n_probes) — time each axle is exactly above each probe in s
        from record start (NaN if never within the record)
    info : dict — dt, n_steps, n_dof, wall times, track range used, static contact forces, ...
    """

    t: np.ndarray
    probes: np.ndarray
    contact_force: np.ndarray
    axle_x: np.ndarray
    axle_times: np.ndarray
    info: dict = field(default_factory=dict)


# ---------------------------------------------------------------------------- helpers

def probe_rows(tm: TrackModel, probe: Probe) -> tuple[np.ndarray, np.ndarray]:
    """Coefficient rows of a probe: value = Σ_sys cq[sys] @ u_sys + cv[sys] @ du_sys/dt.

    Returns
    -------
    (cq, cv) : ndarray (2, n_dof) each.
    """
    t = tm.params
    sgn = 1.0 if probe.rail == "left" else -1.0
    cq = np.zeros((2, tm.n_dof))
    cv = np.zeros((2, tm.n_dof))
    if probe.kind == "pad_force":
        p = tm.nearest_sleeper(probe.x_m)
        w, z = tm.w_idx[tm.sl_node[p]], tm.sl_idx[p]
        for sy, f in ((0, 1.0), (1, sgn)):
            cq[sy, w], cq[sy, z] = f * t.pad_k, -f * t.pad_k
            cv[sy, w], cv[sy, z] = f * t.pad_c, -f * t.pad_c
    elif probe.kind == "strain":
        r = tm.moment_row(probe.x_m) * (-t.h_foot / (t.E * t.I))
        cq[0], cq[1] = r, sgn * r
        cv[0], cv[1] = t.beta * r, t.beta * sgn * r  # viscous part of the Kelvin-Voigt moment
    else:
        r = tm.deflection_row(probe.x_m)
        cq[0], cq[1] = r, sgn * r
    return cq, cv


def strain_corrections(tm: TrackModel, probes: list[Probe]) -> tuple[np.ndarray, ...]:
    """Per-probe data of the in-element point-load moment correction of strain probes.

    Returns (n_parts, element (n,2), ξ (n,2), weight (n,2), wheel side (n,), scale (n,)).
    """
    t = tm.params
    n = len(probes)
    sc_n = np.zeros(n, np.int64)
    sc_e = np.full((n, 2), -1, np.int64)
    sc_xi = np.zeros((n, 2))
    sc_w = np.zeros((n, 2))
    sc_side = np.zeros(n, np.int64)
    sc_scale = np.zeros(n)
    for i, p in enumerate(probes):
        if p.kind != "strain":
            continue
        parts = tm.moment_parts(p.x_m)
        sc_n[i] = len(parts)
        for z, (e, xi, w) in enumerate(parts):
            sc_e[i, z], sc_xi[i, z], sc_w[i, z] = e, xi, w
        sc_side[i] = 0 if p.rail == "left" else 1
        sc_scale[i] = -t.h_foot / (t.E * t.I)
    return sc_n, sc_e, sc_xi, sc_w, sc_side, sc_scale


def _sparse_probes(rows: list[tuple[np.ndarray, np.ndarray]]):
    ptr, sy_l, dof_l, cq_l, cv_l = [0], [], [], [], []
    for cq, cv in rows:
        nz = np.nonzero((cq != 0) | (cv != 0))
        sy_l.append(nz[0])
        dof_l.append(nz[1])
        cq_l.append(cq[nz])
        cv_l.append(cv[nz])
        ptr.append(ptr[-1] + len(nz[0]))
    cat = (lambda xs, dt: np.ascontiguousarray(np.concatenate(xs).astype(dt))
           if xs else np.zeros(0, dt))
    return (np.asarray(ptr, np.int64), cat(sy_l, np.int64), cat(dof_l, np.int64),
            cat(cq_l, np.float64), cat(cv_l, np.float64))


def _kinematics(v0: float, acc: float, dist: float) -> float:
    """Time (s) to travel ``dist`` from speed v0 with constant acceleration; raises if stopped."""
    if acc == 0.0:
        return dist / v0
    disc = v0 * v0 + 2 * acc * dist
    if disc <= 0:
        raise SimulationError(f"train stops before the end of the record (speed {v0} m/s, "
                              f"acceleration {acc} m/s^2, distance {dist:.1f} m)")
    return (-v0 + np.sqrt(disc)) / acc


def choose_dt(speed_max: float, h: float, fs_out: float, dt: float | None = None,
              flat_min: float | None = None) -> tuple[float, int]:
    """Integration step (s) and the number of steps per output sample.

    Default: ``dt <= min(1 ms, 0.11 h / v)`` (the wheel moves at most 11 % of an element per
    step; 0.2 ms at 80 m/s with 0.15 m elements), and at most 1/8 of a wheel flat's passage
    time; then reduced so that ``1 / fs_out`` is an integer multiple of dt.
    """
    if dt is None:
        dmax = min(1e-3, 0.11 * h / max(speed_max, 1e-6))
        if flat_min is not None:
            dmax = min(dmax, flat_min / 8 / max(speed_max, 1e-6))
        n_sub = int(np.ceil(1.0 / (fs_out * dmax) - 1e-9))
    else:
        if not dt > 0:
            raise SimulationError(f"{dt=} must be > 0")
        n_sub = max(1, int(round(1.0 / (fs_out * dt))))
    return 1.0 / (fs_out * n_sub), n_sub


class TrackSolver:
    """Static and Newmark-effective factorisations of a track model (both systems)."""

    def __init__(self, tm: TrackModel):
        self.tm = tm
        self._k_lu = [spla.splu(k.tocsc()) for k in tm.K]
        self._m_lu = [spla.splu(m.tocsc()) for m in tm.M]

    def static(self, sy: int, f: np.ndarray) -> np.ndarray:
        """K_sys^-1 f."""
        return self._k_lu[sy].solve(f)

    def mass_solve(self, sy: int, f: np.ndarray) -> np.ndarray:
        """M_sys^-1 f."""
        return self._m_lu[sy].solve(f)

    def newmark(self, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Banded Cholesky (rows of Uᵀ, inverse diagonal) of K + 2/dt C + 4/dt² M, and M, C in
        diagonal storage, stacked over both systems."""
        tm = self.tm
        u = max(half_bandwidth(k) for k in tm.K + tm.M + tm.C)
        uts, dinvs, mds, cds = [], [], [], []
        for sy in range(2):
            keff = tm.K[sy] + (2.0 / dt) * tm.C[sy] + (4.0 / dt ** 2) * tm.M[sy]
            ab = sla.cholesky_banded(to_upper_banded(keff, u), lower=False)
            uts.append(np.ascontiguousarray(ab.T))
            dinvs.append(1.0 / ab[u])
            mds.append(to_dia(tm.M[sy], u))
            cds.append(to_dia(tm.C[sy], u))
        return (np.ascontiguousarray(np.stack(uts)), np.ascontiguousarray(np.stack(dinvs)),
                np.ascontiguousarray(np.stack(mds)), np.ascontiguousarray(np.stack(cds)))


def _axle_vectors(tm: TrackModel, xs: np.ndarray, deriv: bool = False) -> np.ndarray:
    """Consistent load vectors (n_axles, n_dof) (or their x-derivatives) of unit loads at xs."""
    out = np.zeros((len(xs), tm.n_dof))
    for i, x in enumerate(xs):
        e, xi = tm.locate(float(x))
        n, dn = hermite(xi, tm.h)
        out[i, tm.element_dofs(e)] = dn if deriv else n
    return out


def static_equilibrium(ts: TrackSolver, veh: VehicleModel, xa: np.ndarray, c_h: np.ndarray,
                       r0: np.ndarray, f_ext: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nonlinear static equilibrium of the vehicles on the track.

    Parameters
    ----------
    ts : TrackSolver ; veh : VehicleModel
    xa : ndarray (n_axles,) — axle positions in m
    c_h : ndarray (n_wheels,) — Hertz constants
    r0 : ndarray (n_wheels,) — extra penetration (irregularity − flat) in m
    f_ext : ndarray (n_v,) — vehicle load vector (gravity + inertial) in N

    Returns
    -------
    (x_v, F) : vehicle displacements, contact forces (n_wheels,) in N
    """
    nw, nv = veh.n_wheels, veh.n_dof
    nvec = _axle_vectors(ts.tm, xa)
    sig = np.where(np.arange(nw) % 2 == 0, 1.0, -1.0)
    comp = [nvec @ np.column_stack([ts.static(sy, nvec[i]) for i in range(len(xa))])
            for sy in range(2)]
    ax = np.arange(nw) // 2
    phi = 0.5 * comp[0][np.ix_(ax, ax)] + 0.5 * np.outer(sig, sig) * comp[1][np.ix_(ax, ax)]
    # linearised start: contact springs around the rigid-rail statics
    kkt = np.zeros((nv + nw, nv + nw))
    kkt[:nv, :nv], kkt[:nv, nv:], kkt[nv:, :nv] = veh.K, veh.B, veh.B.T
    rhs = np.concatenate([f_ext, np.zeros(nw)])
    f0 = np.linalg.solve(kkt, rhs)[nv:]
    if np.any(f0 <= 0):
        raise SimulationError("a wheel is unloaded in the static equilibrium (check CoG offsets)")
    d0 = (f0 / c_h) ** (2 / 3)
    kl = 1.5 * f0 / d0
    # linear contact: F = kl (B^T x - phi F + r0 - dref) with dref chosen so F = f0 at d0
    x = np.zeros(nv)
    F = f0.copy()
    for it in range(60):
        delta = veh.B.T @ x - phi @ F + r0
        pos = delta > 0
        fh = np.where(pos, c_h * np.clip(delta, 0, None) ** 1.5, 0.0)
        kc = np.where(pos, 1.5 * c_h * np.sqrt(np.clip(delta, 0, None)), 0.0)
        if it == 0:  # use the linearised springs for the first step (δ = 0 initially)
            fh = F - kl * (d0 - delta)
            kc = kl
        res1 = veh.K @ x + veh.B @ F - f_ext
        res2 = F - fh
        jac = np.zeros((nv + nw, nv + nw))
        jac[:nv, :nv], jac[:nv, nv:] = veh.K, veh.B
        jac[nv:, :nv] = -kc[:, None] * veh.B.T
        jac[nv:, nv:] = np.eye(nw) + kc[:, None] * phi
        step = np.linalg.solve(jac, -np.concatenate([res1, res2]))
        x += step[:nv]
        F += step[nv:]
        if np.max(np.abs(step[nv:])) < 1e-9 * np.max(np.abs(F)) and it > 0:
            break
    else:
        raise SimulationError("static equilibrium did not converge")
    return x, F


# ---------------------------------------------------------------------------- main entry

def run_passage(track: TrackParams, train: TrainModel, probes: list[Probe], speed_mps: float,
                *, fs_out: float = 1000.0, direction: int = 1, acceleration_mps2: float = 0.0,
                margin_m: float = 10.0,
                irregularity: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                wheel_flats: list[tuple[int, str, float]] | tuple = (),
                dt: float | None = None,
                progress: Callable[[float], None] | None = None) -> SimResult:
    """Simulate one train passage over the probes.

    Parameters
    ----------
    track : TrackParams — track data
    train : TrainModel — vehicles front first
    probes : list of Probe — virtual sensors (at least one)
    speed_mps : float — train speed at the record start in m/s (> 0)
    fs_out : float — output sampling rate in Hz
    direction : {1, -1} — +1 = towards increasing x
    acceleration_mps2 : float — constant acceleration along the direction of travel in m/s^2
    margin_m : float — record from the first axle ``margin_m`` before the first probe until
        the last axle ``margin_m`` past the last probe (in the direction of travel), in m
    irregularity : (x m, z_left m, z_right m), optional — vertical rail-top profile (positive =
        rail surface higher), linearly interpolated
    wheel_flats : list of (axle index, "left"/"right", flat length m[, impact x m]) — rounded
        (haversine) flats of depth l²/(16 R); an impact happens with the wheel over ``impact x``
        (default: the middle of the probes), then once per wheel revolution (2πR) before and after
    dt : float, optional — integration step in s (rounded so 1/fs_out is a multiple)
    progress : callable, optional — called with the completed fraction (0..1)

    Returns
    -------
    SimResult
    """
    t_wall = time.perf_counter()
    if not probes:
        raise SimulationError("run_passage: no probes")
    if not speed_mps > 0:
        raise SimulationError(f"speed={speed_mps} m/s must be > 0")
    if direction not in (1, -1):
        raise SimulationError(f"direction={direction} must be 1 or -1")
    if not fs_out > 0:
        raise SimulationError(f"fs_out={fs_out} must be > 0")
    d = float(direction)
    offsets = train.axle_offsets()
    n_ax = len(offsets)
    px = np.array([p.x_m for p in probes], float)
    x_first = px.min() if d > 0 else px.max()
    x_last = px.max() if d > 0 else px.min()
    dist = abs(x_last - x_first) + 2 * margin_m + offsets[-1]
    t_end = _kinematics(speed_mps, acceleration_mps2, dist)
    n_out = int(np.floor(t_end * fs_out + 1e-9)) + 1
    # run-in before the record (speed must stay positive)
    n_run_out = max(1, int(np.ceil(RUN_IN_M / speed_mps * fs_out)))
    if acceleration_mps2 > 0:
        n_run_out = max(1, min(n_run_out, int(0.5 * speed_mps / acceleration_mps2 * fs_out)))
    t_begin = -n_run_out / fs_out
    s_begin = speed_mps * t_begin + 0.5 * acceleration_mps2 * t_begin ** 2
    v_begin = speed_mps + acceleration_mps2 * t_begin
    v_end = speed_mps + acceleration_mps2 * t_end
    if v_begin <= 0 or v_end <= 0:
        raise SimulationError("the train speed must stay positive during the simulation")
    xf0 = x_first - d * margin_m  # front axle at t = 0
    xa_rec0 = xf0 - d * offsets  # axle positions at t = 0
    xa_begin = xa_rec0 + d * s_begin
    xa_end = xa_rec0 + d * dist
    allx = np.concatenate([xa_begin, xa_end, px])
    tm = build_track(track, float(allx.min()), float(allx.max()))
    tp = tm.params
    veh = build_train(train)
    nw = veh.n_wheels
    if tp.hertz_constant is not None:
        c_h = np.full(nw, float(tp.hertz_constant))
    else:
        c_h = np.array([jenkins_hertz_constant(r) for r in veh.wheel_radius])
    # flats
    flat_depth, flat_len, flat_s0 = np.zeros(nw), np.ones(nw), np.zeros(nw)
    flat_circ = 2 * np.pi * veh.wheel_radius
    flat_min = None
    x_mid = 0.5 * (px.min() + px.max())
    for item in wheel_flats:
        ax_i, rail, length = item[:3]
        x_imp = float(item[3]) if len(item) > 3 and item[3] is not None else x_mid
        if not (0 <= int(ax_i) < n_ax) or rail not in ("left", "right") or not length > 0:
            raise SimulationError(f"wheel flat {(ax_i, rail, length)!r}: need (axle 0..{n_ax-1}, "
                                  "'left'|'right', length > 0)")
        j = 2 * int(ax_i) + (0 if rail == "left" else 1)
        flat_len[j] = float(length)
        flat_depth[j] = float(length) ** 2 / (16 * veh.wheel_radius[j])
        flat_s0[j] = d * (x_imp - xa_rec0[int(ax_i)])  # rolled distance at an impact
        flat_min = float(length) if flat_min is None else min(flat_min, float(length))
    # irregularity
    if irregularity is not None:
        ix, zl, zr = (np.asarray(a, float) for a in irregularity)
        if ix.ndim != 1 or zl.shape != ix.shape or zr.shape != ix.shape or len(ix) < 2:
            raise SimulationError("irregularity: need 1-D arrays x, z_left, z_right of equal "
                                  "length >= 2")
        if np.any(np.diff(ix) <= 0):
            raise SimulationError("irregularity: x must be strictly increasing")
        irr_x, irr_z = np.ascontiguousarray(ix), np.ascontiguousarray(np.stack([zl, zr]))
    else:
        irr_x, irr_z = np.zeros(0), np.zeros((2, 0))

    def extra_pen(s: float) -> np.ndarray:
        r = np.zeros(nw)
        for j in range(nw):
            xw = xa_rec0[j // 2] + d * s
            if len(irr_x):
                r[j] += np.interp(xw, irr_x, irr_z[j % 2])
            if flat_depth[j] > 0:
                uu = (s - flat_s0[j]) % flat_circ[j]
                if uu > 0.5 * flat_circ[j]:
                    uu -= flat_circ[j]
                if abs(uu) < 0.5 * flat_len[j]:
                    r[j] -= 0.5 * flat_depth[j] * (1 + np.cos(2 * np.pi * uu / flat_len[j]))
        return r

    dt_, n_sub = choose_dt(max(v_begin, v_end, speed_mps), tm.h, fs_out, dt, flat_min)
    n_runin = n_run_out * n_sub
    n_steps = n_runin + (n_out - 1) * n_sub
    # static equilibrium at the start (with the inertial load of the acceleration)
    t_setup = time.perf_counter()
    ts = TrackSolver(tm)
    f_ext = veh.f_gravity + acceleration_mps2 * veh.f_accel
    xv, F = static_equilibrium(ts, veh, xa_begin, c_h, extra_pen(s_begin), f_ext)
    nvec = _axle_vectors(tm, xa_begin)
    dvec = _axle_vectors(tm, xa_begin, deriv=True)
    q = np.zeros((2, tm.n_dof))
    v = np.zeros((2, tm.n_dof))
    a = np.zeros((2, tm.n_dof))
    for sy in range(2):
        fs = 0.5 * (F[0::2] + (1 if sy == 0 else -1) * F[1::2])
        q[sy] = ts.static(sy, nvec.T @ fs)
        v[sy] = ts.static(sy, dvec.T @ fs) * d * v_begin  # quasi-static velocity field
        a[sy] = ts.mass_solve(sy, -(tm.C[sy] @ v[sy]))
    ut, dinv, md, cd = ts.newmark(dt_)
    a0, a1 = 4 / dt_ ** 2, 2 / dt_
    keff_v = veh.K + a1 * veh.C + a0 * veh.M
    hv = np.linalg.inv(keff_v)
    hb = np.ascontiguousarray(hv @ veh.B)
    vmat = np.ascontiguousarray(veh.B.T @ hb)
    xvd = np.zeros(veh.n_dof)
    xvdd = np.zeros(veh.n_dof)
    prow = [probe_rows(tm, p) for p in probes]
    pr = _sparse_probes(prow) + strain_corrections(tm, probes) + (
        tp.beta, np.zeros((2, len(probes))))
    n_slots = 2 * n_ax + 4
    slot_node = np.full(n_slots, -1, np.int64)
    node_slot = np.full(tm.n_nodes, -1, np.int64)
    cols = np.zeros((n_slots, 2, 2, tm.n_dof))
    out_pr = np.full((len(probes), n_out), np.nan)
    out_f = np.full((nw, n_out), np.nan)
    out_x = np.full((n_ax, n_out), np.nan)
    stats = np.zeros(3)
    f_state = F.copy()
    t_setup = time.perf_counter() - t_setup
    args_const = dict(n_runin=n_runin, out_every=n_sub, dt=dt_, t_begin=t_begin, v0=speed_mps,
                      acc=float(acceleration_mps2), direction=d,
                      xa0=np.ascontiguousarray(xa_begin, dtype=float), x0=tm.x0, h=tm.h,
                      w_idx=tm.w_idx.astype(np.int64), th_idx=tm.th_idx.astype(np.int64))
    args_const.update(column_templates(tm, ut, dinv))
    t_loop = time.perf_counter()
    _integrate(args_const, n_steps, ut, dinv, md, cd, q, v, a, False, np.zeros(nw), hv,
               np.ascontiguousarray(veh.M), np.ascontiguousarray(veh.C), f_ext.copy(),
               np.ascontiguousarray(veh.B), hb, vmat, xv, xvd, xvdd, c_h, f_state, irr_x, irr_z,
               flat_depth, flat_len, flat_s0 - s_begin, flat_circ, pr, slot_node, node_slot, cols,
               np.zeros((n_slots, 2, 2, 2), np.int64), out_pr, out_f, out_x, stats, progress)
    t_loop = time.perf_counter() - t_loop
    t = np.arange(n_out) / fs_out
    axle_times = axle_crossing_times(xa_rec0, d, speed_mps, acceleration_mps2, px, t[-1])
    s_load = veh.static_wheel_loads_rigid(acceleration_mps2)
    info = {
        "dt": dt_, "n_steps": n_steps, "n_sub": n_sub, "fs_out": fs_out,
        "n_dof": 2 * tm.n_dof + veh.n_dof, "n_dof_track_system": tm.n_dof,
        "track_x_range_m": (tm.x0, tm.x_end), "track_sleepers": (tm.p_first, tm.p_last),
        "run_in_s": -t_begin, "speed_mps": speed_mps, "direction": direction,
        "acceleration_mps2": acceleration_mps2,
        "static_contact_force": F.reshape(-1, 2), "rigid_static_wheel_loads": s_load,
        "hertz_constant": c_h, "column_solves": int(stats[0]),
        "column_end_ratio": args_const["column_end_ratio"],
        "newton_iterations_mean": float(stats[1] / max(n_steps, 1)),
        "newton_iterations_max": int(stats[2]),
        "wall_setup_s": t_setup, "wall_loop_s": t_loop,
        "wall_time_s": time.perf_counter() - t_wall, "damping": tp.damping,
        "pad_c": tp.pad_c, "ballast_c": tp.ballast_c,
    }
    logger.debug("run_passage: %d steps, dt %.3g s, loop %.3f s", n_steps, dt_, t_loop)
    return SimResult(t, out_pr, out_f.reshape(n_ax, 2, n_out), out_x, axle_times, info)


def axle_crossing_times(xa0: np.ndarray, d: float, v0: float, acc: float, px: np.ndarray,
                        t_max: float) -> np.ndarray:
    """Time (s from record start) each axle is exactly above each probe x (NaN if not in
    [0, t_max]); axle a at x = xa0[a] + d (v0 t + acc t²/2)."""
    s_need = d * (px[None, :] - xa0[:, None])
    if acc == 0:
        tt = s_need / v0
    else:
        disc = v0 * v0 + 2 * acc * s_need
        with np.errstate(invalid="ignore"):
            tt = np.where(disc >= 0, (-v0 + np.sqrt(np.clip(disc, 0, None))) / acc, np.nan)
    tt = np.where((tt >= -1e-12) & (tt <= t_max + 1e-12), tt, np.nan)
    return tt


def column_templates(tm: TrackModel, ut: np.ndarray, dinv: np.ndarray) -> dict:
    """Columns of the inverse Newmark track matrix at the rail DOFs of ``r`` consecutive nodes
    (one sleeper period) in the middle of the track, both systems.

    The track is periodic with the sleeper pitch, so the column at any node is the column of
    the node with the same phase shifted by whole periods (``2 r + 1`` DOF each); near the rail
    ends the true column differs by the end reflection, which is below ~1e-10 of the peak at
    ``end_buffer_m`` (the reflection returns to the wheel attenuated by the square of the decay
    over the buffer, ``info["column_end_ratio"]``, ~1e-4 at dt = 1 ms, i.e. ~1e-8 overall).
    """
    # lazy: start-up (numba)
    from railrec.simulate._kernel import chol_solve

    r = int(round(tm.params.pitch / tm.h))
    mid = (len(tm.sl_node) // 2) * r
    tmpl = np.zeros((r, 2, 2, tm.n_dof))
    for ph in range(r):
        node = mid + ph
        for sy in range(2):
            for kk, d in enumerate((tm.w_idx[node], tm.th_idx[node])):
                col = tmpl[ph, sy, kk]
                col[d] = 1.0
                chol_solve(ut[sy], dinv[sy], col, int(d))
    # decay of the column over the end buffer (exactness of the periodic shift)
    nb = int(round(tm.params.end_buffer_m / tm.h))
    far = tm.w_idx[min(mid + nb, tm.n_nodes - 1)]
    ratio = float(np.max(np.abs(tmpl[0, :, 0, far])) / np.max(np.abs(tmpl[0, :, 0])))
    if ratio ** 2 > 1e-6:  # the end reflection returns to the wheel damped by ratio**2
        logger.warning("track column decays only to %.1e over the end buffer; increase "
                       "end_buffer_m or reduce dt", ratio)
    return {"tmpl": tmpl, "tnode": np.arange(mid, mid + r, dtype=np.int64), "pdofs": 2 * r + 1,
            "column_end_ratio": ratio}


def _integrate(c: dict, n_steps: int, ut, dinv, md, cd, q, v, a, prescribed, f_pres, hv, mv, cv,
               fv, bmat, hb, vmat, xv, xvd, xvdd, c_h, f_state, irr_x, irr_z, flat_depth,
               flat_len, flat_s0, flat_circ, pr, slot_node, node_slot, cols, col_rng, out_pr,
               out_f, out_x, stats, progress) -> None:
    """Run the compiled kernel over all steps (in chunks when reporting progress)."""
    # lazy: start-up (numba)
    from railrec.simulate._kernel import run_kernel

    n_chunks = 1 if progress is None else max(1, min(50, n_steps // 500))
    bounds = np.linspace(0, n_steps, n_chunks + 1).astype(int)
    for i in range(n_chunks):
        run_kernel(int(bounds[i]), int(bounds[i + 1]), c["n_runin"], c["out_every"], c["dt"],
                   c["t_begin"], c["v0"], c["acc"], c["direction"], c["xa0"], c["x0"], c["h"],
                   c["w_idx"], c["th_idx"], ut, dinv, md, cd, q, v, a, prescribed, f_pres,
                   hv, mv, cv, fv, bmat, hb, vmat, xv, xvd, xvdd, c_h, f_state,
                   irr_x, irr_z, flat_depth, flat_len, flat_s0, flat_circ, *pr,
                   slot_node, node_slot, cols, col_rng, c["tmpl"], c["tnode"], c["pdofs"],
                   out_pr, out_f, out_x, stats)
        if progress is not None:
            progress(float(bounds[i + 1]) / max(n_steps, 1))

#: public names of the model's building blocks (the influence tables of simulate/response.py)
axle_vectors = _axle_vectors
integrate = _integrate
sparse_probes = _sparse_probes
