"""Validation campaigns: Monte Carlo grids of simulated passages, error tables and the thesis comparison.

A campaign is a grid (thesis ch. 3 and 6): measurement layouts × vehicle × speeds × car-body
masses × f_n (low-pass cut frequency of the measurement chain) × CoG offsets × SNRs, with a
number of noisy Monte Carlo iterations per cell. It is defined in a TOML file (see
``docs/campaign.md``) or taken from a built-in preset (:data:`PRESETS`: ``quick``,
``thesis-ch3``, ``thesis-ch6``).

Work plan (what makes the full presets affordable):

1. every noise-free passage is simulated **once** per (layout, vehicle, speed, mass, f_n, CoG)
   and cached in ``OUT/cache/sims/`` (shared by all SNRs and iterations);
2. each Monte Carlo iteration re-noises the cached passage (:func:`railrec.simulate.add_noise`,
   seeded from the cell key, so results are reproducible and independent of the grid order)
   and runs only the analyzers the metrics need: all requested analyzers for the first
   ``iterations`` (speed / crossing times / WIM), only the axle counters (tda, fda) for the
   remaining ``count_iterations``;
3. analyzer objects are built once per worker process; units of work (one cell, one SNR, a
   chunk of iterations) run in parallel (``jobs``) and each finished unit is kept as one small
   Parquet file in ``OUT/cache/units/`` — a rerun skips finished units (resumable).

Outputs in ``OUT/``: ``results.parquet`` and ``results.csv`` (tidy: one row per cell, SNR,
iteration and analyzer), ``tables/*.csv`` (summary tables in the thesis' form), ``*.png``
plots and ``report.md`` (our numbers beside the thesis' numbers, cell by cell, with the error
definitions and the layout recommendation).

Error definitions (thesis eq. 3.1–3.7, 6.1; all in %):

- ``E_v = |V̂ − V| / V`` per passage; ``E_Mv`` = its Monte Carlo mean for one mass;
  ``E_mv`` = the mean of ``E_Mv`` over the masses (eq. 3.3/3.4); "max E_Mv" = the largest
  ``E_Mv`` over the masses, reported with that mass (Tab. 3.5, 3.9, 3.11).
- ``E_Ti = |t̂_i − t_i| / t_i`` (crossing time of axle i over a sleeper, t from the first sample).
  Thesis definition (eq. 3.2 + 3.6, scored against Tab. 3.7): on the first sleeper, the Monte
  Carlo mean of each axle's error, then the maximum over the axles (E_MTimax), then the mean
  over masses (E_mTimax). Conservative variant, also reported: per passage the maximum over
  axles *and* sensors, then the Monte Carlo mean — at least as large.
- ``E_N = N_wrong / N_iter`` — share of passages whose axle count differs from the truth (eq. 3.5).
- ``e_max = max_i max(|e_Ri|, |e_Li|)`` with ``e = (N̂ − N) / N`` against the static wheel
  loads (eq. 6.1); the vehicle-mass error and the CoG errors (m) come from the WIM summary.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import hashlib
import io
import json
import math
import os
import re
import time
import tomllib
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from railrec.analysis import run_analyzer
from railrec.errors import ConfigError, PassageFormatError, RailrecError
from railrec.log import logger
from railrec.npzpassage import load_npz, save_npz

#: version of the per-iteration metrics of speed/crossing-time iterations; part of their unit
#: keys (bump when those rows change). 3: per-axle crossing-time errors on the first sleeper.
METRICS_VERSION = 3
#: the same for units of count-only iterations (their rows did not change in version 3, so
#: their finished units stay valid)
COUNT_METRICS_VERSION = 2
#: analyzers that count axles (they run for every count iteration)
COUNTERS = ("tda", "fda")
#: default sleeper pitch of the thesis layouts, m
PITCH_M = 0.6
SPEEDS_CH3 = (2.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0)
THESIS_LAYOUTS = tuple(f"L{i}" for i in range(1, 17))
#: thesis ch. 6 reference station: sleepers at x = 33, 34.2, 38.4 m (sleeper p at (p-1)·0.6 m)
CH6_LAYOUT = (56, 58, 65)


class CampaignError(RailrecError):
    """Invalid campaign file or preset, or a campaign that cannot run."""


# ====================================================================== spec
@dataclass(frozen=True)
class Layout:
    """A measurement layout: a thesis name (``L7``) or a custom list of sleeper ids.

    name : str — label in tables (``L7`` or ``S60-64-68``)
    sleepers : tuple of int — instrumented sleeper ids (1-based, both rails)
    """

    name: str
    sleepers: tuple[int, ...]

    @property
    def n_sleepers(self) -> int:
        return len(self.sleepers)

    @property
    def spacing(self) -> int | None:
        """Number of uninstrumented sleepers between neighbours (thesis Tab. 3.2), None if uneven."""
        d = np.diff(sorted(self.sleepers))
        return int(d[0]) - 1 if len(d) and np.all(d == d[0]) else None

    @property
    def length_m(self) -> float:
        """Occupied length in m: distance between the outer instrumented sleepers (Tab. 3.2)."""
        return (max(self.sleepers) - min(self.sleepers)) * PITCH_M

    @property
    def sim_spec(self) -> Any:
        return self.name if self.name in THESIS_LAYOUTS else list(self.sleepers)


@dataclass(frozen=True)
class Group:
    """One sub-grid of a campaign (all combinations of its axes).

    speeds_mps : m/s; masses_t : car-body masses in t (None: the vehicle's own);
    snrs_db : dB (None: noise-free, one iteration); lowpass_hz : f_n in Hz (None: no filter);
    cog_offsets_m : (xb, yb) car-body CoG offsets in m; iterations : Monte Carlo iterations for
    speed, crossing times and WIM; count_iterations : iterations for the axle count (≥ iterations
    means extra count-only iterations).
    """

    name: str
    layouts: tuple[Layout, ...]
    vehicle: str = "manchester"
    train: str | None = None
    speeds_mps: tuple[float, ...] = (20.0,)
    masses_t: tuple[float | None, ...] = (None,)
    snrs_db: tuple[float | None, ...] = (None,)
    lowpass_hz: tuple[float | None, ...] = (None,)
    cog_offsets_m: tuple[tuple[float, float], ...] = ((0.0, 0.0),)
    iterations: int = 1
    count_iterations: int = 0
    analyzers: tuple[str, ...] = ("tda", "fda")
    fs_hz: float = 1000.0
    kind: str = "load_cell"

    def n_iter(self, snr: float | None) -> int:
        if snr is None:
            return 1
        return max(self.iterations, self.count_iterations)


@dataclass(frozen=True)
class Recommendation:
    """Criteria of the layout recommendation (all in %)."""

    speed_pct: float = 0.5
    count_pct: float = 0.0
    wim_pct: float = 0.5


@dataclass(frozen=True)
class Campaign:
    name: str
    groups: tuple[Group, ...]
    seed: int = 1
    settings: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    chunk: int = 100
    description: str = ""
    recommendation: Recommendation = Recommendation()
    timing: bool = True
    source: str = "preset"


_GROUP_KEYS = {"name", "layouts", "vehicle", "train", "speeds_mps", "masses_t", "snr_db",
               "lowpass_hz", "cog_offsets_m", "iterations", "count_iterations", "analyzers",
               "fs_hz", "kind"}
_TOP_KEYS = _GROUP_KEYS | {"seed", "settings", "group", "chunk", "description", "recommendation",
                           "timing"}


def _none(v: Any) -> bool:
    return isinstance(v, str) and v.strip().lower() in ("none", "off", "null", "")


def _floats(v: Any, where: str, allow_none: bool) -> tuple[float | None, ...]:
    items = v if isinstance(v, list) else [v]
    out: list[float | None] = []
    for x in items:
        if allow_none and _none(x):
            out.append(None)
        elif isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x):
            out.append(float(x))
        else:
            raise CampaignError(f"{where}: {x!r} is not a number" + (" or \"none\"" if allow_none else ""))
    if not out:
        raise CampaignError(f"{where}: empty list")
    return tuple(out)


def parse_layout(v: Any, where: str) -> Layout:
    """A layout from ``"L7"`` or a list of sleeper ids."""
    if isinstance(v, str):
        key = v.strip().upper()
        if key not in THESIS_LAYOUTS:
            raise CampaignError(f"{where}: unknown layout {v!r} (L1…L16 or a list of sleeper ids)")
        from railrec.simulate.layouts import LAYOUTS

        return Layout(key, tuple(LAYOUTS[key]))
    if isinstance(v, list) and len(v) >= 1 and all(isinstance(x, int) and not isinstance(x, bool)
                                                   and x >= 1 for x in v):
        if len(set(v)) != len(v):
            raise CampaignError(f"{where}: duplicate sleeper ids in {v!r}")
        s = tuple(sorted(v))
        return Layout("S" + "-".join(str(x) for x in s), s)
    raise CampaignError(f"{where}: {v!r} is not a layout (L1…L16 or a list of sleeper ids ≥ 1)")


def _group(d: Mapping[str, Any], defaults: Mapping[str, Any], where: str, name: str) -> Group:
    d = {**defaults, **d}
    for k in d:
        if k not in _GROUP_KEYS:
            raise CampaignError(f"{where}: unknown key {k!r} (known: {', '.join(sorted(_GROUP_KEYS))})")
    if "layouts" not in d:
        raise CampaignError(f"{where}: missing key 'layouts'")
    lays = d["layouts"] if isinstance(d["layouts"], list) and (
        not d["layouts"] or not isinstance(d["layouts"][0], int)) else [d["layouts"]]
    layouts = tuple(parse_layout(x, f"{where}.layouts") for x in lays)
    if not layouts:
        raise CampaignError(f"{where}.layouts: empty list")
    cog = d.get("cog_offsets_m", [[0.0, 0.0]])
    if not (isinstance(cog, list) and all(isinstance(c, list) and len(c) == 2 and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in c) for c in cog) and cog):
        raise CampaignError(f"{where}.cog_offsets_m: expected a list of [xb, yb] pairs in m")
    ans = d.get("analyzers", ["tda", "fda"])
    if isinstance(ans, str):
        ans = [a.strip() for a in ans.split(",") if a.strip()]
    if not (isinstance(ans, list) and ans and all(isinstance(a, str) for a in ans)):
        raise CampaignError(f"{where}.analyzers: expected a list of analyzer names")
    for key in ("iterations", "count_iterations"):
        v = d.get(key, 1 if key == "iterations" else 0)
        if not isinstance(v, int) or isinstance(v, bool) or v < (1 if key == "iterations" else 0):
            raise CampaignError(f"{where}.{key}: {v!r} must be an integer ≥ "
                                f"{1 if key == 'iterations' else 0}")
    for key in ("vehicle", "train", "kind"):
        if key in d and not isinstance(d[key], str):
            raise CampaignError(f"{where}.{key}: {d[key]!r} must be a string")
    fs = _floats(d.get("fs_hz", 1000.0), f"{where}.fs_hz", False)
    speeds = _floats(d.get("speeds_mps", [20.0]), f"{where}.speeds_mps", False)
    if any(v <= 0 for v in speeds):  # type: ignore[operator]
        raise CampaignError(f"{where}.speeds_mps: speeds must be > 0")
    masses = _floats(d.get("masses_t", ["none"]), f"{where}.masses_t", True)
    if any(m is not None and m <= 0 for m in masses):
        raise CampaignError(f"{where}.masses_t: masses must be > 0")
    lp = _floats(d.get("lowpass_hz", ["none"]), f"{where}.lowpass_hz", True)
    if any(f is not None and (f <= 0 or f >= fs[0] / 2) for f in lp):  # type: ignore[operator]
        raise CampaignError(f"{where}.lowpass_hz: f_n must be in (0, fs/2)")
    return Group(
        name=name, layouts=layouts, vehicle=d.get("vehicle", "manchester"), train=d.get("train"),
        speeds_mps=speeds, masses_t=masses,  # type: ignore[arg-type]
        snrs_db=_floats(d.get("snr_db", ["none"]), f"{where}.snr_db", True),
        lowpass_hz=lp, cog_offsets_m=tuple((float(a), float(b)) for a, b in cog),
        iterations=d.get("iterations", 1), count_iterations=d.get("count_iterations", 0),
        analyzers=tuple(ans), fs_hz=float(fs[0]), kind=d.get("kind", "load_cell"))


#: campaign and group names: letters, digits and ``_ . , + = @ ( ) -`` and spaces, starting with a
#: letter or digit, at most 80 characters (they appear in file names and in the report)
_NAME = re.compile(r"[^\W_][\w .,+=@()-]{0,79}")


def check_name(v: Any, where: str) -> str:
    """A campaign or group name, or a :class:`CampaignError` (checked before any work: names
    become parts of output file names, e.g. ``wim_<group>.png``)."""
    if not isinstance(v, str) or not _NAME.fullmatch(v) or v != v.strip():
        raise CampaignError(f"{where}: {v!r} is not a valid name (letters, digits, spaces and "
                            "_ . , + = @ ( ) -, starting with a letter or digit, at most 80 "
                            "characters; no '/', no control characters)")
    return v


def _file_part(name: str) -> str:
    """``name`` as one safe file-name component (names from cached data are not trusted)."""
    s = re.sub(r"[^\w.,+=@()-]", "_", str(name)).lstrip(".")
    return s[:80] or "_"


def campaign_from_dict(d: Mapping[str, Any], source: str = "<dict>") -> Campaign:
    """Build and validate a :class:`Campaign` from the parsed TOML structure.

    Raises
    ------
    CampaignError — unknown key, bad value (the message names the file and key).
    """
    for k in d:
        if k not in _TOP_KEYS:
            raise CampaignError(f"unknown key {k!r} (known: {', '.join(sorted(_TOP_KEYS))})", source)
    name = d.get("name", Path(source).stem if source not in ("<dict>", "preset") else "campaign")
    defaults = {k: v for k, v in d.items() if k in _GROUP_KEYS and k != "name"}
    try:
        check_name(name, "name")
        if "group" in d:
            if not isinstance(d["group"], list) or not d["group"]:
                raise CampaignError("group: expected [[group]] tables")
            names = []
            groups = []
            for i, g in enumerate(d["group"]):
                if not isinstance(g, dict):
                    raise CampaignError(f"group[{i}]: expected a [[group]] table")
                gname = check_name(g.get("name", f"group{i + 1}"), f"group[{i}].name")
                if gname in names:
                    raise CampaignError(f"group[{i}].name: duplicate group name {gname!r}")
                names.append(gname)
                groups.append(_group({k: v for k, v in g.items() if k != "name"}, defaults,
                                     f"group[{i}]", gname))
        else:
            groups = [_group({}, defaults, "campaign", "main")]
        settings = d.get("settings", {})
        if not isinstance(settings, dict) or not all(isinstance(v, dict) for v in settings.values()):
            raise CampaignError("settings: expected [settings.<analyzer>] tables")
        rec = d.get("recommendation", {})
        try:
            recommendation = Recommendation(**{k: float(v) for k, v in rec.items()})
        except TypeError:
            raise CampaignError(f"recommendation: unknown key in {sorted(rec)} "
                                "(known: speed_pct, count_pct, wim_pct)") from None
        seed = d.get("seed", 1)
        chunk = d.get("chunk", 100)
        if not isinstance(seed, int) or seed < 0:
            raise CampaignError(f"seed: {seed!r} must be an integer ≥ 0")
        if not isinstance(chunk, int) or chunk < 1:
            raise CampaignError(f"chunk: {chunk!r} must be an integer ≥ 1")
    except CampaignError as err:
        if err.path is None and source not in ("<dict>",):
            raise CampaignError(err.message, source) from None
        raise
    return Campaign(name=str(name), groups=tuple(groups), seed=seed, settings=settings, chunk=chunk,
                    description=str(d.get("description", "")), recommendation=recommendation,
                    timing=bool(d.get("timing", True)), source=source)


def load_campaign(path: str | Path) -> Campaign:
    """Read a campaign TOML file."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as err:
        raise CampaignError(f"cannot read campaign file: {err.strerror}", p) from None
    except tomllib.TOMLDecodeError as err:
        raise CampaignError(f"invalid TOML: {err}", p) from None
    return campaign_from_dict(data, str(p))


# =================================================================== presets
PRESETS: dict[str, dict[str, Any]] = {
    "quick": {
        "name": "quick",
        "description": "Smoke test: 3 layouts × 3 speeds × 2 masses × 2 SNR, few iterations, "
                       "plus one noise-free WIM cell.",
        "chunk": 20,
        "group": [
            {"name": "speed-count", "layouts": ["L1", "L3", "L7"], "speeds_mps": [10.0, 40.0, 70.0],
             "masses_t": [10.0, 50.0], "snr_db": [8.0, 4.0], "iterations": 5,
             "count_iterations": 10, "analyzers": ["tda", "fda"]},
            {"name": "wim", "layouts": ["L7"], "speeds_mps": [20.0], "masses_t": [30.0],
             "lowpass_hz": [20.0], "analyzers": ["wim"]},
        ],
    },
    "thesis-ch3": {
        "name": "thesis-ch3",
        "description": "Thesis ch. 3 (Tab. 3.1–3.3): 16 layouts × 9 speeds 2–80 m/s × 5 car-body "
                       "masses 10–50 t × SNR 8/4 dB; 50 Monte Carlo iterations for speed and "
                       "crossing times (the thesis converged at 40–49), 1000 for axle counts.",
        "group": [
            {"name": "ch3", "layouts": list(THESIS_LAYOUTS), "speeds_mps": list(SPEEDS_CH3),
             "masses_t": [10.0, 20.0, 30.0, 40.0, 50.0], "snr_db": [8.0, 4.0], "iterations": 50,
             "count_iterations": 1000, "analyzers": ["tda", "fda"]},
        ],
    },
    "thesis-ch6": {
        "name": "thesis-ch6",
        "description": "Thesis ch. 6: WIM on the Tab. 6.1 grid (V 10–40 m/s × M 20–50 t × f_n "
                       "10–40 Hz, reference station x = 33, 34.2, 38.4 m), the Tab. 6.3 CoG offsets "
                       "(M = 10 t, f_n = 20 Hz) and layouts 1–16 at f_n = 20 Hz; noise-free as in "
                       "the thesis.",
        "analyzers": ["wim"],
        "group": [
            {"name": "wheel-loads", "layouts": [list(CH6_LAYOUT)],
             "speeds_mps": [10.0, 20.0, 30.0, 40.0], "masses_t": [20.0, 30.0, 40.0, 50.0],
             "lowpass_hz": [10.0, 20.0, 30.0, 40.0]},
            {"name": "cog-x", "layouts": [list(CH6_LAYOUT)], "speeds_mps": [10.0, 20.0, 30.0, 40.0],
             "masses_t": [10.0], "lowpass_hz": [20.0],
             "cog_offsets_m": [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]},
            {"name": "cog-y", "layouts": [list(CH6_LAYOUT)], "speeds_mps": [10.0, 20.0, 30.0, 40.0],
             "masses_t": [10.0], "lowpass_hz": [20.0],
             "cog_offsets_m": [[0.0, 0.0], [0.0, 0.1], [0.0, 0.2], [0.0, 0.3], [0.0, 0.4],
                               [0.0, 0.5]]},
            {"name": "layouts", "layouts": list(THESIS_LAYOUTS),
             "speeds_mps": [10.0, 20.0, 30.0, 40.0], "masses_t": [20.0, 30.0, 40.0, 50.0],
             "lowpass_hz": [20.0]},
        ],
    },
}


def get_campaign(ref: str | Path) -> Campaign:
    """A preset name (``quick``, ``thesis-ch3``, ``thesis-ch6``) or a campaign TOML path."""
    key = str(ref)
    if key in PRESETS:
        return campaign_from_dict(PRESETS[key], "preset")
    p = Path(key)
    if p.suffix.lower() != ".toml" and not p.exists():
        raise CampaignError(f"unknown preset {key!r} (presets: {', '.join(PRESETS)}; "
                            "or a campaign .toml file)")
    return load_campaign(p)


# ================================================================== planning
def _digest(obj: Any, n: int = 16) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:n]


def _stable_seed(*parts: Any) -> int:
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

    def kwargs(self) -> dict[str, Any]:
        kw: dict[str, Any] = dict(speed_mps=self.speed_mps, layout=self.layout.sim_spec, fs=self.fs_hz,
                                  lowpass_hz=self.lowpass_hz, snr_db=None, xb=self.xb, yb=self.yb,
                                  seed=self.seed, kind=self.kind)
        if self.train is not None:
            kw["train"] = self.train
        else:
            kw["vehicle"] = self.vehicle
            kw["carbody_mass_t"] = self.mass_t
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

    def cost_proxy(self) -> float:
        n_speed = max(0, min(self.it1, self.speed_iterations) - self.it0)
        n_count = (self.it1 - self.it0) - n_speed
        per = self.sim.cost_proxy() * (1 + 0.5 * self.sim.layout.n_sleepers)
        weight = len(self.analyzers) + (3 if "wim" in self.analyzers else 0)
        return per * (n_speed * weight + n_count * len(COUNTERS))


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
                            sk = {"layout": lay.sleepers, "vehicle": g.vehicle, "train": g.train,
                                  "speed": v, "mass": m, "fn": fn, "xb": xb, "yb": yb, "fs": g.fs_hz,
                                  "kind": g.kind, "seed": c.seed}
                            key = _digest(sk)
                            sim = sims.setdefault(key, SimTask(key, lay, g.vehicle, g.train, v, m, fn,
                                                               xb, yb, g.fs_hz, g.kind, c.seed))
                            for snr in g.snrs_db:
                                n = g.n_iter(snr)
                                speed_it = 1 if snr is None else g.iterations
                                for it0 in range(0, n, c.chunk):
                                    it1 = min(n, it0 + c.chunk)
                                    uk = _digest({"sim": key, "group": g.name, "snr": snr, "it": [it0, it1],
                                                  "speed_it": speed_it, "an": g.analyzers,
                                                  "fp": fingerprint, "seed": c.seed,
                                                  "metrics": (METRICS_VERSION if it0 < speed_it
                                                              else COUNT_METRICS_VERSION),
                                                  "campaign": c.name}, 20)
                                    units.append(Unit(uk, g.name, sim, snr, it0, it1, speed_it,
                                                      tuple(g.analyzers)))
    return Plan(c, sims, units, dict(fingerprint))


# ================================================================= execution
_W: dict[str, Any] = {}


def _default_backend() -> tuple[Callable[..., Any], Callable[..., Any]]:
    from railrec.simulate import add_noise, simulate

    return simulate, add_noise


def _init_worker(names: Sequence[str], settings: Mapping[str, Mapping[str, Any]],
                 backend: tuple[Callable[..., Any], Callable[..., Any]] | None = None) -> None:
    """Build the analyzers once per worker process."""
    import warnings

    warnings.filterwarnings("ignore")
    from railrec.analysis import Pipeline

    pipe = Pipeline(list(names), settings) if names else None
    _W["pipe"] = pipe
    _W["backend"] = backend
    _W["clean"] = (None, None)


def _backend() -> tuple[Callable[..., Any], Callable[..., Any]]:
    b = _W.get("backend")
    return b if b is not None else _default_backend()


def _atomic_bytes(path: Path, data: bytes) -> None:
    """Write a campaign output crash-safely (temp file, fsync, rename)."""
    from railrec.mcapio import atomic_output

    with atomic_output(path) as f:
        f.write(data)


def _savefig(fig: Any, path: Path, dpi: int = 90) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    _atomic_bytes(path, buf.getvalue())


def _run_sim(sim: SimTask, cache: str) -> tuple[str, float, str | None]:
    """Simulate one noise-free passage into the cache; returns (key, seconds, error)."""
    path = Path(cache) / f"{sim.key}.npz"
    if path.exists():
        return sim.key, 0.0, None
    t0 = time.perf_counter()
    simulate, _ = _backend()
    try:
        p = simulate(**sim.kwargs())
    except RailrecError as err:
        return sim.key, time.perf_counter() - t0, str(err)
    except Exception as err:  # a simulator bug must not stop the campaign
        return sim.key, time.perf_counter() - t0, f"{type(err).__name__}: {err}"
    save_npz(p, path)
    return sim.key, time.perf_counter() - t0, None


def _load_clean(sim: SimTask, cache: str) -> Any:
    """The cached noise-free passage of ``sim``. The cache is data (``.npz``, no pickle),
    validated on load; a damaged or tampered file is simulated again."""
    key, p = _W.get("clean", (None, None))
    if key == sim.key:
        return p
    path = Path(cache) / f"{sim.key}.npz"
    try:
        p = load_npz(path)
    except PassageFormatError as err:
        logger.warning("campaign cache: %s; simulating it again", err)
        with contextlib.suppress(OSError):
            path.unlink()
        _, _, error = _run_sim(sim, cache)
        if error is not None:
            raise CampaignError(f"cannot re-simulate a damaged cache entry: {error}", path)
        p = load_npz(path)
    _W["clean"] = (sim.key, p)
    return p


def _rel_pct(est: float | None, true: float) -> float:
    if est is None or not np.isfinite(est) or true == 0:
        return float("nan")
    return 100.0 * (float(est) - true) / true


def _fda_time_errors(summary: Mapping[str, Any], truth: Mapping[str, Any]) -> tuple[float, float]:
    """(max over axles and sensors of |t̂−t|/t in %, the same in ms); NaN when counts differ."""
    est = summary.get("axle_times_s") or {}
    true = truth.get("axle_times_s") or {}
    worst_pct, worst_ms, n = 0.0, 0.0, 0
    for sid, tt in true.items():
        te = est.get(sid)
        if te is None or len(te) != len(tt):
            return float("nan"), float("nan")
        for a, b in zip(te, tt):
            if a is None or b is None or not np.isfinite(a):
                return float("nan"), float("nan")
            d = abs(float(a) - float(b))
            worst_ms = max(worst_ms, d * 1e3)
            if b > 0:
                worst_pct = max(worst_pct, 100.0 * d / float(b))
            n += 1
    return (worst_pct, worst_ms) if n else (float("nan"), float("nan"))


def first_sleeper(truth: Mapping[str, Any]) -> str | None:
    """The sensor the train reaches first (smallest true crossing time; ties: truth order)."""
    times = truth.get("axle_times_s") or {}
    return min(times, key=lambda sid: min(times[sid])) if times else None


def _fda_first_sleeper_errors(summary: Mapping[str, Any], truth: Mapping[str, Any]) -> str:
    """Per-axle |t̂−t|/t in % on the first sleeper (thesis eq. 3.2, Fig. 3.17), as a JSON list;
    "" when the axle counts differ (no axle-to-axle match)."""
    sid = first_sleeper(truth)
    if sid is None:
        return ""
    tt = (truth.get("axle_times_s") or {})[sid]
    te = (summary.get("axle_times_s") or {}).get(sid)
    if te is None or len(te) != len(tt):
        return ""
    out = []
    for a, b in zip(te, tt):
        if a is None or not np.isfinite(a) or not b:
            return ""
        out.append(round(100.0 * abs(float(a) - float(b)) / float(b), 9))
    return json.dumps(out)


def _wim_metrics(summary: Mapping[str, Any], truth: Mapping[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {"e_max_pct": float("nan"), "mass_err_pct": float("nan"),
                           "cog_x_err_m": float("nan"), "cog_y_err_m": float("nan"),
                           "wheel_err_pct": ""}
    wl = summary.get("wheel_loads_kN") or {}
    st = truth.get("static_wheel_loads_N") or {}
    errs: dict[str, list[float]] = {}
    ok = True
    for rail in ("left", "right"):
        e, t = wl.get(rail), st.get(rail)
        if e is None or t is None or len(e) != len(t):
            ok = False
            out["status"] = "axle_mismatch"
            out["error"] = f"{0 if e is None else len(e)} wheels estimated, {len(t or [])} true"
            break
        errs[rail] = [_rel_pct(None if a is None else a * 1e3, b) for a, b in zip(e, t)]
    if ok and errs:
        allv = np.abs(np.array(errs["left"] + errs["right"], dtype=float))
        out["e_max_pct"] = float(np.max(allv)) if np.all(np.isfinite(allv)) else float("nan")
        out["wheel_err_pct"] = json.dumps({k: [round(x, 6) for x in v] for k, v in errs.items()})
    tv = truth.get("vehicles") or []
    true_mass = sum(float(v.get("mass_t", 0.0)) for v in tv)
    if summary.get("total_mass_t") is not None and true_mass > 0:
        out["mass_err_pct"] = _rel_pct(summary["total_mass_t"], true_mass)
    ev = summary.get("vehicles") or []
    if ev and tv and len(ev) == len(tv):
        dx = [abs(float(a["cog_m"]["x"]) - float(b["cog_m"]["x"])) for a, b in zip(ev, tv)
              if a.get("cog_m") and a["cog_m"].get("x") is not None]
        dy = [abs(float(a["cog_m"]["y"]) - float(b["cog_m"]["y"])) for a, b in zip(ev, tv)
              if a.get("cog_m") and a["cog_m"].get("y") is not None]
        if dx:
            out["cog_x_err_m"] = max(dx)
        if dy:
            out["cog_y_err_m"] = max(dy)
    return out


ROW_COLUMNS = ("campaign", "group", "layout", "n_sleepers", "spacing", "length_m", "vehicle",
               "speed_mps", "mass_t", "lowpass_hz", "xb_m", "yb_m", "snr_db", "it", "noise_seed",
               "phase", "analyzer", "status", "error", "time_ms", "speed_est_mps", "speed_err_pct",
               "axle_count", "true_axle_count", "count_ok", "t_err_max_pct", "t_err_max_ms",
               "e_max_pct", "mass_err_pct", "cog_x_err_m", "cog_y_err_m", "wheel_err_pct",
               "t_err_first_pct")


def analyze_iteration(analyzers: Mapping[str, Any], order: Sequence[str], noisy: Any,
                      truth: Mapping[str, Any], count_only: bool) -> list[dict[str, Any]]:
    """Run the analyzers on one noisy passage; one metrics dict per analyzer (no base columns)."""
    results: dict[str, Any] = {}
    rows = []
    for name in order:
        if count_only and name not in COUNTERS:
            continue
        a = analyzers[name]
        row: dict[str, Any] = {"analyzer": name, "phase": "count" if count_only else "speed",
                               "status": "ok", "error": ""}
        missing = [r for r in a.requires if r not in results]
        if missing:
            row.update(status="failed", error=f"needs {', '.join(missing)} (failed)")
            rows.append(row)
            continue
        upstream = {r: results[r].stored() for r in a.requires}
        t0 = time.perf_counter()
        try:
            res = run_analyzer(a, noisy, upstream)
        except Exception as err:  # record, never stop the campaign
            row.update(status="failed", error=f"{type(err).__name__}: {err}"[:300],
                       time_ms=1e3 * (time.perf_counter() - t0))
            rows.append(row)
            continue
        row["time_ms"] = 1e3 * (time.perf_counter() - t0)
        results[name] = res
        s = res.summary
        if name in COUNTERS or "speed_mps" in s:
            v = s.get("speed_mps")
            row["speed_est_mps"] = float("nan") if v is None else float(v)
            row["speed_err_pct"] = _rel_pct(v, float(truth["speed_mps"]))
            n = s.get("axle_count")
            row["axle_count"] = -1 if n is None else int(n)
            row["true_axle_count"] = int(truth.get("axle_count", -1))
            row["count_ok"] = bool(n is not None and int(n) == int(truth.get("axle_count", -1)))
            if v is None:
                row["status"] = "no_train"
        if name == "fda" and not count_only:
            row["t_err_max_pct"], row["t_err_max_ms"] = _fda_time_errors(s, truth)
            row["t_err_first_pct"] = _fda_first_sleeper_errors(s, truth)
        if name == "wim":
            row.update(_wim_metrics(s, truth))  # may set status "axle_mismatch"
        rows.append(row)
    return rows


def _unit_rows(unit: Unit, campaign: str, cache: str) -> list[dict[str, Any]]:
    pipe = _W["pipe"]
    order = [n for n in pipe.order]
    clean = _load_clean(unit.sim, cache)
    truth = clean.truth or {}
    _, add_noise = _backend()
    lay = unit.sim.layout
    base = {"campaign": campaign, "group": unit.group, "layout": lay.name,
            "n_sleepers": lay.n_sleepers, "spacing": -1 if lay.spacing is None else lay.spacing,
            "length_m": lay.length_m, "vehicle": unit.sim.train or unit.sim.vehicle,
            "speed_mps": unit.sim.speed_mps,
            "mass_t": float("nan") if unit.sim.mass_t is None else unit.sim.mass_t,
            "lowpass_hz": float("nan") if unit.sim.lowpass_hz is None else unit.sim.lowpass_hz,
            "xb_m": unit.sim.xb, "yb_m": unit.sim.yb,
            "snr_db": float("nan") if unit.snr_db is None else unit.snr_db}
    wanted = set(unit.analyzers)
    analyzers = pipe.analyzers
    # requested analyzers plus their requirements, in dependency order
    need = set()
    for n in order:
        if n in wanted or any(n in analyzers[w].requires for w in wanted if w in analyzers):
            need.add(n)
    order = [n for n in order if n in need]
    rows = []
    for it in range(unit.it0, unit.it1):
        if unit.snr_db is None:
            seed = 0
            noisy = clean
        else:
            seed = _stable_seed(unit.sim.key, unit.snr_db, it) % (2**31 - 1)
            noisy = add_noise(clean, unit.snr_db, seed)
        count_only = it >= unit.speed_iterations
        for r in analyze_iteration(analyzers, order, noisy, truth, count_only):
            rows.append({**base, "it": it, "noise_seed": seed, **r})
    return rows


def _arrow_table(rows: list[dict[str, Any]]):
    import pyarrow as pa

    cols: dict[str, list[Any]] = {c: [] for c in ROW_COLUMNS}
    for r in rows:
        for c in ROW_COLUMNS:
            cols[c].append(r.get(c))
    types = {"campaign": pa.string(), "group": pa.string(), "layout": pa.string(),
             "vehicle": pa.string(), "phase": pa.string(), "analyzer": pa.string(),
             "status": pa.string(), "error": pa.string(), "wheel_err_pct": pa.string(),
             "t_err_first_pct": pa.string(),
             "n_sleepers": pa.int32(), "spacing": pa.int32(), "it": pa.int32(),
             "noise_seed": pa.int64(), "axle_count": pa.int32(), "true_axle_count": pa.int32(),
             "count_ok": pa.bool_()}
    arrays = {}
    for c in ROW_COLUMNS:
        t = types.get(c, pa.float64())
        vals = cols[c]
        if t == pa.float64():
            vals = [float("nan") if v is None else float(v) for v in vals]
        elif t == pa.string():
            vals = ["" if v is None else str(v) for v in vals]
        arrays[c] = pa.array(vals, type=t)
    return pa.table(arrays)


def _run_unit(unit: Unit, campaign: str, cache: str, out_dir: str) -> tuple[str, float, int]:
    import pyarrow.parquet as pq

    t0 = time.perf_counter()
    rows = _unit_rows(unit, campaign, cache)
    table = _arrow_table(rows)
    path = Path(out_dir) / f"{unit.key}.parquet"
    buf = io.BytesIO()
    pq.write_table(table, buf, compression="zstd")
    _atomic_bytes(path, buf.getvalue())
    return unit.key, time.perf_counter() - t0, len(rows)


@dataclass
class RunStats:
    """What a campaign run did (wall times in s)."""

    sims_total: int = 0
    sims_run: int = 0
    sims_failed: dict[str, str] = field(default_factory=dict)
    units_total: int = 0
    units_run: int = 0
    rows: int = 0
    sim_seconds: float = 0.0
    analysis_seconds: float = 0.0
    wall_seconds: float = 0.0
    estimate_seconds: float | None = None
    jobs: int = 1


def _pool(jobs: int, names: Sequence[str], settings: Mapping[str, Any], backend: Any):
    from concurrent.futures import ProcessPoolExecutor
    import multiprocessing as mp

    ctx = mp.get_context("spawn") if os.name == "nt" else mp.get_context("fork")
    return ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_init_worker,
                               initargs=(tuple(names), dict(settings), backend))


class _DaskPool:
    """Campaign work on a Dask cluster: ``scheduler`` address, or a LocalCluster of ``jobs``
    single-threaded worker processes bound to 127.0.0.1. Workers share the output directory
    by path (shared filesystem), like the batch engine."""

    def __init__(self, jobs: int, scheduler: str | None, names: Sequence[str],
                 settings: Mapping[str, Any], backend: Any):
        from railrec.daskcluster import connect

        # a local cluster: mutual TLS on 127.0.0.1, no dashboard (docs/security.md)
        self._stack = contextlib.ExitStack()
        self.client = self._stack.enter_context(connect(scheduler, jobs))
        # build the analyzers once in every worker (workers joining later are not initialised)
        self.client.run(_init_worker, tuple(names), dict(settings), backend)
        self.executor = self.client.get_executor(pure=False)

    def submit(self, fn: Callable[..., Any], *args: Any):
        return self.executor.submit(fn, *args)

    def __enter__(self):
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stack.close()


class _Inline:
    """A serial stand-in for the process pool (jobs=1, tests)."""

    def __init__(self, names: Sequence[str], settings: Mapping[str, Any], backend: Any):
        _init_worker(names, settings, backend)

    def submit(self, fn: Callable[..., Any], *args: Any):
        from concurrent.futures import Future

        f: Future = Future()
        try:
            f.set_result(fn(*args))
        except BaseException as err:  # noqa: BLE001 - forwarded to the caller
            f.set_exception(err)
        return f

    def shutdown(self, wait: bool = True, cancel_futures: bool = False) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc: Any) -> None:
        pass


def _progress(enabled: bool):
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                               TimeElapsedColumn, TimeRemainingColumn)

    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn(),
                    disable=not enabled, transient=False)


def _all_names(c: Campaign) -> list[str]:
    names: list[str] = []
    for g in c.groups:
        for a in g.analyzers:
            if a not in names:
                names.append(a)
        if g.count_iterations > g.iterations:
            for a in COUNTERS:
                if a in g.analyzers and a not in names:
                    names.append(a)
    return names


def _unit_size(u: "Unit") -> float:
    """Per-iteration size of a unit (record samples × sensor factor), see :meth:`Unit.cost_proxy`."""
    return u.sim.cost_proxy() * (1 + 0.5 * u.sim.layout.n_sleepers)


def estimate(plan: Plan, jobs: int, cache: Path, backend: Any = None,
             pilot_iterations: int = 3) -> tuple[float, dict[str, float]]:
    """Estimate the wall time (s) of the remaining work from pilot runs in this process.

    Two pilots, the smallest and the largest unit (their simulations are kept in the cache,
    not wasted), time a few iterations of the analyzers each. The analysis time per iteration
    is fitted as ``k · size^α`` between them (α in [0, 1.2]: the analyzers decimate long, slow
    records, so the cost grows less than linearly with the record length); simulations scale
    linearly with their time steps. The sum is divided by ``jobs``.
    """
    units = [u for u in plan.units if u.snr_db is not None] or plan.units
    if not units:
        return 0.0, {}
    pending_sims = [s for s in plan.sims.values() if not (cache / "sims" / f"{s.key}.npz").exists()]
    by_size = sorted(units, key=_unit_size)
    pilots: list[Unit] = []  # the smallest, the median and the largest unit (distinct sizes)
    for u in (by_size[0], by_size[len(by_size) // 2], by_size[-1]):
        if not pilots or _unit_size(u) > 1.5 * _unit_size(pilots[-1]):
            pilots.append(u)
    # warm-up (JIT compilation, imports) on the cheapest other pending simulation (cached)
    pilot_keys = {pu.sim.key for pu in pilots}
    others = sorted((s for s in pending_sims if s.key not in pilot_keys), key=lambda s: s.cost_proxy())
    _run_sim(others[0] if others else pilots[0].sim, str(cache / "sims"))
    t_sim_rate: list[float] = []

    def timed(u: "Unit") -> float:  # mean wall time of one _unit_rows call, >= 0.3 s of runs
        runs, t0 = 0, time.perf_counter()
        while runs < 1 or (time.perf_counter() - t0 < 0.3 and runs < 30):
            _unit_rows(u, plan.campaign.name, str(cache / "sims"))
            runs += 1
        return (time.perf_counter() - t0) / runs

    # per pilot: P1 = a one-iteration unit (fixed per-unit cost: loading the simulation, the
    # table...) and C = the marginal cost of one weighted iteration (count-only iterations
    # are cheaper than speed iterations; both weighted as in Unit.cost_proxy)
    fits: list[tuple[float, float, float, float]] = []  # (size, P1, C, weight of P1)
    for pu in pilots:
        was_pending = pu.sim in pending_sims and not (cache / "sims" / f"{pu.sim.key}.npz").exists()
        _, t_sim, err = _run_sim(pu.sim, str(cache / "sims"))
        if err:
            raise CampaignError(f"pilot simulation failed: {err}")
        if was_pending and t_sim > 0.0:
            t_sim_rate.append(t_sim / pu.sim.cost_proxy())
        one = dataclasses.replace(pu, it0=0, it1=1, speed_iterations=min(1, pu.speed_iterations))
        more = dataclasses.replace(one, it1=1 + pilot_iterations)
        _unit_rows(one, plan.campaign.name, str(cache / "sims"))  # warm-up
        p1, pk = timed(one), timed(more)
        size = _unit_size(pu)
        w1, wk = one.cost_proxy() / size, more.cost_proxy() / size
        fits.append((size, p1, max(pk - p1, 1e-6) / max(wk - w1, 1e-9), w1))

    def interp(i: int, size: float) -> float:  # piecewise power law through the pilots
        xs = [math.log(f[0]) for f in fits]
        ys = [math.log(max(f[i], 1e-9)) for f in fits]
        x = math.log(size)
        if len(fits) == 1:
            return fits[0][i] * size / fits[0][0]
        j = 0 if x <= xs[1] else len(xs) - 2
        for k in range(len(xs) - 1):
            if xs[k] <= x <= xs[k + 1]:
                j = k
        slope = min(1.2, max(0.0, (ys[j + 1] - ys[j]) / (xs[j + 1] - xs[j])))
        return math.exp(ys[j] + slope * (x - xs[j]))

    w1 = fits[0][3]
    done = {p.stem for p in (cache / "units").glob("*.parquet")}
    analysis = 0.0
    for u in plan.units:
        if u.key in done:
            continue
        s = _unit_size(u)
        analysis += interp(1, s) + max(u.cost_proxy() / s - w1, 0.0) * interp(2, s)
    t_iter = [fits[-1][2] * w1]
    pending_sims = [s for s in pending_sims if not (cache / "sims" / f"{s.key}.npz").exists()]
    rate = max(t_sim_rate) if t_sim_rate else 0.0
    sims = sum(s.cost_proxy() for s in pending_sims) * rate
    total = (analysis + sims) / max(1, jobs)
    return total, {"pilot_sim_s": rate * pilots[-1].sim.cost_proxy(),
                   "pilot_iteration_s": t_iter[-1],
                   "analysis_s": analysis, "simulation_s": sims}


def run_campaign(campaign: Campaign, out: str | Path, jobs: int = 1, progress: bool = True,
                 report: bool = True, backend: tuple[Callable[..., Any], Callable[..., Any]] | None = None,
                 echo: Callable[[str], None] | None = None, engine: str = "local",
                 scheduler: str | None = None) -> RunStats:
    """Run (or resume) a campaign into ``out`` and write results, tables, plots and the report.

    Parameters
    ----------
    campaign : Campaign — the grid
    out : path — output directory (created); finished units in ``out/cache`` are reused
    jobs : int — worker processes (1: in this process)
    progress : bool — rich progress bar
    report : bool — write tables, plots and report.md after the run
    backend : (simulate, add_noise), optional — **internal test hook**: replaces
        :func:`railrec.simulate.simulate` / :func:`~railrec.simulate.add_noise` (e.g. by the
        synthetic passages of ``tests/synthetic.py``); must be picklable for ``jobs > 1``
    echo : callable, optional — where to print the estimate and stage messages (default: log)
    engine : str — "local" (process pool of ``jobs``) or "dask" (``scheduler`` address, or a
        LocalCluster of ``jobs`` workers)
    scheduler : str or None — Dask scheduler address, e.g. ``tcp://10.0.0.5:8786``

    Returns
    -------
    RunStats
    """
    from railrec.analysis import Pipeline

    say = echo or (lambda s: logger.info("%s", s))
    from railrec.safety import check_jobs

    check_jobs(jobs, "jobs")
    if scheduler:
        from railrec.daskcluster import check_scheduler

        check_scheduler(scheduler)
    out = Path(out)
    cache = out / "cache"
    (cache / "sims").mkdir(parents=True, exist_ok=True)
    (cache / "units").mkdir(parents=True, exist_ok=True)
    names = _all_names(campaign)
    try:
        pipe = Pipeline(names, campaign.settings)
    except RailrecError as err:
        raise CampaignError(f"analyzers: {err}") from None
    fp = pipe.fingerprint()
    plan = plan_campaign(campaign, fp)
    _atomic_bytes(out / "campaign.json", json.dumps(_campaign_json(campaign), indent=1).encode())
    stats = RunStats(sims_total=len(plan.sims), units_total=len(plan.units), jobs=jobs)
    t_start = time.perf_counter()
    _init_worker(names, campaign.settings, backend)
    done = {p.stem for p in (cache / "units").glob("*.parquet")}
    todo_units = [u for u in plan.units if u.key not in done]
    missing_before = {k for k in plan.sims if not (cache / "sims" / f"{k}.npz").exists()}
    if todo_units:
        est, parts = estimate(plan, jobs, cache, backend)
        stats.estimate_seconds = est
        say(f"campaign {campaign.name}: {len(plan.sims)} simulations, {len(plan.units)} units "
            f"({len(todo_units)} to run) on {jobs} job(s); estimated wall time "
            f"{est / 60:.1f} min (simulations {parts.get('simulation_s', 0) / 60 / jobs:.1f} min, "
            f"analysis {parts.get('analysis_s', 0) / 60 / jobs:.1f} min; pilot: simulation "
            f"{parts.get('pilot_sim_s', 0):.2f} s, one iteration "
            f"{1e3 * parts.get('pilot_iteration_s', 0):.1f} ms)")
    else:
        say(f"campaign {campaign.name}: all {len(plan.units)} units done (cached); writing outputs")
    todo_sims = [s for s in plan.sims.values() if not (cache / "sims" / f"{s.key}.npz").exists()
                 and any(u.sim.key == s.key for u in todo_units)]
    if engine not in ("local", "dask"):
        raise CampaignError(f"engine={engine!r} must be 'local' or 'dask'")
    if engine == "dask":
        pool = _DaskPool(jobs, scheduler, names, campaign.settings, backend)
    elif jobs <= 1:
        pool = _Inline(names, campaign.settings, backend)
    else:
        pool = _pool(jobs, names, campaign.settings, backend)
    failed_sims: set[str] = set()
    with pool, _progress(progress) as prog:
        if todo_sims:
            task = prog.add_task("simulate", total=len(todo_sims))
            futs = [pool.submit(_run_sim, s, str(cache / "sims"))
                    for s in sorted(todo_sims, key=lambda s: -s.cost_proxy())]
            for f in _as_completed(futs):
                key, dt, err = f.result()
                stats.sim_seconds += dt
                if err:
                    failed_sims.add(key)
                    stats.sims_failed[key] = err
                    logger.warning("simulation %s failed: %s", key, err)
                prog.advance(task)
        runnable = [u for u in todo_units if u.sim.key not in failed_sims]
        if runnable:
            total_cost = sum(u.cost_proxy() for u in runnable)
            task = prog.add_task("analyze", total=len(runnable))
            futs = [pool.submit(_run_unit, u, campaign.name, str(cache / "sims"), str(cache / "units"))
                    for u in sorted(runnable, key=lambda u: (u.sim.key, u.it0))]
            for f in _as_completed(futs):
                _, dt, n = f.result()
                stats.units_run += 1
                stats.analysis_seconds += dt
                stats.rows += n
                prog.advance(task)
            del total_cost
    stats.wall_seconds = time.perf_counter() - t_start
    stats.sims_run = len({k for k in missing_before if (cache / "sims" / f"{k}.npz").exists()})
    say(f"campaign {campaign.name}: ran {stats.sims_run} simulations and {stats.units_run} units in "
        f"{stats.wall_seconds / 60:.2f} min wall time")
    table = collect(plan, out)
    timing = None
    if report:
        if campaign.timing and any(set(COUNTERS) & set(g.analyzers) for g in campaign.groups):
            try:
                timing = measure_timings(campaign, backend=backend)
            except RailrecError as err:
                logger.warning("timing comparison skipped: %s", err)
        write_outputs(plan, table, out, stats, timing)
    return stats


def _as_completed(futs):
    from concurrent.futures import as_completed

    return as_completed(futs)


def _campaign_json(c: Campaign) -> dict[str, Any]:
    return {"name": c.name, "description": c.description, "seed": c.seed, "chunk": c.chunk,
            "settings": c.settings, "source": c.source,
            "groups": [{**{k: v for k, v in dataclasses.asdict(g).items() if k != "layouts"},
                        "layouts": {lay.name: list(lay.sleepers) for lay in g.layouts}}
                       for g in c.groups]}


def collect(plan: Plan, out: Path):
    """Concatenate the finished units of this plan into ``results.parquet`` and ``results.csv``."""
    import pyarrow as pa
    import pyarrow.csv as pcsv
    import pyarrow.parquet as pq

    tables = []
    for u in plan.units:
        p = out / "cache" / "units" / f"{u.key}.parquet"
        if p.exists():
            tables.append(pq.read_table(p))
    # units finished by an older metrics version lack newer columns: filled with nulls
    table = (pa.concat_tables(tables, promote_options="default") if tables
             else _arrow_table([]))
    buf = io.BytesIO()
    pq.write_table(table, buf, compression="zstd")
    _atomic_bytes(out / "results.parquet", buf.getvalue())
    buf = io.BytesIO()
    pcsv.write_csv(table, buf)
    _atomic_bytes(out / "results.csv", buf.getvalue())
    return table


# ================================================================ summaries
class Frame:
    """Minimal column store over the tidy results (numpy arrays by column)."""

    def __init__(self, table: Any):
        self.cols = {name: np.asarray(table.column(name).to_numpy(zero_copy_only=False))
                     for name in table.column_names}
        self.n = table.num_rows

    def __getitem__(self, k: str) -> np.ndarray:
        return self.cols[k]

    def mask(self, **eq: Any) -> np.ndarray:
        m = np.ones(self.n, bool)
        for k, v in eq.items():
            col = self.cols[k]
            if v is None:
                m &= np.isnan(col.astype(float))
            elif isinstance(v, (list, tuple, set)):
                m &= np.isin(col, list(v))
            else:
                m &= col == v
        return m

    def unique(self, k: str, m: np.ndarray | None = None) -> list[Any]:
        col = self.cols[k] if m is None else self.cols[k][m]
        vals = list(dict.fromkeys(col.tolist()))
        try:
            return sorted(vals, key=lambda x: (isinstance(x, float) and math.isnan(x), x))
        except TypeError:
            return vals


def _layout_sort_key(name: str) -> tuple[int, str]:
    return (int(name[1:]), "") if name.startswith("L") and name[1:].isdigit() else (999, name)


def _finite_mean(x: np.ndarray) -> float:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else float("nan")


def speed_tables(f: Frame, analyzer: str, snr: float) -> dict[str, Any]:
    """E_mv (mean over masses of the MC-mean |E_v|) and max E_Mv (with its mass) per layout × speed.

    Also the signed mean (for information) and the number of speed iterations used.
    """
    m = f.mask(analyzer=analyzer, snr_db=snr, phase="speed")
    out: dict[str, Any] = {"E_mv": {}, "E_Mv_max": {}, "E_mv_signed": {}, "n_iter": {},
                           "no_speed": {}, "E_Mv_max_signed": {}}
    if not m.any():
        return out
    lay, spd, mass = f["layout"][m], f["speed_mps"][m], f["mass_t"][m]
    err = f["speed_err_pct"][m].astype(float)
    cells: dict[tuple[str, float], dict[float, list[float]]] = defaultdict(lambda: defaultdict(list))
    for L_, v, M, e in zip(lay, spd, mass, err):
        cells[(L_, float(v))][float(M)].append(e)
    for key, per_mass in cells.items():
        means, signed, n_bad = {}, [], 0
        for M, es in per_mass.items():
            a = np.asarray(es, float)
            n_bad += int(np.sum(~np.isfinite(a)))
            # a passage without a speed estimate counts as 100 % error (it is not silently dropped)
            absd = np.where(np.isfinite(a), np.abs(a), 100.0)
            means[M] = float(absd.mean())
            signed.append(_finite_mean(a))
        out["E_mv"][key] = float(np.mean(list(means.values())))
        Mmax = max(means, key=lambda k: means[k])
        out["E_Mv_max"][key] = (means[Mmax], Mmax)
        out["E_Mv_max_signed"][key] = signed[list(means).index(Mmax)]
        out["E_mv_signed"][key] = float(np.nanmean(signed)) if np.any(np.isfinite(signed)) else float("nan")
        out["n_iter"][key] = min(len(v) for v in per_mass.values())
        out["no_speed"][key] = n_bad
    return out


def thesis_time_error(per_axle: Sequence[Sequence[float]]) -> float:
    """Thesis eq. 3.2 + 3.6 for one mass: the Monte Carlo mean of each axle's error, then the
    maximum over the axles (NaN without iterations)."""
    if not per_axle:
        return float("nan")
    return float(np.max(np.mean(np.asarray(per_axle, float), axis=0)))


def time_tables(f: Frame, snr: float) -> dict[str, Any]:
    """FDA crossing times per layout × speed, in %.

    ``E_mTimax`` / ``E_MTimax_max`` (with its mass): conservative, the per-passage maximum over
    axles and sensors, then Monte Carlo and mass means. ``E_mTimax_th`` / ``E_MTimax_th_max``:
    the thesis definition on the first sleeper (eq. 3.2 + 3.6, NaN for rows written before
    metrics version 3). Also the worst error in ms and the passages left out (wrong count).
    """
    m = f.mask(analyzer="fda", snr_db=snr, phase="speed")
    out: dict[str, Any] = {"E_mTimax": {}, "E_MTimax_max": {}, "ms_max": {}, "excluded": {},
                           "E_mTimax_th": {}, "E_MTimax_th_max": {}}
    cells: dict[tuple[str, float], dict[float, list[tuple[float, float]]]] = defaultdict(
        lambda: defaultdict(list))
    firsts: dict[tuple[str, float], dict[float, list[list[float]]]] = defaultdict(
        lambda: defaultdict(list))
    col = f.cols.get("t_err_first_pct")
    first_vals = col[m] if col is not None else [None] * int(m.sum())
    for L_, v, M, e, ms, fe in zip(f["layout"][m], f["speed_mps"][m], f["mass_t"][m],
                                   f["t_err_max_pct"][m], f["t_err_max_ms"][m], first_vals):
        cells[(L_, float(v))][float(M)].append((float(e), float(ms)))
        if fe:
            firsts[(L_, float(v))][float(M)].append(json.loads(fe))
    for key, per_mass in firsts.items():
        th = {}
        for M, lists in per_mass.items():
            n_ax = Counter(len(x) for x in lists).most_common(1)[0][0]
            th[M] = thesis_time_error([x for x in lists if len(x) == n_ax])
        out["E_mTimax_th"][key] = _finite_mean(np.array(list(th.values())))
        Mmax = max(th, key=lambda k: th[k])
        out["E_MTimax_th_max"][key] = (th[Mmax], Mmax)
    for key, per_mass in cells.items():
        means = {}
        worst_ms = 0.0
        excluded = 0
        for M, es in per_mass.items():
            a = np.array([x for x, _ in es])
            excluded += int(np.sum(~np.isfinite(a)))
            means[M] = _finite_mean(a)
            b = np.array([y for _, y in es])
            worst_ms = max(worst_ms, float(np.nanmax(b)) if np.any(np.isfinite(b)) else float("nan"))
        out["E_mTimax"][key] = _finite_mean(np.array(list(means.values())))
        fin = {k: v for k, v in means.items() if math.isfinite(v)}
        Mmax = max(fin, key=lambda k: fin[k]) if fin else next(iter(means))
        out["E_MTimax_max"][key] = (means[Mmax], Mmax)
        out["ms_max"][key] = worst_ms
        out["excluded"][key] = excluded
    return out


def count_tables(f: Frame, analyzer: str, snr: float) -> dict[str, Any]:
    """E_N per layout × speed: worst mass (%), wrong counts and passages in the cell."""
    m = f.mask(analyzer=analyzer, snr_db=snr)
    out: dict[str, Any] = {"E_N_max": {}, "wrong": {}, "n": {}, "per_mass": {}}
    cells: dict[tuple[str, float], dict[float, list[bool]]] = defaultdict(lambda: defaultdict(list))
    for L_, v, M, ok in zip(f["layout"][m], f["speed_mps"][m], f["mass_t"][m], f["count_ok"][m]):
        cells[(L_, float(v))][float(M)].append(bool(ok))
    for key, per_mass in cells.items():
        rates = {M: 100.0 * (1 - np.mean(oks)) for M, oks in per_mass.items()}
        out["E_N_max"][key] = max(rates.values())
        out["wrong"][key] = int(sum(len(o) - sum(o) for o in per_mass.values()))
        out["n"][key] = int(sum(len(o) for o in per_mass.values()))
        out["per_mass"][key] = rates
    return out


def _md_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _fmt(x: float, nd: int = 2) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    if abs(x) < 0.01 and x != 0:
        return f"{x:.3f}"
    return f"{x:.{nd}f}"


# ============================================================ reference data
def reference_dir() -> Path:
    return Path(str(resources.files("railrec") / "campaign_reference"))


def load_reference(name: str) -> list[dict[str, str]]:
    """Rows of a shipped thesis table (``tab3_4`` …), as dicts of strings."""
    p = reference_dir() / f"{name}.csv"
    with open(p, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def reference_sources() -> dict[str, Any]:
    return json.loads((reference_dir() / "sources.json").read_text(encoding="utf-8"))


#: (thesis table, analyzer, SNR, metric) of the ch. 3 speed tables
SPEED_REFS = (("3.4", "tda", 8.0, "E_mv"), ("3.5", "tda", 8.0, "E_Mv_max"), ("3.6", "tda", 4.0, "E_mv"),
              ("3.8", "fda", 8.0, "E_mv"), ("3.9", "fda", 8.0, "E_Mv_max"), ("3.10", "fda", 4.0, "E_mv"),
              ("3.11", "fda", 4.0, "E_Mv_max"))
#: SPEC.md "Targets": where the thesis shows less than this (%), the target is this
TARGET_FLOOR_PCT = 0.05


def _beats(ours: float, theirs: float) -> bool | None:
    if ours is None or not math.isfinite(ours):
        return None
    return ours <= max(abs(theirs), TARGET_FLOOR_PCT) + 1e-12


def _mark(b: bool | None) -> str:
    return "–" if b is None else ("✅" if b else "❌")


# ================================================================== verdicts
#: SPEC.md "Targets": a cell within this factor of the Cramér–Rao bound is "at the bound"
BOUND_FACTOR = 1.15
VERDICTS = ("beats thesis", "at the bound", "behind")


def verdict(ours: float | None, thesis: float, bound: float | None) -> str | None:
    """The verdict of one cell (SPEC "Targets": MAE ≤ max(|thesis|, 0.05 %, 1.15 × B)).

    ``"beats thesis"`` when ``ours ≤ max(|thesis|, 0.05 %)``; else ``"at the bound"`` when
    ``ours ≤ 1.15 × bound``; else ``"behind"``; None without our value. A missing or non-finite
    bound cannot make a cell "at the bound".
    """
    if ours is None or not math.isfinite(ours):
        return None
    if ours <= max(abs(float(thesis)), TARGET_FLOOR_PCT) + 1e-12:
        return "beats thesis"
    if bound is not None and math.isfinite(bound) and bound > 0 \
            and ours <= BOUND_FACTOR * bound + 1e-12:
        return "at the bound"
    return "behind"


def _tally(verdicts: Iterable[str | None]) -> dict[str, int]:
    c = Counter(v for v in verdicts if v is not None)
    return {k: c.get(k, 0) for k in VERDICTS}


def _cell_of(k: Any) -> tuple[str, float]:
    return str(k[0]), float(k[1])


def read_bounds_csv(path: Path) -> dict[tuple[str, float], dict[str, dict[str, float]]]:
    """Cell bounds written by ``bench/bench_bounds.py`` (``tables/bounds.csv``): columns
    ``layout, speed_mps`` and ``<metric>_mean`` / ``<metric>_max`` (metric e.g. ``speed_8``)."""
    out: dict[tuple[str, float], dict[str, dict[str, float]]] = {}
    with open(path, newline="", encoding="utf-8") as fh:
        for r in csv.DictReader(fh):
            d = out.setdefault((r["layout"], float(r["speed_mps"])), {"mean": {}, "max": {}})
            for k, val in r.items():
                for agg in ("mean", "max"):
                    if k.endswith("_" + agg) and val not in ("", None):
                        d[agg][k[: -len(agg) - 1]] = float(val)
    return out


def write_bounds_csv(path: Path, bounds: Mapping[tuple[str, float], Mapping[str, Mapping[str, float]]]
                     ) -> None:
    metrics = sorted({m for b in bounds.values() for m in b.get("mean", {})})
    fh = io.StringIO(newline="")
    w = csv.writer(fh)
    w.writerow(["layout", "speed_mps"] + [f"{m}_{agg}" for m in metrics for agg in ("mean", "max")])
    for cell in sorted(bounds, key=lambda c: (_layout_sort_key(c[0]), c[1])):
        b = bounds[cell]
        w.writerow([cell[0], f"{cell[1]:g}"] + [
            "" if m not in b.get(agg, {}) else f"{b[agg][m]:.6g}"
            for m in metrics for agg in ("mean", "max")])
    _atomic_bytes(Path(path), fh.getvalue().encode("utf-8"))


def _speed_refs() -> dict[str, dict[tuple[str, float], tuple[float, str | None]]]:
    return {tab: {(r["layout"], float(r["speed_mps"])): (float(r["value_pct"]), r.get("mass_t") or None)
                  for r in load_reference(f"tab{tab.replace('.', '_')}")}
            for tab, *_ in SPEED_REFS}


def _ratio_txt(o: float, b: float | None) -> str:
    return "–" if b is None or not math.isfinite(o) or not b else f"{o / b:.2f}"


def _signed_txt(x: float | None) -> str:
    return "–" if x is None or not math.isfinite(x) else f"{x:+.3f}"


def speed_verdict_section(sts: Mapping[tuple[str, float], Mapping[str, Any]],
                          bounds: Mapping[tuple[str, float], Mapping[str, Mapping[str, float]]],
                          score: dict[str, dict[str, int]], long_rows: list[list[Any]]) -> str:
    """Markdown of the speed comparison (Tab. 3.4–3.6, 3.8–3.11) from :func:`speed_tables`
    outputs ``sts[(analyzer, snr)]``; adds the per-table tallies to ``score`` and one row per
    cell and table to ``long_rows`` (``tables/verdicts.csv``)."""
    refs = _speed_refs()
    lines = ["## Speed (thesis Tab. 3.4–3.6, 3.8–3.11)", "",
             "Each cell: our mean absolute error (E_mv, or the worst mass' E_Mv) beside our signed "
             "mean, the thesis' value, the Cramér–Rao bound B of the cell (`bench/bench_bounds.py`: "
             "the MAE of an efficient unbiased estimator on the same noise-free passages; for the "
             "max-over-masses tables the largest bound over the masses) and ours/B. Verdict: "
             f"**beats thesis** (ours ≤ max(|thesis|, {TARGET_FLOOR_PCT} %)), **at the bound** "
             f"(ours ≤ {BOUND_FACTOR} × B) or **behind**; the target is met by the first two. "
             "A thesis value below B can only come from an estimator biased towards the true "
             "speed: the thesis' integer lags at speeds whose delays are whole numbers of "
             "samples (see the thesis-method comparison in `docs/validation/thesis-method/`). "
             "Many thesis cells behave like signed means (negative entries); they are compared "
             "by magnitude."]
    for (an, snr), st in sts.items():
        if not st.get("E_mv"):
            continue
        for tab, a2, s2, metric in SPEED_REFS:
            if a2 != an or s2 != snr:
                continue
            rmap = refs[tab]
            rows, vs, ratios = [], [], []
            for cell in sorted(st["E_mv"], key=lambda c: (_layout_sort_key(c[0]), c[1])):
                if cell not in rmap:
                    continue
                th, thm = rmap[cell]
                b = bounds.get(cell, {}).get("mean" if metric == "E_mv" else "max", {}).get(f"speed_{snr:g}")
                if metric == "E_mv":
                    o, M = st["E_mv"][cell], None
                    sg = st.get("E_mv_signed", {}).get(cell)
                else:
                    o, M = st["E_Mv_max"][cell]
                    sg = st.get("E_Mv_max_signed", {}).get(cell)
                v = verdict(o, th, b)
                vs.append(v)
                if b and math.isfinite(o):
                    ratios.append(o / b)
                ours_txt = _fmt(o, 3) + (f" (M={M:g})" if M is not None and math.isfinite(M) else "")
                th_txt = f"{th:g}" + (f" (M={thm})" if thm else "")
                rows.append([cell[0], f"{cell[1]:g}", ours_txt, _signed_txt(sg), th_txt,
                             _fmt(b, 3) if b else "–", _ratio_txt(o, b), v or "–"])
                long_rows.append([tab, an, snr, metric, cell[0], cell[1], o, sg, th, b,
                                  (o / b) if b else float("nan"), v or ""])
            if not rows:
                continue
            t = _tally(vs)
            key = f"Tab. {tab} ({an.upper()} {metric}, SNR {snr:g} dB)"
            score[key] = {**t, "cells": len(rows)}
            q = np.percentile(ratios, [50, 5, 95]) if ratios else [float("nan")] * 3
            name = {"E_mv": "E_mv [%] (mean over masses)",
                    "E_Mv_max": "max over masses of E_Mv [%] (mass in t)"}[metric]
            behind = [r for r in rows if r[-1] == "behind"]
            lines += ["", f"### {an.upper()}, SNR {snr:g} dB: {name} — vs thesis Tab. {tab}", "",
                      f"**beats thesis {t['beats thesis']}, at the bound {t['at the bound']}, "
                      f"behind {t['behind']}** of {len(rows)} cells; ours/B median {q[0]:.2f} "
                      f"(5–95 %: {q[1]:.2f}–{q[2]:.2f})."]
            hdr = ["layout", "V m/s", "ours %", "ours signed %", "thesis %", "B %", "ours/B", "verdict"]
            if behind:
                lines += ["", "Cells behind:", "", _md_table(hdr, behind)]
            lines += ["", f"<details><summary>All {len(rows)} cells</summary>", "",
                      _md_table(hdr, rows), "", "</details>"]
    return "\n".join(lines) + "\n"


def time_verdict_section(tts: Mapping[float, Mapping[str, Any]],
                         bounds: Mapping[tuple[str, float], Mapping[str, Mapping[str, float]]],
                         score: dict[str, dict[str, int]], long_rows: list[list[Any]]) -> str:
    """Markdown of the FDA crossing-time comparison (Tab. 3.7, L6) from :func:`time_tables`
    outputs ``tts[snr]``, and a grid of every layout's values (no thesis counterpart)."""
    ref = load_reference("tab3_7")
    rmap = {(float(r["snr_db"]), r["metric"], float(r["speed_mps"])): float(r["value_pct"]) for r in ref}
    lines = ["## FDA crossing times (thesis Tab. 3.7, Layout 6)", "",
             "Two definitions (see the error definitions): *thesis* = eq. 3.2 + 3.6 on the first "
             "sleeper (Monte Carlo mean per axle, then the worst axle), the one Tab. 3.7 uses; "
             "*conservative* = the maximum over axles and sensors per passage before the Monte "
             "Carlo mean (≥ thesis). B = the Cramér–Rao bound of the thesis-definition quantity "
             "(first sleeper, worst axle; mean over the masses, for max E_MTimax the largest over "
             "the masses). Verdicts as for speed, for the thesis definition; the conservative "
             "value (about 1.45 × the thesis definition for an efficient estimator) has no bound "
             "of its own and is only compared with the thesis (its ours/B is shown for scale). Signed means: the result rows store |t̂ − t| per axle "
             "(metrics version 3), so no signed crossing-time mean is shown."]
    for snr in sorted(tts, reverse=True):
        tt = tts[snr]
        if not tt.get("E_mTimax"):
            continue
        rows = []
        vs: dict[str, list[str | None]] = {"thesis": [], "conservative": []}
        for metric, th_key, cons_key, agg in (("E_mTimax", "E_mTimax_th", "E_mTimax", "mean"),
                                               ("E_MTimax_max", "E_MTimax_th_max", "E_MTimax_max", "max")):
            for v in sorted({k[2] for k in rmap if k[0] == snr and k[1] == metric}):
                cell = ("L6", float(v))
                if cell not in tt.get(cons_key, {}):
                    continue
                th = rmap[(snr, metric, v)]
                b = bounds.get(cell, {}).get(agg, {}).get(f"times_{snr:g}")
                sig = bounds.get(cell, {}).get(agg, {}).get(f"times_ms_{snr:g}")
                o_th = tt.get(th_key, {}).get(cell)
                o_th = o_th[0] if isinstance(o_th, tuple) else o_th
                o_c = tt[cons_key][cell]
                o_c = o_c[0] if isinstance(o_c, tuple) else o_c
                v_th = verdict(o_th, th, b) if o_th is not None else None
                # the conservative quantity has no bound of its own (B is the thesis-definition
                # one, ~1.45x below it): only whether it beats the thesis
                v_c = None if o_c is None or not math.isfinite(o_c) else (
                    "beats thesis" if verdict(o_c, th, None) == "beats thesis" else "not below thesis")
                vs["thesis"].append(v_th)
                vs["conservative"].append(v_c)
                rows.append([metric.replace("_max", " (max over masses)"), f"{v:g}",
                             _fmt(o_th if o_th is not None else float("nan"), 3), f"{th:g}",
                             _fmt(b, 3) if b else "–", _fmt(sig, 3) if sig else "–",
                             _ratio_txt(o_th if o_th is not None else float("nan"), b), v_th or "–",
                             _fmt(o_c, 3), _ratio_txt(o_c, b), v_c or "–"])
                long_rows.append(["3.7", "fda", snr, metric + " thesis", "L6", v,
                                  o_th if o_th is not None else float("nan"), float("nan"), th, b,
                                  (o_th / b) if (b and o_th is not None) else float("nan"), v_th or ""])
                long_rows.append(["3.7", "fda", snr, metric + " conservative", "L6", v, o_c,
                                  float("nan"), th, b, (o_c / b) if b else float("nan"), v_c or ""])
        caps = []
        if any(x is not None for x in vs["thesis"]):
            t = _tally(vs["thesis"])
            n = sum(t.values())
            score[f"Tab. 3.7 (FDA crossing times L6, SNR {snr:g} dB, thesis definition)"] = {**t, "cells": n}
            caps.append(f"thesis definition: beats thesis {t['beats thesis']}, at the bound "
                        f"{t['at the bound']}, behind {t['behind']} of {n}")
        cons = [x for x in vs["conservative"] if x is not None]
        if cons:
            nb = sum(x == "beats thesis" for x in cons)
            score[f"Tab. 3.7 (FDA crossing times L6, SNR {snr:g} dB, conservative definition; no "
                  f"bound of its own)"] = [nb, len(cons)]
            caps.append(f"conservative definition: beats thesis {nb} of {len(cons)}")
        lines += ["", f"### SNR {snr:g} dB: " + "; ".join(caps)]
        if rows:
            lines += ["", _md_table(["metric", "V m/s", "ours (thesis def.) %", "thesis %", "B %",
                                     "B σ ms", "ours/B", "verdict", "ours (conservative) %",
                                     "ours/B", "verdict"], rows)]
        # every layout, no thesis counterpart
        lays = sorted({k[0] for k in tt["E_mTimax"]}, key=_layout_sort_key)
        speeds = sorted({k[1] for k in tt["E_mTimax"]})
        grid = []
        for L_ in lays:
            for label, key in (("E_mTimax thesis", "E_mTimax_th"), ("E_mTimax conservative", "E_mTimax"),
                               ("max \\|Δt\\| ms", "ms_max")):
                if not tt.get(key):
                    continue
                r = [L_, label]
                for v in speeds:
                    val = tt[key].get((L_, v))
                    val = val[0] if isinstance(val, tuple) else val
                    txt = "" if val is None else _fmt(val, 3 if key != "ms_max" else 2)
                    if key == "ms_max" and tt.get("excluded", {}).get((L_, v)):
                        txt += f" ({tt['excluded'][(L_, v)]} excl.)"
                    r.append(txt)
                grid.append(r)
        lines += ["", f"<details><summary>Every layout, SNR {snr:g} dB (no thesis counterpart "
                  "outside L6)</summary>", "",
                  _md_table(["layout", "metric"] + [f"{v:g} m/s" for v in speeds], grid), "",
                  "</details>"]
    return "\n".join(lines) + "\n"


def score_summary_md(score: Mapping[str, Any], plots: Sequence[str]) -> str:
    lines = ["## Summary: ours against the thesis and the Cramér–Rao bound", ""]
    if not score:
        return "\n".join(lines + ["No cell has a thesis counterpart in this campaign."])
    ver = {k: v for k, v in score.items() if isinstance(v, dict)}
    other = {k: v for k, v in score.items() if not isinstance(v, dict)}
    if ver:
        lines += [f"Target per cell (docs/campaign.md, \"Targets and verdicts\"): ours ≤ "
                  f"max(|thesis|, {TARGET_FLOOR_PCT} %, {BOUND_FACTOR} × B), B = the Cramér–Rao "
                  "bound of the cell, for the E_mv tables (3.4, 3.6, 3.8, 3.10) and Tab. 3.7. The "
                  "max-over-masses tables (3.5, 3.9, 3.11) are shown with the same verdicts but are "
                  "no target: a maximum of 5 Monte Carlo means lies above the bound by their "
                  "spread (for an efficient estimator with 50 passages per mass about 1.12 × B on "
                  "average).", ""]
        rows = [[k, str(v["cells"]), str(v["beats thesis"]), str(v["at the bound"]), str(v["behind"]),
                 f"{v['beats thesis'] + v['at the bound']} / {v['cells']}"] for k, v in ver.items()]
        lines.append(_md_table(["comparison", "cells", "beats thesis", "at the bound (≤ "
                                f"{BOUND_FACTOR}× B)", "behind", "target met"], rows))
    if other:
        rows = [[k, f"{b} / {n}"] for k, (b, n) in other.items()]
        lines += ["", _md_table(["comparison", "met / cells"], rows)]
    if plots:
        lines += ["", "Plots: " + ", ".join(f"[{p}]({p})" for p in plots)]
    return "\n".join(lines)


def _thesis_tab(an: str, snr: float, metric: str = "E_mv") -> str | None:
    return next((t for t, a2, s2, m2 in SPEED_REFS if a2 == an and s2 == snr and m2 == metric), None)


def plot_speed(sts: Mapping[tuple[str, float], Mapping[str, Any]],
               bounds: Mapping[tuple[str, float], Mapping[str, Mapping[str, float]]], out: Path,
               layout_info: Mapping[str, tuple[int, float]]) -> list[str]:
    """E_mv vs speed per layout (ours, thesis, bound) and vs sensor spacing (Fig. 3.6/3.30)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    refs = _speed_refs()
    made = []
    for (an, snr), st in sts.items():
        if not st.get("E_mv"):
            continue
        tab = _thesis_tab(an, snr)
        rmap = refs[tab] if tab else {}
        lays = sorted({k[0] for k in st["E_mv"]}, key=_layout_sort_key)
        ncol = min(4, len(lays))
        nrow = -(-len(lays) // ncol)
        fig, axs = plt.subplots(nrow, ncol, figsize=(3.1 * ncol, 2.35 * nrow + 0.6), squeeze=False,
                                sharex=True, sharey=True)
        for ax in axs.ravel()[len(lays):]:
            ax.set_visible(False)
        for ax, L_ in zip(axs.ravel(), lays):
            vs = sorted(v for (l2, v) in st["E_mv"] if l2 == L_)
            ax.plot(vs, [st["E_mv"][(L_, v)] for v in vs], "o-", color="C0", ms=3.5, lw=1.4,
                    label="ours")
            bv = [(v, bounds.get((L_, v), {}).get("mean", {}).get(f"speed_{snr:g}")) for v in vs]
            bv = [(v, b) for v, b in bv if b]
            if bv:
                ax.plot([v for v, _ in bv], [b for _, b in bv], ":", color="k", lw=1.6,
                        zorder=4, label="Cramér–Rao bound B")
                ax.fill_between([v for v, _ in bv], [b for _, b in bv],
                                [BOUND_FACTOR * b for _, b in bv], color="0.5", alpha=0.18, lw=0,
                                label=f"B … {BOUND_FACTOR}×B")
            tv = [(v, rmap[(L_, v)][0]) for v in vs if (L_, v) in rmap]
            if tv:
                mag = [max(abs(t), 0.005) for _, t in tv]
                ax.plot([v for v, _ in tv], mag, "s--", color="C1", ms=3.5, lw=1.0,
                        mfc="C1", label=f"thesis Tab. {tab} (|value|)")
                neg = [(v, m) for (v, t), m in zip(tv, mag) if t <= 0]
                if neg:
                    ax.plot([v for v, _ in neg], [m for _, m in neg], "s", color="C1", mfc="white",
                            ms=4.5, label="thesis ≤ 0 (|value|, 0 at 0.005)")
            ax.set_yscale("log")
            n, length = layout_info.get(L_, (0, float("nan")))
            ax.set_title(f"{L_}: {n} sleepers, {length:g} m", fontsize=8)
            ax.grid(alpha=0.3, which="both")
            ax.tick_params(labelsize=7)
        for ax in axs[-1]:
            ax.set_xlabel("speed [m/s]", fontsize=8)
        for ax in axs[:, 0]:
            ax.set_ylabel("E_mv [%]", fontsize=8)
        handles, labels = [], []
        for ax in axs.ravel():
            for h, lab in zip(*ax.get_legend_handles_labels()):
                if lab not in labels:
                    handles.append(h)
                    labels.append(lab)
        fig.legend(handles, labels, loc="upper center", ncol=len(labels), fontsize=7, frameon=False,
                   bbox_to_anchor=(0.5, 1.0))
        fig.suptitle(f"{an.upper()} speed error vs speed, SNR {snr:g} dB", y=1.0 - 0.35 / (2.35 * nrow + 0.6) - 0.02,
                     fontsize=9)
        fig.tight_layout(rect=(0, 0, 1, 1 - 0.6 / (2.35 * nrow + 0.6)))
        name = f"speed_vs_speed_{an}_snr{snr:g}.png"
        _savefig(fig, out / name)
        plt.close(fig)
        made.append(name)
        # error vs number / spacing of sensors (Fig. 3.6 / 3.30): ours, thesis, bound
        fig, ax = plt.subplots(figsize=(6.4, 4.6))
        ns = sorted({layout_info.get(L_, (0, 0.0))[0] for L_ in lays})
        for i, n in enumerate(ns):
            pts = []
            for L_ in lays:
                nn, length = layout_info.get(L_, (0, float("nan")))
                if nn != n:
                    continue
                cells = [(l2, v) for (l2, v) in st["E_mv"] if l2 == L_]
                ours = float(np.mean([st["E_mv"][c] for c in cells]))
                th = [abs(rmap[c][0]) for c in cells if c in rmap]
                bb = [bounds.get(c, {}).get("mean", {}).get(f"speed_{snr:g}") for c in cells]
                bb = [b for b in bb if b]
                pts.append((length / max(1, n - 1), ours, float(np.mean(th)) if th else float("nan"),
                            float(np.mean(bb)) if len(bb) == len(cells) else float("nan")))
            pts.sort()
            x = [p[0] for p in pts]
            ax.plot(x, [p[1] for p in pts], "o-", color=f"C{i}", label=f"{n} sleepers: ours")
            if any(math.isfinite(p[2]) for p in pts):
                ax.plot(x, [p[2] for p in pts], "s--", color=f"C{i}", mfc="white", lw=1,
                        label=f"{n} sleepers: thesis")
            if any(math.isfinite(p[3]) for p in pts):
                ax.plot(x, [p[3] for p in pts], ":", color=f"C{i}", lw=1.5, label=f"{n} sleepers: bound")
        ax.set_yscale("log")
        ax.set_xlabel("mean distance between instrumented sleepers [m]")
        ax.set_ylabel("E_mv averaged over speeds [%]")
        ax.set_title(f"{an.upper()}, SNR {snr:g} dB (cf. thesis Fig. 3.6/3.30)", fontsize=10)
        ax.grid(alpha=0.3, which="both")
        fig.legend(*ax.get_legend_handles_labels(), fontsize=6.5, ncol=max(1, len(ns)),
                   loc="lower center", frameon=False)
        fig.tight_layout(rect=(0, 0.14, 1, 1))
        name = f"speed_vs_layout_{an}_snr{snr:g}.png"
        _savefig(fig, out / name)
        plt.close(fig)
        made.append(name)
    return made


def _write_verdicts(out: Path, rows: list[list[Any]]) -> None:
    fh = io.StringIO(newline="")
    w = csv.writer(fh)
    w.writerow(["table", "analyzer", "snr_db", "metric", "layout", "speed_mps", "ours_pct",
                "ours_signed_pct", "thesis_pct", "bound_pct", "ours_over_bound", "verdict"])
    for r in rows:
        w.writerow(["" if (isinstance(x, float) and not math.isfinite(x)) or x is None else
                    (round(x, 6) if isinstance(x, float) else x) for x in r])
    _atomic_bytes(out / "tables" / "verdicts.csv", fh.getvalue().encode("utf-8"))


# ==================================================================== timing
def measure_timings(campaign: Campaign, layouts: Sequence[str] = ("L1", "L5", "L9", "L13"),
                    speed_mps: float = 20.0, mass_t: float = 30.0, snr_db: float = 8.0,
                    repeats: int = 20, backend: Any = None) -> dict[str, Any]:
    """TDA vs FDA time per passage on this machine, in the form of thesis Tab. 3.12–3.14.

    One Manchester-wagon passage per layout (2–5 sleepers), re-noised ``repeats`` times; each
    analyzer is timed on the same noisy passages (median of the repeats, s). Per task: the
    analyzer's run is profiled and the time spent in its detection kernels (axle counting) is
    separated from the rest (crossing times and speed); see :data:`TASK_FUNCTIONS`.
    """
    from railrec.analysis import get_analyzer_class

    simulate, add_noise = backend if backend is not None else _default_backend()
    s = campaign.settings
    ans = {n: get_analyzer_class(n).from_settings(s.get(n, {})) for n in COUNTERS}
    out: dict[str, Any] = {"speed_mps": speed_mps, "mass_t": mass_t, "snr_db": snr_db,
                           "repeats": repeats, "layouts": {}, "machine": _machine()}
    for lay in layouts:
        lo = parse_layout(lay, "timing")
        try:
            clean = simulate(vehicle="manchester", carbody_mass_t=mass_t, speed_mps=speed_mps,
                             layout=lo.sim_spec, seed=campaign.seed)
        except TypeError:
            clean = simulate(speed_mps=speed_mps, layout=lo.sim_spec, seed=campaign.seed)
        noisy = [add_noise(clean, snr_db, k) for k in range(repeats)]
        row: dict[str, Any] = {"n_sleepers": lo.n_sleepers}
        for n, a in ans.items():
            a.run(noisy[0], {})  # warm-up (FFT plans, numba)
            ts = []
            for q in noisy:
                t0 = time.perf_counter()
                a.run(q, {})
                ts.append(time.perf_counter() - t0)
            row[n] = {"total_s": float(np.median(ts))}
            row[n].update(_task_split(a, noisy[: min(5, repeats)], n, float(np.median(ts))))
        out["layouts"][lay] = row
    return out


#: kernel functions whose time counts as "train detection" (axle counting) per analyzer;
#: everything else in ``run`` is "crossing times & speed".
TASK_FUNCTIONS: dict[str, tuple[str, ...]] = {
    "tda": ("peaks_min_distance", "sliding_max"),
    "fda": ("max_psd_db", "moving_average", "runs_above", "detect_peaks"),
}


def _task_split(a: Any, passages: Sequence[Any], name: str, total: float) -> dict[str, float]:
    import cProfile
    import pstats

    pr = cProfile.Profile()
    pr.enable()
    for q in passages:
        a.run(q, {})
    pr.disable()
    st = pstats.Stats(pr)
    det = 0.0
    whole = 0.0
    keys = TASK_FUNCTIONS.get(name, ())
    for (fn, _line, func), (_cc, _nc, _tt, ct, _callers) in st.stats.items():  # type: ignore[attr-defined]
        if func == "run" and ("analyzers" in fn) and fn.endswith(f"{name}.py"):
            whole = max(whole, ct)
        if any(func == k or func.startswith(k) for k in keys) and "analyzers" in fn:
            det += ct
    if whole <= 0 or det <= 0:
        return {"detection_s": float("nan"), "crossing_times_speed_s": float("nan")}
    share = min(1.0, det / whole)
    return {"detection_s": total * share, "crossing_times_speed_s": total * (1 - share)}


def _machine() -> str:
    import platform

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} logical CPUs, Python {platform.python_version()}"


# =================================================================== outputs
def write_outputs(plan: Plan, table: Any, out: Path, stats: RunStats | None = None,
                  timing: Mapping[str, Any] | None = None) -> Path:
    """Summary tables (CSV), plots (PNG) and ``report.md``; returns the report path."""
    f = Frame(table)
    (out / "tables").mkdir(exist_ok=True)
    rep = _Report(plan, f, out, stats, timing)
    text = rep.build()
    path = out / "report.md"
    _atomic_bytes(path, text.encode("utf-8"))
    return path


class _Report:
    def __init__(self, plan: Plan, f: Frame, out: Path, stats: RunStats | None,
                 timing: Mapping[str, Any] | None):
        self.plan, self.f, self.out, self.stats, self.timing = plan, f, out, stats, timing
        self.c = plan.campaign
        self.parts: list[str] = []
        self.plots: list[str] = []
        self.score: dict[str, Any] = {}
        self.verdict_rows: list[list[Any]] = []
        self._bounds: dict[tuple[str, float], dict[str, dict[str, float]]] | None = None

    @property
    def bounds(self) -> dict[tuple[str, float], dict[str, dict[str, float]]]:
        """Cramér–Rao bounds per cell (:mod:`railrec.bounds`) of the noise-free passages this
        campaign simulated (read from its simulation cache); else ``tables/bounds.csv``."""
        if self._bounds is None:
            self._bounds = {}
            snrs = sorted({float(x) for g in self.c.groups if set(COUNTERS) & set(g.analyzers)
                           for x in g.snrs_db if x is not None}, reverse=True)
            items = []
            sims_dir = self.out / "cache" / "sims"
            if snrs:
                from railrec.bounds import bounds_of

                for sim in self.plan.sims.values():
                    if not (sims_dir / f"{sim.key}.npz").exists():
                        continue
                    p = _load_clean(sim, str(sims_dir))
                    if not (p.truth or {}).get("speed_mps"):
                        continue
                    try:
                        items.append(((sim.layout.name, sim.speed_mps), bounds_of(p, snrs)))
                    except (ValueError, np.linalg.LinAlgError) as err:
                        logger.debug("bound of %s: %s", sim.key, err)
            if items:
                from railrec.bounds import cell_bounds

                self._bounds = cell_bounds(items)
            elif (self.out / "tables" / "bounds.csv").exists():
                self._bounds = read_bounds_csv(self.out / "tables" / "bounds.csv")
        return self._bounds

    # ------------------------------------------------------------ helpers
    def add(self, *s: str) -> None:
        self.parts.extend(s)

    def write_csv(self, name: str, header: list[str], rows: Iterable[Sequence[Any]]) -> None:
        fh = io.StringIO(newline="")
        w = csv.writer(fh)
        w.writerow(header)
        for r in rows:
            w.writerow(["" if (isinstance(x, float) and not math.isfinite(x)) else
                        (round(x, 6) if isinstance(x, float) else x) for x in r])
        _atomic_bytes(self.out / "tables" / f"{name}.csv", fh.getvalue().encode("utf-8"))

    def layouts(self, m: np.ndarray | None = None) -> list[str]:
        return sorted(self.f.unique("layout", m), key=_layout_sort_key)

    # --------------------------------------------------------------- build
    def build(self) -> str:
        c, f = self.c, self.f
        self.add(f"# Validation campaign `{c.name}`", "")
        if c.description:
            self.add(c.description, "")
        self.add(self._overview(), "")
        self.add(DEFINITIONS, "")
        has_counters = f.n and np.isin(f["analyzer"], list(COUNTERS)).any()
        has_speed_grid = has_counters and np.any(np.isfinite(f["snr_db"].astype(float)))
        body: list[str] = []
        if has_speed_grid:
            body.append(self._speed_section())
            body.append(self._time_section())
            body.append(self._count_section())
        if f.n and (f["analyzer"] == "wim").any():
            body.append(self._wim_section())
        if self.timing:
            body.append(self._timing_section())
        rec = self._recommendation()
        summary = self._score_summary()
        self.add(summary, "", rec, "")
        self.add(*body)
        failures = self._failures()
        if failures:
            self.add(failures)
        return "\n".join(self.parts).rstrip() + "\n"

    def _overview(self) -> str:
        s, f = self.stats, self.f
        lines = ["## Run", ""]
        rows = [["groups", ", ".join(f"`{g.name}`" for g in self.c.groups)],
                ["simulations (noise-free, cached)", str(len(self.plan.sims))],
                ["units of work", str(len(self.plan.units))],
                ["result rows (cell × SNR × iteration × analyzer)", str(f.n)]]
        if s is not None:
            rows += [["jobs", str(s.jobs)],
                     ["wall time this run", f"{s.wall_seconds / 60:.2f} min"],
                     ["simulations run / units run this run", f"{s.sims_run} / {s.units_run}"]]
            if s.estimate_seconds is not None:
                rows.append(["estimated wall time at start", f"{s.estimate_seconds / 60:.2f} min"])
        rows.append(["machine", _machine()])
        versions = ", ".join(f"{n} {d.get('version', '?')}" for n, d in
                             sorted(self.plan.fingerprint.items()) if isinstance(d, Mapping))
        if versions:
            rows.append(["analyzer versions", versions])
        for g in self.c.groups:
            rows.append([f"group `{g.name}`",
                         f"{len(g.layouts)} layouts × {len(g.speeds_mps)} speeds × "
                         f"{len(g.masses_t)} masses × {len(g.lowpass_hz)} f_n × "
                         f"{len(g.cog_offsets_m)} CoG × {len(g.snrs_db)} SNR; iterations "
                         f"{g.iterations} (speed/times/WIM), {max(g.iterations, g.count_iterations)}"
                         f" (axle count); analyzers {', '.join(g.analyzers)}"])
        lines.append(_md_table(["", ""], rows))
        lines += ["", "Files: `results.parquet` / `results.csv` (tidy, one row per cell, SNR, "
                  "iteration and analyzer), `tables/*.csv`, `*.png`."]
        return "\n".join(lines)

    # --------------------------------------------------------------- speed
    def _speed_section(self) -> str:
        f = self.f
        sts: dict[tuple[str, float], dict[str, Any]] = {}
        for an in COUNTERS:
            for snr in (8.0, 4.0) + tuple(x for x in f.unique("snr_db", f.mask(analyzer=an))
                                          if math.isfinite(x) and x not in (8.0, 4.0)):
                st = speed_tables(f, an, snr)
                if not st["E_mv"]:
                    continue
                sts[(an, snr)] = st
                lays = sorted({k[0] for k in st["E_mv"]}, key=_layout_sort_key)
                speeds = sorted({k[1] for k in st["E_mv"]})
                self.write_csv(f"speed_{an}_snr{snr:g}", ["layout", "speed_mps", "E_mv_pct",
                                                          "E_Mv_max_pct", "E_Mv_max_mass_t",
                                                          "E_mv_signed_pct", "n_iter", "no_speed"],
                               [[L_, v, st["E_mv"][(L_, v)], *st["E_Mv_max"][(L_, v)],
                                 st["E_mv_signed"][(L_, v)], st["n_iter"][(L_, v)],
                                 st["no_speed"][(L_, v)]] for L_ in lays for v in speeds
                                if (L_, v) in st["E_mv"]])
        text = speed_verdict_section(sts, self.bounds, self.score, self.verdict_rows)
        info = {}
        for L_ in self.f.unique("layout"):
            sel = self.f["layout"] == L_
            info[L_] = (int(self.f["n_sleepers"][sel][0]), float(self.f["length_m"][sel][0]))
        self.plots += plot_speed(sts, self.bounds, self.out, info)
        return text

    def _time_section(self) -> str:
        f = self.f
        if not (f["analyzer"] == "fda").any():
            return ""
        tts = {}
        for snr in sorted({x for x in f.unique("snr_db", f.mask(analyzer="fda")) if math.isfinite(x)},
                          reverse=True):
            tt = time_tables(f, snr)
            if not tt["E_mTimax"]:
                continue
            tts[snr] = tt
            lays = sorted({k[0] for k in tt["E_mTimax"]}, key=_layout_sort_key)
            speeds = sorted({k[1] for k in tt["E_mTimax"]})
            nan2 = (float("nan"), float("nan"))
            self.write_csv(f"crossing_times_fda_snr{snr:g}", ["layout", "speed_mps", "E_mTimax_pct",
                                                              "E_MTimax_max_pct", "mass_t", "max_abs_ms",
                                                              "excluded_wrong_count", "E_mTimax_thesis_pct",
                                                              "E_MTimax_thesis_max_pct", "thesis_mass_t"],
                           [[L_, v, tt["E_mTimax"][(L_, v)], *tt["E_MTimax_max"][(L_, v)], tt["ms_max"][(L_, v)],
                             tt["excluded"][(L_, v)], tt["E_mTimax_th"].get((L_, v), float("nan")),
                             *tt["E_MTimax_th_max"].get((L_, v), nan2)]
                            for L_ in lays for v in speeds if (L_, v) in tt["E_mTimax"]])
        text = time_verdict_section(tts, self.bounds, self.score, self.verdict_rows)
        self.plots += self._plot_convergence()
        return text

    def _count_section(self) -> str:
        f = self.f
        lines = ["## Axle counting (thesis eq. 3.5, Fig. 3.14–3.16, 3.38–3.43)", "",
                 "E_N [%] = wrong counts / passages, worst mass per cell; the cell shows "
                 "`E_N (wrong/passages)`. The thesis gives figures, not tables: TDA (SNR 8 dB) "
                 "counts wrongly above 60 m/s on every layout; FDA fails at 70/80 m/s (8 dB) and "
                 "60/80 m/s (4 dB) on two-sleeper layouts, above 60 m/s on layouts 5–10 and never on "
                 "layouts 11–16. Target: zero wrong counts at SNR 4 dB for every layout."]
        for an in COUNTERS:
            for snr in sorted({x for x in f.unique("snr_db", f.mask(analyzer=an)) if math.isfinite(x)},
                              reverse=True):
                ct = count_tables(f, an, snr)
                if not ct["E_N_max"]:
                    continue
                lays = sorted({k[0] for k in ct["E_N_max"]}, key=_layout_sort_key)
                speeds = sorted({k[1] for k in ct["E_N_max"]})
                self.write_csv(f"count_{an}_snr{snr:g}", ["layout", "speed_mps", "E_N_max_pct", "wrong",
                                                          "passages"],
                               [[L_, v, ct["E_N_max"][(L_, v)], ct["wrong"][(L_, v)], ct["n"][(L_, v)]]
                                for L_ in lays for v in speeds if (L_, v) in ct["E_N_max"]])
                rows = []
                zero = sum(1 for k in ct["wrong"] if ct["wrong"][k] == 0)
                for L_ in lays:
                    rows.append([L_] + [("" if (L_, v) not in ct["n"] else
                                         f"{_fmt(ct['E_N_max'][(L_, v)], 1)} ({ct['wrong'][(L_, v)]}/{ct['n'][(L_, v)]})"
                                         + ("" if ct["wrong"][(L_, v)] == 0 else " ❌"))
                                        for v in speeds])
                n_pass = sum(ct["n"].values())
                lines += ["", f"### {an.upper()}, SNR {snr:g} dB: {zero} of {len(ct['wrong'])} cells "
                          f"without a wrong count ({sum(ct['wrong'].values())} wrong of {n_pass} passages)",
                          "", _md_table(["layout"] + [f"{v:g} m/s" for v in speeds], rows)]
                self.score[f"axle count {an.upper()} SNR {snr:g} dB (cells with 0 wrong)"] = \
                    [zero, len(ct["wrong"])]
        return "\n".join(lines) + "\n"

    # ----------------------------------------------------------------- WIM
    def _wim_section(self) -> str:
        f = self.f
        m = f.mask(analyzer="wim")
        lines = ["## Weigh-in-motion (thesis ch. 6)", "",
                 "e_max [%] (eq. 6.1) against the static wheel loads; mass error [%] of the vehicle; "
                 "CoG errors in mm. Noise-free records low-passed at f_n as in the thesis. "
                 "The thesis' worst case over its Tab. 6.1 grid is 1.9 % (V = 40 m/s, M = 50 t, "
                 "f_n = 10 Hz); target ≤ 0.5 %, mass ≤ 0.25 %, CoG lateral ≤ 5 mm."]
        rows_all = []
        for i in np.nonzero(m)[0]:
            rows_all.append([f["group"][i], f["layout"][i], f["speed_mps"][i], f["mass_t"][i],
                             f["lowpass_hz"][i], f["xb_m"][i], f["yb_m"][i], f["snr_db"][i],
                             f["e_max_pct"][i], f["mass_err_pct"][i], 1e3 * f["cog_x_err_m"][i],
                             1e3 * f["cog_y_err_m"][i], f["status"][i]])
        self.write_csv("wim", ["group", "layout", "speed_mps", "mass_t", "lowpass_hz", "xb_m", "yb_m",
                               "snr_db", "e_max_pct", "mass_err_pct", "cog_x_err_mm", "cog_y_err_mm",
                               "status"], rows_all)
        e = f["e_max_pct"][m].astype(float)
        miss = np.nonzero(m)[0][~np.isfinite(e)]
        if miss.size:
            lines += ["", f"**{miss.size} WIM cell(s) without a wheel-by-wheel estimate** (the axle "
                      "count upstream was wrong or WIM failed); they count as not beaten:"]
            for i in miss[:12]:
                lines.append(f"- `{f['group'][i]}` {f['layout'][i]}, V = {f['speed_mps'][i]:g} m/s, "
                             f"M = {f['mass_t'][i]:g} t, f_n = {f['lowpass_hz'][i]:g} Hz: "
                             f"{f['status'][i]} {f['error'][i]}".rstrip())
        if np.any(np.isfinite(e)):
            i = np.nonzero(m)[0][int(np.nanargmax(e))]
            worst = float(np.nanmax(e))
            b = _beats(worst, 1.9)
            lines += ["", f"Worst e_max over all WIM cells: **{_fmt(worst)} %** at V = "
                      f"{f['speed_mps'][i]:g} m/s, M = {f['mass_t'][i]:g} t, f_n = "
                      f"{f['lowpass_hz'][i]:g} Hz, {f['layout'][i]} — thesis 1.9 % {_mark(b)}; "
                      f"target 0.5 % {_mark(worst <= 0.5)}.",
                      f"Worst mass error (cells with an estimate): "
                      f"{_fmt(float(np.nanmax(np.abs(f['mass_err_pct'][m][np.isfinite(e)]))), 3)} %; "
                      f"worst CoG error x / y: "
                      f"{_fmt(1e3 * float(np.nanmax(f['cog_x_err_m'][m])), 1)} / "
                      f"{_fmt(1e3 * float(np.nanmax(f['cog_y_err_m'][m])), 1)} mm."]
            self.score["WIM worst e_max vs thesis 1.9 % (cells with an estimate)"] = [int(bool(b)), 1]
            self.score["WIM cells with a wheel-by-wheel estimate"] = [int(m.sum()) - int(miss.size),
                                                                      int(m.sum())]
        else:
            lines += ["", "**No WIM estimate succeeded** (see failures below)."]
        # e_max per V × M for each f_n (main grid = group with >1 f_n, or any)
        groups = list(dict.fromkeys(f["group"][m].tolist()))
        for g in groups:
            gm = m & (f["group"] == g)
            lays = self.layouts(gm)
            fns = f.unique("lowpass_hz", gm)
            speeds = f.unique("speed_mps", gm)
            masses = f.unique("mass_t", gm)
            cogs = sorted({(float(a), float(b)) for a, b in zip(f["xb_m"][gm], f["yb_m"][gm])})
            if len(cogs) > 1:
                lines += self._cog_table(g, gm, cogs, speeds)
                continue
            if len(lays) > 1:
                rows = []
                for L_ in lays:
                    r = [L_]
                    for v in speeds:
                        sel = gm & (f["layout"] == L_) & (f["speed_mps"] == v)
                        r.append(_fmt(float(np.nanmax(f["e_max_pct"][sel])) if np.any(
                            np.isfinite(f["e_max_pct"][sel].astype(float))) else float("nan")))
                    rows.append(r)
                lines += ["", f"### `{g}`: e_max [%] per layout × speed (max over masses; thesis "
                          "Fig. 6.4–6.7: < 1 % with two sleepers … < 0.6 % with five)", "",
                          _md_table(["layout"] + [f"{v:g} m/s" for v in speeds], rows)]
                continue
            for fn in fns:
                rows = []
                for M in masses:
                    r = [f"{M:g} t"]
                    for v in speeds:
                        sel = gm & (f["mass_t"] == M) & (f["speed_mps"] == v) & (
                            (f["lowpass_hz"] == fn) if math.isfinite(fn) else np.isnan(f["lowpass_hz"]))
                        vals = f["e_max_pct"][sel].astype(float)
                        r.append(_fmt(float(np.nanmax(vals))) if np.any(np.isfinite(vals)) else "–")
                    rows.append(r)
                lines += ["", f"### `{g}`: e_max [%], f_n = {fn:g} Hz, layout {', '.join(lays)}", "",
                          _md_table(["M \\ V"] + [f"{v:g} m/s" for v in speeds], rows)]
            lines += self._tab62(gm)
        self.plots += self._plot_wim(m)
        return "\n".join(lines) + "\n"

    def _tab62(self, gm: np.ndarray) -> list[str]:
        f = self.f
        sel = gm & (f["speed_mps"] == 40.0) & (f["mass_t"] == 50.0)
        if not sel.any():
            return []
        ref = load_reference("tab6_2")
        rows = []
        beat = total = 0
        for r in ref:
            fn = float(r["lowpass_hz"])
            s2 = sel & (f["lowpass_hz"] == fn)
            if not s2.any():
                continue
            if not f["wheel_err_pct"][s2][0]:
                total += 1
                rows.append([f"{fn:g}", r["wheel"], "no estimate", r["error_pct"], _mark(False)])
                continue
            we = json.loads(f["wheel_err_pct"][s2][0])
            k = int(r["axle"]) - 1
            if k >= len(we[r["rail"]]):
                continue
            ours = abs(we[r["rail"]][k])
            b = _beats(ours, float(r["error_pct"]))
            beat += bool(b)
            total += 1
            rows.append([f"{fn:g}", r["wheel"], _fmt(ours, 3), r["error_pct"], _mark(b)])
        if not rows:
            return []
        self.score["Tab. 6.2 (WIM per wheel, V 40 m/s, M 50 t)"] = [beat, total]
        return ["", f"### Tab. 6.2: per-wheel error at V = 40 m/s, M = 50 t: **beaten in {beat} of "
                f"{total}**", "", _md_table(["f_n Hz", "wheel", "ours |e| %", "thesis %", ""], rows)]

    def _cog_table(self, g: str, gm: np.ndarray, cogs: list[tuple[float, float]],
                   speeds: list[float]) -> list[str]:
        f = self.f
        lateral = any(b != 0 for _, b in cogs)
        ref = load_reference("tab6_5" if lateral else "tab6_4")
        key = "yb_m" if lateral else "xb_m"
        rmap = {(float(r[key]), float(r["speed_mps"])): float(r["e_max_pct"]) for r in ref}
        rows = []
        beat = total = 0
        for xb, yb in cogs:
            off = yb if lateral else xb
            r = [f"{'Y' if lateral else 'X'}_b = {off:g} m"]
            for v in speeds:
                sel = gm & (f["xb_m"] == xb) & (f["yb_m"] == yb) & (f["speed_mps"] == v)
                e = f["e_max_pct"][sel].astype(float)
                ours = float(np.nanmax(e)) if np.any(np.isfinite(e)) else float("nan")
                cx = 1e3 * float(np.nanmax(f["cog_x_err_m"][sel])) if sel.any() else float("nan")
                cy = 1e3 * float(np.nanmax(f["cog_y_err_m"][sel])) if sel.any() else float("nan")
                txt = f"{_fmt(ours)}"
                if (off, v) in rmap:
                    b = _beats(ours, rmap[(off, v)])
                    beat += bool(b)
                    total += 1
                    txt += f" / {rmap[(off, v)]:g} {_mark(b)}"
                txt += f"; CoG Δx {_fmt(cx, 1)} Δy {_fmt(cy, 1)} mm"
                r.append(txt)
            rows.append(r)
        tab = "6.5" if lateral else "6.4"
        if total:
            self.score[f"Tab. {tab} (WIM e_max with CoG offsets)"] = [beat, total]
        return ["", f"### `{g}`: e_max [%] with car-body CoG offsets vs thesis Tab. {tab}"
                + (f": **beaten in {beat} of {total}**" if total else ""), "",
                _md_table(["offset"] + [f"{v:g} m/s" for v in speeds], rows)]

    # -------------------------------------------------------------- timing
    def _timing_section(self) -> str:
        t = self.timing or {}
        ref = {an: {r["layout"]: r for r in load_reference(f"tab3_{n}")} for an, n in (("tda", 12), ("fda", 13))}
        rat = {r["task"]: (float(r["ratio_min"]), float(r["ratio_max"])) for r in load_reference("tab3_14")}
        rows = []
        ratios: dict[str, list[float]] = defaultdict(list)
        for lay, r in t.get("layouts", {}).items():
            cells = [f"{lay} ({r['n_sleepers']})"]
            for an in COUNTERS:
                x = r.get(an, {})
                th = ref[an].get(lay)
                for k, rk in (("total_s", "total_s"), ("crossing_times_speed_s", "crossing_times_speed_s"),
                              ("detection_s", "detection_s")):
                    ours = x.get(k, float("nan"))
                    cells.append(f"{_fmt(1e3 * ours, 2)}" + (f" / {1e3 * float(th[rk]):g}" if th else ""))
            for k in ("total_s", "crossing_times_speed_s", "detection_s"):
                a, b = r.get("fda", {}).get(k), r.get("tda", {}).get(k)
                if a and b and math.isfinite(a) and math.isfinite(b) and b > 0:
                    ratios[k].append(a / b)
            rows.append(cells)
        lines = ["## Computing time: TDA vs FDA (thesis Tab. 3.12–3.14)", "",
                 f"One Manchester-wagon passage, V = {t.get('speed_mps', 0):g} m/s, M = "
                 f"{t.get('mass_t', 0):g} t, SNR {t.get('snr_db', 0):g} dB, median of "
                 f"{t.get('repeats', 0)} noisy repeats, on {t.get('machine', '?')}. Cells: **ours / "
                 "thesis** in ms (thesis: MATLAB on an i7-4700HQ). The per-task split comes from "
                 "profiling the analyzer's detection kernels; it is approximate.", "",
                 _md_table(["layout (sleepers)", "TDA total", "TDA times & speed", "TDA detection",
                            "FDA total", "FDA times & speed", "FDA detection"], rows), ""]
        rrows = []
        for k, task in (("total_s", "total"), ("detection_s", "detection"),
                        ("crossing_times_speed_s", "crossing_times_speed")):
            v = ratios.get(k, [])
            lo, hi = rat.get(task, (float("nan"), float("nan")))
            rrows.append([task, f"{min(v):.2f} ÷ {max(v):.2f}" if v else "–", f"{lo:g} ÷ {hi:g}"])
        lines += ["Tab. 3.14 form: ratio FDA / TDA", "", _md_table(["task", "ours", "thesis"], rrows)]
        self.write_csv("timing", ["layout", "n_sleepers", "analyzer", "total_s", "crossing_times_speed_s",
                                  "detection_s"],
                       [[lay, r["n_sleepers"], an, r[an].get("total_s"), r[an].get("crossing_times_speed_s"),
                         r[an].get("detection_s")] for lay, r in t.get("layouts", {}).items() for an in COUNTERS
                        if an in r])
        return "\n".join(lines) + "\n"

    # ------------------------------------------------------ recommendation
    def _recommendation(self) -> str:
        f = self.f
        crit = self.c.recommendation
        lines = ["## Layout recommendation", ""]
        if not f.n:
            return "\n".join(lines + ["No results."])
        lays = self.layouts(np.isin(f["analyzer"], list(COUNTERS)) | (f["analyzer"] == "wim"))
        info = []
        for L_ in lays:
            lm = f["layout"] == L_
            row: dict[str, Any] = {"layout": L_, "n": int(f["n_sleepers"][lm][0]),
                                   "length": float(f["length_m"][lm][0])}
            worst_speed = 0.0
            have_speed = False
            for an in COUNTERS:
                for snr in f.unique("snr_db", lm & (f["analyzer"] == an)):
                    if not math.isfinite(snr):
                        continue
                    st = speed_tables(Frame_view(f, lm), an, snr)
                    if st["E_mv"]:
                        have_speed = True
                        worst_speed = max(worst_speed, max(v for v, _ in st["E_Mv_max"].values()))
            row["speed"] = worst_speed if have_speed else float("nan")
            cm = lm & np.isin(f["analyzer"], list(COUNTERS)) & np.isfinite(f["snr_db"].astype(float))
            row["count"] = 100.0 * float(np.mean(~f["count_ok"][cm].astype(bool))) if cm.any() else float("nan")
            row["wrong"] = int(np.sum(~f["count_ok"][cm].astype(bool))) if cm.any() else 0
            wm = lm & (f["analyzer"] == "wim")
            e = f["e_max_pct"][wm].astype(float)
            row["wim"] = float(np.nanmax(e)) if np.any(np.isfinite(e)) else float("nan")
            ok = True
            for k, lim in (("speed", crit.speed_pct), ("wim", crit.wim_pct)):
                if math.isfinite(row[k]) and row[k] > lim:
                    ok = False
            if math.isfinite(row["count"]) and row["count"] > crit.count_pct:
                ok = False
            if wm.any() and not math.isfinite(row["wim"]):
                ok = False
            row["ok"] = ok
            info.append(row)
        self.write_csv("layouts", ["layout", "n_sleepers", "length_m", "worst_speed_err_pct",
                                   "count_err_pct", "wrong_counts", "wim_e_max_pct", "meets_criteria"],
                       [[r["layout"], r["n"], r["length"], r["speed"], r["count"], r["wrong"], r["wim"], r["ok"]]
                        for r in info])
        crit_txt = (f"worst max-over-masses speed error (E_Mv, any analyzer, SNR, speed) ≤ {crit.speed_pct:g} %, "
                    f"axle-count error rate ≤ {crit.count_pct:g} % and WIM e_max ≤ {crit.wim_pct:g} % "
                    "(where measured)")
        good = sorted([r for r in info if r["ok"]], key=lambda r: (r["n"], r["length"],
                                                                   r["speed"] if math.isfinite(r["speed"]) else 0))
        if good:
            best = good[0]
            lines.append(f"**Recommended: {best['layout']}** ({best['n']} sleepers, {best['length']:.1f} m): "
                         f"the fewest sensors (then the shortest site) that meet the criteria: {crit_txt}. "
                         f"Its worst speed error is {_fmt(best['speed'])} %, axle-count error rate "
                         f"{_fmt(best['count'], 2)} % ({best['wrong']} wrong), WIM e_max {_fmt(best['wim'])} %.")
            alt = [r for r in good[1:] if r["n"] == best["n"]]
            if alt:
                lines.append(f"Same sensor count, also meeting the criteria: "
                             f"{', '.join(r['layout'] for r in alt)}.")
        else:
            lines.append(f"**No layout meets the criteria** ({crit_txt}).")
            ranked = sorted(info, key=lambda r: (r["wrong"], r["speed"] if math.isfinite(r["speed"]) else 1e9))
            if ranked:
                lines.append(f"Closest: {ranked[0]['layout']} (worst speed error {_fmt(ranked[0]['speed'])} %, "
                             f"{ranked[0]['wrong']} wrong counts, WIM e_max {_fmt(ranked[0]['wim'])} %).")
        lines.append("The thesis recommends Layout 3 (two sleepers 1.8 m apart) for speed and detection "
                     "(§3.3.1) and Layout 7 (three sleepers, 1.8 m spacing) for WIM (§6.1.1).")
        rows = [[r["layout"], str(r["n"]), f"{r['length']:.1f}", _fmt(r["speed"]), _fmt(r["count"], 2),
                 str(r["wrong"]), _fmt(r["wim"]), "yes" if r["ok"] else "no"] for r in info]
        lines += ["", _md_table(["layout", "sleepers", "length m", "worst speed err %", "count err %",
                                 "wrong counts", "WIM e_max %", "meets"], rows)]
        return "\n".join(lines)

    def _score_summary(self) -> str:
        if self.verdict_rows:
            _write_verdicts(self.out, self.verdict_rows)
        return score_summary_md(self.score, self.plots)

    def _failures(self) -> str:
        f = self.f
        lines = []
        if self.stats and self.stats.sims_failed:
            lines += ["## Failed simulations", ""]
            for k, e in list(self.stats.sims_failed.items())[:20]:
                lines.append(f"- `{k}`: {e}")
        if f.n:
            bad = f["status"] == "failed"
            if bad.any():
                lines += ["", "## Analyzer failures", "",
                          f"{int(bad.sum())} of {f.n} analyzer runs failed. First messages:", ""]
                seen = list(dict.fromkeys(f"{a}: {e}" for a, e in zip(f["analyzer"][bad], f["error"][bad])))
                lines += [f"- {s}" for s in seen[:10]]
        return "\n".join(lines)

    # --------------------------------------------------------------- plots
    def _plot_convergence(self) -> list[str]:
        """Monte Carlo convergence (thesis Fig. 3.21/3.24): running E_mTimax (thesis definition)
        and E_mv vs the number of iterations, with the thesis' Tab. 3.7 / speed-table values and
        the bounds drawn at the right end. Layout 6 (the layout of Tab. 3.7) when present."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.ticker import MaxNLocator

        f = self.f
        m = f.mask(analyzer="fda", phase="speed") & np.isfinite(f["snr_db"].astype(float))
        if not m.any():
            return []
        lays = self.layouts(m)
        lay = "L6" if "L6" in lays else lays[0]
        snr = max(x for x in f.unique("snr_db", m) if math.isfinite(x))
        m &= (f["layout"] == lay) & (f["snr_db"] == snr)
        m &= f["group"] == f["group"][np.flatnonzero(m)[0]]      # one group: at most its speeds
        tab37 = {(float(r["snr_db"]), float(r["speed_mps"])): float(r["value_pct"])
                 for r in load_reference("tab3_7") if r["metric"] == "E_mTimax"} if lay == "L6" else {}
        tab = _thesis_tab("fda", snr)
        spd = _speed_refs()[tab] if tab else {}
        first = f.cols.get("t_err_first_pct")
        fig, axs = plt.subplots(1, 2, figsize=(11, 4.0))
        n_max = 1
        for ci, v in enumerate(f.unique("speed_mps", m)):
            sv = m & (f["speed_mps"] == v)
            its = f["it"][sv]
            n_it = int(its.max()) + 1
            n_max = max(n_max, n_it)
            x_it = np.arange(1, n_it + 1)
            # left: running Monte Carlo mean of each axle's first-sleeper error, worst axle (eq.
            # 3.2 + 3.6) per mass, then the mean over masses
            run_t = []
            if first is not None:
                for M in np.unique(f["mass_t"][sv]):
                    mm = np.flatnonzero(sv & (f["mass_t"] == M))
                    lists = {int(f["it"][i]): json.loads(first[i]) for i in mm if first[i]}
                    if not lists:
                        continue
                    n_ax = Counter(len(x) for x in lists.values()).most_common(1)[0][0]
                    acc = np.zeros(n_ax)
                    cnt = 0
                    r = np.full(n_it, np.nan)
                    for it in range(n_it):
                        x = lists.get(it)
                        if x is not None and len(x) == n_ax:
                            acc += np.asarray(x, float)
                            cnt += 1
                        if cnt:
                            r[it] = float(np.max(acc / cnt))
                    run_t.append(r)
            if run_t:  # exactly right estimates (0) drawn at the 1e-3 % floor of the log axis
                axs[0].plot(x_it, np.maximum(np.nanmean(np.array(run_t), axis=0), 1e-3),
                            color=f"C{ci % 10}", label=f"{v:g} m/s")
            # right: running E_mv (no speed estimate counts as 100 %)
            vals = np.abs(f["speed_err_pct"][sv].astype(float))
            vals = np.where(np.isfinite(vals), vals, 100.0)
            run = []
            for M in np.unique(f["mass_t"][sv]):
                mm = f["mass_t"][sv] == M
                x = np.full(n_it, np.nan)
                x[its[mm]] = vals[mm]
                ok = np.isfinite(x)
                run.append(np.cumsum(np.where(ok, x, 0.0)) / np.maximum(1, np.cumsum(ok)))
            axs[1].plot(x_it, np.maximum(np.nanmean(np.array(run), axis=0), 1e-3), color=f"C{ci % 10}",
                        label=f"{v:g} m/s")
            # thesis values and bounds as short segments at the right end
            b = self.bounds.get((lay, float(v)), {}).get("mean", {})
            seg = [n_it * 1.03, n_it * 1.13]
            for ax, th, bd in ((axs[0], tab37.get((snr, float(v))), b.get(f"times_{snr:g}")),
                               (axs[1], spd.get((lay, float(v)), (None,))[0], b.get(f"speed_{snr:g}"))):
                if th is not None:
                    ax.plot(seg, [abs(th)] * 2, "--", color=f"C{ci % 10}", lw=1.2)
                if bd:
                    ax.plot(seg, [bd] * 2, ":", color=f"C{ci % 10}", lw=2.0)
        axs[0].set_ylabel("running E_mTimax, thesis definition [%]")
        axs[1].set_ylabel("running E_mv [%]")
        for ax in axs:
            ax.set_xlabel("Monte Carlo iterations")
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))
            ax.set_xlim(0.5, n_max * 1.15)
            ax.set_yscale("log")
            ax.grid(alpha=0.3, which="both")
            ax.plot([], [], "--", color="0.3", label="thesis (right end)")
            ax.plot([], [], ":", color="0.3", lw=2, label="bound B (right end)")
            ax.legend(fontsize=6.5, ncol=2)
        refs = ["Tab. 3.7"] if tab37 else []
        if tab:
            refs.append(f"Tab. {tab}")
        fig.suptitle(f"FDA Monte Carlo convergence, {lay}, SNR {snr:g} dB (cf. thesis Fig. 3.21/3.24;"
                     f" thesis values {', '.join(refs) or '–'})", fontsize=10)
        fig.tight_layout()
        name = "convergence_fda.png"
        _savefig(fig, self.out / name)
        plt.close(fig)
        return [name]

    def _plot_wim(self, m: np.ndarray) -> list[str]:
        return plot_wim(self.f, m, self.out)


def plot_wim(f: Frame, m: np.ndarray, out: Path) -> list[str]:
    """WIM e_max vs speed per group (cf. thesis Fig. 6.3–6.7), with the thesis' values (Tab. 6.2
    worst wheel at 40 m/s, 50 t; Tab. 6.4/6.5 without CoG offset) and the 0.5 % target, on a
    log axis that always spans ours, the thesis and the target (one cell is still readable)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    e = f["e_max_pct"].astype(float)
    if not np.any(np.isfinite(e[m])):
        return []
    made = []
    tab62: dict[float, float] = {}
    for r in load_reference("tab6_2"):
        fn = float(r["lowpass_hz"])
        tab62[fn] = max(tab62.get(fn, 0.0), abs(float(r["error_pct"])))
    groups = list(dict.fromkeys(f["group"][m].tolist()))
    for g in groups:
        gm = m & (f["group"] == g) & (f["xb_m"] == 0) & (f["yb_m"] == 0)
        if not gm.any():
            continue
        lays = sorted(f.unique("layout", gm), key=_layout_sort_key)
        fig, ax = plt.subplots(figsize=(6.4, 4.0))
        shown: list[float] = []
        if len(lays) > 1:
            for i, L_ in enumerate(lays):
                sel = gm & (f["layout"] == L_)
                vs = f.unique("speed_mps", sel)
                ys = [np.nanmax(e[sel & (f["speed_mps"] == v)]) for v in vs]
                ax.plot(vs, ys, "o-", color=plt.cm.viridis(i / max(1, len(lays) - 1)), ms=3,
                        lw=1, label=L_)
                shown += ys
            ax.set_title(f"WIM e_max vs speed per layout (`{g}`; cf. Fig. 6.4–6.7)", fontsize=10)
        else:
            cog = bool(np.any(f["xb_m"][m & (f["group"] == g)] != 0)
                       or np.any(f["yb_m"][m & (f["group"] == g)] != 0))
            fns = f.unique("lowpass_hz", gm)
            masses = f.unique("mass_t", gm)
            for i_fn, fn in enumerate(fns):
                col = f"C{i_fn % 10}"
                for i_m, M in enumerate(masses):
                    sel = gm & (f["mass_t"] == M) & ((f["lowpass_hz"] == fn) if math.isfinite(fn)
                                                     else np.isnan(f["lowpass_hz"]))
                    vs = f.unique("speed_mps", sel)
                    if not vs:
                        continue
                    ys = [np.nanmax(e[sel & (f["speed_mps"] == v)]) for v in vs]
                    ax.plot(vs, ys, "os^Dv<>p"[i_m % 8] + "-", color=col, ms=4, lw=1,
                            alpha=0.6 + 0.4 * (i_m + 1) / len(masses),
                            label=f"ours: f_n {fn:g} Hz, M {M:g} t")
                    shown += ys
                if 50.0 in masses and fn in tab62 and not cog:
                    ax.plot([40.0], [tab62[fn]], "*", color=col, ms=11, mec="k", mew=0.5,
                            label=f"thesis Tab. 6.2, f_n {fn:g} Hz")
                    shown.append(tab62[fn])
            if cog:
                lateral = bool(np.any(f["yb_m"][m & (f["group"] == g)] != 0))
                ref = load_reference("tab6_5" if lateral else "tab6_4")
                key = "yb_m" if lateral else "xb_m"
                tv = sorted((float(r["speed_mps"]), abs(float(r["e_max_pct"]))) for r in ref
                            if float(r[key]) == 0.0)
                if tv:
                    ax.plot([v for v, _ in tv], [t for _, t in tv], "s--", color="C1", mfc="white",
                            label=f"thesis Tab. {'6.5' if lateral else '6.4'} (no offset)")
                    shown += [t for _, t in tv]
            ax.set_title(f"WIM e_max vs speed (`{g}`; cf. Fig. 6.3)"
                         + ("" if cog or not tab62 else "; ★ thesis Tab. 6.2: worst wheel at "
                            "40 m/s, 50 t"), fontsize=9)
        ax.axhline(0.5, color="C3", lw=1, ls="-.", label="target 0.5 %")
        vals = [x for x in shown if math.isfinite(x) and x > 0] + [0.5]
        ax.set_yscale("log")
        ax.set_ylim(min(vals) / 3, max(vals) * 3)
        ax.set_xlabel("speed [m/s]")
        ax.set_ylabel("e_max [%]")
        ax.grid(alpha=0.3, which="both")
        n_lab = len(ax.get_legend_handles_labels()[1])
        if n_lab > 8:
            fig.set_size_inches(9.0, 4.4)
            ax.legend(fontsize=6, ncol=1 if len(lays) <= 1 else 2, loc="upper left",
                      bbox_to_anchor=(1.01, 1.0))
        else:
            ax.legend(fontsize=6.5, loc="best")
        fig.tight_layout()
        name = f"wim_{_file_part(g)}.png"
        _savefig(fig, out / name)
        plt.close(fig)
        made.append(name)
    return made


# ====================================================== reports from their tables
def _f(x: str) -> float:
    return float(x) if x not in ("", None) else float("nan")


def speed_tables_from_csv(path: Path) -> dict[str, Any]:
    """:func:`speed_tables`' dict read back from a ``tables/speed_<an>_snr<S>.csv`` file (the
    signed mean of the worst mass is not in the file)."""
    out: dict[str, Any] = {"E_mv": {}, "E_Mv_max": {}, "E_mv_signed": {}, "n_iter": {},
                           "no_speed": {}, "E_Mv_max_signed": {}}
    with open(path, newline="", encoding="utf-8") as fh:
        for r in csv.DictReader(fh):
            k = (r["layout"], float(r["speed_mps"]))
            out["E_mv"][k] = _f(r["E_mv_pct"])
            out["E_Mv_max"][k] = (_f(r["E_Mv_max_pct"]), _f(r["E_Mv_max_mass_t"]))
            out["E_mv_signed"][k] = _f(r["E_mv_signed_pct"])
            out["n_iter"][k] = int(float(r["n_iter"]))
            out["no_speed"][k] = int(float(r["no_speed"]))
    return out


def time_tables_from_csv(path: Path) -> dict[str, Any]:
    """:func:`time_tables`' dict read back from ``tables/crossing_times_fda_snr<S>.csv``."""
    out: dict[str, Any] = {"E_mTimax": {}, "E_MTimax_max": {}, "ms_max": {}, "excluded": {},
                           "E_mTimax_th": {}, "E_MTimax_th_max": {}}
    with open(path, newline="", encoding="utf-8") as fh:
        for r in csv.DictReader(fh):
            k = (r["layout"], float(r["speed_mps"]))
            out["E_mTimax"][k] = _f(r["E_mTimax_pct"])
            out["E_MTimax_max"][k] = (_f(r["E_MTimax_max_pct"]), _f(r["mass_t"]))
            out["ms_max"][k] = _f(r["max_abs_ms"])
            out["excluded"][k] = int(float(r["excluded_wrong_count"] or 0))
            if r.get("E_mTimax_thesis_pct"):
                out["E_mTimax_th"][k] = _f(r["E_mTimax_thesis_pct"])
                out["E_MTimax_th_max"][k] = (_f(r["E_MTimax_thesis_max_pct"]), _f(r["thesis_mass_t"]))
    return out


def _sections(text: str) -> list[str]:
    """Split markdown at its level-2 headings (each part starts with its heading)."""
    parts, cur = [], []
    for line in text.splitlines():
        if line.startswith("## ") and cur:
            parts.append("\n".join(cur).rstrip() + "\n")
            cur = []
        cur.append(line)
    if cur:
        parts.append("\n".join(cur).rstrip() + "\n")
    return parts


def refresh_report(out: str | Path) -> Path:
    """Rebuild a committed report's comparison from its ``tables/`` (for reports whose result
    rows are not kept, e.g. the 67-min thesis-ch3 run): the error definitions, the speed and
    crossing-time sections with the bound and the verdict of every cell (bounds from
    ``tables/bounds.csv``, written by ``bench/bench_bounds.py``), the summary, ``tables/
    verdicts.csv`` and the plots that the tables determine (speed, WIM). Other sections and
    the convergence plot (it needs the result rows) are kept as they are."""
    out = Path(out)
    tables = out / "tables"
    report = out / "report.md"
    bounds = read_bounds_csv(tables / "bounds.csv") if (tables / "bounds.csv").exists() else {}
    sts: dict[tuple[str, float], dict[str, Any]] = {}
    for an in COUNTERS:
        for snr in (8.0, 4.0):
            p = tables / f"speed_{an}_snr{snr:g}.csv"
            if p.exists():
                sts[(an, snr)] = speed_tables_from_csv(p)
    tts = {snr: time_tables_from_csv(tables / f"crossing_times_fda_snr{snr:g}.csv")
           for snr in (8.0, 4.0) if (tables / f"crossing_times_fda_snr{snr:g}.csv").exists()}
    score: dict[str, Any] = {}
    rows: list[list[Any]] = []
    speed_md = speed_verdict_section(sts, bounds, score, rows) if sts else None
    time_md = time_verdict_section(tts, bounds, score, rows) if tts else None
    for an in COUNTERS:
        for snr in (8.0, 4.0):
            p = tables / f"count_{an}_snr{snr:g}.csv"
            if p.exists():
                with open(p, newline="", encoding="utf-8") as fh:
                    wrong = [int(float(r["wrong"])) for r in csv.DictReader(fh)]
                score[f"axle count {an.upper()} SNR {snr:g} dB (cells with 0 wrong)"] = \
                    [sum(w == 0 for w in wrong), len(wrong)]
    if sts:
        info = {}
        if (tables / "layouts.csv").exists():
            with open(tables / "layouts.csv", newline="", encoding="utf-8") as fh:
                info = {r["layout"]: (int(r["n_sleepers"]), float(r["length_m"])) for r in csv.DictReader(fh)}
        plot_speed(sts, bounds, out, info)
    if (tables / "wim.csv").exists():
        import pyarrow.csv as pcsv

        wt = pcsv.read_csv(tables / "wim.csv")
        f = Frame(wt)
        plot_wim(f, np.ones(f.n, bool), out)
    if rows:
        _write_verdicts(out, rows)
    plots = sorted(p.name for p in out.glob("*.png"))
    new = []
    for part in _sections(report.read_text(encoding="utf-8")):
        head = part.splitlines()[0]
        if head.startswith("## Error definitions"):
            part = DEFINITIONS + "\n"
        elif head.startswith("## Speed (") and speed_md:
            part = speed_md
        elif head.startswith("## FDA crossing times") and time_md:
            part = time_md
        elif head.startswith("## Summary") and (speed_md or time_md):
            part = score_summary_md(score, plots) + "\n"
        new.append(part)
    _atomic_bytes(report, "\n".join(new).encode("utf-8"))
    return report


# ============================================== thesis method vs ours, same passages
def _cell_stats(f: Frame, an: str, snr: float) -> dict[tuple[str, str, float], dict[str, float]]:
    """Per (group, layout, speed): MAE, signed mean, share exactly right, passages without a
    speed and wrong axle counts of one analyzer at one SNR."""
    m = f.mask(analyzer=an, snr_db=snr)
    acc: dict[tuple[str, str, float], list[tuple[float, bool]]] = defaultdict(list)
    for g, L_, v, e, ok in zip(f["group"][m], f["layout"][m], f["speed_mps"][m],
                               f["speed_err_pct"][m].astype(float), f["count_ok"][m]):
        acc[(str(g), str(L_), float(v))].append((float(e), bool(ok)))
    out = {}
    for k, xs in acc.items():
        e = np.array([x for x, _ in xs])
        fin = np.isfinite(e)
        out[k] = {"mae": float(np.mean(np.where(fin, np.abs(e), 100.0))),
                  "signed": float(np.mean(e[fin])) if fin.any() else float("nan"),
                  "exact": float(np.mean(np.abs(e[fin]) < 1e-9)) if fin.any() else float("nan"),
                  "no_speed": int(np.sum(~fin)), "wrong": int(sum(not ok for _, ok in xs)),
                  "n": len(xs)}
    return out


def method_comparison(runs: Mapping[str, str | Path], campaign: str | Path, dest: str | Path,
                      reference: str | Path | None = None, intro: str = "") -> Path:
    """Markdown, CSV and plot of two (or more) campaigns run on the same passages with different
    analyzer configurations (e.g. the thesis' methods and ours), against the Cramér–Rao bound.

    ``runs``: {label: campaign output directory} (each with ``results.parquet``; the first also
    with its ``cache/sims``); ``campaign``: the campaign file (or preset) of the first run, whose
    plan maps the simulations to cells; ``reference``: a tables directory of an earlier run of the first label
    whose per-cell E_mv (``speed_<an>_snr<S>.csv``) is shown beside (e.g. the 67-min thesis-ch3
    run of our method on a superset of the same passages). Writes ``dest/report.md``,
    ``dest/cells.csv`` and ``dest/ratio_to_bound_<an>.png``; returns the report path.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pyarrow.parquet as pq

    from railrec.bounds import bounds_of

    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    frames = {lab: Frame(pq.read_table(Path(d) / "results.parquet")) for lab, d in runs.items()}
    first = next(iter(runs.values()))
    sims = Path(first) / "cache" / "sims"
    f0 = next(iter(frames.values()))
    snrs = sorted({float(x) for x in f0["snr_db"].astype(float) if math.isfinite(x)}, reverse=True)
    bounds: dict[tuple[str, float], dict[str, float]] = {}
    for s in plan_campaign(get_campaign(campaign), {}).sims.values():
        p = sims / f"{s.key}.npz"
        if p.exists():  # the cache is data, validated on load (never pickle)
            bounds[(s.layout.name, float(s.speed_mps))] = bounds_of(load_npz(p), snrs)
    ref_tabs: dict[tuple[str, float], dict[tuple[str, float], float]] = {}
    if reference is not None:
        for an in COUNTERS:
            for snr in snrs:
                p = Path(reference) / f"speed_{an}_snr{snr:g}.csv"
                if p.exists():
                    ref_tabs[(an, snr)] = speed_tables_from_csv(p)["E_mv"]
    labels = list(runs)
    stats = {(lab, an, snr): _cell_stats(frames[lab], an, snr) for lab in labels for an in COUNTERS
             for snr in snrs}
    rows_csv = []
    lines = []
    for an in COUNTERS:
        for snr in snrs:
            cells = sorted({k for lab in labels for k in stats[(lab, an, snr)]},
                           key=lambda k: (k[0], _layout_sort_key(k[1]), k[2]))
            for k in cells:
                b = bounds.get((k[1], k[2]), {}).get(f"speed_{snr:g}", float("nan"))
                for lab in labels:
                    s = stats[(lab, an, snr)].get(k)
                    if s is None:
                        continue
                    rows_csv.append([lab, an, snr, k[0], k[1], k[2], s["mae"], s["signed"], s["exact"],
                                     s["no_speed"], s["wrong"], s["n"], b, s["mae"] / b if b else float("nan")])
    fh = io.StringIO(newline="")
    w = csv.writer(fh)
    w.writerow(["method", "analyzer", "snr_db", "speeds", "layout", "speed_mps", "mae_pct", "signed_pct",
                "share_exact", "no_speed", "wrong_counts", "passages", "bound_pct", "mae_over_bound"])
    for r in rows_csv:
        w.writerow(["" if isinstance(x, float) and not math.isfinite(x) else
                    (round(x, 6) if isinstance(x, float) else x) for x in r])
    _atomic_bytes(dest / "cells.csv", fh.getvalue().encode("utf-8"))
    groups = sorted({k[0] for st in stats.values() for k in st}, key=lambda g: (g != "nominal", g))
    for an in COUNTERS:
        lines += ["", f"## {an.upper()}", ""]
        fig, axs = plt.subplots(1, len(snrs), figsize=(6.2 * len(snrs), 3.9), squeeze=False, sharey=True)
        for ax, snr in zip(axs[0], snrs):
            lines += [f"### {an.upper()}, SNR {snr:g} dB", "",
                      "Per speed, over the 16 layouts: mean MAE [%] (signed mean), share of "
                      "passages with an exactly right speed, passages without a speed and wrong "
                      "axle counts (of all passages at that speed), median MAE/B and the number "
                      "of layouts whose MAE is below the bound B (only a biased estimator gets "
                      "there)." + (" *67-min run*: our E_mv of the committed thesis-ch3 run "
                                   "(5 masses × 50 iterations, the same noise for M = 30 t, "
                                   "iterations 0–19), mean over the layouts." if ref_tabs else ""), ""]
            hdr = ["speeds", "V m/s", "method", "MAE % (signed)", "exactly right",
                   "no speed / wrong count", "MAE/B median", "layouts below B"]
            if ref_tabs:
                hdr.append("67-min run")
            hdr.append("B % (mean)")
            tab = []
            for gi, g in enumerate(groups):
                speeds = sorted({k[2] for lab in labels for k in stats[(lab, an, snr)] if k[0] == g})
                for lab_i, lab in enumerate(labels):
                    med = []
                    for v in speeds:
                        r = [(stats[(lab, an, snr)][k], bounds.get((k[1], v), {}).get(f"speed_{snr:g}"))
                             for k in stats[(lab, an, snr)] if k[0] == g and k[2] == v]
                        rat = [s["mae"] / b for s, b in r if b]
                        # exactly right estimates give 0: drawn at the floor of the log axis
                        med.append((v, np.maximum(np.percentile(rat, [25, 50, 75]), 0.01)
                                    if rat else [np.nan] * 3))
                    mk = "o-" if g == "nominal" else "s--"
                    ax.plot([v for v, _ in med], [q[1] for _, q in med], mk, color=f"C{lab_i}",
                            ms=4, label=f"{lab}, {g} speeds")
                    ax.fill_between([v for v, _ in med], [q[0] for _, q in med], [q[2] for _, q in med],
                                    color=f"C{lab_i}", alpha=0.12 if g == "nominal" else 0.06, lw=0)
                for v in speeds:
                    for lab_i, lab in enumerate(labels):
                        ks = [k for k in stats[(lab, an, snr)] if k[0] == g and k[2] == v]
                        ss = [stats[(lab, an, snr)][k] for k in ks]
                        b = [bounds.get((k[1], v), {}).get(f"speed_{snr:g}") for k in ks]
                        bs = [x for x in b if x]
                        rat = [s["mae"] / x for s, x in zip(ss, b) if x]
                        n_all = sum(s["n"] for s in ss)
                        row = [g if lab_i == 0 else "", f"{v:g}" if lab_i == 0 else "", lab,
                               f"{np.mean([s['mae'] for s in ss]):.3f} ({np.nanmean([s['signed'] for s in ss]):+.3f})",
                               f"{100 * np.nanmean([s['exact'] for s in ss]):.0f} %",
                               f"{sum(s['no_speed'] for s in ss)} / {sum(s['wrong'] for s in ss)} of {n_all}",
                               f"{np.median(rat):.2f}" if rat else "–",
                               f"{sum(r < 1 for r in rat)} / {len(rat)}"]
                        if ref_tabs:
                            ref = ref_tabs.get((an, snr), {})
                            vals = [ref[(L_, v)] for L_ in THESIS_LAYOUTS if (L_, v) in ref]
                            row.append(f"{np.mean(vals):.3f}" if g == "nominal" and vals
                                       and lab_i == len(labels) - 1 else "")
                        row.append(f"{np.mean(bs):.3f}" if bs and lab_i == 0 else "")
                        tab.append(row)
            lines += [_md_table(hdr, tab), ""]
            ax.axhline(1.0, color="0.3", lw=1, ls=":")
            ax.axhline(BOUND_FACTOR, color="0.3", lw=0.8, ls="-.")
            ax.set_yscale("log")
            ax.set_title(f"{an.upper()}, SNR {snr:g} dB", fontsize=10)
            ax.set_xlabel("speed [m/s]")
            ax.grid(alpha=0.3, which="both")
        axs[0][0].set_ylabel("MAE / bound B")
        for ax in axs[0]:
            ax.set_ylim(0.008, None)
        axs[0][-1].legend(fontsize=7)
        fig.suptitle(f"{an.upper()}: thesis method and ours on the same passages, MAE / Cramér–Rao "
                     f"bound, median over the layouts (band 25–75 %; 0 drawn at 0.01); dotted: B, "
                     f"dash-dot: {BOUND_FACTOR} B", fontsize=9)
        fig.tight_layout()
        _savefig(fig, dest / f"ratio_to_bound_{an}.png")
        plt.close(fig)
    path = dest / "report.md"
    _atomic_bytes(path, (intro.rstrip() + "\n\n" + "\n".join(lines).lstrip("\n")).lstrip().encode("utf-8"))
    return path


class Frame_view(Frame):
    """A row subset of a :class:`Frame`."""

    def __init__(self, f: Frame, m: np.ndarray):  # noqa: D107 - trivial
        self.cols = {k: v[m] for k, v in f.cols.items()}
        self.n = int(np.sum(m))


DEFINITIONS = """## Error definitions (thesis eq. 3.1–3.7, 6.1)

- **E_v** = |V̂ − V| / V per noisy passage [%]; **E_Mv** = its Monte Carlo mean for one car-body
  mass M; **E_mv** = the mean of E_Mv over the masses (eq. 3.3–3.4); **max E_Mv** = the largest
  E_Mv over the masses, with that mass (Tab. 3.5/3.9/3.11). A passage without a speed estimate
  counts as 100 %.
- **E_Ti** = |t̂_i − t_i| / t_i, crossing time t_i of axle i over a sleeper in s from the first
  sample. *Thesis definition* (eq. 3.2 + 3.6, scored against Tab. 3.7): on the first sleeper
  the train reaches, the Monte Carlo mean of each axle's E_Ti, then the maximum over the axles
  (E_MTimax), then the mean over the masses (E_mTimax). *Conservative* (also shown): per passage
  the maximum over axles *and* sensors (E_Timax), then the Monte Carlo mean and the mean over
  masses; it is ≥ the thesis definition. Passages with a wrong axle count have no
  axle-to-axle match; they are left out of E_Ti (their number is shown as "excl.") and counted
  in E_N.
- **E_N** = N_wrong / N_iter: share of noisy passages with a wrong axle count (eq. 3.5).
- **e_max** = max_i max(|e_Ri|, |e_Li|), e = (N̂ − N)/N against the static wheel loads (eq. 6.1).
- Noise: white, SNR = 10·log10(signal power / noise power) per signal over the whole standard
  record (first axle 10 m before the first instrumented sleeper to the last axle 10 m past the
  last). Each iteration re-noises the cached noise-free passage with a seed derived from the
  cell, SNR and iteration (reproducible).
- **B** = the Cramér–Rao bound of a cell: the mean absolute error of an efficient unbiased
  estimator on the same noise-free passages and noise (`railrec.bounds`, `bench/bench_bounds.py`);
  mean over the masses (max over the masses for the max-over-masses tables).
- **Verdict** per speed and crossing-time cell: *beats thesis* when ours ≤ max(|thesis|, 0.05 %),
  *at the bound* when ours ≤ 1.15 × B, else *behind*; the target (docs/campaign.md, "Targets and
  verdicts") is met by the first two. The thesis defines absolute errors but prints some negative
  cells (they behave like signed means); they are compared by magnitude.
- Thesis values: the tables of the thesis "Development of train parameters estimation
  algorithms …" (ch. 3 and 6), shipped as `railrec/campaign_reference/tab*.csv`."""
