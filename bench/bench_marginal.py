"""False alarms of ``marginal_peak`` (FDA ``marginal_db``, TDA ``marginal_sigma``) on healthy
simulated passages, and how many wrong counts it flags (issue #15, SPEC "Signal quality").

Usage::

    python bench/bench_marginal.py                   # 48 clean passages x 21 noise seeds = 1008
    python bench/bench_marginal.py --clean 12 --noise 5

Clean passages: the Manchester wagon, (kind, layout, speed) drawn without repetition from
load cell / strain gauge / FBG x L1 L3 L5 L7 L9 L11 L13 L16 x 5 10 20 40 60 80 m/s (fixed
seed); each gets white noise at SNR 8, 11, 14, 17, 20 dB in turn (``simulate.add_noise``).
A passage is healthy: no fault, constant speed. Prints the passages whose count FDA or TDA
marks ``marginal_peak`` and the wrong counts (flagged or not).
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from railrec import simulate as sim  # noqa: E402
from railrec.analyzers.fda import FDA  # noqa: E402
from railrec.analyzers.tda import TDA  # noqa: E402

KINDS = ("load_cell", "strain_gauge", "fbg")
LAYOUTS = ("L1", "L3", "L5", "L7", "L9", "L11", "L13", "L16")
SPEEDS = (5.0, 10.0, 20.0, 40.0, 60.0, 80.0)
SNRS = (8.0, 11.0, 14.0, 17.0, 20.0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--clean", type=int, default=48)
    ap.add_argument("--noise", type=int, default=21, help="noisy copies per clean passage")
    ap.add_argument("-v", action="store_true", help="print every flagged passage")
    a = ap.parse_args()
    grid = list(itertools.product(KINDS, LAYOUTS, SPEEDS))
    rng = np.random.default_rng(15)
    pick = [grid[i] for i in rng.permutation(len(grid))[:a.clean]]
    fda, tda = FDA(), TDA()
    n = 0
    flag = {"fda": 0, "tda": 0}
    wrong = {"fda": [0, 0], "tda": [0, 0]}     # [wrong and flagged, wrong and not flagged]
    t0 = time.perf_counter()
    for k, (kind, lay, v) in enumerate(pick):
        clean = sim.simulate(kind=kind, layout=lay, speed_mps=v, seed=k)
        truth = clean.truth["axle_count"]
        for j in range(a.noise):
            snr = SNRS[j % len(SNRS)]
            p = sim.add_noise(clean, snr, 1000 * k + j)
            n += 1
            for name, an in (("fda", fda), ("tda", tda)):
                r = an.run(p, {})
                m = "marginal_peak" in r.quality
                bad = r.summary["axle_count"] != truth
                flag[name] += m
                if bad:
                    wrong[name][0 if m else 1] += 1
                if (m or bad) and a.v:
                    print(f"  {name} {kind} {lay} {v:g} m/s {snr:g} dB noise {1000 * k + j}: "
                          f"count {r.summary['axle_count']}/{truth}"
                          f"{' marginal_peak' if m else ''}", flush=True)
        print(f"{k + 1}/{len(pick)} {kind} {lay} {v:g} m/s: {n} passages, marginal FDA "
              f"{flag['fda']} TDA {flag['tda']}; wrong FDA {wrong['fda']} TDA {wrong['tda']} "
              f"([flagged, not]) {time.perf_counter() - t0:.0f} s", flush=True)
    for name in ("fda", "tda"):
        print(f"{name}: {flag[name]} of {n} healthy passages marginal_peak "
              f"({100 * flag[name] / n:.2f} %, ok kept in {100 * (1 - flag[name] / n):.2f} %); "
              f"wrong counts {sum(wrong[name])}: flagged {wrong[name][0]}, "
              f"not flagged {wrong[name][1]}")


if __name__ == "__main__":
    main()
