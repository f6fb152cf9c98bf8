"""Basis functions of the WIM analyzer: the response of every sensor to one moving unit load.

A :class:`Basis` tabulates, for each sensor ``k`` and each loaded rail ``r`` (0 left,
1 right, track-fixed), the sensor's response to a 1 N wheel load against the relative
along-travel position ``xi = u_load - u_sensor`` (m, ``u = direction * x``) on a uniform grid.
Cross-rail coupling is the ``r != rail(k)`` half.

Bases come from the simulator (:mod:`railrec.simulate`):

* ``"quasi_static"``: static influence lines (``influence_lines``); independent of speed,
  one basis per station and track. The track's inertia and damping are ignored, so the error
  grows with speed (see docs/wim.md for the measured error against the dynamic basis).
* ``"dynamic"``: the response to a single load moving at the passage's speed
  (``single_load_response``), computed on a geometric grid of *speed buckets* and blended
  linearly between the two buckets around the estimated speed.
* ``"auto"``: quasi-static up to ``quasi_static_max_speed_mps``, dynamic above.

:class:`BasisCache` keeps built bases in an in-memory LRU and on disk (``.npz`` files named by
the SHA-256 digest of everything the basis depends on: sensor kinds, positions and rails,
track parameters, direction, method, speed bucket, grid), so batch runs build each basis once
per station/track/speed bucket, not once per passage.
"""

from __future__ import annotations

import logging
import os
import tempfile
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence
import dataclasses
import errno
import fcntl
import time
import importlib.util

import numpy as np

from railrec.digest import json_digest

logger = logging.getLogger("railrec")

#: basis-format version, part of every cache key (bump when the tabulation changes).
BASIS_FORMAT = 1
RAIL_INDEX = {"left": 0, "right": 1}
PROBE_KIND = {"load_cell": "pad_force", "strain_gauge": "strain", "fbg": "strain"}


@dataclass(frozen=True)
class SensorGeometry:
    """What a basis needs to know of a sensor.

    Parameters
    ----------
    id : str — sensor id
    kind : str — ``load_cell``, ``strain_gauge`` or ``fbg``
    position_m : float — position along the track in m
    rail : str — ``left`` or ``right``
    si_factor : float — multiplies the simulator's physical quantity (pad force in N or strain)
        to give the sensor's SI sample unit (1 for load cells and strain gauges,
        ``λ0 (1 − p_e)`` in m for FBGs)
    """

    id: str
    kind: str
    position_m: float
    rail: str
    si_factor: float = 1.0

    @classmethod
    def from_sensor(cls, sensor: Any) -> "SensorGeometry":
        """From a :class:`railrec.station.Sensor`."""
        f = 1.0
        if sensor.kind == "fbg":
            f = sensor.fbg_wavelength_nm * 1e-9 * (1.0 - sensor.fbg_strain_optic)
        return cls(id=sensor.id, kind=sensor.kind, position_m=float(sensor.position_m),
                   rail=sensor.rail, si_factor=float(f))

    def key(self) -> dict[str, Any]:
        return {"id": self.id, "kind": self.kind, "x": round(self.position_m, 9),
                "rail": self.rail, "f": self.si_factor}


@dataclass(frozen=True)
class Basis:
    """Tabulated unit-load responses.

    Parameters
    ----------
    sensor_ids : tuple of str — sensor order of ``values``
    xi0 : float — first grid point in m
    dxi : float — grid step in m
    values : numpy.ndarray — (n_sensors, 2, n_xi) response per N of a load on rail r
        (0 left, 1 right), in the sensor's SI unit
    speed_mps : float — speed the basis was computed for (nan for quasi-static)
    method : str — ``quasi_static``, ``dynamic`` or ``synthetic``
    digest : str — cache key
    """

    sensor_ids: tuple[str, ...]
    xi0: float
    dxi: float
    values: np.ndarray
    speed_mps: float = float("nan")
    method: str = "synthetic"
    digest: str = ""

    @property
    def xi(self) -> np.ndarray:
        """Grid positions in m."""
        return self.xi0 + self.dxi * np.arange(self.values.shape[-1])

    def select(self, ids: Sequence[str]) -> "Basis":
        """The basis restricted/reordered to the given sensor ids."""
        idx = [self.sensor_ids.index(i) for i in ids]
        return Basis(tuple(ids), self.xi0, self.dxi, self.values[idx], self.speed_mps,
                     self.method, self.digest)

    def blend(self, other: "Basis", w: float) -> "Basis":
        """``(1 - w) * self + w * other`` (same grid and sensors)."""
        if (other.sensor_ids != self.sensor_ids or other.values.shape != self.values.shape
                or abs(other.xi0 - self.xi0) > 1e-12 or abs(other.dxi - self.dxi) > 1e-15):
            raise ValueError("cannot blend bases on different grids or sensors")
        v = (1 - w) * self.values + w * other.values
        sp = (1 - w) * self.speed_mps + w * other.speed_mps
        return Basis(self.sensor_ids, self.xi0, self.dxi, v, sp, self.method,
                     f"{self.digest}+{other.digest}@{w:.6f}")

    def scaled(self, gains: np.ndarray) -> "Basis":
        """Basis with sensor k multiplied by ``gains[k]`` (calibration factors)."""
        g = np.asarray(gains, float)[:, None, None]
        return Basis(self.sensor_ids, self.xi0, self.dxi, self.values * g, self.speed_mps,
                     self.method, self.digest)

    def save(self, path: Path) -> None:
        """Atomically write as ``.npz``."""
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as fh:
                np.savez(fh, values=self.values, xi0=self.xi0, dxi=self.dxi,
                         speed_mps=self.speed_mps, method=self.method, digest=self.digest,
                         sensor_ids=np.array(self.sensor_ids))
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    @classmethod
    def load(cls, path: Path) -> "Basis":
        with np.load(path, allow_pickle=False) as z:
            return cls(tuple(str(s) for s in z["sensor_ids"]), float(z["xi0"]), float(z["dxi"]),
                       np.array(z["values"]), float(z["speed_mps"]), str(z["method"]),
                       str(z["digest"]))


def tabulate(sensors: Sequence[SensorGeometry], fn: Callable[[int, int, np.ndarray], np.ndarray],
             half_width_m: float = 10.0, dxi: float = 0.005, method: str = "synthetic",
             speed_mps: float = float("nan")) -> Basis:
    """Basis from a function ``fn(k, load_rail, xi) -> response per N`` (synthetic tests).

    Parameters
    ----------
    sensors : sequence of SensorGeometry
    fn : callable — (sensor index, loaded rail 0/1, xi array in m) -> response per N
    half_width_m : float — grid covers ``[-half_width_m, half_width_m]``
    dxi : float — grid step in m
    """
    n = int(round(2 * half_width_m / dxi)) + 1
    xi = -half_width_m + dxi * np.arange(n)
    vals = np.array([[fn(k, r, xi) for r in range(2)] for k in range(len(sensors))])
    return Basis(tuple(s.id for s in sensors), float(xi[0]), float(dxi), vals,
                 speed_mps, method)


# --------------------------------------------------------------------------- simulator bases
def _digest(obj: Any) -> str:
    return json_digest(obj)  # railrec.digest: the one definition


def _track_params(track: Mapping[str, Any]) -> Any:
    # lazy: start-up (railrec.simulate.params)
    from railrec.simulate.params import TrackParams  # type: ignore[import-not-found]

    base = TrackParams()
    if not track:
        return base

    if dataclasses.is_dataclass(base):
        return dataclasses.replace(base, **dict(track))
    return TrackParams(**dict(track))


def _probes(sensors: Sequence[SensorGeometry], shift_m: float) -> list[Any]:
    # lazy: start-up (scipy.linalg, scipy.sparse, scipy.sparse.linalg)
    from railrec.simulate.engine import Probe  # type: ignore[import-not-found]

    return [Probe(kind=PROBE_KIND[s.kind], x_m=s.position_m + shift_m, rail=s.rail)
            for s in sensors]


def chain_lowpass_hz(passage: Any) -> float | None:
    """Cut frequency (Hz) of a passage's measurement-chain low-pass, if the passage records it.

    Looked up in the passage info, its ``simulation``/``params`` tables and the ground truth
    (keys ``lowpass_hz``, ``f_n_hz``, ``cutoff_hz``); None when absent (measured data: the
    analyzers' own ``lowpass_hz`` option then decides). Shared by WIM and FDA's crossing model.
    """
    info = passage.info or {}
    truth = passage.truth or {}
    places = [info, info.get("simulation") or {}, info.get("params") or {},
              truth.get("simulation") or {}, truth]
    for d in places:
        if isinstance(d, Mapping):
            for key in ("lowpass_hz", "f_n_hz", "cutoff_hz"):
                if d.get(key) is not None:
                    return float(d[key])
    return None


def model_shift(sleeper_origin_m: float, pitch_m: float) -> float:
    """Shift ``x_model - x_station`` that puts the station's sleepers on the model's grid.

    The model track has its sleepers at multiples of the pitch; the basis is a function of the
    relative position only, so any whole-pitch shift is equivalent.
    """
    return float(-(sleeper_origin_m - round(sleeper_origin_m / pitch_m) * pitch_m))


def _grid(half_width_m: float, dxi: float) -> np.ndarray:
    n = int(round(2 * half_width_m / dxi)) + 1
    return -half_width_m + dxi * np.arange(n)


def build_quasi_static(sensors: Sequence[SensorGeometry], track: Mapping[str, Any], direction: int,
                       half_width_m: float = 8.0, dxi: float = 0.005,
                       shift_m: float = 0.0) -> Basis:
    """Quasi-static basis from the simulator's static influence lines.

    Parameters
    ----------
    sensors : sequence of SensorGeometry
    track : mapping — track-parameter overrides (station ``track`` table, calibration)
    direction : int — +1 or -1 (the grid is along travel: ``x = x_k + direction * xi``)
    half_width_m : float — grid covers ``[-half_width_m, half_width_m]`` m around each sensor
    dxi : float — grid step in m
    shift_m : float — station-to-model coordinate shift in m (:func:`model_shift`)
    """
    # lazy: start-up (scipy.linalg, scipy.sparse, scipy.sparse.linalg)
    from railrec.simulate.response import influence_lines  # type: ignore[import-not-found]

    tp = _track_params(track)
    probes = _probes(sensors, shift_m)
    xi = _grid(half_width_m, dxi)
    px = np.array([p.x_m for p in probes])
    # one influence-line evaluation on a common grid covering every sensor's window
    lo = np.floor((px.min() - half_width_m) / dxi) - 1
    hi = np.ceil((px.max() + half_width_m) / dxi) + 1
    xg = dxi * np.arange(lo, hi + 1)
    vals = np.zeros((len(sensors), 2, len(xi)))
    for r, rail in enumerate(("left", "right")):
        il = np.asarray(influence_lines(tp, probes, rail, xg), float)
        for k, s in enumerate(sensors):
            vals[k, r] = np.interp(px[k] + direction * xi, xg, il[k]) * s.si_factor
    return Basis(tuple(s.id for s in sensors), float(xi[0]), float(dxi), vals, float("nan"),
                 "quasi_static")


def build_dynamic(sensors: Sequence[SensorGeometry], track: Mapping[str, Any], direction: int,
                  speed_mps: float, half_width_m: float = 8.0, dxi: float = 0.005,
                  shift_m: float = 0.0, load_N: float = 1e5) -> Basis:
    """Dynamic basis: the simulated response to one load ``load_N`` moving at ``speed_mps``.

    The simulator output is resampled onto the relative-position grid using the load's
    position at every output sample.
    """
    # lazy: start-up (scipy.linalg, scipy.sparse, scipy.sparse.linalg)
    from railrec.simulate.response import single_load_response  # type: ignore[import-not-found]

    tp = _track_params(track)
    probes = _probes(sensors, shift_m)
    xi = _grid(half_width_m, dxi)
    fs_out = max(speed_mps / dxi, 200.0)
    vals = np.zeros((len(sensors), 2, len(xi)))
    for r, rail in enumerate(("left", "right")):
        res = single_load_response(tp, probes, rail, speed_mps, fs_out=fs_out, load_N=load_N,
                                   margin_m=half_width_m + 0.5, direction=direction,
                                   method="dynamic")
        y = np.asarray(res.probes, float) / load_N
        xl = np.asarray(res.load_x, float)
        for k, s in enumerate(sensors):
            xi_k = direction * (xl - probes[k].x_m)
            order = np.argsort(xi_k)
            vals[k, r] = np.interp(xi, xi_k[order], y[k][order], left=0.0, right=0.0) * s.si_factor
    return Basis(tuple(s.id for s in sensors), float(xi[0]), float(dxi), vals, float(speed_mps),
                 "dynamic")


# --------------------------------------------------------------------------- cache
def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/railrec/wim-basis`` (``~/.cache/railrec/wim-basis`` by default)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "railrec" / "wim-basis"


class BasisCache:
    """In-memory LRU plus on-disk cache of simulator bases.

    Parameters
    ----------
    cache_dir : path or None — directory of the ``.npz`` files; None disables the disk cache
    maxsize : int — number of bases kept in memory
    lock_timeout_s : float — how long to wait for another process building the same basis

    A basis missing on disk is built under an exclusive ``flock`` on ``<digest>.lock`` next
    to its ``<digest>.npz``: when several processes (batch workers) need the same new basis at
    once, one builds it and the others wait, then load its file. The lock dies with its
    holder (a killed builder frees it at once; the next waiter builds); after
    ``lock_timeout_s`` (a hung holder) or when locking is impossible (read-only directory, a
    filesystem without ``flock``) the basis is built without the lock. The ``.npz`` is written
    atomically (temp file, fsync, rename), so a reader never sees a partial file.
    """

    def __init__(self, cache_dir: str | Path | None = None, maxsize: int = 64,
                 lock_timeout_s: float = 120.0):
        self.cache_dir = None if cache_dir is None else Path(cache_dir)
        self.maxsize = int(maxsize)
        self.lock_timeout_s = float(lock_timeout_s)
        self._mem: OrderedDict[str, Basis] = OrderedDict()
        self.builds = 0  # number of bases built (not found in any cache)
        self.disk_hits = 0
        self.waits = 0  # builds awaited from another process (then found on disk)

    def _load(self, path: Path) -> Basis | None:
        if not path.exists():
            return None
        try:
            b = Basis.load(path)
        except Exception as err:  # corrupt cache file: rebuild
            logger.warning("wim: ignoring unreadable basis cache file %s (%s)", path, err)
            return None
        self.disk_hits += 1
        return b

    def _lock(self, path: Path) -> int | None:
        """fd holding the build lock of ``path`` (``<digest>.lock``), or None (build anyway)."""
        lock_path = path.with_suffix(".lock")
        try:
            lock_path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as err:
            logger.debug("wim: no basis build lock %s (%s)", lock_path, err)
            return None
        deadline = time.monotonic() + self.lock_timeout_s
        waited = False
        delay = 0.005
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                if waited:
                    self.waits += 1
                return fd
            except OSError as err:
                if err.errno not in (errno.EAGAIN, errno.EACCES):
                    logger.debug("wim: cannot lock %s (%s); building without it", lock_path, err)
                    os.close(fd)
                    return None
            if time.monotonic() > deadline:
                logger.warning("wim: basis %s still locked by another process after %g s; "
                               "building it here too", path.stem, self.lock_timeout_s)
                os.close(fd)
                return None
            waited = True
            time.sleep(delay)
            delay = min(2 * delay, 0.05)

    def _build(self, digest: str, build: Callable[[], Basis], path: Path | None) -> Basis:
        t0 = time.perf_counter()
        b = build()
        b = Basis(b.sensor_ids, b.xi0, b.dxi, b.values, b.speed_mps, b.method, digest)
        self.builds += 1
        logger.debug("wim: built basis %s (%s) in %.3f s", digest[:12], b.method,
                     time.perf_counter() - t0)
        if path is not None:
            try:
                b.save(path)
            except OSError as err:
                logger.warning("wim: cannot write basis cache %s (%s)", path, err)
        return b

    def get(self, key: Mapping[str, Any], build: Callable[[], Basis]) -> Basis:
        """Return the cached basis for ``key`` or build, store and return it."""
        digest = _digest({"format": BASIS_FORMAT, **key})
        b = self._mem.get(digest)
        if b is not None:
            self._mem.move_to_end(digest)
            return b
        path = self.cache_dir / f"{digest}.npz" if self.cache_dir is not None else None
        b = self._load(path) if path is not None else None
        if b is None:
            fd = self._lock(path) if path is not None else None
            try:
                if fd is not None:  # another process may have built it while we waited
                    b = self._load(path)
                if b is None:
                    b = self._build(digest, build, path)
            finally:
                if fd is not None:
                    os.close(fd)  # releases the lock
        self._mem[digest] = b
        while len(self._mem) > self.maxsize:
            self._mem.popitem(last=False)
        return b


#: process-wide caches, one per cache directory (analyzers built per passage share them).
_CACHES: dict[str | None, BasisCache] = {}


def shared_cache(cache_dir: str | Path | None) -> BasisCache:
    key = None if cache_dir is None else str(cache_dir)
    if key not in _CACHES:
        _CACHES[key] = BasisCache(cache_dir)
    return _CACHES[key]


def simulator_available() -> bool:
    """True when the simulator modules bases are built from are installed.

    Looked up, not imported: importing ``railrec.simulate.engine`` (scipy.linalg, scipy.sparse)
    costs ~0.25 s of every warm analysis whose bases come from the cache (#17); the functions
    are imported where a basis is built.
    """
    try:
        return all(importlib.util.find_spec(m) is not None for m in
                   ("railrec.simulate.response", "railrec.simulate.engine",
                    "railrec.simulate.params"))
    except ImportError:  # the parent package itself cannot be imported
        return False


@dataclass(frozen=True)
class BasisProvider:
    """Chooses, builds (through a cache) and blends simulator bases for a passage.

    Parameters
    ----------
    method : str — ``auto``, ``dynamic`` or ``quasi_static``
    quasi_static_max_speed_mps : float — ``auto`` uses quasi-static bases up to this speed
    bucket_ratio : float — neighbouring dynamic speed buckets differ by this factor
    half_width_m : float — basis grid half width in m
    dxi : float — basis grid step in m
    cache : BasisCache
    """

    method: str
    quasi_static_max_speed_mps: float
    bucket_ratio: float
    half_width_m: float
    dxi: float
    cache: BasisCache

    def bucket_speeds(self, speed_mps: float) -> tuple[float, float, float]:
        """(lower bucket speed, upper bucket speed, blend weight) around ``speed_mps``."""
        q = np.log(speed_mps) / np.log(self.bucket_ratio)
        j = int(np.floor(q))
        v1, v2 = self.bucket_ratio ** j, self.bucket_ratio ** (j + 1)
        return float(v1), float(v2), float((speed_mps - v1) / (v2 - v1))

    def resolved_method(self, speed_mps: float) -> str:
        if self.method == "auto":
            return "quasi_static" if speed_mps <= self.quasi_static_max_speed_mps else "dynamic"
        return self.method

    def basis(self, sensors: Sequence[SensorGeometry], track: Mapping[str, Any], direction: int,
              speed_mps: float, shift_m: float = 0.0) -> Basis:
        """The basis for these sensors and track at ``speed_mps`` (m/s).

        ``shift_m`` is the station-to-model coordinate shift (:func:`model_shift`).
        """
        method = self.resolved_method(speed_mps)
        common = {"sensors": [s.key() for s in sensors], "track": dict(sorted(track.items())),
                  "direction": int(direction), "half_width_m": self.half_width_m,
                  "dxi": self.dxi, "shift_m": round(shift_m, 9), "simulate": _simulate_version()}
        if method == "quasi_static":
            return self.cache.get({**common, "method": "quasi_static"},
                                  lambda: build_quasi_static(sensors, track, direction,
                                                             self.half_width_m, self.dxi, shift_m))
        v1, v2, w = self.bucket_speeds(speed_mps)
        b1, b2 = (self.cache.get({**common, "method": "dynamic", "speed": round(v, 9)},
                                 lambda v=v: build_dynamic(sensors, track, direction, v,
                                                           self.half_width_m, self.dxi, shift_m))
                  for v in (v1, v2))
        return b1.blend(b2, w)


def _simulate_version() -> str:
    try:
        # lazy: optional dependency
        import railrec.simulate as sim

        return str(getattr(sim, "__version__", getattr(sim, "MODEL_VERSION", "0")))
    except ImportError:
        return "none"
