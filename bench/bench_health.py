"""Signal-health stage: false-alarm rate on healthy passages, cost per passage, and how often
each simulated fault names the faulty sensor (docs/health.md quotes the output).

    python bench/bench_health.py                 # false alarms (>= 500 passages) + cost
    python bench/bench_health.py --faults        # + named-sensor rate per fault kind and SNR
    python bench/bench_health.py --quick         # a small grid (smoke run)

Healthy grid: layouts L1 L3 L7 L13 x speeds 5 10 20 40 80 m/s x load cell / strain gauge /
FBG (+ the chapter-4 train on L7 at 2500 Hz), each noise-free and with white noise at 20 and
8 dB (4 noise seeds each). A false alarm is a passage whose health is not clean (any sensor
repaired, excluded or given a reason). Cost: ``assess`` of a 6-sensor passage (L7, 1 kHz,
20 m/s: 6 x ~2000 samples), median of repeated calls; quote it with the load average.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time

import numpy as np


def _load() -> str:
    return "load average %.2f, %.2f, %.2f" % os.getloadavg()


def healthy_grid(quick: bool):
    lays = ("L1", "L7") if quick else ("L1", "L3", "L7", "L13")
    speeds = (5.0, 80.0) if quick else (5.0, 10.0, 20.0, 40.0, 80.0)
    kinds = ("load_cell",) if quick else ("load_cell", "strain_gauge", "fbg")
    cases = [dict(layout=lay, speed_mps=v, kind=k) for lay in lays for v in speeds for k in kinds]
    if not quick:
        cases += [dict(train="chapter4", layout="L7", speed_mps=v, fs=2500.0) for v in (10.0, 30.0)]
        cases += [dict(layout="L3", speed_mps=15.0, acceleration_mps2=-0.8)]
    return cases


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--faults", action="store_true")
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--pipeline", type=int, default=0, metavar="N",
                    help="also run tda,fda,wim on N healthy noisy passages and count verdicts")
    args = ap.parse_args()

    from railrec.health import assess
    from railrec.simulate.faults import apply_faults
    from railrec.simulate.scenario import add_noise, simulate

    print(f"start: {_load()}")
    t0 = time.perf_counter()
    bases = []
    for i, c in enumerate(healthy_grid(args.quick)):
        bases.append((c, simulate(seed=100 + i, **c)))
    print(f"simulated {len(bases)} noise-free passages in {time.perf_counter() - t0:.0f} s")

    # ---------------------------------------------------------------- false alarms
    total = alarms = 0
    examples = []
    for c, p0 in bases:
        variants = [p0] + [add_noise(p0, snr, 1000 + s) for snr in (20.0, 8.0)
                           for s in range(args.seeds)]
        for k, p in enumerate(variants):
            h = assess(p)
            total += 1
            if not h.clean:
                alarms += 1
                if len(examples) < 10:
                    examples.append((c, k, {i: (x.use, x.reasons, x.evidence)
                                            for i, x in h.sensors.items() if x.reasons}))
    upper = 1 - 0.05 ** (1 / total)  # one-sided 95 % bound with zero events (rule of three)
    print(f"false alarms: {alarms} of {total} healthy passages ({100 * alarms / total:.2f} %; "
          f"target <= 0.1 %; 95 % upper bound with 0 alarms would be {100 * upper:.2f} %)")
    for e in examples:
        print("  alarm:", e)

    # ---------------------------------------------------------------- cost per passage
    p6 = add_noise(simulate(seed=7, layout="L7", speed_mps=20.0), 20.0, 1)
    n = len(p6.signals[0].samples)
    for _ in range(20):
        assess(p6)
    times = []
    for _ in range(300):
        t = time.perf_counter()
        assess(p6)
        times.append(time.perf_counter() - t)
    cpu0 = time.process_time()
    for _ in range(100):
        assess(p6)
    cpu = (time.process_time() - cpu0) / 100
    print(f"cost: assess of {len(p6.signals)} sensors x {n} samples: median "
          f"{1e3 * statistics.median(times):.3f} ms wall, min {1e3 * min(times):.3f} ms, "
          f"{1e3 * cpu:.3f} ms CPU (target <= 1 ms); {_load()}")
    pf = apply_faults(p6, ["hum:s65l", "spikes:s62r"], seed=1)
    tf = []
    for _ in range(50):
        t = time.perf_counter()
        assess(pf)
        tf.append(time.perf_counter() - t)
    print(f"cost with a hum and a spiky sensor (detect + repair): median "
          f"{1e3 * statistics.median(tf):.3f} ms wall; {_load()}")

    if args.pipeline:
        from collections import Counter

        from railrec.analysis import Pipeline

        pipe = Pipeline(["tda", "fda", "wim"])
        verdicts, worse = Counter(), []
        k = 0
        while k < args.pipeline:
            for c, p0 in bases:
                if k >= args.pipeline:
                    break
                p = add_noise(p0, (20.0, 8.0)[k % 2], 5000 + k)
                k += 1
                errors: dict = {}
                pipe.run_passage(p, errors=errors)
                for n in ("tda", "fda", "wim"):
                    q = p.estimates.get(n, {}).get("summary", {}).get("quality")
                    v = q["verdict"] if q else f"error: {errors.get(n, '?')[:60]}"
                    verdicts[(n, v)] += 1
                    if v != "ok" and len(worse) < 12:
                        worse.append((c, n, v, q and q["reasons"]))
        print(f"pipeline verdicts on {k} healthy noisy passages (20/8 dB alternating): "
              + ", ".join(f"{n} {v}: {c}" for (n, v), c in sorted(verdicts.items())))
        for w in worse:
            print("  not ok:", w)
        print(f"  {_load()}")

    if not args.faults:
        return
    # ---------------------------------------------------------------- faults named
    faults = ["dead:{s}", "dead:{s}:mode=noise", "clip:{s}:0.6", "spikes:{s}", "hum:{s}",
              "drift:{s}", "gain:{s}:5", "gain:{s}:-5", "gap:{s}", "skew:{s}:2"]
    from collections import Counter

    named, runs, blamed = Counter(), Counter(), Counter()
    for c, p0 in bases:
        if c.get("train") or c.get("acceleration_mps2"):
            continue
        for snr in (20.0, 8.0):
            p = add_noise(p0, snr, 77)
            ids = [s.id for s in p.signals]
            for fi, f in enumerate(faults):
                sid = ids[(fi * 3 + 1) % len(ids)]
                h = assess(apply_faults(p, [f.format(s=sid)], seed=fi))
                key = (f.split(":", 2)[0] + (":" + f.split(":", 2)[2] if f.count(":") > 1 else ""),
                       c["layout"] != "L1" and c["layout"] != "L3", snr)
                runs[key] += 1
                named[key] += bool(h.sensors[sid].reasons)
                blamed[key] += any(x.reasons for i, x in h.sensors.items() if i != sid)
    print("faulty sensor named (share of passages), by fault, layout class and SNR:")
    print(f"  {'fault':<18} {'layouts':<12} {'SNR dB':>6} {'named':>8} {'other blamed':>13}")
    for key in sorted(runs):
        f, big, snr = key
        print(f"  {f:<18} {'>=3 sleepers' if big else '2 sleepers':<12} {snr:>6.0f} "
              f"{named[key]:>3}/{runs[key]:<4} {blamed[key]:>6}/{runs[key]}")
    print(f"end: {_load()}")


if __name__ == "__main__":
    main()
