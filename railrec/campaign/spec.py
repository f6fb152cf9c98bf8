"""Campaign files: the grid model (layouts, groups, campaign) and the TOML/dict parser with its
checks.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from railrec.errors import RailrecError
from railrec.options import (check_int, check_keys, check_number, check_string, check_table, fail,
                             read_toml)
from railrec.errors import SimulationError
from railrec.simulate.faults import parse_fault
from railrec.simulate.layouts import LAYOUTS


def _builtin() -> dict[str, Any]:
    """``builtin.toml`` (package data): the built-in analyzers' names, as data."""
    text = (resources.files("railrec.campaign") / "builtin.toml").read_text(encoding="utf-8")
    return tomllib.loads(text)


BUILTIN = _builtin()
#: a group's analyzers when the campaign file names none (builtin.toml)
DEFAULT_ANALYZERS: tuple[str, ...] = tuple(BUILTIN["default_analyzers"])
#: older names of ``[recommendation]`` keys still accepted in campaign files (builtin.toml)
RECOMMENDATION_ALIASES: dict[str, str] = dict(BUILTIN.get("recommendation_aliases", {}))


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
    speed, crossing times and weighing; count_iterations : iterations for the axle count (≥ iterations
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
    analyzers: tuple[str, ...] = DEFAULT_ANALYZERS
    fs_hz: float = 1000.0
    kind: str = "load_cell"
    #: sensor faults applied after the noise (issue #15): each entry one set of fault specs
    #: ``KIND:SENSOR[:PARAMS]`` (:mod:`railrec.simulate.faults`; SENSOR ``S<n>`` is the n-th
    #: sensor of the layout), ``()`` the healthy passage
    faults: tuple[tuple[str, ...], ...] = ((),)
    #: constant accelerations in m/s² (negative: braking) of the simulated train
    accelerations_mps2: tuple[float, ...] = (0.0,)
    #: speed profiles (``stop-and-go[:KEY=V,...]`` or a speed table ``t_s:v_mps,...``; the
    #: simulator's ``profile``), None: constant speed
    profiles: tuple[str | None, ...] = (None,)

    @property
    def robust(self) -> bool:
        """True when the group has a fault or vehicle-profile axis: its rows carry the fault,
        acceleration, profile and quality columns."""
        return (self.faults != ((),) or self.accelerations_mps2 != (0.0,)
                or self.profiles != (None,))

    def n_iter(self, snr: float | None) -> int:
        if snr is None:
            return 1
        return max(self.iterations, self.count_iterations)


@dataclass(frozen=True)
class Recommendation:
    """Criteria of the layout recommendation (all in %): the worst max-over-masses speed error,
    the axle-count error rate, the weigh-in-motion e_max (the thesis' weighing analyzer)."""

    speed_pct: float = 0.5
    count_pct: float = 0.0
    weighing_pct: float = 0.5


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
               "fs_hz", "kind", "faults", "accelerations_mps2", "profiles"}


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
            fail(where, f"{x!r} is not a number", 'a number or "none"' if allow_none else "a number",
                 error=CampaignError)
    if not out:
        fail(where, "empty list", "at least one value", error=CampaignError)
    return tuple(out)


def parse_layout(v: Any, where: str) -> Layout:
    """A layout from ``"L7"`` or a list of sleeper ids."""
    if isinstance(v, str):
        key = v.strip().upper()
        if key not in THESIS_LAYOUTS:
            fail(where, f"unknown layout {v!r}", "L1…L16 or a list of sleeper ids", error=CampaignError)

        return Layout(key, tuple(LAYOUTS[key]))
    if isinstance(v, list) and len(v) >= 1 and all(isinstance(x, int) and not isinstance(x, bool)
                                                   and x >= 1 for x in v):
        if len(set(v)) != len(v):
            fail(where, f"duplicate sleeper ids in {v!r}", error=CampaignError)
        s = tuple(sorted(v))
        return Layout("S" + "-".join(str(x) for x in s), s)
    fail(where, f"{v!r} is not a layout", "L1…L16 or a list of sleeper ids ≥ 1", error=CampaignError)


def _group(d: Mapping[str, Any], defaults: Mapping[str, Any], where: str, name: str) -> Group:
    d = {**defaults, **d}
    check_keys(d, sorted(_GROUP_KEYS), required=("layouts",), where=where, error=CampaignError)
    lays = d["layouts"] if isinstance(d["layouts"], list) and (
        not d["layouts"] or not isinstance(d["layouts"][0], int)) else [d["layouts"]]
    layouts = tuple(parse_layout(x, f"{where}.layouts") for x in lays)
    if not layouts:
        fail(f"{where}.layouts", "empty list", "at least one layout", error=CampaignError)
    cog = d.get("cog_offsets_m", [[0.0, 0.0]])
    if not (isinstance(cog, list) and all(isinstance(c, list) and len(c) == 2 and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in c) for c in cog) and cog):
        fail(f"{where}.cog_offsets_m", f"{cog!r} is not valid", "a list of [xb, yb] pairs in m",
             error=CampaignError)
    ans = d.get("analyzers", list(DEFAULT_ANALYZERS))
    if isinstance(ans, str):
        ans = [a.strip() for a in ans.split(",") if a.strip()]
    if not (isinstance(ans, list) and ans and all(isinstance(a, str) for a in ans)):
        fail(f"{where}.analyzers", f"{ans!r} is not valid", "a list of analyzer names",
             error=CampaignError)
    for key in ("iterations", "count_iterations"):
        check_int(d.get(key, 1 if key == "iterations" else 0), f"{where}.{key}",
                  at_least=1 if key == "iterations" else 0, error=CampaignError)
    for key in ("vehicle", "train", "kind"):
        if key in d:
            check_string(d[key], f"{where}.{key}", error=CampaignError)
    fs = _floats(d.get("fs_hz", 1000.0), f"{where}.fs_hz", False)
    speeds = _floats(d.get("speeds_mps", [20.0]), f"{where}.speeds_mps", False)
    if any(v <= 0 for v in speeds):  # type: ignore[operator]
        fail(f"{where}.speeds_mps", f"{min(speeds)!r} is out of range", "speeds > 0",  # type: ignore[type-var]
             error=CampaignError)
    masses = _floats(d.get("masses_t", ["none"]), f"{where}.masses_t", True)
    if any(m is not None and m <= 0 for m in masses):
        fail(f"{where}.masses_t", f"{min(m for m in masses if m is not None)!r} is out of range",
             "masses > 0", error=CampaignError)
    lp = _floats(d.get("lowpass_hz", ["none"]), f"{where}.lowpass_hz", True)
    if any(f is not None and (f <= 0 or f >= fs[0] / 2) for f in lp):  # type: ignore[operator]
        fail(f"{where}.lowpass_hz", f"{[f for f in lp if f is not None]!r} is out of range",
             "f_n in (0, fs/2)", error=CampaignError)
    return Group(
        name=name, layouts=layouts, vehicle=d.get("vehicle", "manchester"), train=d.get("train"),
        speeds_mps=speeds, masses_t=masses,  # type: ignore[arg-type]
        snrs_db=_floats(d.get("snr_db", ["none"]), f"{where}.snr_db", True),
        lowpass_hz=lp, cog_offsets_m=tuple((float(a), float(b)) for a, b in cog),
        iterations=d.get("iterations", 1), count_iterations=d.get("count_iterations", 0),
        analyzers=tuple(ans), fs_hz=float(fs[0]), kind=d.get("kind", "load_cell"),
        faults=_faults(d.get("faults", ["none"]), f"{where}.faults"),
        accelerations_mps2=_floats(d.get("accelerations_mps2", [0.0]),
                                   f"{where}.accelerations_mps2", False),  # type: ignore[arg-type]
        profiles=_profiles(d.get("profiles", ["none"]), f"{where}.profiles"))


def _faults(v: Any, where: str) -> tuple[tuple[str, ...], ...]:
    """The fault axis: "none" (healthy), a fault spec, or a list of specs applied together."""

    items = v if isinstance(v, list) else [v]
    if not items:
        fail(where, "empty list", "at least one entry", error=CampaignError)
    out: list[tuple[str, ...]] = []
    for x in items:
        if _none(x):
            out.append(())
            continue
        specs = x if isinstance(x, list) else [x]
        if not specs or not all(isinstance(s, str) and s.strip() for s in specs):
            fail(where, f"{x!r} is not a fault", '"none", "KIND:SENSOR[:PARAMS]" or a list of them',
                 error=CampaignError)
        for s in specs:
            try:
                parse_fault(s)
            except SimulationError as err:
                raise CampaignError(f"{where}: {str(err).removeprefix('--fault ')}") from None
        out.append(tuple(s.strip() for s in specs))
    if len(set(out)) != len(out):
        fail(where, "duplicate entries", error=CampaignError)
    return tuple(out)


def _profiles(v: Any, where: str) -> tuple[str | None, ...]:
    items = v if isinstance(v, list) else [v]
    if not items:
        fail(where, "empty list", "at least one entry", error=CampaignError)
    out: list[str | None] = []
    for x in items:
        if _none(x):
            out.append(None)
        elif isinstance(x, str):
            out.append(x.strip())
        else:
            fail(where, f"{x!r} is not a speed profile",
                 '"stop-and-go[:K=V,...]", a speed table "t_s:v_mps,..." or "none"',
                 error=CampaignError)
    return tuple(out)


#: campaign and group names: letters, digits and ``_ . , + = @ ( ) -`` and spaces, starting with a
#: letter or digit, at most 80 characters (they appear in file names and in the report)
_NAME = re.compile(r"[^\W_][\w .,+=@()-]{0,79}")


def check_name(v: Any, where: str) -> str:
    """A campaign or group name, or a :class:`CampaignError` (checked before any work: names
    become parts of output file names, e.g. ``<analyzer>_<group>.png``)."""
    if not isinstance(v, str) or not _NAME.fullmatch(v) or v != v.strip():
        fail(where, f"{v!r} is not a valid name", "letters, digits, spaces and "
             "_ . , + = @ ( ) -, starting with a letter or digit, at most 80 "
             "characters; no '/', no control characters", error=CampaignError)
    return v


def file_part(name: str) -> str:
    """``name`` as one safe file-name component (names from cached data are not trusted)."""
    s = re.sub(r"[^\w.,+=@()-]", "_", str(name)).lstrip(".")
    return s[:80] or "_"


def campaign_from_dict(d: Mapping[str, Any], source: str = "<dict>") -> Campaign:
    """Build and validate a :class:`Campaign` from the parsed TOML structure.

    Raises
    ------
    CampaignError — unknown key, bad value (the message names the file and key).
    """
    check_keys(d, sorted(_TOP_KEYS), error=CampaignError, path=source)
    name = d.get("name", Path(source).stem if source not in ("<dict>", "preset") else "campaign")
    defaults = {k: v for k, v in d.items() if k in _GROUP_KEYS and k != "name"}
    try:
        check_name(name, "name")
        if "group" in d:
            if not isinstance(d["group"], list) or not d["group"]:
                fail("group", f"{d['group']!r} is not valid", "[[group]] tables", error=CampaignError)
            names = []
            groups = []
            for i, g in enumerate(d["group"]):
                if not isinstance(g, dict):
                    fail(f"group[{i}]", f"{g!r} is not a table", "a [[group]] table",
                         error=CampaignError)
                gname = check_name(g.get("name", f"group{i + 1}"), f"group[{i}].name")
                if gname in names:
                    fail(f"group[{i}].name", f"duplicate group name {gname!r}", error=CampaignError)
                names.append(gname)
                groups.append(_group({k: v for k, v in g.items() if k != "name"}, defaults,
                                     f"group[{i}]", gname))
        else:
            groups = [_group({}, defaults, "campaign", "main")]
        settings = d.get("settings", {})
        check_table(settings, "settings", error=CampaignError)
        for an, v in settings.items():
            check_table(v, f"settings.{an}", error=CampaignError)
        rec = check_table(d.get("recommendation", {}), "recommendation", error=CampaignError)
        known = [f.name for f in fields(Recommendation)]
        check_keys(rec, known + sorted(RECOMMENDATION_ALIASES), where="recommendation",
                   error=CampaignError)
        crit: dict[str, float] = {}
        for k, v in rec.items():
            criterion = RECOMMENDATION_ALIASES.get(k, k)
            if criterion in crit:
                fail(f"recommendation.{k}", f"the same criterion as {criterion!r}", "one of the two",
                     error=CampaignError)
            crit[criterion] = check_number(v, f"recommendation.{k}", error=CampaignError)
        recommendation = Recommendation(**crit)
        seed = check_int(d.get("seed", 1), "seed", at_least=0, error=CampaignError)
        chunk = check_int(d.get("chunk", 100), "chunk", at_least=1, error=CampaignError)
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
    data, _ = read_toml(p, "campaign file", error=CampaignError)
    return campaign_from_dict(data, str(p))
