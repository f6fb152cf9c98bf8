"""FDA's cached numba kernel is loaded without numba's target-context refresh (issue 17).

numba's ``load_overload`` refreshes the target context first, which imports numba's whole
lowering library (~0.3-0.6 s CPU of every warm ``railrec analyze``); loading cached object
code only needs NRT (``fda_kernels._light_cache_load``). These tests check that a warm
analyze no longer imports that library, that the estimates are the same bits as through
numba's own loader, and that the kernel's cached object code needs no symbol that only the
refresh would register.
"""

from __future__ import annotations

import shutil
import subprocess
import sys

import numpy as np
import pytest

import railrec
from tests.startup_checks import analyze_modules as _analyze, assert_same_estimates

#: numba modules only the target context's refresh imports (its lowering library)
REFRESH_ONLY = {"numba.np.linalg", "numba.np.arraymath", "numba.np.polynomial.polynomial_core",
                "numba.np.random.generator_core", "numba.typed.dictobject"}
#: back to numba's own loader (the class method) before the first call
NUMBA_LOADER = ("from railrec.analyzers import fda_kernels as K\n"
                "del K.gn_kernel()._cache.load_overload\n")


def test_warm_analyze_skips_numbas_lowering_library_with_the_same_estimates(cli, samples,
                                                                             tmp_path):
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    cli("import", samples / "site-a.csv", "--station", samples / "site-a.toml", "-o", a,
        check=True)
    shutil.copy(a, b)
    _analyze(a)  # may compile the kernel / build the WIM bases; then warm
    mods = _analyze(a)
    assert "numba" in mods and "railrec.analyzers.fda" in mods
    assert not mods & REFRESH_ONLY, sorted(mods & REFRESH_ONLY)
    mods_b = _analyze(b, pre=NUMBA_LOADER)  # numba's loader: refresh, the lowering library
    assert REFRESH_ONLY <= mods_b
    assert_same_estimates(railrec.read(a).estimates, railrec.read(b).estimates, {"fda", "wim"})


def test_light_load_in_process_equals_numbas_loader():
    """A random problem through the light loader and through numba's loader (two fresh
    interpreters; warm cache): the same bits, and the light one ran from the cache."""
    code = ("import sys, numpy as np\n"
            "from railrec.analyzers import fda_kernels as K\n"
            "from railrec.analyzers.fda_warm import warm_kernel\n"
            "k = K.gn_kernel()\n"
            "if sys.argv[1] == 'numba':\n"
            "    del k._cache.load_overload\n"
            "warm_kernel()\n"
            "assert k.signatures and sum(k.stats.cache_hits.values()) == 1, k.stats\n"
            "rng = np.random.default_rng(3)\n"
            "dxi, hw = 0.01, 1.0\n"
            "xi = np.arange(-hw, hw + dxi / 2, dxi)\n"
            "G = np.stack([np.exp(-(xi / w) ** 2) for w in (0.25, 0.35, 0.3)])\n"
            "dG = np.gradient(G, dxi, axis=-1)\n"
            "fs, v = 500.0, 15.0\n"
            "t = np.arange(400) / fs\n"
            "T0 = np.array([[0.2, 0.21, 0.22], [0.4, 0.41, 0.42]])\n"
            "Y = np.stack([sum(np.interp(v * (t - T0[a, r] - 0.004), xi, G[r], left=0, right=0)"
            " for a in range(2)) for r in range(3)]) + 0.01 * rng.standard_normal((3, 400))\n"
            "T, info = K.fit_crossing_times(Y, 0.0, 1 / fs, T0, np.full((2, 3), v), float(xi[0]),"
            " dxi, G, dG, hw, iterations=8, template_rows=np.arange(3))\n"
            "sys.stdout.write(T.tobytes().hex() + info['rss'].tobytes().hex() + ' '"
            " + str(info['iterations']))\n")
    out = {}
    for mode in ("numba", "light"):
        r = subprocess.run([sys.executable, "-c", code, mode], capture_output=True, text=True,
                           timeout=900)
        assert r.returncode == 0, r.stderr[-2000:]
        out[mode] = r.stdout
    assert out["numba"] == out["light"] and len(out["light"]) > 100


def test_cached_object_code_needs_only_symbols_known_without_refresh():
    """Every symbol the kernel's cached object code leaves undefined resolves after the light
    load (NRT by ``rtsys.initialize``, numba's helpers and the C API registered with the target
    context, libc/libm from the process) without the refresh: a kernel that needed a symbol only
    the lowering library registers would fail here instead of crashing in its first call."""
    code = ("import struct, sys\n"
            "import llvmlite.binding as ll\n"
            "from railrec.analyzers import fda_kernels as K\n"
            "from railrec.analyzers.fda_warm import warm_kernel\n"
            "k = K.gn_kernel()\n"
            "warm_kernel()\n"
            "assert sum(k.stats.cache_hits.values()) == 1, k.stats\n"
            "assert 'numba.np.linalg' not in sys.modules\n"
            "cf = k._cache._cache_file\n"
            "obj = [cf._load_data(f)[0][2][0] for f in cf._load_index().values()][0]\n"
            "assert obj[:4] == b'\\x7fELF' and obj[4] == 2, obj[:8]  # ELF64\n"
            "shoff, = struct.unpack_from('<Q', obj, 0x28)\n"
            "shentsize, shnum = struct.unpack_from('<HH', obj, 0x3A)\n"
            "sh = [struct.unpack_from('<IIQQQQIIQQ', obj, shoff + i * shentsize)"
            " for i in range(shnum)]\n"
            "names = []\n"
            "for s in sh:\n"
            "    if s[1] != 2:  # SHT_SYMTAB\n"
            "        continue\n"
            "    strtab = sh[s[6]]\n"
            "    for j in range(s[5] // 24):\n"
            "        st_name, info, other, shndx, value, size = struct.unpack_from("
            "'<IBBHQQ', obj, s[4] + j * 24)\n"
            "        if shndx == 0 and st_name:\n"
            "            end = obj.index(b'\\0', strtab[4] + st_name)\n"
            "            names.append(obj[strtab[4] + st_name:end].decode())\n"
            "missing = [n for n in names if not ll.address_of_symbol(n)]\n"
            "print(len(names), *missing)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    count, *missing = r.stdout.split()
    assert int(count) > 10 and not missing, r.stdout


@pytest.mark.slow
def test_a_cold_cache_compiles_by_signature_and_gives_the_same_bits(tmp_path):
    """An empty numba cache (``NUMBA_CACHE_DIR``): the first call compiles through
    ``dispatcher.compile(signature)`` (``fda_kernels._load_for``) and saves the cache, the
    next process loads it lightly; both give the bits of the default (warm) cache."""
    import os

    code = ("import sys, numpy as np\n"
            "from railrec.analyzers import fda_kernels as K\n"
            "k = K.gn_kernel()\n"
            "rng = np.random.default_rng(4)\n"
            "dxi, hw = 0.01, 1.0\n"
            "xi = np.arange(-hw, hw + dxi / 2, dxi)\n"
            "G = np.stack([np.exp(-(xi / w) ** 2) for w in (0.25, 0.3)])\n"
            "dG = np.gradient(G, dxi, axis=-1)\n"
            "fs, v = 400.0, 25.0\n"
            "t = np.arange(300) / fs\n"
            "T0 = np.array([[0.3, 0.31]])\n"
            "Y = np.stack([np.interp(v * (t - T0[0, r] - 0.003), xi, G[r], left=0, right=0)"
            " for r in range(2)]) + 0.02 * rng.standard_normal((2, 300))\n"
            "T, info = K.fit_crossing_times(Y, 0.0, 1 / fs, T0, np.full((1, 2), v), float(xi[0]),"
            " dxi, G, dG, hw, iterations=8, template_rows=np.arange(2))\n"
            "print(T.tobytes().hex(), info['rss'].tobytes().hex(), sum(k.stats.cache_hits.values()),"
            " sum(k.stats.cache_misses.values()))\n")
    cold = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    out = []
    for env in (cold, cold, None):
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           timeout=1800, env=env)
        assert r.returncode == 0, r.stderr[-2000:]
        out.append(r.stdout.split())
    assert out[0][2:] == ["0", "1"] and out[1][2:] == ["1", "0"], out  # compiled, then loaded
    assert out[0][:2] == out[1][:2] == out[2][:2]
