"""The thesis' methods and ours on the same noisy passages, on and off the sample lattice.

Runs (with ``--run``) the two campaigns of ``docs/validation/thesis-method/``
(``campaign-thesis.toml``: ``TDAConfig.thesis()`` / ``FDAConfig.thesis()``;
``campaign-ours.toml``: the default analyzers) with ``railrec campaign -j 1``, then writes the
comparison (:func:`railrec.campaign.method_comparison`: per speed the MAE, signed mean, share of
exactly right speeds, missing speeds and wrong counts, MAE / Cramér–Rao bound) to
``docs/validation/thesis-method/report.md`` with ``cells.csv`` and two plots.

Both campaigns use seed 1 and the thesis-ch3 grid's cells, so their nominal-speed passages
(M = 30 t, iterations 0–19) carry the same noise as the committed 67-min thesis-ch3 run;
its E_mv (5 masses × 50 iterations) is shown beside ours.

Usage::

    python bench/thesis_method.py [--run] [--thesis-out DIR] [--ours-out DIR]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "validation" / "thesis-method"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", action="store_true", help="run (or resume) both campaigns first")
    ap.add_argument("--thesis-out", type=Path, default=Path("/tmp/railrec-thesis-method"))
    ap.add_argument("--ours-out", type=Path, default=Path("/tmp/railrec-ours-same-passages"))
    ap.add_argument("--note", default="", help="extra text for the report (e.g. wall times, load)")
    a = ap.parse_args()
    if a.run:
        for toml, out in (("campaign-thesis.toml", a.thesis_out), ("campaign-ours.toml", a.ours_out)):
            t0 = time.perf_counter()
            cmd = [sys.executable, "-c", "from railrec.cli import main; main()", "campaign",
                   str(DOC / toml), "-o", str(out), "-j", "1", "--no-progress"]
            subprocess.run(cmd, check=True, env={**os.environ, "RERUN_ANALYTICS": "0"})
            print(f"{toml}: {time.perf_counter() - t0:.0f} s, load {os.getloadavg()}", file=sys.stderr)
    from railrec.campaign import method_comparison

    intro = f"""# The thesis' methods and ours on the same passages

`python bench/thesis_method.py` (campaign files beside this report). Both campaigns run the
cells of the thesis-ch3 grid with seed 1, so every passage carries the same noise in both and,
at the nominal speeds, the same noise as the committed 67-min thesis-ch3 run (its iterations
0–19 at M = 30 t).

What was run (reduced grid, one process): 16 layouts (L1–L16) × 9 nominal speeds
(2, 10, …, 80 m/s) and 9 speeds 2 % off them (×0.98 / ×1.02 alternately: 1.96, 10.2, 19.6,
30.6, 39.2, 51, 58.8, 71.4, 78.4 m/s, where no layout's delays are whole numbers of samples)
× car-body mass 30 t × SNR 8 and 4 dB × 20 iterations = 11 520 noisy passages, each analysed by
four analyzers: the thesis' TDA and FDA (`TDAConfig.thesis()`, `FDAConfig.thesis()`; the
`[settings]` of `campaign-thesis.toml`) and ours (TDA 1.2.0, FDA 1.4.0 defaults). The full
thesis-ch3 grid has 5 masses and 50 iterations; the 67-min run of our method on it is shown
beside (column *67-min run*, mean over the layouts).

B = the Cramér–Rao bound of each cell on its own noise-free passage (`railrec.bounds`). An
unbiased estimator cannot go below B; the thesis' integer lags can, where the true delay is a
whole number of samples, because their error is then zero unless the noise moves the peak by
a whole sample ("exactly right"). Off the lattice the same estimator is judged by MAE/B.
{a.note}
"""
    path = method_comparison({"thesis method": a.thesis_out, "ours": a.ours_out},
                             DOC / "campaign-thesis.toml", DOC,
                             reference=ROOT / "docs" / "validation" / "thesis-ch3" / "tables",
                             intro=intro)
    print(path)


if __name__ == "__main__":
    main()
