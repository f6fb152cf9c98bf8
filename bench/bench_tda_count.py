"""Verification of the TDA axle count (issue 4): zero wrong counts at SNR 4 dB, every layout.

The full thesis-ch3 campaign (1.44 M TDA count passages) found 15 passages counted 5 instead of
4 axles with TDA 1.1.0 (always a noise bump on the flank of an axle pulse, about 1.2 m from it,
that passed the height threshold ``max(6 σ, 0.12 · local max)``). TDA 1.2.0 also requires the
peak's prominence (rise above the valley that separates it from any higher part of the stack)
to pass the same threshold (``axle_peak_test="prominence"``; ``"height"`` = 1.1.0).

Parts (``--parts``, default all)::

    repro    the 15 campaign passages, rebuilt exactly (campaign simulation + noise seed)
    cells    the 15 failing cells x --cell-iters fresh noisy passages at their SNR
    sweep    16 layouts x speeds 2,10,30,50,60,70,80 m/s x SNR 4 dB x --sweep-iters passages
             (car-body mass cycles 10..50 t with the iteration)
    notrain  noise-only records: kernel (random sizes/rates/positions) and plugin (the sensors
             of simulated passages, noise at the SNR-4-dB level of the train) -> 0 axles
    speed    speed MAE of 1.2.0 vs 1.1.0 on the same noisy passages (a few cells)
    timing   time per passage of 1.2.0 vs 1.1.0 (interleaved, best of rounds)

Usage::

    nice -n 10 python bench/bench_tda_count.py --parts repro,cells          # ~5 min (9 with --compare)
    nice -n 10 python bench/bench_tda_count.py --parts sweep,notrain,speed,timing   # ~5 min
    python bench/bench_tda_count.py --cache /work/ch3/cache/sims  # reuse campaign simulations

(times on the shared 2-core machine at load 3-4; without ``--cache`` the 560 sweep simulations
add 1-2 min)

Noise seeds of ``cells``/``sweep`` are fresh (``_stable_seed("bench_tda_count", ...)``), not the
campaign's. ``--compare`` also runs 1.1.0 (``axle_peak_test="height"``) on every passage.
A passage counts as wrong when its axle count differs from the truth (a missed train = 0 axles
is wrong too); direction errors are reported separately. Margins: over the passages of a part,
the largest ``prominence / threshold`` of a peak rejected by the prominence test (noise bumps,
must stay < 1) and the smallest of an accepted peak (axles, must stay > 1).
"""

from __future__ import annotations

import argparse
import pickle
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import railrec.analyzers.tda_kernels as K  # noqa: E402
from railrec.analyzers.tda import TDA  # noqa: E402
from railrec.campaign import _stable_seed, get_campaign, plan_campaign  # noqa: E402

#: the 15 wrong TDA 1.1.0 counts of the thesis-ch3 campaign (docs/validation/thesis-ch3):
#: layout, speed m/s, car-body mass t, SNR dB, iteration, noise seed (results.parquet)
CAMPAIGN_FAILURES = (
    ("L1", 30, 20, 4, 128, 322131673), ("L3", 50, 30, 4, 282, 1240264602),
    ("L3", 60, 30, 4, 440, 1256842010), ("L3", 70, 30, 8, 977, 1347830756),
    ("L4", 60, 20, 8, 84, 2077950887), ("L4", 80, 10, 8, 747, 826067031),
    ("L4", 80, 30, 8, 225, 2010566864), ("L6", 80, 40, 4, 325, 652407457),
    ("L8", 50, 30, 4, 343, 752823087), ("L8", 50, 40, 4, 998, 2122277808),
    ("L11", 80, 50, 4, 918, 1522605351), ("L12", 60, 20, 4, 506, 2068226),
    ("L13", 70, 10, 4, 879, 1120111731), ("L15", 60, 20, 4, 52, 408108798),
    ("L15", 80, 40, 4, 582, 777414642),
)
SWEEP_SPEEDS = (2.0, 10.0, 30.0, 50.0, 60.0, 70.0, 80.0)
MASSES = (10.0, 20.0, 30.0, 40.0, 50.0)


# ----------------------------------------------------------------------------- margins
class Margins:
    """Wraps :func:`peaks_min_distance` to record prominence / threshold of the stack peaks.

    Diagnostic only: the first call per :func:`tda_core` run is the stack (the second is the
    thesis autocorrelation, which has no prominence argument and is ignored).
    """

    def __init__(self) -> None:
        self.reset()
        self._orig = K.peaks_min_distance

    def reset(self) -> None:
        self.max_rejected = 0.0
        self.min_accepted = np.inf

    def __enter__(self) -> "Margins":
        orig = self._orig

        def spy(x, threshold, distance, prominence=None):
            out = orig(x, threshold, distance, prominence)
            if prominence is not None:
                x = np.asarray(x, float)
                thr = np.broadcast_to(np.asarray(threshold, float), x.shape)
                mid = x[1:-1]
                cand = np.nonzero((mid > x[:-2]) & (mid >= x[2:]) & (mid > thr[1:-1]))[0] + 1
                if cand.size:
                    ratio = K.peak_prominences(x, cand) / np.broadcast_to(
                        np.asarray(prominence, float), x.shape)[cand]
                    rej = ratio <= 1.0
                    if rej.any():
                        self.max_rejected = max(self.max_rejected, float(ratio[rej].max()))
                    if out.size:
                        self.min_accepted = min(self.min_accepted,
                                                float(ratio[np.isin(cand, out)].min()))
            return out

        K.peaks_min_distance = spy
        return self

    def __exit__(self, *exc) -> None:
        K.peaks_min_distance = self._orig

    def text(self) -> str:
        return (f"margins: max rejected prominence/threshold {self.max_rejected:.3f}, "
                f"min accepted {self.min_accepted:.2f}")


# ----------------------------------------------------------------------------- passages
class Cells:
    """Noise-free campaign passages (thesis-ch3 plan: same simulation keys and seeds)."""

    def __init__(self, cache: str | None) -> None:
        self.plan = plan_campaign(get_campaign("thesis-ch3"), {})
        self.by_cell = {(s.layout.name, s.speed_mps, s.mass_t): s for s in self.plan.sims.values()}
        self.cache = Path(cache) if cache else None
        self._mem: dict = {}
        self.sim_s = 0.0

    def sim(self, layout: str, speed: float, mass: float):
        return self.by_cell[(layout, float(speed), float(mass))]

    def clean(self, layout: str, speed: float, mass: float):
        s = self.sim(layout, speed, mass)
        if s.key not in self._mem:
            t0 = time.perf_counter()
            pk = self.cache / f"{s.key}.pkl" if self.cache else None
            if pk is not None and pk.exists():
                p = pickle.loads(pk.read_bytes())
            else:
                from railrec.simulate import simulate
                p = simulate(**s.kwargs())
            self.sim_s += time.perf_counter() - t0
            if len(self._mem) > 8:
                self._mem.clear()
            self._mem[s.key] = p
        return self._mem[s.key]


def _noisy(clean, snr: float, seed: int):
    from railrec.simulate import add_noise
    return add_noise(clean, float(snr), int(seed))


class Tally:
    def __init__(self) -> None:
        self.n = self.wrong = self.missed = self.direction = 0
        self.counts: dict[int, int] = {}

    def add(self, summary: dict, truth: dict) -> None:
        self.n += 1
        n = int(summary["axle_count"])
        if n != int(truth["axle_count"]):
            self.wrong += 1
            self.counts[n] = self.counts.get(n, 0) + 1
        if summary["speed_mps"] is None:
            self.missed += 1
        elif summary["direction"] != truth["direction"]:
            self.direction += 1

    def text(self) -> str:
        extra = f" (counted: {self.counts})" if self.counts else ""
        return (f"wrong {self.wrong}/{self.n}{extra}, no train {self.missed}, "
                f"direction {self.direction}")


def _analyzers(compare: bool) -> dict[str, TDA]:
    out = {"1.2.0": TDA()}
    if compare:
        out["1.1.0"] = TDA(axle_peak_test="height")
    return out


# ----------------------------------------------------------------------------- parts
def part_repro(cells: Cells) -> None:
    print("\n## repro: the 15 wrong counts of the thesis-ch3 campaign, rebuilt exactly")
    new, old = TDA(), TDA(axle_peak_test="height")
    print("layout speed mass SNR   it  seed        1.1.0  1.2.0  true")
    bad = 0
    with Margins() as mg:
        for lay, v, m, snr, it, seed in CAMPAIGN_FAILURES:
            s = cells.sim(lay, v, m)
            assert _stable_seed(s.key, float(snr), it) % (2**31 - 1) == seed, (lay, v, m, it)
            p = _noisy(cells.clean(lay, v, m), snr, seed)
            a, b = old.run(p).summary["axle_count"], new.run(p).summary["axle_count"]
            bad += b != p.truth["axle_count"]
            print(f"{lay:<6s} {v:5d} {m:4d} {snr:3d} {it:4d}  {seed:<10d}  {a:5d}  {b:5d}  "
                  f"{p.truth['axle_count']:4d}")
        print(f"1.2.0 wrong: {bad}/{len(CAMPAIGN_FAILURES)}; {mg.text()}")


def part_cells(cells: Cells, iters: int, compare: bool) -> None:
    print(f"\n## cells: the 15 failing campaign cells x {iters} fresh noisy passages at their SNR")
    ans = _analyzers(compare)
    totals = {k: Tally() for k in ans}
    t0 = time.perf_counter()
    with Margins() as mg:
        for lay, v, m, snr, _, _ in CAMPAIGN_FAILURES:
            s = cells.sim(lay, v, m)
            clean = cells.clean(lay, v, m)
            tal = {k: Tally() for k in ans}
            for it in range(iters):
                p = _noisy(clean, snr, _stable_seed("bench_tda_count", s.key, snr, it) % (2**31 - 1))
                for k, an in ans.items():
                    r = an.run(p).summary
                    tal[k].add(r, p.truth)
                    totals[k].add(r, p.truth)
            print(f"{lay:<4s} {v:3d} m/s {m:3d} t SNR {snr} dB: "
                  + "; ".join(f"{k}: {t.text()}" for k, t in tal.items()), flush=True)
        print("total: " + "; ".join(f"{k}: {t.text()}" for k, t in totals.items()))
        print(mg.text())
    print(f"({time.perf_counter() - t0:.0f} s)")


def part_sweep(cells: Cells, iters: int, compare: bool) -> None:
    layouts = [f"L{i}" for i in range(1, 17)]
    print(f"\n## sweep: 16 layouts x {len(SWEEP_SPEEDS)} speeds x SNR 4 dB x {iters} passages "
          f"(mass cycles {MASSES} t); wrong counts per cell (1.2.0"
          f"{', 1.1.0 in brackets' if compare else ''})")
    ans = _analyzers(compare)
    print("layout " + " ".join(f"{v:>9.0f}" for v in SWEEP_SPEEDS))
    totals = {k: Tally() for k in ans}
    by_speed = {v: {k: Tally() for k in ans} for v in SWEEP_SPEEDS}
    t0 = time.perf_counter()
    t_an = 0.0
    with Margins() as mg:
        for lay in layouts:
            row = []
            for v in SWEEP_SPEEDS:
                tal = {k: Tally() for k in ans}
                for it in range(iters):
                    m = MASSES[it % len(MASSES)]
                    s = cells.sim(lay, v, m)
                    p = _noisy(cells.clean(lay, v, m), 4.0,
                               _stable_seed("bench_tda_count", s.key, 4.0, it) % (2**31 - 1))
                    for k, an in ans.items():
                        ta = time.perf_counter()
                        r = an.run(p).summary
                        if k == "1.2.0":
                            t_an += time.perf_counter() - ta
                        for t in (tal[k], totals[k], by_speed[v][k]):
                            t.add(r, p.truth)
                cell = f"{tal['1.2.0'].wrong}"
                if compare:
                    cell += f"[{tal['1.1.0'].wrong}]"
                row.append(f"{cell:>9s}")
            print(f"{lay:<6s} " + " ".join(row), flush=True)
        for v in SWEEP_SPEEDS:
            print(f"  {v:4.0f} m/s: " + "; ".join(f"{k}: {t.text()}" for k, t in by_speed[v].items()))
        print("total: " + "; ".join(f"{k}: {t.text()}" for k, t in totals.items()))
        print(mg.text())
    n = totals["1.2.0"].n
    print(f"({time.perf_counter() - t0:.0f} s; 1.2.0 analysis {t_an / n * 1e3:.2f} ms/passage mean, "
          f"simulations {cells.sim_s:.0f} s)")


def part_notrain(cells: Cells, n_kernel: int, n_plugin: int) -> None:
    print("\n## notrain: noise-only records")
    from bench_tda import noise_only_counts

    rng = np.random.default_rng(4242)
    axles, speeds = noise_only_counts(n_kernel, rng)
    print(f"kernel: {n_kernel} records (1-5 positions, 500-25000 samples, 500/1000/2500 Hz): "
          f"false axles {axles}, false speeds {speeds}")
    from railrec.passage import Passage, Signal
    an = TDA()
    axles = speeds = n = 0
    layouts = [f"L{i}" for i in range(1, 17)]
    for k in range(n_plugin):
        lay, v = layouts[k % 16], SWEEP_SPEEDS[(k // 16) % len(SWEEP_SPEEDS)]
        clean = cells.clean(lay, v, 30.0)
        sigs = []
        for s in clean.signals:
            sd = np.sqrt(np.mean(s.samples ** 2) / 10 ** 0.4)
            sigs.append(Signal(sensor=s.sensor, fs=s.fs, t0_ns=s.t0_ns,
                               samples=rng.normal(0.0, sd, s.samples.size)))
        r = an.run(Passage(station=clean.station, signals=sigs, info={}, truth=None)).summary
        axles += r["axle_count"]
        speeds += r["speed_mps"] is not None
        n += 1
    print(f"plugin: {n} records (sensors and length of the sweep passages, noise of SNR 4 dB): "
          f"false axles {axles}, false speeds {speeds}")


def part_speed(cells: Cells, iters: int) -> None:
    print(f"\n## speed: MAE [%] of 1.2.0 vs 1.1.0 on the same {iters} noisy passages per cell")
    new, old = TDA(), TDA(axle_peak_test="height")
    print("cell                 SNR   MAE 1.1.0  MAE 1.2.0  max |diff| [m/s]")
    for lay, v, m, snr, _, _ in CAMPAIGN_FAILURES[::3] + (("L1", 2, 30, 4, 0, 0),
                                                         ("L16", 10, 30, 4, 0, 0)):
        s = cells.sim(lay, v, m)
        clean = cells.clean(lay, v, m)
        e_old, e_new, diff = [], [], 0.0
        for it in range(iters):
            p = _noisy(clean, snr, _stable_seed("bench_tda_count/speed", s.key, it) % (2**31 - 1))
            a, b = old.run(p).summary["speed_mps"], new.run(p).summary["speed_mps"]
            e_old.append(np.inf if a is None else abs(a - v) / v * 100)
            e_new.append(np.inf if b is None else abs(b - v) / v * 100)
            if a is not None and b is not None:
                diff = max(diff, abs(a - b))
        print(f"{lay:<4s} {v:3d} m/s {m:3d} t     {snr:3d}   {np.mean(e_old):9.4f}  "
              f"{np.mean(e_new):9.4f}  {diff:.2e}")


def _best(an: TDA, p, reps: int, rounds: int) -> float:
    an.run(p)
    best = np.inf
    for _ in range(rounds):
        t = time.perf_counter()
        for _ in range(reps):
            an.run(p)
        best = min(best, (time.perf_counter() - t) / reps)
    return best * 1e3


def part_timing(cells: Cells, rounds: int) -> None:
    from tests.synthetic import MANCHESTER_AXLES, synthetic_passage
    print(f"\n## timing: ms per passage (best of {rounds} rounds, 1.1.0 and 1.2.0 interleaved)")
    new, old = TDA(), TDA(axle_peak_test="height")
    cases = [(f"synthetic Manchester L1 {v} m/s SNR 8", synthetic_passage(
        speed=v, sleepers=(64, 65), snr_db=8, seed=1)) for v in (2, 10, 20, 40, 80)]
    axles = np.concatenate([MANCHESTER_AXLES + 26.0 * k for k in range(20)])
    cases.append(("synthetic 80 axles L1 20 m/s SNR 8", synthetic_passage(
        speed=20, sleepers=(64, 65), axles=axles, snr_db=8, seed=1)))
    for lay, v in (("L1", 80.0), ("L8", 50.0), ("L16", 2.0)):
        cases.append((f"simulated {lay} {v:.0f} m/s 30 t SNR 4",
                      _noisy(cells.clean(lay, v, 30.0), 4.0, 1)))
    tot_old = tot_new = 0.0
    for name, p in cases:
        reps = 20
        a = b = np.inf
        for _ in range(rounds):  # interleave so that load changes hit both alike
            a = min(a, _best(old, p, reps, 1))
            b = min(b, _best(new, p, reps, 1))
        tot_old += a
        tot_new += b
        print(f"{name:<40s} 1.1.0 {a:7.3f}  1.2.0 {b:7.3f}  ({100 * (b / a - 1):+5.1f} %)")
    print(f"sum over cases: 1.1.0 {tot_old:.2f} ms, 1.2.0 {tot_new:.2f} ms "
          f"({100 * (tot_new / tot_old - 1):+.1f} %)")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", default="repro,cells,sweep,notrain,speed,timing")
    ap.add_argument("--cell-iters", type=int, default=5000)
    ap.add_argument("--sweep-iters", type=int, default=500)
    ap.add_argument("--notrain-kernel", type=int, default=1000)
    ap.add_argument("--notrain-plugin", type=int, default=500)
    ap.add_argument("--speed-iters", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--compare", action="store_true",
                    help="also run 1.1.0 (axle_peak_test=height) in cells and sweep")
    ap.add_argument("--cache", default=None,
                    help="directory of campaign simulation pickles (<sim key>.pkl) to reuse")
    a = ap.parse_args(argv)
    parts = set(filter(None, a.parts.split(",")))
    cells = Cells(a.cache)
    print(f"# TDA axle-count verification (TDA {TDA.version})")
    t0 = time.perf_counter()
    if "repro" in parts:
        part_repro(cells)
    if "cells" in parts:
        part_cells(cells, a.cell_iters, a.compare)
    if "sweep" in parts:
        part_sweep(cells, a.sweep_iters, a.compare)
    if "notrain" in parts:
        part_notrain(cells, a.notrain_kernel, a.notrain_plugin)
    if "speed" in parts:
        part_speed(cells, a.speed_iters)
    if "timing" in parts:
        part_timing(cells, a.rounds)
    print(f"\n# total {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
