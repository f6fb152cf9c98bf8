"""Benchmark: FDA per-axle crossing-time accuracy against thesis Tab. 3.7 (issue 4), before/after.

Usage::

    python bench/bench_fda_times.py                       # L6, 50 passages per cell (~2-4 min)
    python bench/bench_fda_times.py --layouts L6,L1,L3,L11 --n 50
    python bench/bench_fda_times.py --n 10 --speeds 20,80  # quick look

Passages: ``railrec.simulate.simulate`` (Manchester wagon, car-body mass 10/30/50 t, 1 kHz, load
cells, standard record), one noise-free simulation per (layout, speed, mass) and
``add_noise(clean, snr, seed)`` per passage, seeds 0..n-1, as in ``railrec campaign``.

Metric: the campaign's (``railrec.analyzers.campaign_metrics.time_errors``): per passage
``E_Ti = max over axles and sensors of |t̂ − t| / t`` (t from the first sample, truth = the
axle exactly over the sensor's sleeper), Monte Carlo mean per mass; ``E_mTimax`` = mean over the
masses, ``max E_MTimax`` = the worst mass. Target per cell = ``max(|thesis|, 0.05 %)`` (SPEC
"Targets"; the thesis prints signed values, e.g. −0.04 at 80 m/s, compared by magnitude).
Also printed: the worst |Δt| in ms, the mean *signed* error in ms over all axles and sensors
(bias; the noise averages out), wrong axle counts, and the speed MAE.

Variants: ``before`` = FDA 1.2.0 behaviour (``crossing_model="never"``,
``crossing_times="measured"``: triangle-smoothed peak + parabola); ``after`` = the default
configuration (model-based Gauss–Newton fit of single-load responses + motion-fitted times).
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from railrec.analyzers.fda import FDA  # noqa: E402
from railrec.analyzers.campaign_metrics import time_errors as _fda_time_errors  # noqa: E402

TAB37 = ROOT / "railrec" / "campaign_reference" / "tab3_7.csv"
FLOOR_PCT = 0.05


def load_tab37() -> dict[tuple[float, str, float], tuple[float, float | None]]:
    """{(snr, metric, speed): (value %, mass t or None)} of thesis Tab. 3.7 (Layout 6)."""
    out = {}
    with open(TAB37, newline="", encoding="utf-8") as fh:
        for r in csv.DictReader(fh):
            out[(float(r["snr_db"]), r["metric"], float(r["speed_mps"]))] = (
                float(r["value_pct"]), float(r["mass_t"]) if r["mass_t"] else None)
    return out


def signed_errors_ms(summary: dict, truth: dict) -> np.ndarray:
    est = summary.get("axle_times_s") or {}
    out = []
    for sid, tt in (truth.get("axle_times_s") or {}).items():
        te = est.get(sid)
        if te is None or len(te) != len(tt):
            return np.zeros(0)
        out.extend((float(a) - float(b)) * 1e3 for a, b in zip(te, tt))
    return np.array(out)


def relative_errors_pct(summary: dict, truth: dict) -> dict[str, np.ndarray] | None:
    """{sensor: |t̂ − t| / t per axle in %}, or None when the axle counts differ."""
    est = summary.get("axle_times_s") or {}
    out = {}
    for sid, tt in (truth.get("axle_times_s") or {}).items():
        te = est.get(sid)
        if te is None or len(te) != len(tt):
            return None
        tt = np.asarray(tt, float)
        out[sid] = 100.0 * np.abs(np.asarray(te, float) - tt) / tt
    return out


def thesis_e_timax(per_passage: list[dict[str, np.ndarray]], first: str) -> tuple[float, float]:
    """Thesis eq. 3.2 + 3.6: the Monte Carlo mean of each axle's error, then the max over the
    axles — on the first measurement sleeper (``first``, as Fig. 3.17) and over all sensors."""
    if not per_passage:
        return float("nan"), float("nan")
    means = {sid: np.mean([pp[sid] for pp in per_passage], axis=0) for sid in per_passage[0]}
    return float(np.max(means[first])), float(max(np.max(m) for m in means.values()))


def run_cell(variants: dict[str, FDA], clean, snr: float, n: int) -> dict[str, dict[str, float]]:
    from railrec.simulate import add_noise

    truth = clean.truth
    v_true = float(truth["speed_mps"])
    acc = {k: {"e": [], "ms": [], "signed": [], "wrong": 0, "sp": [], "t": [], "rel": []}
           for k in variants}
    first = min(truth["axle_times_s"], key=lambda sid: min(truth["axle_times_s"][sid]))
    for seed in range(n):
        noisy = add_noise(clean, snr, seed)
        for name, fda in variants.items():
            t0 = time.perf_counter()
            s = fda.run(noisy, {}).summary
            a = acc[name]
            a["t"].append(time.perf_counter() - t0)
            if s["axle_count"] != truth["axle_count"]:
                a["wrong"] += 1
                continue
            e, ms = _fda_time_errors(s, truth)
            a["e"].append(e)
            a["ms"].append(ms)
            a["signed"].extend(signed_errors_ms(s, truth).tolist())
            rel = relative_errors_pct(s, truth)
            if rel is not None:
                a["rel"].append(rel)
            if s["speed_mps"] is not None:
                a["sp"].append(abs(s["speed_mps"] - v_true) / v_true * 100)
    out = {}
    for name, a in acc.items():
        th_first, th_all = thesis_e_timax(a["rel"], first)
        out[name] = {"Eth": th_first, "Eth_all": th_all, "E": float(np.nanmean(a["e"])) if a["e"] else float("nan"),
                     "max_ms": float(np.nanmax(a["ms"])) if a["ms"] else float("nan"),
                     "bias_ms": float(np.mean(a["signed"])) if a["signed"] else float("nan"),
                     "wrong": a["wrong"], "speed_mae": float(np.mean(a["sp"])) if a["sp"] else float("nan"),
                     "t_ms": 1e3 * float(np.median(a["t"]))}
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--layouts", default="L6")
    ap.add_argument("--speeds", default="2,10,20,40,60,80")
    ap.add_argument("--masses", default="10,30,50")
    ap.add_argument("--snrs", default="8,4")
    ap.add_argument("--n", type=int, default=50, help="noisy passages per cell")
    a = ap.parse_args()
    from railrec.simulate import simulate

    layouts = a.layouts.split(",")
    speeds = [float(v) for v in a.speeds.split(",")]
    masses = [float(m) for m in a.masses.split(",")]
    snrs = [float(s) for s in a.snrs.split(",")]
    variants = {"before": FDA(crossing_model="never", crossing_times="measured"), "after": FDA()}
    tab = load_tab37()
    print(f"# FDA crossing times vs thesis Tab. 3.7 — FDA {FDA.version}, n={a.n} passages per "
          f"cell, masses {masses} t, 1 kHz load cells")
    beaten = {k: {s: [0, 0] for s in snrs} for k in variants}
    beaten_th = {k: {s: [0, 0] for s in snrs} for k in variants}
    t_all = time.perf_counter()
    for lay in layouts:
        for snr in snrs:
            print(f"\n## {lay}, SNR {snr:g} dB  (E in %, ours before -> after / thesis target)")
            print("speed |  E_mTimax before  after  target | max E_MTimax before  after  target"
                  " | max|dt| ms before  after | bias ms before  after | wrong b/a | speed MAE % b/a"
                  " | ms/passage b/a | thesis-definition E_mTimax after: first sleeper, all")
            for v in speeds:
                cells = {}
                for m in masses:
                    clean = _clean(simulate, lay, v, m)
                    cells[m] = run_cell(variants, clean, snr, a.n)
                row = {}
                for name in variants:
                    E = {m: cells[m][name]["E"] for m in masses}
                    row[name] = dict(
                        Em=float(np.nanmean(list(E.values()))),
                        EM=max(E.values()), M=max(E, key=lambda m: E[m]),
                        ms=max(cells[m][name]["max_ms"] for m in masses),
                        bias=float(np.mean([cells[m][name]["bias_ms"] for m in masses])),
                        wrong=sum(cells[m][name]["wrong"] for m in masses),
                        sp=float(np.mean([cells[m][name]["speed_mae"] for m in masses])),
                        t=float(np.median([cells[m][name]["t_ms"] for m in masses])),
                        Eth=float(np.nanmean([cells[m][name]["Eth"] for m in masses])),
                        Eth_all=float(np.nanmean([cells[m][name]["Eth_all"] for m in masses])))
                ref_m = tab.get((snr, "E_mTimax", v))
                ref_M = tab.get((snr, "E_MTimax_max", v))
                tgt_m = max(abs(ref_m[0]), FLOOR_PCT) if (lay == "L6" and ref_m) else None
                tgt_M = max(abs(ref_M[0]), FLOOR_PCT) if (lay == "L6" and ref_M) else None

                def mark(x, tgt):
                    return "" if tgt is None else (" ok" if x <= tgt else " NO")
                b, f = row["before"], row["after"]
                for name in variants:
                    if tgt_m is not None:
                        beaten[name][snr][0] += row[name]["Em"] <= tgt_m
                        beaten[name][snr][1] += 1
                        beaten_th[name][snr][0] += row[name]["Eth"] <= tgt_m
                        beaten_th[name][snr][1] += 1
                ts = lambda x: "  -  " if x is None else f"{x:5.2f}"  # noqa: E731
                print(f"{v:5.0f} | {b['Em']:7.3f}{mark(b['Em'], tgt_m):3s} {f['Em']:7.3f}"
                      f"{mark(f['Em'], tgt_m):3s} {ts(tgt_m)} | {b['EM']:7.3f} {f['EM']:7.3f}"
                      f"{mark(f['EM'], tgt_M):3s} (M={f['M']:g}) {ts(tgt_M)} | {b['ms']:6.2f} "
                      f"{f['ms']:6.2f} | {b['bias']:+6.3f} {f['bias']:+6.3f} | {b['wrong']}/{f['wrong']}"
                      f" | {b['sp']:.3f}/{f['sp']:.3f} | {b['t']:.1f}/{f['t']:.1f}"
                      f" | {f['Eth']:.3f}{mark(f['Eth'], tgt_m):3s} {f['Eth_all']:.3f}", flush=True)
    if "L6" in layouts:
        print("\nTab. 3.7 E_mTimax cells beaten (L6): " + "; ".join(
            f"{name}: " + ", ".join(f"SNR {s:g}: {beaten[name][s][0]}/{beaten[name][s][1]}"
                                    for s in snrs) for name in variants))
        print("Same with the thesis' definition (eq. 3.2 + 3.6: Monte Carlo mean per axle on the "
              "first sleeper, then the max over axles): " + "; ".join(
                  f"{name}: " + ", ".join(f"SNR {s:g}: {beaten_th[name][s][0]}/{beaten_th[name][s][1]}"
                                          for s in snrs) for name in variants))
    print(f"total {time.perf_counter() - t_all:.0f} s")


_CLEAN: dict = {}


def _clean(simulate, lay: str, v: float, m: float):
    key = (lay, v, m)
    if key not in _CLEAN:
        _CLEAN.clear()
        _CLEAN[key] = simulate("manchester", carbody_mass_t=m, speed_mps=v, layout=lay, fs=1000.0,
                               kind="load_cell")
    return _CLEAN[key]


if __name__ == "__main__":
    main()
