"""Information bounds of the thesis-ch3 grid: which thesis cells no unbiased estimator can beat.

For every cell of the chapter-3 grid (16 layouts × 9 speeds × 5 car-body masses, the
noise-free passages the campaign simulates) this computes the Cramér–Rao bound of

* the **speed** (Tab. 3.4/3.6/3.8/3.10): every signal p is the same waveform delayed by the
  slowness q = 1/V times its position x_p, in white noise of the SPEC variance
  ``σ_p² = mean(s_p²)/10^(SNR/10)``; the waveform and a common time shift are nuisances.
  Fisher information of q: ``Σ_p E_p (x_p − x̄)²`` with ``E_p = Σ_t ṡ_p(t)² / σ_p²`` and x̄ the
  E-weighted mean position. Both rails count as separate signals.
* the **crossing times** on L6 (Tab. 3.7): axle k crosses sleeper j at ``t_k + q·x_j``; each
  axle's pulse on each signal carries ``E_pk = Σ_window ṡ_p² / σ_p²`` (window = halfway to the
  neighbouring axles' crossings; overlaps of neighbouring pulses are ignored, which makes the
  bound optimistic); unknowns t_1..t_K and q; bound of the crossing time at the first sleeper,
  relative to the crossing time from the first sample (thesis eq. 3.2), worst axle.

An efficient unbiased estimator with Gaussian errors has a mean absolute error of
``sqrt(2/π)·σ_CRB``; that is the number compared here (column ``bound``). The bound assumes
the waveform is known exactly and ignores the information in the pulse width (which needs an
exact track model); it is therefore optimistic for the model-free methods of the thesis.
A thesis cell whose target ``max(|thesis|, 0.05 %)`` is below the bound can only be matched
by an estimator biased towards that very speed (the thesis' integer lags at lag-lattice
speeds), not by a better unbiased one.

Ours = the committed campaign tables in ``docs/validation/thesis-ch3/tables`` (crossing
times: the thesis-definition columns).

Usage::

    python bench/bench_bounds.py [--jobs 2] [--cache DIR] [--out FILE.md] [--refresh-report]

It also writes the bound of every cell to ``docs/validation/thesis-ch3/tables/bounds.csv``
(mean and max over the masses), which the campaign report reads for the verdict of each cell;
``--refresh-report`` then rebuilds the comparison sections and plots of the committed
``docs/validation/thesis-ch3/report.md`` from its tables (:func:`railrec.campaign.refresh_report`).
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TABLES = ROOT / "docs" / "validation" / "thesis-ch3" / "tables"
FLOOR = 0.05  # SPEC "Targets" floor, %
SPEED_TABS = (("tda", 8.0, "3.4"), ("tda", 4.0, "3.6"), ("fda", 8.0, "3.8"), ("fda", 4.0, "3.10"))


from railrec.bounds import MAE_GAUSS, _derivative, bounds_of  # noqa: E402,F401  (moved to the library)


def _one(args):
    key, kwargs, cache = args
    from railrec.npzpassage import load_npz, save_npz

    path = Path(cache) / f"{key}.npz"  # data, validated on load (no pickle: docs/security.md)
    if path.exists():
        p = load_npz(path)
    else:
        from railrec.simulate import simulate

        p = simulate(**kwargs)
        save_npz(p, path)
    return key, bounds_of(p)


def _read_table(name: str) -> dict[tuple[str, float], dict[str, str]]:
    with open(TABLES / name, newline="", encoding="utf-8") as fh:
        return {(r["layout"], float(r["speed_mps"])): r for r in csv.DictReader(fh)}


def _thesis(tab: str) -> dict[tuple[str, float], float]:
    from railrec.campaign import load_reference

    return {(r["layout"], float(r["speed_mps"])): float(r["value_pct"])
            for r in load_reference("tab" + tab.replace(".", "_"))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/railrec-bounds-cache"))
    ap.add_argument("--out", type=Path, default=None, help="also write the report here (.md)")
    ap.add_argument("--refresh-report", action="store_true",
                    help="rebuild the committed thesis-ch3 report's comparison from its tables")
    a = ap.parse_args()
    from railrec.campaign import get_campaign, plan_campaign

    plan = plan_campaign(get_campaign("thesis-ch3"), {})
    a.cache.mkdir(parents=True, exist_ok=True)
    tasks = [(k, s.kwargs(), str(a.cache)) for k, s in plan.sims.items()]
    t0 = time.perf_counter()
    res: dict[str, dict[str, float]] = {}
    with ProcessPoolExecutor(a.jobs) as ex:
        for i, (k, b) in enumerate(ex.map(_one, tasks, chunksize=4)):
            res[k] = b
            if (i + 1) % 80 == 0:
                print(f"... {i + 1}/{len(tasks)} passages, {time.perf_counter() - t0:.0f} s",
                      file=sys.stderr)
    # cell bound = mean over the masses (as E_mv is the mean of the per-mass errors)
    cells: dict[tuple[str, float], dict[str, list[float]]] = {}
    for k, s in plan.sims.items():
        c = cells.setdefault((s.layout.name, float(s.speed_mps)), {})
        for m, val in res[k].items():
            c.setdefault(m, []).append(val)
    bound = {cell: {m: float(np.mean(v)) for m, v in d.items()} for cell, d in cells.items()}
    bound_max = {cell: {m: float(np.max(v)) for m, v in d.items()} for cell, d in cells.items()}
    from railrec.campaign import write_bounds_csv

    write_bounds_csv(TABLES / "bounds.csv",
                     {cell: {"mean": bound[cell], "max": bound_max[cell]} for cell in bound})

    lines = [f"# Cramér–Rao bounds of the thesis-ch3 grid (`python bench/bench_bounds.py`, "
             f"{time.perf_counter() - t0:.0f} s)", "",
             "bound = MAE of an efficient unbiased estimator, mean over the 5 masses; target = "
             f"max(|thesis|, {FLOOR} %).", ""]
    lines += ["| table | analyzer, SNR | cells beaten | lost | lost with target < bound "
              "(unattainable unbiased) | lost with target ≥ bound | ours / bound: median, "
              "5–95 % |", "|---|---|---|---|---|---|---|"]
    detail = []
    for an, snr, tab in SPEED_TABS:
        ours = _read_table(f"speed_{an}_snr{snr:g}.csv")
        th = _thesis(tab)
        beaten = lost = below = 0
        ratios = []
        attainable = []
        for cell, r in ours.items():
            o = float(r["E_mv_pct"])
            tgt = max(abs(th[cell]), FLOOR)
            b = bound[cell][f"speed_{snr:g}"]
            ratios.append(o / b)
            if o <= tgt + 1e-12:
                beaten += 1
                continue
            lost += 1
            if tgt < b:
                below += 1
            else:
                attainable.append(f"{cell[0]} {cell[1]:g} m/s: ours {o:.3f}, thesis "
                                  f"{th[cell]:.2f}, bound {b:.3f}")
        q = np.percentile(ratios, [50, 5, 95])
        lines.append(f"| {tab} | {an.upper()}, {snr:g} dB | {beaten}/{len(ours)} | {lost} | {below} | "
                     f"{lost - below} | {q[0]:.2f}, {q[1]:.2f}–{q[2]:.2f} |")
        if attainable:
            detail.append(f"\n{an.upper()} {snr:g} dB, lost cells whose target is above the "
                          f"bound:\n" + "\n".join(f"- {x}" for x in attainable))
    lines += detail
    # crossing times on L6 (Tab. 3.7), thesis definition, from the campaign tables
    lines += ["", "## Crossing times, L6 (Tab. 3.7, thesis definition eq. 3.2 + 3.6 on the first "
              "sleeper; campaign tables)", "",
              "bound: first sleeper, worst axle; for max E_MTimax the largest bound over the masses.",
              "", "| SNR | metric | V m/s | ours | thesis | target | bound % | bound σ ms | result |",
              "|---|---|---|---|---|---|---|---|---|"]
    from railrec.campaign import load_reference

    tab37 = {(float(r["snr_db"]), r["metric"], float(r["speed_mps"])): float(r["value_pct"])
             for r in load_reference("tab3_7")}
    counts = {"beaten": 0, "lost, target < bound": 0, "lost, target ≥ bound": 0}
    for snr in (8.0, 4.0):
        ours_t = _read_table(f"crossing_times_fda_snr{snr:g}.csv")
        for metric, col, agg in (("E_mTimax", "E_mTimax_thesis_pct", bound),
                                 ("E_MTimax_max", "E_MTimax_thesis_max_pct", bound_max)):
            for v in sorted({k[2] for k in tab37 if k[0] == snr and k[1] == metric}):
                thv = tab37[(snr, metric, v)]
                o = float(ours_t[("L6", v)][col])
                b = agg[("L6", v)][f"times_{snr:g}"]
                sig = agg[("L6", v)][f"times_ms_{snr:g}"]
                tgt = max(abs(thv), FLOOR)
                res = ("beaten" if o <= tgt + 1e-12 else
                       "lost, target < bound" if tgt < b else "lost, target ≥ bound")
                counts[res] += 1
                lines.append(f"| {snr:g} | {metric} | {v:g} | {o:.3f} | {thv:.2f} | {tgt:.2f} | "
                             f"{b:.3f} | {sig:.3f} | {res} |")
    lines.append("\nTab. 3.7 cells: " + ", ".join(f"{k} {n}" for k, n in counts.items()))
    text = "\n".join(lines) + "\n"
    print(text)
    if a.out:
        from railrec.mcapio import atomic_output

        with atomic_output(a.out) as fh:
            fh.write(text.encode())
    if a.refresh_report:
        from railrec.campaign import refresh_report

        print(f"refreshed {refresh_report(TABLES.parent)}", file=sys.stderr)


if __name__ == "__main__":
    main()
