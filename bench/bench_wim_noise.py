"""Where does the WIM error at SNR 20 dB come from? (issue 5 diagnosis)

For every cell (layout, V, M, f_n) of the noise campaign of ``bench_wim.py``:

* the **least-squares bound**: covariance of the wheel loads for white noise of the given SNR,
  from the design matrix at the *true* timing at the full sampling rate,
  ``cov = (Aᵀ Σ⁻¹ A)⁻¹`` (loads only, timing known = Cramér–Rao bound of the linear model), and
  the **joint bound** with the axle offsets, ``v0`` and ``a`` unknown as well (Fisher matrix of
  ``[A | J]``, J the Jacobian of the model signal w.r.t. the kinematics at the true loads) —
  the bound of any estimator that takes the timing from the same noisy record;
  standard deviations of the relative wheel loads, the vehicle mass and the CoG x/y;
* Monte Carlo with several seeds of: FDA timing + refinement (the analyzer's default), FDA
  timing without refinement (thesis), true timing without refinement (pure LS noise), true
  timing + refinement.

Run: ``OPENBLAS_NUM_THREADS=1 python bench/bench_wim_noise.py [--seeds 8] [--layouts L5,L7]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from bench_wim import FDA, UNION, loads_of, sim, subset, truth_fda  # noqa: E402

from railrec.analyzers import wim_kernels as K  # noqa: E402
from railrec.analyzers.wim import WIM, chain_sos  # noqa: E402
from railrec.simulate import add_noise  # noqa: E402
from railrec.simulate.layouts import LAYOUTS  # noqa: E402
from railrec.simulate.sensors import noise_std  # noqa: E402


def bounds(w: WIM, p, snr_db: float) -> dict:
    """LS (timing known) and joint (timing unknown) standard deviations at the true timing."""
    prep = w.prepare(p, truth_fda(p))
    kin = K.fit_kinematics(prep["T"], prep["u"], speed_hint=prep["speed"], acceleration_hint=0.0)
    t = prep["t"]
    v_mid = float(kin.speed_at(0.5 * (t[0] + t[-1])))
    basis = w.get_basis(prep["geoms"], prep["track"], prep["direction"], v_mid, prep["gains"],
                        prep.get("shift", 0.0))
    fs = prep["fs"]
    sos = chain_sos(prep["lowpass"], fs, w.config.lowpass_order)
    L = loads_of(p)
    # exact model: unfiltered design and kinematic Jacobian, then the chain filter in time (the
    # filtered basis depends on speed, so d/dv0 and d/da must see the filter act in time)
    dbasis = np.gradient(basis.values, basis.dxi, axis=-1)
    A, J = K.design_and_jacobian(kin, t, prep["u"], basis.xi0, basis.dxi, basis.values, dbasis,
                                 L, True, True)
    n_s0 = len(prep["geoms"])
    A = K.apply_chain_filter(A, n_s0, sos)
    J = K.apply_chain_filter(J, n_s0, sos)
    n_s = len(prep["geoms"])
    sig = np.array([noise_std(x, snr_db) for x in prep["X"]])
    wr = np.repeat(1.0 / sig, len(t))
    n_l = A.shape[1]
    M = K._center(np.hstack([A, J]) * wr[:, None], n_s)  # offsets eliminated, whitened
    out = {}
    n_c = M.shape[1]
    for name, cols in (("ls", np.arange(n_l)), ("joint", np.arange(n_c)),
                       ("joint_a_known", np.arange(n_c - 1))):
        Mm = M[:, cols]
        nrm = np.linalg.norm(Mm, axis=0)
        R = np.linalg.qr(Mm / nrm, mode="r")
        Ri = np.linalg.inv(R)
        C = (Ri @ Ri.T) / np.outer(nrm, nrm)
        C = C[:n_l, :n_l]
        out[name] = derived_std(C, L, kin.axle_positions_m, w.config.contact_distance_m)
    return out


def derived_std(C: np.ndarray, L: np.ndarray, axle_pos: np.ndarray, s: float) -> dict:
    """Std of relative wheel loads (max over wheels), relative mass, CoG x and y (m)."""
    lv = L.ravel()
    rel = np.sqrt(np.diag(C)) / lv
    tot = lv.sum()
    g_mass = np.ones_like(lv) / tot
    x = 0.5 * (axle_pos[0] + axle_pos[-1]) - axle_pos  # from the midpoint, towards axle 1
    n = len(axle_pos)
    X = np.concatenate([x, x])
    xg = float(X @ lv / tot)
    g_x = (X - xg) / tot
    Y = np.concatenate([np.full(n, s / 2), np.full(n, -s / 2)])
    yg = float(Y @ lv / tot)
    g_y = (Y - yg) / tot
    sd = lambda g: float(np.sqrt(g @ C @ g))  # noqa: E731
    return {"wheel": float(rel.max()), "wheel_rms": float(np.sqrt(np.mean(rel**2))), "mass": sd(g_mass),
            "x": sd(g_x), "y": sd(g_y)}


def err(r, p) -> tuple[float, float, float, float, float]:
    """max |relative wheel-load error|, mass error, CoG dx, dy (m), rms relative wheel error."""
    tl = loads_of(p)
    W = np.array([r.estimates["wheel_loads_N/left"], r.estimates["wheel_loads_N/right"]])
    v = r.summary["vehicles"][0]
    tv = p.truth["vehicles"][0]
    e = W / tl - 1
    return (float(np.max(np.abs(e))), v["mass_t"] / tv["mass_t"] - 1,
            v["cog_m"]["x"] - tv["cog_m"]["x"], v["cog_m"]["y"] - tv["cog_m"]["y"],
            float(np.sqrt(np.mean(e**2))))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=6)
    ap.add_argument("--layouts", default="L5,L7,L13")
    ap.add_argument("--speeds", default="10,20,30,40")
    ap.add_argument("--masses", default="20,50")
    ap.add_argument("--fns", default="10,20,40")
    ap.add_argument("--modes", default="fda+ref,fda,truth,truth+ref")
    ap.add_argument("--snr", type=float, default=20.0)
    ap.add_argument("--cache", default=os.path.join(tempfile.gettempdir(), "railrec-bench-wim-cache"))
    args = ap.parse_args(argv)
    layouts = args.layouts.split(",")
    speeds = [float(v) for v in args.speeds.split(",")]
    masses = [float(m) for m in args.masses.split(",")]
    fns = [float(f) for f in args.fns.split(",")]
    modes = args.modes.split(",")
    seeds = list(range(1, args.seeds + 1))
    w_ref = WIM(cache_dir=args.cache)
    w_nor = WIM(cache_dir=args.cache, refine_timing=False)
    print(f"# SNR {args.snr} dB, seeds {seeds}, yb 0.2 m; errors: max over seeds, masses, f_n; "
          "rms over seeds for 'sd'")
    print("# bounds: std of relative wheel load (worst wheel) / mass / CoG x mm, timing known (ls) "
          "and timing unknown (joint)")
    t0 = time.perf_counter()
    table = {}
    for V in speeds:
        for M in masses:
            full = sim(carbody_mass_t=M, speed_mps=V, layout=UNION, yb=0.2)
            for fn in fns:
                for lay in layouts:
                    clean = subset(full, LAYOUTS[lay], fn)
                    b = bounds(w_ref, clean, args.snr)
                    res = {m: [] for m in modes}
                    for sd in seeds:
                        p = add_noise(clean, args.snr, sd)
                        up = None
                        for m in modes:
                            w = w_ref if m.endswith("+ref") else w_nor
                            if m.startswith("fda"):
                                if up is None:
                                    FDA.run_passage(p)
                                    up = p.estimates["fda"]
                                u = up
                            else:
                                u = truth_fda(p)
                            try:
                                res[m].append(err(w.run(p, {"fda": u}), p))
                            except Exception as e:  # reported, not hidden
                                res[m].append((np.nan,) * 5)
                                print(f"  fail {lay} V{V} M{M} fn{fn} seed{sd} {m}: {e}")
                    table[(lay, V, M, fn)] = (b, {m: np.array(v) for m, v in res.items()})
                    r = table[(lay, V, M, fn)][1]
                    cells = " | ".join(
                        f"{m}: {100 * np.nanmax(r[m][:, 0]):5.2f} {100 * np.nanmax(np.abs(r[m][:, 1])):5.2f}"
                        f" {1e3 * np.nanmax(np.abs(r[m][:, 2])):5.1f}" for m in modes)
                    print(f"{lay:>4} V={V:>3.0f} M={M:>2.0f} fn={fn:>2.0f} | bound ls "
                          f"{100 * b['ls']['wheel']:5.3f} {100 * b['ls']['mass']:5.3f} {1e3 * b['ls']['x']:4.1f}"
                          f" joint {100 * b['joint']['wheel']:5.3f} {100 * b['joint']['mass']:5.3f}"
                          f" {1e3 * b['joint']['x']:4.1f} || {cells}   ({time.perf_counter() - t0:.0f} s)",
                          flush=True)
    # summary per layout and speed: max over M, f_n, seeds; and rms/bound ratios
    print("\n# summary per layout and speed: bound std (worst wheel; max over cells); per mode: max over"
          " masses, f_n, seeds of wheel % / |mass| % / |dx| mm, mean of the worst-wheel error %,"
          " and rms of all relative wheel errors over the rms per-wheel bound (1 = efficient)")
    for lay in layouts:
        for V in speeds:
            keys = [k for k in table if k[0] == lay and k[1] == V]
            jb = max(table[k][0]["joint"]["wheel"] for k in keys)
            jm = max(table[k][0]["joint"]["mass"] for k in keys)
            jx = max(table[k][0]["joint"]["x"] for k in keys)
            lb = max(table[k][0]["ls"]["wheel"] for k in keys)
            # efficiency: rms of all relative wheel errors over the rms of the per-wheel bounds
            lrms = np.sqrt(np.mean([table[k][0]["ls"]["wheel_rms"] ** 2 for k in keys]))
            jrms = np.sqrt(np.mean([table[k][0]["joint"]["wheel_rms"] ** 2 for k in keys]))
            parts = []
            for m in modes:
                a = np.concatenate([table[k][1][m] for k in keys])
                parts.append(f"{m}: {100 * np.nanmax(a[:, 0]):5.2f}/{100 * np.nanmax(np.abs(a[:, 1])):5.3f}/"
                             f"{1e3 * np.nanmax(np.abs(a[:, 2])):4.1f} mean {100 * np.nanmean(a[:, 0]):5.2f}"
                             f" rms/ls {np.sqrt(np.nanmean(a[:, 4] ** 2)) / lrms:4.2f}"
                             f" rms/joint {np.sqrt(np.nanmean(a[:, 4] ** 2)) / jrms:4.2f}")
            print(f"{lay:>4} V={V:>3.0f}: bound sd ls {100 * lb:5.3f} joint {100 * jb:5.3f} % "
                  f"(mass {100 * jm:5.3f} %, x {1e3 * jx:4.1f} mm) || " + " | ".join(parts))
    print(f"\ntotal {time.perf_counter() - t0:.0f} s, {len(seeds)} seeds")
    return 0


if __name__ == "__main__":
    sys.exit(main())
