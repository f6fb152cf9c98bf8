"""Imported by the batch's forkserver (:func:`railrec.batch._preload_modules`): runs the
warm-ups (:mod:`railrec._warm`) when one of the analyzers named in ``RAILREC_WARM_UP`` has a
:meth:`~railrec.analysis.Analyzer.warm_up`; otherwise imports nothing more."""

from __future__ import annotations

import os

from railrec.analysis import Analyzer
from railrec.plugins import class_of

_NAMES = [n.strip() for n in os.environ.get("RAILREC_WARM_UP", "").split(",") if n.strip()]
_BASE = getattr(Analyzer.warm_up, "__func__", None)

if any(cls is not None and getattr(cls.warm_up, "__func__", None) is not _BASE
       for cls in map(class_of, _NAMES)):
    import railrec._warm  # noqa: F401 - the import runs the warm-ups
