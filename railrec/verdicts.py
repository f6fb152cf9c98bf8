"""Selecting passages by their quality verdicts (SPEC.md "Signal quality"; issue #15).

``railrec batch --verdict`` and ``railrec catalog query|export --verdict`` take the same terms
(repeatable, or a comma list; a passage is selected when it matches ANY term):

- ``V`` (one of ``ok``, ``degraded``, ``uncertain``, ``failed``): the passage's worst verdict
  over the analyzer sections it holds is ``V`` (the catalog's ``verdict`` column,
  :func:`railrec.health.verdict_of`);
- ``ANALYZER:V``: that analyzer's section has verdict ``V`` (an analyzer that has not run, or
  whose section has no ``quality``, matches no term).

A passage without any quality section (never analysed, or analysed before the health stage)
has no verdict and matches nothing; so does an unreadable file. The verdicts are the ones
stored in the files (batch: before it re-analyses the selected passages).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any, Iterable, Mapping

from railrec.errors import ConfigError
from railrec.health import VERDICTS, verdict_of, worst

_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_.-]{0,63}")


class VerdictSelectionError(ConfigError):
    """A ``--verdict`` term that is not ``V`` or ``ANALYZER:V``."""


@dataclass(frozen=True)
class VerdictSelection:
    """Parsed ``--verdict`` terms: ``worst`` verdicts and ``(analyzer, verdict)`` pairs."""

    worst: frozenset[str]
    per_analyzer: frozenset[tuple[str, str]]

    def matches(self, verdicts: Mapping[str, Any], worst_verdict: str | None = None) -> bool:
        """True when a passage with these per-analyzer verdicts ({analyzer: verdict}) matches
        any term; ``worst_verdict`` defaults to the worst of ``verdicts``."""
        w = worst_verdict if worst_verdict is not None else worst(verdicts.values())
        if w in self.worst:
            return True
        return any(verdicts.get(a) == v for a, v in self.per_analyzer)

    def describe(self) -> str:
        """The terms as the user would write them, sorted: ``degraded,NAME:failed``."""
        return ",".join(sorted(self.worst, key=VERDICTS.index)
                        + sorted(f"{a}:{v}" for a, v in self.per_analyzer))


def parse_verdicts(values: Iterable[str] | None,
                   option: str = "--verdict") -> VerdictSelection | None:
    """The selection of ``--verdict`` values (each a term or a comma list); None when none is
    given. Raises :class:`VerdictSelectionError` naming the bad term."""
    terms = [t.strip() for v in (values or ()) for t in str(v).split(",")]
    if values and not any(terms):
        raise VerdictSelectionError(f"{option}: empty (expected one of {', '.join(VERDICTS)} "
                                    "or ANALYZER:VERDICT)")
    worst_set: set[str] = set()
    pairs: set[tuple[str, str]] = set()
    for t in terms:
        if not t:
            continue
        name, sep, v = t.rpartition(":")
        v = v.strip().lower()
        if v not in VERDICTS or (sep and not _NAME.fullmatch(name.strip())):
            raise VerdictSelectionError(
                f"{option}: {t!r} is not a verdict (expected one of {', '.join(VERDICTS)}, "
                "or ANALYZER:VERDICT such as NAME:uncertain)")
        if sep:
            pairs.add((name.strip(), v))
        else:
            worst_set.add(v)
    if not worst_set and not pairs:
        return None
    return VerdictSelection(frozenset(worst_set), frozenset(pairs))


def passage_verdicts(passage: Any) -> dict[str, str]:
    """{analyzer: verdict} of the analyzer sections of a passage that have a quality verdict
    (a passage read with ``estimates=True``; the signals are not needed)."""
    out: dict[str, str] = {}
    for name, est in sorted(passage.estimates.items()):
        s = est.get("summary") if isinstance(est, Mapping) else None
        v = verdict_of({name: s}) if isinstance(s, Mapping) else None
        if v is not None:
            out[name] = v
    return out


def file_verdicts(path: str) -> dict[str, str] | None:
    """:func:`passage_verdicts` of a passage file; None when it cannot be read."""
    # lazy: start-up (railrec.mcapio, railrec.digest, railrec.jsonutil and 10 more)
    from railrec.errors import RailrecError
    from railrec.mcapio import read_passage

    try:
        return passage_verdicts(read_passage(path, signals=False, estimates=True))
    except RailrecError:
        return None
    except Exception:  # noqa: BLE001 - an odd file is not selected; batch reports it when run
        return None


__all__ = ["VerdictSelection", "VerdictSelectionError", "file_verdicts", "parse_verdicts",
           "passage_verdicts"]
