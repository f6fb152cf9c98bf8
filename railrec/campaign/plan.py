"""Planning: the grid expanded into noise-free simulations and units of work, with deterministic
keys.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from typing import Any, Mapping

from railrec.campaign.spec import Campaign, Layout


#: version of the per-iteration metrics of speed/crossing-time iterations; part of their unit
#: keys (bump when those rows change). 3: per-axle crossing-time errors on the first sleeper.
#: 4: their signed counterparts (``t_err_max_signed_pct``, ``t_err_first_signed_pct``).
METRICS_VERSION = 4


#: the same for units of count-only iterations (their rows did not change in versions 3 and 4,
#: so their finished units stay valid)
COUNT_METRICS_VERSION = 2


#: version of the robustness columns (fault, verdict, flagged, sensor_named...) of robust groups
ROBUST_METRICS_VERSION = 1


# ================================================================== planning
def _digest(obj: Any, n: int = 16) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:n]


def stable_seed(*parts: Any) -> int:
    return int(hashlib.sha256(json.dumps(parts, default=str).encode()).hexdigest()[:12], 16)


@dataclass(frozen=True)
class SimTask:
    """One noise-free simulation (shared by all SNRs and iterations of its cells)."""

    key: str
    layout: Layout
    vehicle: str
    train: str | None
    speed_mps: float
    mass_t: float | None
    lowpass_hz: float | None
    xb: float
    yb: float
    fs_hz: float
    kind: str
    seed: int
    acceleration_mps2: float = 0.0
    profile: str | None = None

    def kwargs(self) -> dict[str, Any]:
        kw: dict[str, Any] = dict(speed_mps=self.speed_mps, layout=self.layout.sim_spec, fs=self.fs_hz,
                                  lowpass_hz=self.lowpass_hz, snr_db=None, xb=self.xb, yb=self.yb,
                                  seed=self.seed, kind=self.kind)
        if self.train is not None:
            kw["train"] = self.train
        else:
            kw["vehicle"] = self.vehicle
            kw["carbody_mass_t"] = self.mass_t
        if self.acceleration_mps2:
            kw["acceleration_mps2"] = self.acceleration_mps2
        if self.profile is not None:
            kw["profile"] = self.profile
        return kw

    def cost_proxy(self) -> float:
        """Relative cost: record duration (s) × rate; the sensor count enters the analysis cost."""
        travel = self.layout.length_m + 20.0 + 22.0
        return travel / self.speed_mps * self.fs_hz


@dataclass(frozen=True)
class Unit:
    """One unit of analysis work: a cell at one SNR and a chunk of its iterations."""

    key: str
    group: str
    sim: SimTask
    snr_db: float | None
    it0: int
    it1: int
    speed_iterations: int
    analyzers: tuple[str, ...]
    #: sensor faults applied to every noisy passage of the unit (``()``: healthy)
    faults: tuple[str, ...] = ()
    #: rows carry the robustness columns (fault, acceleration, profile, quality)
    robust: bool = False

    def cost_proxy(self) -> float:
        n_speed = max(0, min(self.it1, self.speed_iterations) - self.it0)
        n_count = (self.it1 - self.it0) - n_speed
        per = self.sim.cost_proxy() * (1 + 0.5 * self.sim.layout.n_sleepers)
        # relative weights only (the estimate scales them by pilot runs): one per requested
        # analyzer in both phases
        weight = len(self.analyzers)
        return per * (n_speed * weight + n_count * weight)


@dataclass
class Plan:
    campaign: Campaign
    sims: dict[str, SimTask]
    units: list[Unit]
    fingerprint: dict[str, Any]


def plan_campaign(c: Campaign, fingerprint: Mapping[str, Any]) -> Plan:
    """Expand the grid into simulations and units of work (deterministic keys)."""
    sims: dict[str, SimTask] = {}
    units: list[Unit] = []
    for g in c.groups:
        for lay in g.layouts:
            for v in g.speeds_mps:
                for m in (g.masses_t if g.train is None else (None,)):
                    for fn in g.lowpass_hz:
                        for xb, yb in g.cog_offsets_m:
                            for acc in g.accelerations_mps2:
                                for prof in g.profiles:
                                    _plan_cell(c, g, fingerprint, sims, units, lay, v, m, fn,
                                               xb, yb, acc, prof)
    return Plan(c, sims, units, dict(fingerprint))


def _plan_cell(c: Campaign, g: Any, fingerprint: Mapping[str, Any], sims: dict[str, SimTask],
               units: list[Unit], lay: Layout, v: float, m: float | None, fn: float | None,
               xb: float, yb: float, acc: float, prof: str | None) -> None:
    """The simulation and the units of one grid cell (keys of cells without the vehicle-profile
    and fault axes are those of earlier versions: their caches stay valid)."""
    sk = {"layout": lay.sleepers, "vehicle": g.vehicle, "train": g.train,
          "speed": v, "mass": m, "fn": fn, "xb": xb, "yb": yb, "fs": g.fs_hz,
          "kind": g.kind, "seed": c.seed}
    if acc:
        sk["accel"] = acc
    if prof is not None:
        sk["profile"] = prof
    key = _digest(sk)
    sim = sims.setdefault(key, SimTask(key, lay, g.vehicle, g.train, v, m, fn,
                                       xb, yb, g.fs_hz, g.kind, c.seed, acc, prof))
    for faults in g.faults:
        for snr in g.snrs_db:
            n = g.n_iter(snr)
            speed_it = 1 if snr is None else g.iterations
            for it0 in range(0, n, c.chunk):
                it1 = min(n, it0 + c.chunk)
                uk_d = {"sim": key, "group": g.name, "snr": snr, "it": [it0, it1],
                        "speed_it": speed_it, "an": g.analyzers,
                        "fp": fingerprint, "seed": c.seed,
                        "metrics": (METRICS_VERSION if it0 < speed_it
                                    else COUNT_METRICS_VERSION),
                        "campaign": c.name}
                if g.robust:
                    uk_d["faults"] = list(faults)
                    uk_d["robust"] = ROBUST_METRICS_VERSION
                uk = _digest(uk_d, 20)
                units.append(Unit(uk, g.name, sim, snr, it0, it1, speed_it,
                                  tuple(g.analyzers), tuple(faults), g.robust))


def all_names(c: Campaign) -> list[str]:
    names: list[str] = []
    for g in c.groups:
        for a in g.analyzers:
            if a not in names:
                names.append(a)
    return names


def unit_size(u: "Unit") -> float:
    """Per-iteration size of a unit (record samples × sensor factor), see :meth:`Unit.cost_proxy`."""
    return u.sim.cost_proxy() * (1 + 0.5 * u.sim.layout.n_sleepers)
