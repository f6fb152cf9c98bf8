"""FDA's warm-up (:meth:`FDA.warm_up`): run the numba crossing-time fit once on a tiny problem.

Batch workers are forked from a forkserver that warms the analyzers it will run
(:mod:`railrec._warm`): numba loads the machine code from its on-disk cache (or, on the very
first run of a new kernel version, compiles it and writes its cache, as the first real call
would) and every forked worker inherits the loaded dispatcher instead of paying ~0.2 s on its
first passage. The kernel is a pure function and the result is discarded: no estimate changes.
"""

from __future__ import annotations


def warm_kernel() -> bool:
    """Run FDA's crossing-time fit once on a tiny problem; True if a compiled kernel was used."""
    # lazy: start-up (numpy)
    import numpy as np

    from railrec.analyzers import fda_kernels as K

    kernel = K.gn_kernel()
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
