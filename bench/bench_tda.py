"""Benchmark of the TDA analyzer: speed error vs thesis Tab. 3.4/3.6, axle counts, no-train
records, computing time and its scaling.

Usage::

    python bench/bench_tda.py                 # default subset (a few minutes on one core)
    python bench/bench_tda.py --iters 40 --count-iters 1000 --layouts all
    python bench/bench_tda.py --source synthetic   # force the quasi-static synthetic model

Signals come from ``railrec.simulate.simulate`` when it works (``--source auto``), else
from ``tests/synthetic.py`` (quasi-static BOEF influence lines). Noise follows SPEC.md
"Targets": white noise per signal at SNR = 10·log10(mean(x²)/σ²) over the whole standard
record. The speed error of a cell is the mean absolute relative error over the Monte-Carlo
iterations and the car-body masses (thesis E_mv); a cell passes if it is at most
max(|thesis cell|, 0.05 %).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from railrec.analyzers.tda import TDA, extract  # noqa: E402
from railrec.analyzers.tda_kernels import TDAParams, tda_core  # noqa: E402
from railrec.passage import Passage, Signal  # noqa: E402

SPEEDS = (2, 10, 20, 30, 40, 50, 60, 70, 80)
LAYOUTS = {
    1: (64, 65), 2: (64, 66), 3: (64, 67), 4: (63, 67), 5: (64, 65, 66), 6: (64, 66, 68),
    7: (62, 65, 68), 8: (60, 64, 68), 9: (63, 64, 65, 66), 10: (60, 62, 64, 66),
    11: (58, 61, 64, 67), 12: (56, 60, 64, 68), 13: (63, 64, 65, 66, 67),
    14: (60, 62, 64, 66, 68), 15: (58, 61, 64, 67, 70), 16: (56, 60, 64, 68, 72),
}
# thesis Tab. 3.4 (SNR 8 dB) and Tab. 3.6 (SNR 4 dB): E_mv [%], layout -> speeds 2..80 m/s
TAB34 = {
    1: (0.26, 0.42, 0.87, 1.2, 0.4, 0.12, -0.16, 4.69, 0.94),
    2: (0.02, 0.25, 0.35, 0.78, 0.01, 0.18, -0.04, 1.22, 0.02),
    3: (0.14, 0.20, 0.29, 0.39, 0.17, 0.03, 0.02, 1.62, 0.39),
    4: (0.08, 0.15, 0.24, 0.41, 0.03, 0.04, 0.05, 0.69, 0.09),
    5: (0.22, 0.34, 0.76, 1.09, 0.15, -0.12, 0, 2.38, 0.2),
    6: (0.11, 0.19, 0.39, 0.44, -0.1, -0.08, -0.03, 0.95, -0.11),
    7: (0.05, 0.09, 0.23, 0.34, -0.1, -0.08, -0.03, 1.00, -0.1),
    8: (0.05, 0.12, 0.15, 0.29, 0.04, 0.04, 0, 0.56, 0.02),
    9: (0.18, 0.28, 0.48, 0.94, -0.11, -0.02, -0.24, 2.34, 0.14),
    10: (0.08, 0.17, 0.41, 0.48, -0.05, 0.04, 0.02, 0.84, 0.09),
    11: (0.05, 0.12, 0.20, 0.23, 0, -0.03, -0.01, 0.85, -0.01),
    12: (0.04, 0.06, 0.14, 0.26, 0, 0.03, 0.03, 0.50, 0.01),
    13: (0.15, 0.20, 0.62, 0.67, 0.08, 0.13, 0.08, 2.00, 0.3),
    14: (0.1, 0.15, 0.30, 0.38, -0.03, 0.00, 0.00, 0.70, 0),
    15: (0.05, 0.05, 0.20, 0.30, 0.02, 0.00, 0, 0.72, 0.15),
    16: (0.04, 0.07, 0.12, 0.20, 0.03, 0.01, 0, 0.36, 0),
}
TAB36 = {
    1: (0.43, 2.40, 5.84, 12.70, 2.30, 5.80, 7.30, 27.00, 6.50),
    2: (0.27, 1.89, 3.44, 3.70, 2.23, 2.00, 1.08, 11.46, 2.14),
    3: (0.27, 1.40, 1.88, 3.00, 0.83, 0.65, 2.30, 6.80, 0.91),
    4: (0.13, 0.57, 1.55, 2.50, -0.40, 0.36, 0.31, 4.76, 1.50),
    5: (0.39, 2.90, 4.40, 6.55, 2.00, 1.06, 3.23, 15.76, 1.20),
    6: (0.22, 1.30, 2.60, 2.65, 0.40, -0.33, 1.89, 8.37, 0.60),
    7: (0.12, 1.20, 1.30, 2.14, 0.85, 0.80, 0.50, 5.40, 1.50),
    8: (0.03, 0.28, 0.70, 1.50, 0.40, 0.27, 0.60, 3.27, 0.34),
    9: (0.34, 1.90, 3.34, 6.30, 1.00, 1.69, -0.40, 13.84, 2.77),
    10: (0.17, 0.98, 1.82, 3.00, 1.20, 0.35, 0.70, 7.12, 1.20),
    11: (0.06, 0.77, 1.00, 1.38, 0.28, -0.095, -0.84, 4.39, 0.90),
    12: (0.06, 0.60, 0.93, 1.00, 0.25, -0.06, 0.30, 2.74, 0.02),
    13: (0.23, 0.30, 0.56, 0.78, 0.32, 0.43, 0.37, 2.10, 0.38),
    14: (0.12, 0.16, 0.34, 0.29, 0.12, 0.25, -0.03, 0.89, 0.05),
    15: (0.08, 0.08, 0.19, 0.32, 0.08, 0.09, 0.05, 0.68, 0.02),
    16: (0.08, 0.07, 0.12, 0.16, 0.05, 0.027, 0.13, 0.43, -0.01),
}
FLOOR_PCT = 0.05
G = 9.81
BOGIES_WHEELSETS_KG = 2 * 2615 + 4 * 2091


# ----------------------------------------------------------------------------- signals
def _simulator():
    try:
        import railrec.simulate as sim
        sim.simulate(vehicle="manchester", carbody_mass_t=30, speed_mps=40, layout="L1",
                     fs=1000)
        return sim
    except Exception as err:  # not built yet / broken: fall back and say so
        print(f"# simulator unavailable ({type(err).__name__}: {err}); using tests/synthetic.py")
        return None


class Source:
    """Noise-free passages from the simulator or the synthetic model (cached per cell)."""

    def __init__(self, kind: str):
        self.sim = _simulator() if kind in ("auto", "sim") else None
        if kind == "sim" and self.sim is None:
            raise SystemExit("--source sim: simulator unavailable")
        self.name = "railrec.simulate" if self.sim else "tests/synthetic.py"
        self._cache: dict = {}

    def clean(self, layout: int, speed: float, mass_t: float, direction: int = 1,
              fs: float = 1000.0, kind: str = "load_cell") -> Passage:
        key = (layout, speed, mass_t, direction, fs, kind)
        if key not in self._cache:
            if self.sim is not None:
                p = self.sim.simulate(vehicle="manchester", carbody_mass_t=mass_t, speed_mps=speed,
                                      layout=f"L{layout}", fs=fs, direction=direction, kind=kind)
            else:
                from tests.synthetic import synthetic_passage
                wheel = (mass_t * 1e3 + BOGIES_WHEELSETS_KG) * G / 8
                p = synthetic_passage(speed=speed, sleepers=LAYOUTS[layout], fs=fs,
                                      wheel_load=(wheel, wheel), direction=direction, kind=kind)
            self._cache = {key: p} if len(self._cache) > 64 else {**self._cache, key: p}
        return self._cache[key]


def add_noise(p: Passage, snr_db: float, rng: np.random.Generator) -> Passage:
    """White noise per signal at SPEC SNR (signal power over the whole record)."""
    sigs = []
    for s in p.signals:
        sd = np.sqrt(np.mean(s.samples**2) / 10 ** (snr_db / 10))
        sigs.append(Signal(sensor=s.sensor, fs=s.fs, t0_ns=s.t0_ns,
                           samples=s.samples + rng.normal(0, sd, s.samples.size)))
    return Passage(station=p.station, signals=sigs, info=p.info, truth=p.truth)


def crlb_mae_pct(p: Passage, snr_db: float, speed: float) -> float:
    """Cramér–Rao bound of the speed error (mean absolute, %), white noise at SPEC SNR.

    One waveform s(t) seen at positions x_p with arrival times t0 + slowness·x_p in white
    noise of variance σ_p² (mean of the rails at that position): the Fisher information of
    the slowness is ``sum_p E_p (x_p - x̄)²`` with ``E_p = sum ṡ_p² / σ_p²`` and ``x̄`` the
    ``E_p``-weighted mean position. MAE of a Gaussian estimate = sqrt(2/π)·std.
    """
    inp = extract(p)
    n = inp.x.shape[1]
    k = np.fft.rfftfreq(n, 1 / inp.fs)
    info = []
    for row, sids in zip(inp.x, inp.sensors):
        var = sum(np.mean(p[sid].samples ** 2) / 10 ** (snr_db / 10)
                  for sid in sids) / len(sids) ** 2
        ds = np.fft.irfft(2j * np.pi * k * np.fft.rfft(row), n)  # ds/dt
        info.append(np.sum(ds ** 2) / var)
    info = np.array(info)
    xbar = np.sum(info * inp.positions_m) / info.sum()
    fisher = np.sum(info * (inp.positions_m - xbar) ** 2)
    return float(np.sqrt(2 / np.pi) * np.sqrt(1 / fisher) * speed * 100)


# ----------------------------------------------------------------------------- benchmarks
def speed_tables(src: Source, layouts, speeds, masses, iters: int, analyzers: dict) -> None:
    for snr, tab, tname in ((8.0, TAB34, "Tab. 3.4"), (4.0, TAB36, "Tab. 3.6")):
        for label, an in analyzers.items():
            print(f"\n## speed MAE [%] at SNR {snr:g} dB, {label}: ours (thesis {tname} | "
                  f"Cramér-Rao bound); * = worse than max(|thesis|, {FLOOR_PCT} %)")
            print("layout " + " ".join(f"{v:>21d}" for v in speeds))
            fails = total = below_bound = 0
            for lay in layouts:
                cells = []
                for v in speeds:
                    errs = []
                    bounds = []
                    for m in masses:
                        clean = src.clean(lay, v, m)
                        bounds.append(crlb_mae_pct(clean, snr, v))
                        rng = np.random.default_rng(hash((lay, v, m, int(snr))) % 2**32)
                        for it in range(iters):
                            r = an.run(add_noise(clean, snr, rng), {}).summary
                            est = r["speed_mps"]
                            errs.append(np.inf if est is None else abs(est - v) / v * 100)
                    mae = float(np.mean(errs))
                    th = tab[lay][SPEEDS.index(v)]
                    bound = float(np.mean(bounds))
                    bad = mae > max(abs(th), FLOOR_PCT)
                    fails += bad
                    below_bound += bad and max(abs(th), FLOOR_PCT) < bound
                    total += 1
                    cells.append(f"{mae:6.3f}{'*' if bad else ' '}({th:5.2f}|{bound:5.3f})")
                print(f"L{lay:<5d} " + " ".join(cells))
            print(f"cells worse than thesis: {fails}/{total}; of these, thesis value below the "
                  f"Cramér-Rao bound: {below_bound}")


def off_grid(src: Source, iters: int, analyzers: dict) -> None:
    """Speeds between the thesis grid: integer lags cannot lock onto the true delay there."""
    speeds = (23.7, 47.3, 66.1, 77.7)  # lags d·fs/v not integer for any thesis pair
    for snr in (8.0, 4.0):
        print(f"\n## off-grid speeds, MAE [%] at SNR {snr:g} dB, mass 30 t "
              f"(ours / Cramér-Rao bound per analyzer)")
        print("layout analyzer" + " " * 40 + " ".join(f"{v:>14.1f}" for v in speeds))
        for lay in (1, 7, 16):
            for label, an in analyzers.items():
                cells = []
                for v in speeds:
                    clean = src.clean(lay, v, 30.0)
                    rng = np.random.default_rng(7 * lay + int(10 * v))
                    errs = []
                    for _ in range(iters):
                        est = an.run(add_noise(clean, snr, rng), {}).summary["speed_mps"]
                        errs.append(np.inf if est is None else abs(est - v) / v * 100)
                    cells.append(f"{np.mean(errs):6.3f}/{crlb_mae_pct(clean, snr, v):6.3f}")
                print(f"L{lay:<5d} {label[:45]:<46s} " + " ".join(cells))


def axle_counts(src: Source, layouts, speeds, masses, iters: int, an: TDA) -> None:
    print(f"\n## wrong axle counts / direction at SNR 4 dB, {iters} noisy passages per cell "
          f"(masses {masses} t, alternating direction)")
    print("layout " + " ".join(f"{v:>6d}" for v in speeds))
    worst = 0
    for lay in layouts:
        cells = []
        for v in speeds:
            wrong = 0
            for it in range(iters):
                m = masses[it % len(masses)]
                d = 1 if it % 2 == 0 else -1
                clean = src.clean(lay, v, m, direction=d)
                rng = np.random.default_rng(1_000_003 * lay + 1009 * v + it)
                r = an.run(add_noise(clean, 4.0, rng), {}).summary
                wrong += (r["axle_count"] != 4) or (r["direction"] != d)
            worst = max(worst, wrong)
            cells.append(f"{wrong:6d}")
        print(f"L{lay:<5d} " + " ".join(cells))
    print(f"max wrong per cell: {worst}")


def noise_only_counts(n_records: int, rng: np.random.Generator) -> tuple[int, int]:
    """(false axles, false speeds) of TDA on pure-noise records (1-5 positions, random fs/scale)."""
    false_axles = false_speed = 0
    for _ in range(n_records):
        n_pos = int(rng.integers(1, 6))
        n = int(rng.integers(500, 25000))
        fs = float(rng.choice([500.0, 1000.0, 2500.0]))
        pos = np.sort(rng.choice(np.arange(60) * 0.6, n_pos, replace=False))
        x = rng.normal(size=(n_pos, n)) * 10 ** rng.uniform(-6, 5)
        r = tda_core(x, fs, pos, TDAParams())
        false_axles += r.axle_count
        false_speed += r.speed_mps is not None
    return false_axles, false_speed


def no_train(n_records: int) -> None:
    false_axles, false_speed = noise_only_counts(n_records, np.random.default_rng(2024))
    print(f"\n## no-train records: {n_records} pure-noise records (1-5 positions, 500-25000 "
          f"samples, fs 500/1000/2500 Hz): false axles {false_axles}, false speeds {false_speed}")


def _time(an: TDA, p: Passage, reps: int, rounds: int = 3) -> float:
    an.run(p, {})
    best = np.inf
    for _ in range(rounds):
        t = time.perf_counter()
        for _ in range(reps):
            an.run(p, {})
        best = min(best, (time.perf_counter() - t) / reps)
    return best * 1e3


def timing() -> None:
    from tests.synthetic import MANCHESTER_AXLES, synthetic_passage
    an = TDA()
    print("\n## computing time (best of 3), Manchester wagon, 2 sleepers x 2 rails, 1 kHz, "
          "SNR 8 dB")
    for v in (2, 10, 20, 40, 80):
        p = synthetic_passage(speed=v, sleepers=(64, 65), snr_db=8, seed=1)
        n = len(p.signals[0].samples)
        print(f"  {v:3d} m/s  {n:6d} samples  {_time(an, p, 20):7.2f} ms")
    print("\n## scaling with the number of axles (wagons coupled, 20 m/s, L1, 1 kHz)")
    for wagons in (1, 2, 5, 10, 20):
        axles = np.concatenate([MANCHESTER_AXLES + 26.0 * k for k in range(wagons)])
        p = synthetic_passage(speed=20, sleepers=(64, 65), axles=axles, snr_db=8, seed=1)
        n = len(p.signals[0].samples)
        t = _time(an, p, 10)
        r = an.run(p, {}).summary
        print(f"  {4 * wagons:3d} axles  {n:6d} samples  {t:7.2f} ms  {t / n * 1e3:6.2f} us/sample"
              f"  counted {r['axle_count']}")
    print("\n## scaling with the number of sensors (20 m/s, Manchester, 1 kHz, both rails)")
    for n_pos in (2, 4, 8, 16, 32):
        sl = tuple(60 + 2 * k for k in range(n_pos))
        p = synthetic_passage(speed=20, sleepers=sl, snr_db=8, seed=1)
        t = _time(an, p, 5)
        print(f"  {2 * n_pos:3d} sensors  {t:7.2f} ms  {t / (2 * n_pos):6.3f} ms/sensor")



def perf_table(layouts=(1, 6, 16), speeds=(2, 10, 40, 80), iters: int = 30,
               count_iters: int = 300, reps: int = 7) -> None:
    """Time per passage and accuracy on the real simulator (issue 4 speed work).

    Per cell: one noise-free Manchester passage (30 t, 1 kHz, seed 0), time of ``TDA().run``
    (best of ``reps`` after warm-up, SNR 8 dB), speed MAE over ``iters`` noisy passages at
    SNR 8 and 4 dB (``railrec.simulate.add_noise`` seeds 1000+k), wrong axle counts or
    directions over ``count_iters`` passages at SNR 4 dB (seeds 5000+k).
    """
    import railrec.simulate as sim
    an = TDA()
    print(f"\n## time and accuracy on railrec.simulate (Manchester 30 t, 1 kHz): time = best of "
          f"{reps}; MAE over {iters} passages; wrong counts over {count_iters} at SNR 4 dB")
    print("layout speed  samples   ms/passage  MAE8[%]  MAE4[%]  wrong")
    for lay in layouts:
        for v in speeds:
            clean = sim.simulate(vehicle="manchester", carbody_mass_t=30, speed_mps=v,
                                 layout=f"L{lay}", fs=1000, seed=0)
            ms = _time(an, sim.add_noise(clean, 8.0, 1), 1, reps)
            mae = {}
            for snr in (8.0, 4.0):
                errs = []
                for k in range(iters):
                    est = an.run(sim.add_noise(clean, snr, 1000 + k), {}).summary["speed_mps"]
                    errs.append(np.inf if est is None else abs(est - v) / v * 100)
                mae[snr] = float(np.mean(errs))
            wrong = 0
            for k in range(count_iters):
                r = an.run(sim.add_noise(clean, 4.0, 5000 + k), {}).summary
                wrong += (r["axle_count"] != 4) or (r["direction"] != 1)
            print(f"L{lay:<5d} {v:5d} {len(clean.signals[0].samples):8d} {ms:10.2f}  "
                  f"{mae[8.0]:7.4f}  {mae[4.0]:7.4f}  {wrong:5d}", flush=True)


def grid_time(layouts=tuple(range(1, 17)), speeds=SPEEDS, reps: int = 5) -> None:
    """Mean time per passage over the campaign grid (layouts x speeds, 1 kHz, SNR 8 dB)."""
    import railrec.simulate as sim
    an = TDA()
    ts = np.zeros((len(layouts), len(speeds)))
    for a, lay in enumerate(layouts):
        for b, v in enumerate(speeds):
            clean = sim.simulate(vehicle="manchester", carbody_mass_t=30, speed_mps=v,
                                 layout=f"L{lay}", fs=1000, seed=0)
            ts[a, b] = _time(an, sim.add_noise(clean, 8.0, 1), 1, reps)
    print(f"\n## time per passage [ms] over L{layouts[0]}-L{layouts[-1]} x {speeds[0]}-"
          f"{speeds[-1]} m/s (best of {reps}, railrec.simulate, 1 kHz)")
    print("speed  " + " ".join(f"{v:6d}" for v in speeds))
    print("mean   " + " ".join(f"{t:6.2f}" for t in ts.mean(axis=0)))
    print("max    " + " ".join(f"{t:6.2f}" for t in ts.max(axis=0)))
    print(f"grid mean {ts.mean():.2f} ms, max {ts.max():.2f} ms")

def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--source", choices=("auto", "sim", "synthetic"), default="auto")
    ap.add_argument("--iters", type=int, default=10,
                    help="Monte-Carlo iterations per mass and cell")
    ap.add_argument("--masses", default="10,30,50")
    ap.add_argument("--layouts", default="all", help="'all' or comma list of layout numbers")
    ap.add_argument("--count-iters", type=int, default=1000)
    ap.add_argument("--count-layouts", default="1,5,9,16")
    ap.add_argument("--count-speeds", default="2,20,60,70,80")
    ap.add_argument("--no-train", type=int, default=1000)
    ap.add_argument("--compare", action="store_true", help="also run the thesis variant")
    ap.add_argument("--skip", default="",
                    help="comma list of: speed,offgrid,count,notrain,timing,perf,gridtime")
    a = ap.parse_args(argv)
    skip = set(filter(None, a.skip.split(",")))
    layouts = list(LAYOUTS) if a.layouts == "all" else [int(x) for x in a.layouts.split(",")]
    masses = [float(x) for x in a.masses.split(",")]
    src = Source(a.source)
    print(f"# TDA benchmark, signals from {src.name}")
    analyzers = {"TDA default (fourier, lsq)": TDA()}
    if a.compare:
        analyzers["thesis variant (integer lags, mean of pairs, Tab. 2.1)"] = TDA(
            interpolation="integer", combine="mean", cutoff_mode="tab2.1")
    t0 = time.perf_counter()
    if "speed" not in skip:
        speed_tables(src, layouts, SPEEDS, masses, a.iters, analyzers)
    if "offgrid" not in skip:
        off_grid(src, 3 * a.iters, analyzers)
    if "count" not in skip:
        axle_counts(src, [int(x) for x in a.count_layouts.split(",")],
                    [int(x) for x in a.count_speeds.split(",")], masses, a.count_iters, TDA())
    if "notrain" not in skip:
        no_train(a.no_train)
    if "timing" not in skip:
        timing()
    if "perf" not in skip:
        perf_table()
    if "gridtime" not in skip:
        grid_time()
    print(f"\n# total {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
