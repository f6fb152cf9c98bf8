"""Checks shared by the start-up tests (issue 17): which modules a warm ``railrec analyze``
loads, and that two passages' estimates are the same bits."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

#: ``railrec analyze`` in a fresh interpreter that prints its loaded modules at exit; ``{pre}``
#: runs first
MAIN = ("import atexit, sys\n"
        "{pre}"
        "atexit.register(lambda: print('MODULES', *sorted(sys.modules), file=sys.stderr))\n"
        "from railrec.cli import main\n"
        "sys.argv[1:] = sys.argv[2:]\n"
        "main()\n")


def analyze_modules(path, pre: str = "") -> set[str]:
    """The modules loaded by ``railrec analyze PATH --with tda,fda,wim`` after ``pre``."""
    r = subprocess.run([sys.executable, "-c", MAIN.format(pre=pre), "-", "analyze", str(path),
                        "--with", "tda,fda,wim"], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    return set(r.stderr.split("MODULES", 1)[1].split())


def assert_same_estimates(ea: dict, eb: dict, required: set[str]) -> None:
    """``ea`` and ``eb`` (``Passage.estimates``) have the same analyzers (``required`` among
    them), the same keys, and equal values: arrays of the same dtype, bit for bit (NaN = NaN)."""
    assert set(ea) == set(eb) and required <= set(ea)
    for name in ea:
        assert set(ea[name]) == set(eb[name]), name
        for key, va in ea[name].items():
            vb = eb[name][key]
            if isinstance(va, np.ndarray):
                assert va.dtype == vb.dtype and np.array_equal(va, vb, equal_nan=True), (name, key)
            else:
                assert va == vb, (name, key)
