"""Station description: the site, its sensors and (optionally) its track model.

A station file is TOML (see SPEC.md "Station file")::

    name = "site-a"
    [[sensor]]
    id = "s64l"
    kind = "load_cell"
    position_m = 37.8
    rail = "left"
    unit = "kN"

Parsing is strict: unknown keys, duplicate ids, unknown kinds, rails or units
are errors that name the key.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal, Mapping, get_args

from railrec.errors import StationError
from railrec.files import read_regular
from railrec.options import check_choice, check_keys, check_number, fail, one_of

Kind = Literal["load_cell", "strain_gauge", "fbg"]
Rail = Literal["left", "right"]

KINDS: tuple[str, ...] = get_args(Kind)
RAILS: tuple[str, ...] = get_args(Rail)

#: SI unit used inside the library for each sensor kind.
SI_UNIT: dict[str, str] = {"load_cell": "N", "strain_gauge": "strain", "fbg": "m"}

#: accepted file units per kind and the factor that converts them to SI.
UNIT_FACTORS: dict[str, dict[str, float]] = {
    "load_cell": {"N": 1.0, "kN": 1e3},
    "strain_gauge": {"strain": 1.0, "ustrain": 1e-6},
    "fbg": {"nm": 1e-9, "pm": 1e-12},
}

_SENSOR_REQUIRED = ("id", "kind", "position_m", "rail", "unit")
_SENSOR_OPTIONAL = ("gauge_factor", "fbg_wavelength_nm", "fbg_strain_optic")
#: optional keys for imports from acquisition files (SPEC.md "Measured data formats")
_SENSOR_IMPORT = ("channel", "scale", "offset")
_OPTIONAL_RANGE = {"gauge_factor": (0.0, math.inf), "fbg_wavelength_nm": (0.0, math.inf),
                   "fbg_strain_optic": (-1.0, 1.0)}  # open intervals
#: largest station file read (a station of 100 000 sensors is ~15 MB of TOML)
MAX_STATION_BYTES = 64 << 20
_TOP_REQUIRED = ("name", "sensor")
_TOP_OPTIONAL = ("sleeper_pitch_m", "sleeper_origin_m", "track")


@dataclass(frozen=True)
class Sensor:
    """One sensor of a station.

    Parameters
    ----------
    id : str — unique sensor id (also the CSV column name)
    kind : str — ``load_cell``, ``strain_gauge`` or ``fbg``
    position_m : float — position along the track in m
    rail : str — ``left`` or ``right`` (facing increasing x)
    unit : str — unit of the recorded values in files (kN, N, strain, ustrain, nm, pm)
    """

    id: str
    kind: Kind
    position_m: float
    rail: Rail
    unit: str
    gauge_factor: float | None = None
    fbg_wavelength_nm: float = 1550.0
    fbg_strain_optic: float = 0.22
    channel: str | None = None
    scale: float | None = None
    offset: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.id, str) or _unsafe_text(self.id):
            raise StationError(f"sensor id {self.id!r} must be a string without control "
                               "characters")
        if self.kind not in KINDS:
            raise StationError(f"sensor {self.id!r}: kind={self.kind!r} is not one of {KINDS}")
        if self.rail not in RAILS:
            raise StationError(f"sensor {self.id!r}: rail={self.rail!r} is not one of {RAILS}")
        if self.unit not in UNIT_FACTORS[self.kind]:
            raise StationError(
                f"sensor {self.id!r}: unit={self.unit!r} is not valid for kind {self.kind!r} "
                f"(one of {tuple(UNIT_FACTORS[self.kind])})"
            )

    @property
    def channel_name(self) -> str:
        """Name of this sensor's channel in acquisition files (``channel`` key, default the id)."""
        return self.channel if self.channel is not None else self.id

    @property
    def si_unit(self) -> str:
        """SI unit of the samples inside the library (N, strain or m)."""
        return SI_UNIT[self.kind]

    @property
    def to_si(self) -> float:
        """Factor converting values in ``unit`` to SI."""
        return UNIT_FACTORS[self.kind][self.unit]

    def __repr__(self) -> str:
        # for display only (positions like 40.199999999999996 read as 40.2); values unchanged
        opt = "".join(f", {k}={_short(getattr(self, k))}" for k in _SENSOR_OPTIONAL
                      if getattr(self, k) != _SENSOR_DEFAULTS[k])
        return (f"Sensor(id={self.id!r}, kind={self.kind!r}, position_m={_short(self.position_m)}, "
                f"rail={self.rail!r}, unit={self.unit!r}{opt})")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        if d["gauge_factor"] is None:
            del d["gauge_factor"]
        for key in _SENSOR_IMPORT:
            if d[key] is None:
                del d[key]
        return d


_SENSOR_DEFAULTS = {"gauge_factor": None, "fbg_wavelength_nm": 1550.0, "fbg_strain_optic": 0.22}


def _short(x: Any) -> str:
    """A float for display: rounded to 1e-9 (``40.199999999999996`` -> ``40.2``)."""
    return repr(round(x, 9)) if isinstance(x, float) else repr(x)


@dataclass(frozen=True)
class Station:
    """A measurement site: name, sensors (in station order) and track description."""

    name: str
    sensors: tuple[Sensor, ...]
    sleeper_pitch_m: float = 0.6
    sleeper_origin_m: float = 0.0
    track: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "sensors", tuple(self.sensors))
        if not isinstance(self.name, str) or _unsafe_text(self.name):
            raise StationError(f"station name {self.name!r} must be a string without control "
                               "characters")
        if not self.sensors:
            raise StationError("station has no [[sensor]]")
        seen: set[str] = set()
        for s in self.sensors:
            if s.id in seen:
                raise StationError(f"duplicate sensor id {s.id!r}")
            seen.add(s.id)
        if not (self.sleeper_pitch_m > 0):
            raise StationError(f"sleeper_pitch_m={self.sleeper_pitch_m!r} must be > 0")

    def __repr__(self) -> str:
        # for display only; the stored values are unchanged
        track = f", track={dict(self.track)!r}" if self.track else ""
        return (f"Station(name={self.name!r}, sensors=[{', '.join(map(repr, self.sensors))}], "
                f"sleeper_pitch_m={_short(self.sleeper_pitch_m)}, "
                f"sleeper_origin_m={_short(self.sleeper_origin_m)}{track})")

    def sensor(self, sensor_id: str) -> Sensor:
        for s in self.sensors:
            if s.id == sensor_id:
                return s
        raise KeyError(sensor_id)

    @property
    def ids(self) -> list[str]:
        return [s.id for s in self.sensors]

    def sleeper_index(self, position_m: float) -> float:
        """Fractional sleeper index k of a position (sleepers at origin + k·pitch)."""
        return (position_m - self.sleeper_origin_m) / self.sleeper_pitch_m

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "name": self.name,
            "sleeper_pitch_m": self.sleeper_pitch_m,
            "sleeper_origin_m": self.sleeper_origin_m,
        }
        if self.track:
            d["track"] = dict(self.track)
        d["sensor"] = [s.to_dict() for s in self.sensors]
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], path: str | Path | None = None, *,
                  strict_ids: bool = True) -> "Station":
        """Build a station from a parsed TOML/JSON mapping, strictly validated.

        ``strict_ids=False`` (stations stored in passage files written before the id rule)
        accepts any id without control characters, '/' or outer spaces.
        """
        try:
            return _station_from_dict(data, strict_ids)
        except StationError as err:
            raise StationError(err.message, path) from None

    def to_toml(self) -> str:
        """Serialise as a station TOML file (round-trips through :func:`load_station`)."""
        lines = [f"name = {_toml_value(self.name)}"]
        lines.append(f"sleeper_pitch_m = {_toml_value(self.sleeper_pitch_m)}")
        lines.append(f"sleeper_origin_m = {_toml_value(self.sleeper_origin_m)}")
        if self.track:
            lines.append("")
            lines.append("[track]")
            for k, v in self.track.items():
                lines.append(f"{k} = {_toml_value(v)}")
        for s in self.sensors:
            lines.append("")
            lines.append("[[sensor]]")
            for k, v in s.to_dict().items():
                lines.append(f"{k} = {_toml_value(v)}")
        return "\n".join(lines) + "\n"


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _number(value: Any, where: str) -> float:
    return check_number(value, where, error=StationError)


#: what a sensor id may contain (SPEC "Station file": ids are identifiers, used as CSV
#: column names and in channel topics ``/sensors/<id>``)
ID_RULE = ("1-128 letters, digits and the characters _ - . + : (no spaces, control "
           "characters, '/' or ','; not 'time_s')")
_ID_PUNCT = frozenset("_-.+:")


def is_sensor_id(sid: str) -> bool:
    """True if ``sid`` is a valid sensor id of a station file (see :data:`ID_RULE`)."""
    return (0 < len(sid) <= 128 and sid != "time_s"
            and all(c.isalnum() or c in _ID_PUNCT for c in sid))


def _unsafe_text(text: str) -> bool:
    """Control (Cc), format (Cf: bidi overrides, ...), separator-line/paragraph or surrogate
    characters: text that could rewrite a terminal or a log line when printed."""
    import unicodedata  # lazy: the Unicode database loads on the first name checked

    return any(unicodedata.category(c) in ("Cc", "Cf", "Zl", "Zp", "Cs") for c in text)


def _station_from_dict(data: Mapping[str, Any], strict_ids: bool = True) -> Station:
    if not isinstance(data, Mapping):
        raise StationError("station must be a table")
    check_keys(data, _TOP_REQUIRED + _TOP_OPTIONAL, required=_TOP_REQUIRED, error=StationError)
    name = data["name"]
    if not isinstance(name, str) or not name:
        raise StationError(f"'name' must be a non-empty string, got {name!r}")
    if _unsafe_text(name):
        raise StationError(f"key 'name' = {name!r} contains a control character")
    raw_sensors = data["sensor"]
    if not isinstance(raw_sensors, list) or not raw_sensors:
        raise StationError("'sensor' must be a non-empty array of tables ([[sensor]])")
    sensors = []
    for i, raw in enumerate(raw_sensors, start=1):
        where = f"sensor #{i}"
        if not isinstance(raw, Mapping):
            raise StationError(f"{where} must be a table")
        check_keys(raw, _SENSOR_REQUIRED + _SENSOR_OPTIONAL + _SENSOR_IMPORT,
                   required=_SENSOR_REQUIRED, where=where, error=StationError)
        sid = raw["id"]
        if not isinstance(sid, str) or not sid or sid.strip() != sid or "/" in sid or sid == "time_s":
            raise StationError(f"{where}: key 'id' must be a non-empty string without '/' or spaces, got {sid!r}")
        if _unsafe_text(sid):
            raise StationError(f"{where}: key 'id' = {sid!r} contains a control character")
        if strict_ids and not is_sensor_id(sid):
            raise StationError(f"{where}: key 'id' = {sid!r} is not an identifier ({ID_RULE})")
        where = f"sensor {sid!r}"
        for key in ("kind", "rail", "unit"):
            if not isinstance(raw[key], str):
                raise StationError(f"{where}: key {key!r} must be a string, got {raw[key]!r}")
        check_choice(raw["kind"], f"{where}: key 'kind'", KINDS, error=StationError)
        check_choice(raw["rail"], f"{where}: key 'rail'", RAILS, error=StationError)
        units = UNIT_FACTORS[raw["kind"]]
        if raw["unit"] not in units:
            fail(f"{where}: key 'unit'", f"{raw['unit']!r} is not a unit of kind {raw['kind']!r}",
                 one_of(units), error=StationError)
        kwargs: dict[str, Any] = {
            "id": sid,
            "kind": raw["kind"],
            "position_m": _number(raw["position_m"], f"{where}: key 'position_m'"),
            "rail": raw["rail"],
            "unit": raw["unit"],
        }
        for key in _SENSOR_OPTIONAL:
            if key in raw:
                lo, hi = _OPTIONAL_RANGE[key]
                kwargs[key] = check_number(raw[key], f"{where}: key {key!r}", lo=lo,
                                           hi=None if hi == math.inf else hi, error=StationError)
        if "channel" in raw:
            ch = raw["channel"]
            if not isinstance(ch, str) or not ch or ch.strip() != ch:
                raise StationError(f"{where}: key 'channel' must be a non-empty string without "
                                   f"leading/trailing spaces, got {ch!r}")
            kwargs["channel"] = ch
        for key in ("scale", "offset"):
            if key in raw:
                kwargs[key] = _number(raw[key], f"{where}: key {key!r}")
        if kwargs.get("scale") == 0.0:
            fail(f"{where}: key 'scale'", "0.0 is zero", "a non-zero number", error=StationError)
        sensors.append(Sensor(**kwargs))
    seen: set[str] = set()
    for sid in (s.id for s in sensors):
        if sid in seen:
            raise StationError(f"duplicate sensor id {sid!r} (key 'id')")
        seen.add(sid)
    seen_ch: set[str] = set()
    for s in sensors:
        if s.channel_name in seen_ch:
            raise StationError(f"sensor {s.id!r}: key 'channel' = {s.channel_name!r} is the channel "
                               "of another sensor too")
        seen_ch.add(s.channel_name)
    kwargs2: dict[str, Any] = {}
    for key in ("sleeper_pitch_m", "sleeper_origin_m"):
        if key in data:
            kwargs2[key] = _number(data[key], f"key {key!r}")
    track = data.get("track", {})
    if not isinstance(track, Mapping):
        raise StationError("key 'track' must be a table")
    _validate_track(track)
    return Station(name=name, sensors=tuple(sensors), track=dict(track), **kwargs2)


def _validate_track(track: Mapping[str, Any]) -> None:
    """Check the ``track`` overrides against the simulator's parameter names, if installed."""
    try:
        # lazy: optional upward lookup (the simulator's parameter names), see tests/test_layers.py
        from railrec.simulate.params import TRACK_PARAMETER_NAMES  # type: ignore[import-not-found]
    except ImportError:  # simulator not available: accept numbers only
        TRACK_PARAMETER_NAMES = None
    for key, value in track.items():
        if TRACK_PARAMETER_NAMES is not None and key not in TRACK_PARAMETER_NAMES:
            fail("track", f"unknown key {key!r}", one_of(sorted(TRACK_PARAMETER_NAMES)),
                 error=StationError)
        if not isinstance(value, (int, float, str, bool)):
            fail(f"track: key {key!r}", f"{value!r} is not a number or string",
                 "a number or a string", error=StationError)


def load_station(path: str | Path) -> Station:
    """Read and validate a station TOML file.

    Raises
    ------
    StationError — invalid TOML or invalid content; the message names file and key.
    """
    p = Path(path)
    try:
        text = read_regular(p, StationError, what="station file",
                            limit=MAX_STATION_BYTES).decode("utf-8")
    except UnicodeDecodeError as err:
        raise StationError(f"cannot read station file: {err}", p) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise StationError(f"invalid TOML: {err}", p) from None
    return Station.from_dict(data, p)
