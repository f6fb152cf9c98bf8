"""Vehicle and train descriptions in TOML: the built-in catalogue and user files.

Vehicle file
------------
Top-level keys are the fields of :class:`railrec.simulate.params.VehicleParams`, the tables
``[bogie]`` and ``[wheelset]`` the fields of ``BogieParams`` and ``WheelsetParams`` (SI units:
kg, kg m², m, N/m, N s/m, N m/rad). Keys left out keep the dataclass defaults (the Manchester
Wagon). Unknown keys are errors naming the key and the file::

    name = "manchester"
    carbody_mass = 32000.0
    bogie_positions_m = [9.5, -9.5]
    [bogie]
    mass = 2615.0
    [wheelset]
    mass = 2091.0

Train file
----------
An ordered list of vehicles, first vehicle first (its first axle is axle 1 of the passage)::

    name = "chapter4"
    description = "optional free text"
    [[vehicle]]
    vehicle = "locomotive_bbb"          # catalogue name or path (relative to the train file)
    [[vehicle]]
    vehicle = "wagon_2axle"
    gap_m = 5.5                         # last axle of the previous vehicle → first axle of this one
    carbody_mass = 12000.0              # optional overrides of vehicle fields (also [vehicle.bogie])

The built-in catalogue lives in ``railrec/simulate/data``: vehicles as ``<name>.toml``, trains
as ``<name>.train.toml``; copies of these files are in ``samples/vehicles`` and
``samples/trains``.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

from railrec.errors import SimulationError

_TRAIN_TOP = ("name", "description", "vehicle")
_TRAIN_VEHICLE = ("vehicle", "gap_m")


def _data_dir() -> Path:
    return Path(str(resources.files("railrec.simulate") / "data"))


def catalogue_vehicles() -> list[str]:
    """Names of the built-in vehicles."""
    return sorted(p.name[:-5] for p in _data_dir().glob("*.toml") if not p.name.endswith(".train.toml"))


def catalogue_trains() -> list[str]:
    """Names of the built-in trains."""
    return sorted(p.name[: -len(".train.toml")] for p in _data_dir().glob("*.train.toml"))


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise SimulationError("file not found", path) from None
    except (OSError, UnicodeDecodeError) as err:
        raise SimulationError(f"cannot read file: {err}", path) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise SimulationError(f"invalid TOML: {err}", path) from None


def _is_path(ref: str | Path) -> bool:
    return isinstance(ref, Path) or ref.endswith(".toml") or "/" in ref or "\\" in ref


def _resolve(ref: str | Path, kind: str, base: Path | None = None) -> Path:
    if _is_path(ref):
        p = Path(ref)
        if base is not None and not p.is_absolute():
            p = base / p
        return p
    suffix = ".toml" if kind == "vehicle" else ".train.toml"
    p = _data_dir() / f"{ref}{suffix}"
    if not p.is_file():
        known = catalogue_vehicles() if kind == "vehicle" else catalogue_trains()
        raise SimulationError(f"unknown {kind} {ref!r} (catalogue: {', '.join(known)}; or give a .toml path)")
    return p


# -- generic TOML -> dataclass mapping -------------------------------------------------------

def _field_types(cls: type) -> dict[str, Any]:
    try:
        return typing.get_type_hints(cls)
    except Exception:  # unresolvable annotations: fall back to defaults below
        return {}


def _default_of(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        return f.default_factory()  # type: ignore[misc]
    return dataclasses.MISSING


def _nested_class(f: dataclasses.Field, hints: Mapping[str, Any]) -> type | None:
    hint = hints.get(f.name)
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        return hint
    default = _default_of(f)
    if dataclasses.is_dataclass(default) and not isinstance(default, type):
        return type(default)
    return None


def _convert(value: Any, default: Any, where: str, path: Path | None) -> Any:
    """Light type check/coercion of one TOML value against the field default."""
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise SimulationError(f"{where} must be true or false, got {value!r}", path)
        return value
    if isinstance(default, (int, float)) or default is None and isinstance(value, (int, float)):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise SimulationError(f"{where} must be a number, got {value!r}", path)
        if not math.isfinite(value):
            raise SimulationError(f"{where} must be finite, got {value!r}", path)
        return float(value) if isinstance(default, float) or default is None else value
    if isinstance(default, str):
        if not isinstance(value, str):
            raise SimulationError(f"{where} must be a string, got {value!r}", path)
        return value
    if isinstance(default, (tuple, list)) or isinstance(value, list):
        if not isinstance(value, list):
            raise SimulationError(f"{where} must be an array, got {value!r}", path)
        for v in value:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise SimulationError(f"{where} must be an array of numbers, got {value!r}", path)
        return tuple(float(v) for v in value)
    return value


def build_dataclass(cls: type, data: Mapping[str, Any], path: Path | None = None,
                    where: str = "") -> Any:
    """Build dataclass ``cls`` from a TOML mapping, strictly (unknown keys are errors).

    Parameters
    ----------
    cls : type — a dataclass; fields whose type (or default) is a dataclass are nested tables
    data : mapping — parsed TOML
    path : Path, optional — file named in error messages
    where : str — table prefix for error messages (``"bogie."``)
    """
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    hints = _field_types(cls)
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in fields:
            raise SimulationError(
                f"unknown key {where + key!r} (allowed: {', '.join(sorted(fields))})", path)
        f = fields[key]
        nested = _nested_class(f, hints)
        if nested is not None:
            if not isinstance(value, Mapping):
                raise SimulationError(f"key {where + key!r} must be a table", path)
            kwargs[key] = build_dataclass(nested, value, path, where=f"{where}{key}.")
        else:
            kwargs[key] = _convert(value, _default_of(f), f"key {where + key!r}", path)
    missing = [n for n, f in fields.items() if n not in kwargs and _default_of(f) is dataclasses.MISSING]
    if missing:
        raise SimulationError(f"missing required key {where + missing[0]!r}", path)
    try:
        return cls(**kwargs)
    except SimulationError as err:
        raise SimulationError(err.message, path) from None
    except (TypeError, ValueError) as err:
        raise SimulationError(f"invalid {where.rstrip('.') or cls.__name__}: {err}", path) from None


def _deep_merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = v
    return out


# -- public API ------------------------------------------------------------------------------

def load_vehicle(ref: str | Path, overrides: Mapping[str, Any] | None = None):
    """Load a vehicle from the catalogue (by name) or a TOML file.

    Parameters
    ----------
    ref : str or Path — catalogue name (``"manchester"``, ``"locomotive_bbb"``, ``"wagon_2axle"``,
        ``"wagon_4axle"``) or path of a vehicle TOML file
    overrides : mapping, optional — field values replacing those of the file (same keys as the
        file; nested tables merge)

    Returns
    -------
    VehicleParams

    Raises
    ------
    SimulationError — unknown name, missing file, invalid TOML, unknown key (named with the file).
    """
    # lazy: start-up (numpy)
    from railrec.simulate.params import VehicleParams

    path = _resolve(ref, "vehicle")
    data = _read_toml(path)
    if overrides:
        data = _deep_merge(data, overrides)
    names = {f.name for f in dataclasses.fields(VehicleParams)}
    if "name" in names and "name" not in data:
        data["name"] = path.name[:-5] if path.name.endswith(".toml") else path.name
    return build_dataclass(VehicleParams, data, path)


def load_train(ref: str | Path):
    """Load a train (ordered vehicles with coupling gaps) from the catalogue or a TOML file.

    Parameters
    ----------
    ref : str or Path — catalogue train name (``"chapter4"``) or path of a train TOML file

    Returns
    -------
    TrainModel — ``vehicles`` in order of passage, ``gaps_m[i]`` = distance in m from the last axle
    of vehicle ``i`` to the first axle of vehicle ``i + 1``.
    """
    # lazy: start-up (numpy)
    from railrec.simulate.params import TrainModel, VehicleParams

    path = _resolve(ref, "train")
    data = _read_toml(path)
    for key in data:
        if key not in _TRAIN_TOP:
            raise SimulationError(f"unknown key {key!r} (allowed: {', '.join(_TRAIN_TOP)})", path)
    if "name" in data and not isinstance(data["name"], str):
        raise SimulationError("key 'name' must be a string", path)
    entries = data.get("vehicle")
    if not isinstance(entries, list) or not entries:
        raise SimulationError("a train needs at least one [[vehicle]] table", path)
    vfields = {f.name for f in dataclasses.fields(VehicleParams)}
    vehicles, gaps = [], []
    for i, entry in enumerate(entries, start=1):
        where = f"vehicle #{i}"
        if not isinstance(entry, Mapping):
            raise SimulationError(f"{where} must be a table", path)
        for key in entry:
            if key not in _TRAIN_VEHICLE and key not in vfields:
                raise SimulationError(
                    f"{where}: unknown key {key!r} (allowed: {', '.join(_TRAIN_VEHICLE)} or a vehicle field)",
                    path)
        ref_v = entry.get("vehicle")
        if not isinstance(ref_v, str) or not ref_v:
            raise SimulationError(f"{where}: missing key 'vehicle' (catalogue name or path)", path)
        if i == 1:
            if "gap_m" in entry:
                raise SimulationError(f"{where}: key 'gap_m' is not allowed on the first vehicle", path)
        else:
            gap = entry.get("gap_m")
            if isinstance(gap, bool) or not isinstance(gap, (int, float)) or not (gap > 0):
                raise SimulationError(f"{where}: key 'gap_m' must be a number > 0, got {gap!r}", path)
            gaps.append(float(gap))
        overrides = {k: v for k, v in entry.items() if k not in _TRAIN_VEHICLE}
        try:
            vpath = _resolve(ref_v, "vehicle", base=path.parent)
            vehicles.append(load_vehicle(vpath, overrides))
        except SimulationError as err:
            raise SimulationError(f"{where} ({ref_v}): {err}", path) from None
    try:
        return TrainModel(vehicles=vehicles, gaps_m=gaps)
    except (TypeError, ValueError) as err:
        raise SimulationError(f"invalid train: {err}", path) from None
