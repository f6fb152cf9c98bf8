"""Checking options and configuration tables: one helper, one error style.

Every configuration railrec reads (``--set`` values and analyzer configurations, station files,
campaign files, calibration and known-loads files) reports a bad entry as one line::

    FILE: KEY: what is wrong (expected ...)

``FILE`` is the error's path (:class:`~railrec.errors.RailrecError` puts it first; absent for
command-line options), ``KEY`` names the entry as the user wrote it (``ANALYZER.PARAM``,
``sensor 's64l': key 'kind'``), the value is quoted (``'laser' is not valid``) and the
parenthesis says what would be accepted.

Files: :func:`read_toml` (``cannot read <what>: ...`` / ``invalid TOML: ...``), then the
checks below on its tables (:func:`check_keys`, :func:`check_table`, :func:`check_number`,
:func:`check_int`, :func:`check_bool`, :func:`check_string`, :func:`check_choice`); dataclass
configurations (``--set``, ``--trigger``) go through :func:`coerce` / :func:`check_fields`.
Used by station files, analyzer configurations, campaign files, calibration and known-loads
files and the recorder's trigger configuration.

The helpers raise the caller's error class (``error=StationError``, ...; default
:class:`~railrec.errors.ConfigError`) with the caller's ``path``. :func:`coerce` converts a
value (a parsed ``--set`` string or a TOML value) to a typed dataclass field (``int``,
``float``, ``bool``, ``str``, ``Literal[...]``, unions, tuples, lists, dicts).
"""

from __future__ import annotations

import json
import math
import tomllib
import types
import typing
from pathlib import Path
from dataclasses import fields, is_dataclass
from typing import Any, Iterable, Literal, Mapping, NoReturn, get_args, get_origin

from railrec.errors import ConfigError, RailrecError

ErrorType = type[RailrecError]


def message(key: str, what: str, expected: str | None = None) -> str:
    """``KEY: what is wrong (expected ...)`` (no key: ``what (expected ...)``)."""
    text = f"{key}: {what}" if key else what
    return f"{text} (expected {expected})" if expected else text


def fail(key: str, what: str, expected: str | None = None, *, error: ErrorType = ConfigError,
         path: str | Path | None = None) -> NoReturn:
    """Raise ``error(message(key, what, expected), path)``."""
    raise error(message(key, what, expected), path)


def one_of(choices: Iterable[Any]) -> str:
    """``one of a, b, c`` (strings unquoted, as a user types them)."""
    return "one of " + ", ".join(c if isinstance(c, str) else repr(c) for c in choices)


def check_keys(table: Mapping[str, Any], allowed: Iterable[str], *, required: Iterable[str] = (),
               where: str = "", error: ErrorType = ConfigError,
               path: str | Path | None = None) -> None:
    """Unknown keys, then missing required keys, of a table (``where`` names the table)."""
    allowed = tuple(allowed)
    for key in table:
        if key not in allowed:
            fail(where, f"unknown key {key!r}", one_of(allowed), error=error, path=path)
    for key in required:
        if key not in table:
            fail(where, f"missing required key {key!r}", error=error, path=path)


def check_number(value: Any, key: str, *, lo: float | None = None, hi: float | None = None,
                 error: ErrorType = ConfigError, path: str | Path | None = None) -> float:
    """A finite number (not a bool), optionally in the open interval (lo, hi); as float."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        fail(key, f"{value!r} is not a number", "a finite number", error=error, path=path)
    if not math.isfinite(value):
        fail(key, f"{value!r} is not finite", "a finite number", error=error, path=path)
    if (lo is not None and not value > lo) or (hi is not None and not value < hi):
        lo_text = "-inf" if lo is None else f"{lo:g}"
        hi_text = "inf" if hi is None else f"{hi:g}"
        fail(key, f"{value!r} is out of range", f"a number in ({lo_text}, {hi_text})",
             error=error, path=path)
    return float(value)


def check_int(value: Any, key: str, *, at_least: int | None = None,
              error: ErrorType = ConfigError, path: str | Path | None = None) -> int:
    """An integer (not a bool, not a float), optionally ``>= at_least``."""
    expected = "an integer" + ("" if at_least is None else f" ≥ {at_least}")
    if isinstance(value, bool) or not isinstance(value, int):
        fail(key, f"{value!r} is not an integer", expected, error=error, path=path)
    if at_least is not None and value < at_least:
        fail(key, f"{value!r} is out of range", expected, error=error, path=path)
    return value


def check_at_least(value: Any, key: str, at_least: float, *, error: ErrorType = ConfigError,
                   path: str | Path | None = None) -> float:
    """A finite number ``>= at_least`` (a closed bound; :func:`check_number` is open)."""
    v = check_number(value, key, error=error, path=path)
    if not v >= at_least:
        fail(key, f"{value!r} is out of range", f"a number ≥ {at_least:g}", error=error,
             path=path)
    return v


def check_bool(value: Any, key: str, *, error: ErrorType = ConfigError,
               path: str | Path | None = None) -> bool:
    """``true`` or ``false``."""
    if not isinstance(value, bool):
        fail(key, f"{value!r} is not a boolean", "true or false", error=error, path=path)
    return value


def check_string(value: Any, key: str, *, expected: str = "a string", nonempty: bool = False,
                 error: ErrorType = ConfigError, path: str | Path | None = None) -> str:
    """A string (``nonempty``: not empty)."""
    if not isinstance(value, str) or (nonempty and not value):
        fail(key, f"{value!r} is not valid", expected, error=error, path=path)
    return value


def check_table(value: Any, key: str, *, error: ErrorType = ConfigError,
                path: str | Path | None = None) -> dict:
    """A TOML table (a dict)."""
    if not isinstance(value, dict):
        fail(key, f"{value!r} is not a table", "a table", error=error, path=path)
    return value


def check_fields(obj: Any, where: str, *, error: ErrorType = ConfigError,
                 path: str | Path | None = None) -> None:
    """Every field of the dataclass ``obj`` is a finite number (``where.field``)."""
    assert is_dataclass(obj)
    for f in fields(obj):
        check_number(getattr(obj, f.name), f"{where}.{f.name}" if where else f.name,
                     error=error, path=path)


def read_toml(path: str | Path, what: str, *, error: ErrorType = ConfigError) -> tuple[dict, bytes]:
    """The parsed TOML document of ``path`` and its bytes; ``cannot read <what>: <reason>`` or
    ``invalid TOML: <reason>`` (both naming the file) otherwise."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as err:
        fail("", f"cannot read {what}: {err.strerror}", error=error, path=p)
    try:
        return tomllib.loads(data.decode("utf-8")), data
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        fail("", f"invalid TOML: {err}", error=error, path=p)


def check_choice(value: Any, key: str, choices: Iterable[Any], *, error: ErrorType = ConfigError,
                 path: str | Path | None = None) -> Any:
    """``value`` if it is one of ``choices``."""
    choices = tuple(choices)
    if value not in choices:
        fail(key, f"{value!r} is not valid", one_of(choices), error=error, path=path)
    return value


# ====================================================== typed values (dataclass fields)
def parse_value(text: str) -> Any:
    """Parse a ``--set`` value: JSON (numbers, true/false, null, lists, quoted strings) or a bare string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        low = text.strip().lower()
        if low in ("true", "false"):
            return low == "true"
        if low in ("none", "null"):
            return None
        return text


def literal_text(tp: Any, text: str) -> bool:
    """True if ``text`` is, verbatim, one of the string literals ``tp`` allows.

    Such a ``--set`` value stays a string (an option value called "none" or "true" is not
    turned into None or a bool).
    """
    origin = get_origin(tp)
    if origin is Literal:
        return text in get_args(tp)
    if origin in (typing.Union, types.UnionType):
        return any(literal_text(a, text) for a in get_args(tp))
    return False


def coerce(value: Any, tp: Any, key: str, *, error: ErrorType = ConfigError,
           path: str | Path | None = None) -> Any:
    """``value`` converted to the type ``tp`` of the entry ``key`` (a string of a list type is
    split at commas); a value that does not fit raises ``error`` in the style of this module."""

    def bad(what: str, expected: str) -> NoReturn:
        fail(key, what, expected, error=error, path=path)

    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin is Literal:
        if value not in get_args(tp):
            bad(f"{value!r} is not valid", one_of(get_args(tp)))
        return value
    if origin in (typing.Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return coerce(value, a, key, error=error, path=path)
            except RailrecError as err:
                errors.append(err)
        if errors:
            raise errors[0]
        bad(f"{value!r} is not valid", str(tp))
    if origin in (tuple, list):
        if isinstance(value, str):
            value = [parse_value(x) for x in value.split(",") if x.strip()]
        if not isinstance(value, (list, tuple)):
            bad(f"{value!r} is not a list", "a list (or comma-separated values)")
        args = get_args(tp)
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            return tuple(coerce(v, args[0], key, error=error, path=path) for v in value)
        if origin is tuple and args:
            if len(args) != len(value):
                bad(f"{value!r} has {len(value)} items", f"{len(args)} items")
            return tuple(coerce(v, a, key, error=error, path=path) for v, a in zip(value, args))
        item = args[0] if args else Any
        seq = [coerce(v, item, key, error=error, path=path) for v in value]
        return tuple(seq) if origin is tuple else seq
    if tp is bool:
        if isinstance(value, bool):
            return value
        bad(f"{value!r} is not a boolean", "true or false")
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or \
                not math.isfinite(value) or int(value) != value:
            bad(f"{value!r} is not an integer", "an integer")
        return int(value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            bad(f"{value!r} is not a number", "a number")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            return json.dumps(value) if not isinstance(value, (int, float)) else str(value)
        return value
    if origin is dict or tp is dict:
        if not isinstance(value, dict):
            bad(f"{value!r} is not a table", "a table")
        return value
    return value


__all__ = ["check_at_least", "check_bool", "check_choice", "check_fields", "check_int",
           "check_keys", "check_number", "check_string", "check_table", "coerce", "fail",
           "literal_text", "message", "one_of", "parse_value", "read_toml"]
