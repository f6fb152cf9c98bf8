"""Warm-up of what every batch worker needs before its first passage (forkserver preload).

``railrec batch --jobs N`` forks its workers from a forkserver that imports the modules of
:func:`railrec.batch._preload_modules`. Importing this module there additionally runs FDA's
numba kernel (the Gauss–Newton crossing-time fit) once on a tiny dummy problem, with the same
argument types as a real passage: numba loads the machine code from its on-disk cache (or, on
the very first run of a new kernel version, compiles it; numba then writes its own cache, as
the first real call would) and every forked worker inherits the loaded dispatcher instead of
paying ~0.2 s on its first passage.

Nothing else is touched: no response basis is built or loaded, no file of the archive or of
the basis cache is written, and the result is discarded (the kernel is a pure function, so
warming it cannot change any estimate). Importing it in a normal process only costs the
warm-up (~0.2 s); a failure is logged at debug level and ignored.
"""

from __future__ import annotations

import time

from railrec.log import logger


def warm_fda_kernel() -> bool:
    """Run FDA's crossing-time fit once on a tiny problem; True if a compiled kernel was used."""
    import numpy as np

    from railrec.analyzers import fda_kernels as K

    kernel = K._gn_kernel()
    if kernel is None:  # numba unavailable: the numpy fallback has nothing to warm
        return False
    dxi, hw = 0.01, 1.0
    xi = np.arange(-hw, hw + dxi / 2, dxi)
    g = np.exp(-(xi / 0.3) ** 2)
    G = np.stack([g, g])
    dG = np.gradient(G, dxi, axis=-1)
    fs, v = 200.0, 20.0
    t = np.arange(80) / fs
    T0 = np.array([[0.2, 0.2]])
    Y = np.stack([np.interp(v * (t - T0[0, r] - 0.003), xi, g, left=0.0, right=0.0)
                  for r in range(2)])
    # the same call shape as FDA._model_times (template_rows given, per-row speeds)
    K.fit_crossing_times(Y, 0.0, 1.0 / fs, T0, np.full((1, 2), v), float(xi[0]), dxi, G, dG,
                         hw, iterations=4, tol_s=1e-5, template_rows=np.arange(2))
    return True


def warm() -> dict[str, float]:
    """Warm everything this module knows; ``{what: seconds}`` of each warm-up that ran."""
    out: dict[str, float] = {}
    t0 = time.perf_counter()
    try:
        if warm_fda_kernel():
            out["fda_kernel"] = time.perf_counter() - t0
    except Exception as err:  # noqa: BLE001 - warming is an optimisation only
        logger.debug("warm-up of FDA's kernel failed: %s: %s", type(err).__name__, err)
    return out


#: what the import warmed (``{name: seconds}``); set once per process
WARMED: dict[str, float] = warm()
