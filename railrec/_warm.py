"""Warm-up of what every batch worker needs before its first passage (forkserver preload).

``railrec batch --jobs N`` forks its workers from a forkserver that imports the modules of
:func:`railrec.batch._preload_modules`. Importing this module there additionally runs the
:meth:`~railrec.analysis.Analyzer.warm_up` of each analyzer named in the environment variable
``RAILREC_WARM_UP`` (comma-separated; set by the batch before it starts the forkserver; unset:
every installed analyzer), so that every forked worker inherits what they loaded (e.g. compiled
kernels) instead of paying for it on its first passage.

A warm-up must not change any estimate and must not write a file of the archive. Importing this
module in a normal process only costs the warm-ups; a failure is logged at debug level and
ignored.
"""

from __future__ import annotations

import os
from railrec.plugins import warm_up


def warm() -> dict[str, float]:
    """Warm the analyzers of ``RAILREC_WARM_UP``; ``{analyzer: seconds}`` of each that ran."""
    names = os.environ.get("RAILREC_WARM_UP")
    wanted = None if names is None else [n.strip() for n in names.split(",") if n.strip()]
    return warm_up(wanted)


#: what the import warmed (``{analyzer: seconds}``); set once per process
WARMED: dict[str, float] = warm()
