"""A warm `railrec analyze` does not import scipy.linalg (issue 17, start-up time).

numba's BLAS check, run when the first cached kernel is loaded, imports
``scipy.linalg.cython_blas`` and with it all of scipy.linalg; FDA's kernel call loads that
extension module alone for the duration of its first call
(``fda_kernels._light_blas_check``). These tests check that the import is gone, that the
estimates are the same bits as with scipy.linalg imported, and that a later
``import scipy.linalg`` is normal.
"""

from __future__ import annotations

import shutil
import subprocess
import sys

import railrec
from tests.startup_checks import analyze_modules as _analyze, assert_same_estimates


def test_warm_analyze_skips_scipy_linalg_with_the_same_estimates(cli, samples, tmp_path):
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    cli("import", samples / "site-a.csv", "--station", samples / "site-a.toml", "-o", a,
        check=True)
    shutil.copy(a, b)
    _analyze(a)  # may compile the kernel / build the WIM bases; then warm
    mods = _analyze(a)
    assert "numba" in mods and "railrec.analyzers.fda" in mods
    assert "scipy.linalg" not in mods and "scipy.linalg.cython_blas" not in mods
    # the same passage with scipy.linalg imported first (numba's own path): the same bits
    mods_b = _analyze(b, pre="import scipy.linalg\n")
    assert "scipy.linalg" in mods_b
    assert_same_estimates(railrec.read(a).estimates, railrec.read(b).estimates, {"fda", "wim"})


def test_scipy_linalg_imports_normally_afterwards():
    code = (
        "import sys\n"
        "from railrec.analyzers import fda_kernels as K\n"
        "class Cold:\n"
        "    signatures = []\n"
        "with K._light_blas_check(Cold()):\n"
        "    inside = sys.modules['scipy.linalg.cython_blas']\n"
        "    assert 'scipy.linalg' not in sys.modules\n"
        "assert 'scipy.linalg.cython_blas' not in sys.modules\n"
        "import numpy as np, scipy.linalg, scipy.linalg.cython_blas as cb\n"
        "assert cb is scipy.linalg.cython_blas\n"
        "assert cb.__pyx_capi__['dgemm'] is not None and cb.__name__ == inside.__name__\n"
        "q, r = scipy.linalg.qr(np.eye(3) * 2.0)\n"
        "assert abs(abs(r[0, 0]) - 2.0) < 1e-12\n"
        "class Warm:\n"
        "    signatures = [1]\n"
        "with K._light_blas_check(Warm()):\n"
        "    pass\n"
        "assert sys.modules['scipy.linalg.cython_blas'] is cb\n"
        "print('ok')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-2000:]
