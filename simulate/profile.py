"""Speed profiles with stops, and the quasi-static response of a train along such a profile.

The time-integration engine (:func:`railrec.simulate.engine.run_passage`) runs a train at a
constant acceleration whose speed stays positive: it cannot stop a train on the site and start
it again. This module adds the minimal support a continuously running site needs:

* :class:`SpeedProfile` — distance travelled by the first axle as piecewise
  constant-acceleration segments (cruise, brake, stand still, accelerate), evaluated at any
  times, and inverted (time at which a distance is reached).
* :class:`InfluenceTable` — the static influence lines of the FE track model
  (:func:`railrec.simulate.response.influence_lines`, by reciprocity) of every probe for a unit
  load on each rail, tabulated once on a fine grid.
* :meth:`InfluenceTable.response` — quasi-static superposition of the static wheel loads
  (:meth:`TrainModel.static_wheel_loads`, the vehicle models' statics) moving along any axle
  position history. With the track's inertia and damping left out this is the low-speed limit
  of the engine (within 1 % at 2 m/s, see docs/simulator.md); at high speed the dynamic
  engine's responses differ by the amounts tabulated there. A standing train gives its
  static response exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from railrec.errors import SimulationError
from railrec.simulate.engine import Probe
from railrec.simulate.params import TrackParams


@dataclass(frozen=True)
class SpeedProfile:
    """Distance s(t) of the first axle (m, along the direction of travel) from t = 0 (s).

    Parameters
    ----------
    v0 : float — speed at t = 0 in m/s (>= 0)
    segments : tuple of (duration_s, acceleration_mps2) — consecutive constant-acceleration
        phases; after the last one the speed stays constant. The speed must never go below 0
        (a phase that brakes to exactly 0 and a standing phase ``(dwell_s, 0.0)`` stop a train).
    """

    v0: float
    segments: tuple[tuple[float, float], ...] = ()

    def __post_init__(self) -> None:
        if not self.v0 >= 0:
            raise SimulationError(f"speed profile: v0={self.v0!r} must be >= 0")
        t, s, v = [0.0], [0.0], [float(self.v0)]
        for dur, acc in self.segments:
            if not dur >= 0:
                raise SimulationError(f"speed profile: duration {dur!r} must be >= 0")
            v1 = v[-1] + acc * dur
            if v1 < -1e-9 * max(1.0, v[-1]):
                raise SimulationError(f"speed profile: speed {v1:.3g} m/s < 0 after a phase of "
                                      f"{dur} s at {acc} m/s^2")
            s.append(s[-1] + v[-1] * dur + 0.5 * acc * dur * dur)
            v.append(max(v1, 0.0))
            t.append(t[-1] + dur)
        acc = [a for _, a in self.segments] + [0.0]
        object.__setattr__(self, "_t", np.array(t))
        object.__setattr__(self, "_s", np.array(s))
        object.__setattr__(self, "_v", np.array(v))
        object.__setattr__(self, "_a", np.array(acc))

    # -- builders ---------------------------------------------------------------------
    @classmethod
    def constant(cls, v: float) -> "SpeedProfile":
        return cls(v, ())

    @classmethod
    def braking(cls, v0: float, v1: float, distance_m: float) -> "SpeedProfile":
        """From ``v0`` to ``v1`` (m/s) over ``distance_m`` at constant deceleration, then ``v1``."""
        a = (v1 * v1 - v0 * v0) / (2 * distance_m)
        return cls(v0, (((v1 - v0) / a if a else 0.0, a),))

    @classmethod
    def stop_and_go(cls, v0: float, stop_at_m: float, dwell_s: float, accel_mps2: float,
                    v_leave: float) -> "SpeedProfile":
        """Brake from ``v0`` to a stand-still at ``stop_at_m``, stand ``dwell_s``, then
        accelerate at ``accel_mps2`` up to ``v_leave`` and keep it."""
        if not (v0 > 0 and stop_at_m > 0 and dwell_s >= 0 and accel_mps2 > 0 and v_leave > 0):
            raise SimulationError("stop_and_go: need v0, stop_at_m, accel, v_leave > 0, dwell >= 0")
        dec = -v0 * v0 / (2 * stop_at_m)
        return cls(v0, ((v0 / -dec, dec), (dwell_s, 0.0), (v_leave / accel_mps2, accel_mps2)))

    # -- evaluation -------------------------------------------------------------------
    @property
    def phases(self) -> list[dict]:
        """JSON-able phases: start time, distance, speed, acceleration."""
        return [{"t_s": float(t), "s_m": float(s), "v_mps": float(v), "a_mps2": float(a)}
                for t, s, v, a in zip(self._t, self._s, self._v, self._a)]

    def position(self, t: np.ndarray) -> np.ndarray:
        """Distance in m at times ``t`` (s; t < 0 extrapolates at the initial speed)."""
        t = np.asarray(t, dtype=np.float64)
        k = np.clip(np.searchsorted(self._t, t, side="right") - 1, 0, len(self._t) - 1)
        tau = t - self._t[k]
        neg = t < 0
        tau = np.where(neg, t, tau)
        a = np.where(neg, 0.0, self._a[k])
        return self._s[k] + self._v[k] * tau + 0.5 * a * tau * tau

    def speed(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        k = np.clip(np.searchsorted(self._t, t, side="right") - 1, 0, len(self._t) - 1)
        return np.maximum(self._v[k] + np.where(t < 0, 0.0, self._a[k]) * (t - self._t[k]), 0.0)

    def time_at(self, s: float) -> float:
        """First time (s) at which the distance ``s`` (m, >= 0) is reached (inf if never)."""
        if s <= 0:
            return 0.0 if self.v0 > 0 or s == 0 else -np.inf
        k = int(np.searchsorted(self._s, s, side="left")) - 1
        k = max(k, 0)
        if k >= len(self._s) - 1:  # in the last, constant-speed phase
            k = len(self._s) - 1
            v = self._v[k]
            return float(self._t[k] + (s - self._s[k]) / v) if v > 0 else np.inf
        ds, v, a = s - self._s[k], self._v[k], self._a[k]
        if abs(a) < 1e-15:
            return float(self._t[k] + ds / v) if v > 0 else np.inf
        disc = max(v * v + 2 * a * ds, 0.0)
        return float(self._t[k] + (-v + np.sqrt(disc)) / a)

    def time_of_distance(self, s: float) -> float:
        return self.time_at(s)


class InfluenceTable:
    """Static influence lines of the probes for a unit load on each rail, on a fixed grid.

    Parameters
    ----------
    track : TrackParams — the track model (FE rails on discrete sleepers)
    probes : list of Probe — virtual sensors (model coordinates)
    half_width_m : float — the load is felt within ±half_width_m of the outermost probes
        (beyond, the response is below ~1e-6 of its peak on the default track)
    dx_m : float — grid step in m (linear interpolation between grid points)
    """

    def __init__(self, track: TrackParams, probes: list[Probe], half_width_m: float = 14.0,
                 dx_m: float = 0.005):
        # lazy: start-up (railrec.simulate.response)
        from railrec.simulate.response import influence_lines

        px = np.array([p.x_m for p in probes])
        self.x0 = float(px.min() - half_width_m)
        self.dx = float(dx_m)
        n = int(np.ceil((px.max() + half_width_m - self.x0) / dx_m)) + 1
        self.x = self.x0 + self.dx * np.arange(n)
        self.lines = np.stack([influence_lines(track, probes, r, self.x) for r in ("left", "right")])
        self.lines[:, :, 0] = 0.0  # outside the table the load is not felt
        self.lines[:, :, -1] = 0.0
        self.n_probes = len(probes)

    @property
    def x_end(self) -> float:
        return float(self.x[-1])

    def response(self, axle_x: np.ndarray, wheel_loads: np.ndarray,
                 out: np.ndarray | None = None) -> np.ndarray:
        """Probe signals (n_probes, n) for axles at positions ``axle_x`` (n_axles, n) in model m.

        wheel_loads : (n_axles, 2) — static [left, right] wheel loads in N
        out : optional array (n_probes, n) to add into
        """
        axle_x = np.atleast_2d(axle_x)
        n = axle_x.shape[1]
        if out is None:
            out = np.zeros((self.n_probes, n))
        last = len(self.x) - 1
        for i in range(axle_x.shape[0]):
            xa = axle_x[i]
            lo, hi = xa.min(), xa.max()
            if hi <= self.x0 or lo >= self.x_end:
                continue
            inside = np.nonzero((xa > self.x0) & (xa < self.x_end))[0]
            if inside.size == 0:
                continue
            a, b = inside[0], inside[-1] + 1  # positions are monotonic in time: one run
            u = (xa[a:b] - self.x0) / self.dx
            k = np.clip(u.astype(np.int64), 0, last - 1)
            w = u - k
            pl, pr = float(wheel_loads[i, 0]), float(wheel_loads[i, 1])
            tab = pl * self.lines[0] + pr * self.lines[1]  # (n_probes, n_grid)
            out[:, a:b] += tab[:, k] * (1.0 - w) + tab[:, k + 1] * w
        return out


# -- speed profiles of single simulated passages (``railrec simulate --profile``) -----------

#: defaults of the named ``stop-and-go`` profile (see :func:`parse_profile`)
STOP_AND_GO_DEFAULTS = {"stop": 0.0, "dwell": 30.0, "decel": 1.0, "accel": 0.5, "leave": None}


def _num(text: str, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise SimulationError(f"--profile: {what} {text!r} is not a number") from None
    if not np.isfinite(v):
        raise SimulationError(f"--profile: {what} {text!r} must be finite")
    return v


def profile_from_table(points: list[tuple[float, float]]) -> SpeedProfile:
    """Piecewise-linear speed through ``(t_s, v_mps)`` points (t from the record start, the first
    point at t = 0, times strictly increasing, speeds >= 0); constant after the last point."""
    if not points:
        raise SimulationError("--profile: empty speed table")
    if points[0][0] != 0.0:
        raise SimulationError(f"--profile: the speed table must start at t = 0 (got {points[0][0]:g} s)")
    for t, v in points:
        if v < 0:
            raise SimulationError(f"--profile: speed {v:g} m/s at {t:g} s must be >= 0")
    segs = []
    for (t0, v0), (t1, v1) in zip(points, points[1:]):
        if not t1 > t0:
            raise SimulationError(f"--profile: times must increase ({t0:g} s, then {t1:g} s)")
        segs.append((t1 - t0, (v1 - v0) / (t1 - t0)))
    return SpeedProfile(points[0][1], tuple(segs))


def parse_profile(text: str) -> dict:
    """Parse ``--profile``: a speed table ``t_s:v_mps,...`` (``0:20,8:12,20:12``) or the named
    profile ``stop-and-go[:key=value,...]`` with keys ``stop`` (m: where the middle of the train
    comes to rest, from the middle of the layout along the direction of travel; default 0),
    ``dwell`` (s standing, 30), ``decel`` (m/s² braking, 1), ``accel`` (m/s² pulling away, 0.5),
    ``leave`` (m/s, final speed; default the passage ``--speed``).

    Returns ``{"kind": "table", "points": [...]}`` or ``{"kind": "stop-and-go", **params}``
    (resolved to a :class:`SpeedProfile` by :func:`stop_and_go_for`/:func:`profile_from_table`).
    """
    s = text.strip()
    if s.lower().startswith("stop-and-go"):
        rest = s[len("stop-and-go"):]
        params = dict(STOP_AND_GO_DEFAULTS)
        if rest:
            if not rest.startswith(":"):
                raise SimulationError(f"--profile {text!r}: parameters go after ':', "
                                      "e.g. stop-and-go:dwell=60,decel=0.8")
            for item in rest[1:].split(","):
                key, sep, value = item.partition("=")
                key = key.strip()
                if not sep or key not in STOP_AND_GO_DEFAULTS:
                    raise SimulationError(f"--profile {text!r}: {item!r} must be KEY=VALUE with KEY "
                                          f"one of {', '.join(STOP_AND_GO_DEFAULTS)}")
                params[key] = _num(value.strip(), key)
        for key in ("decel", "accel"):
            if not params[key] > 0:
                raise SimulationError(f"--profile {text!r}: {key}={params[key]:g} must be > 0")
        if params["dwell"] < 0:
            raise SimulationError(f"--profile {text!r}: dwell={params['dwell']:g} must be >= 0")
        if params["leave"] is not None and not params["leave"] > 0:
            raise SimulationError(f"--profile {text!r}: leave={params['leave']:g} must be > 0")
        return {"kind": "stop-and-go", **params}
    points = []
    for item in s.split(","):
        t, sep, v = item.partition(":")
        if not sep:
            raise SimulationError(f"--profile {text!r}: {item!r} must be T_S:V_MPS "
                                  "(a speed table 0:20,8:12) or a named profile stop-and-go")
        points.append((_num(t.strip(), "time"), _num(v.strip(), "speed")))
    profile_from_table(points)  # validate now (one-line error)
    return {"kind": "table", "points": points}


def stop_and_go_for(v0: float, stop_distance_m: float, *, dwell: float, decel: float,
                    accel: float, leave: float) -> tuple[SpeedProfile, dict]:
    """Profile from the record start (first axle at s = 0) that cruises at ``v0``, brakes at
    ``decel`` to rest with the first axle at ``stop_distance_m``, stands ``dwell`` s and pulls
    away at ``accel`` up to ``leave``. If the braking distance is longer than the distance to
    the stop, the record starts while braking (speed ``sqrt(2 decel stop_distance_m)``)."""
    if not stop_distance_m > 0:
        raise SimulationError(f"--profile stop-and-go: the train would stop {-stop_distance_m:.1f} m "
                              "before the record starts (move 'stop' along the direction of travel)")
    brake = v0 * v0 / (2 * decel)
    segs: list[tuple[float, float]] = []
    if brake <= stop_distance_m:
        v_start = v0
        cruise = (stop_distance_m - brake) / v0
        if cruise > 0:
            segs.append((cruise, 0.0))
    else:
        v_start = float(np.sqrt(2 * decel * stop_distance_m))
    segs += [(v_start / decel, -decel), (dwell, 0.0), (leave / accel, accel)]
    prof = SpeedProfile(v_start, tuple(segs))
    t_stop = prof.time_at(stop_distance_m - 1e-12)
    return prof, {"v_start_mps": v_start, "stop_distance_m": stop_distance_m,
                  "stop_time_s": [float(t_stop), float(t_stop + dwell)]}
