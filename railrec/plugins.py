"""The installed analyzer plugins as the applications see them (report, viewer, catalog,
batch, demo): their classes, and the pick of the best source of a headline value.

The applications never name an analyzer: they iterate over :func:`classes` and call the
output hooks of :class:`railrec.analysis.Analyzer`. A plugin that fails to load is left out
(logged at debug level; ``railrec analyzers`` and ``railrec analyze`` report it).
"""

from __future__ import annotations

import math
from typing import Any, Mapping
import time

from railrec.analysis import Analyzer, AnalyzerError, CatalogColumn, available, get_analyzer_class
from railrec.log import logger

_CLASSES: dict[str, type[Analyzer]] | None = None


def classes() -> dict[str, type[Analyzer]]:
    """Every installed analyzer class that loads: {name: class}, in name order (cached)."""
    global _CLASSES
    if _CLASSES is None:
        out: dict[str, type[Analyzer]] = {}
        for name in available():
            try:
                out[name] = get_analyzer_class(name)
            except AnalyzerError as err:
                logger.debug("analyzer plugin left out: %s", err)
        _CLASSES = out
    return _CLASSES


_ONE: dict[str, type[Analyzer] | None] = {}


def class_of(name: str) -> type[Analyzer] | None:
    """The installed class of analyzer ``name`` (None: not installed or broken); loads only
    that plugin (and what it imports)."""
    if _CLASSES is not None:
        return _CLASSES.get(name)
    if name not in _ONE:
        try:
            _ONE[name] = get_analyzer_class(name)
        except AnalyzerError as err:
            logger.debug("analyzer plugin left out: %s", err)
            _ONE[name] = None
    return _ONE[name]


def _selected(names: list[str] | None) -> dict[str, type[Analyzer]]:
    if names is None:
        return classes()
    out = {n: class_of(n) for n in sorted(set(names))}
    return {n: c for n, c in out.items() if c is not None}


def hooks_of(name: str) -> type[Analyzer]:
    """The class whose output hooks show analyzer ``name``'s results: its own, or the
    defaults of :class:`Analyzer` (a section of an analyzer that is not installed)."""
    cls = class_of(name)
    if cls is not None:
        return cls
    return type(f"Unknown_{name}", (Analyzer,), {"name": name})


def _finite(v: Any) -> bool:
    if isinstance(v, bool):
        return True
    return isinstance(v, (int, float)) and math.isfinite(v)


def catalog_columns() -> dict[str, list[tuple[str, CatalogColumn]]]:
    """{column: [(analyzer, CatalogColumn), ...] best first} over the installed analyzers
    (highest priority first; ties by analyzer name)."""
    out: dict[str, list[tuple[str, CatalogColumn]]] = {}
    for name, cls in classes().items():
        for col, spec in (cls.catalog_columns or {}).items():
            out.setdefault(col, []).append((name, spec))
    for col in out:
        out[col].sort(key=lambda item: (-item[1].priority, item[0]))
    return out


def headline(summaries: Mapping[str, Mapping[str, Any]]) -> dict[str, tuple[Any, str | None]]:
    """The catalog's headline values of one passage: {column: (value, analyzer)}.

    ``summaries`` is {analyzer: stored summary}. Per column the analyzer with the highest
    priority whose ``catalog_values`` gives a value wins (a number must be finite); a column
    that ``follows`` another takes its value from that column's winner when there is one.
    Columns without a value are (None, None).
    """
    cols = catalog_columns()
    values: dict[str, dict[str, Any]] = {}
    for name in {n for entries in cols.values() for n, _ in entries}:
        s = summaries.get(name)
        if isinstance(s, Mapping):
            try:
                values[name] = dict(classes()[name].catalog_values(s) or {})
            except Exception as err:  # noqa: BLE001 - one plugin's bug must not stop an index
                logger.debug("catalog_values of %s failed: %s: %s", name, type(err).__name__, err)

    def usable(v: Any) -> bool:
        return v is not None and (isinstance(v, str) or _finite(v) or isinstance(v, int))

    out: dict[str, tuple[Any, str | None]] = {}
    for col, entries in cols.items():
        out[col] = (None, None)
        for name, _ in entries:
            v = values.get(name, {}).get(col)
            if usable(v):
                out[col] = (v, name)
                break
    for col, entries in cols.items():
        follows = next((spec.follows for _, spec in entries if spec.follows), None)
        if follows and out.get(follows, (None, None))[1] is not None:
            winner = out[follows][1]
            v = values.get(winner, {}).get(col)
            out[col] = (v, winner) if usable(v) else (None, None)
    return out


def viewer_hints(estimates: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """The merged :meth:`Analyzer.viewer_hints` of every installed analyzer for one
    passage's ``estimates`` ({analyzer: stored estimates}); per key the analyzer with the
    highest ``catalog_columns[key].priority`` (0 without one) that gives it wins."""
    best: dict[str, tuple[int, str, Any]] = {}
    for name, cls in classes().items():
        est = estimates.get(name) or {}
        try:
            hints = cls.viewer_hints(est) or {}
        except Exception as err:  # noqa: BLE001 - a hint is a display nicety only
            logger.debug("viewer_hints of %s failed: %s: %s", name, type(err).__name__, err)
            continue
        for key, v in hints.items():
            if v is None:
                continue
            spec = (cls.catalog_columns or {}).get(key)
            prio = spec.priority if spec is not None else 0
            if key not in best or prio > best[key][0]:
                best[key] = (prio, name, v)
    return {k: v for k, (_, _, v) in best.items()}


def compile_pending(names: list[str] | None = None) -> list[str]:
    """What the first run of the analyzers ``names`` (None: all installed) will compile."""
    todo: list[str] = []
    for name, cls in _selected(names).items():
        try:
            todo += [t for t in cls.compile_pending() if t not in todo]
        except Exception as err:  # noqa: BLE001 - a notice only
            logger.debug("compile_pending of %s failed: %s", name, err)
    return todo


def warm_up(names: list[str] | None = None) -> dict[str, float]:
    """Run :meth:`Analyzer.warm_up` of the analyzers ``names`` (None: all installed);
    ``{name: seconds}`` of each that ran. A failure is logged at debug level and ignored."""
    out: dict[str, float] = {}
    for name, cls in _selected(names).items():
        if getattr(cls.warm_up, "__func__", None) is getattr(Analyzer.warm_up, "__func__", None):
            continue
        t0 = time.perf_counter()
        try:
            cls.warm_up()
            out[name] = time.perf_counter() - t0
        except Exception as err:  # noqa: BLE001 - warming is an optimisation only
            logger.debug("warm-up of %s failed: %s: %s", name, type(err).__name__, err)
    return out
