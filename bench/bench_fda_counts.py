"""Wrong FDA axle counts on strain gauge / FBG passages at 40-80 m/s (issue #15), before / after
the load check (``min_load_db``; "before" = ``min_load_db=None``, FDA <= 1.4.0).

Usage::

    python bench/bench_fda_counts.py                     # SG/FBG x 40..80 m/s x clean/8 dB x 10
    python bench/bench_fda_counts.py --seeds 3 --snr none,8,14 --kinds load_cell

Each seed uses another layout (L1, L3, L5, L7, L9, L11, L13, L14, L15, L16 in turn), the
Manchester wagon (4 axles), 1 kHz; noisy passages are the clean one plus white noise
(``simulate.add_noise``, noise seed = seed). Prints per cell the wrong counts before and after
and the verdicts after (FDA's own; ``analyzers_disagree`` needs the pipeline and is not counted).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from railrec.analyzers.fda import FDA  # noqa: E402
from railrec import simulate as sim  # noqa: E402

LAYOUTS = ("L1", "L3", "L5", "L7", "L9", "L11", "L13", "L14", "L15", "L16")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--kinds", default="strain_gauge,fbg")
    ap.add_argument("--speeds", default="40,50,60,70,80")
    ap.add_argument("--snr", default="none,8", help="comma list; none = noise-free")
    ap.add_argument("--seeds", type=int, default=10)
    a = ap.parse_args()
    snrs = [None if s == "none" else float(s) for s in a.snr.split(",")]
    old, new = FDA(min_load_db=None), FDA()
    tot_old = tot_new = n = 0
    t_old = t_new = 0.0
    verdicts: Counter = Counter()
    print(f"{'kind':13s} {'v':>4s} {'snr':>5s} {'n':>3s} {'wrong before':>12s} {'wrong after':>11s}"
          "  after: counts (wrong)")
    for kind in a.kinds.split(","):
        for v in (float(x) for x in a.speeds.split(",")):
            cells = {snr: [0, 0, []] for snr in snrs}
            for seed in range(a.seeds):
                lay = LAYOUTS[seed % len(LAYOUTS)]
                clean = sim.simulate(kind=kind, layout=lay, speed_mps=v, seed=seed)
                truth = clean.truth["axle_count"]
                for snr in snrs:
                    p = clean if snr is None else sim.add_noise(clean, snr, seed)
                    c0 = time.process_time()
                    ro = old.run(p, {})
                    c1 = time.process_time()
                    rn = new.run(p, {})
                    c2 = time.process_time()
                    t_old += c1 - c0
                    t_new += c2 - c1
                    cell = cells[snr]
                    cell[0] += ro.summary["axle_count"] != truth
                    if rn.summary["axle_count"] != truth:
                        cell[1] += 1
                        cell[2].append(f"{lay}:{rn.summary['axle_count']}")
                    verdicts[rn.verdict or "ok"] += 1
                    n += 1
            for snr, (wo, wn, bad) in cells.items():
                tot_old += wo
                tot_new += wn
                print(f"{kind:13s} {v:4.0f} {str(snr):>5s} {a.seeds:3d} {wo:12d} {wn:11d}  "
                      f"{' '.join(bad)}", flush=True)
    print(f"total: {n} passages, wrong counts before {tot_old}, after {tot_new}; "
          f"FDA verdicts after {dict(verdicts)}")
    # (no timing here: the old variant runs first and builds the shared basis caches; see
    # bench/bench_fda.py and the interleaved A/B in docs/detection.md)


if __name__ == "__main__":
    main()
