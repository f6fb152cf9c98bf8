"""Summary tables in the thesis' form (speed, crossing times, axle counts) from the result rows."""

from __future__ import annotations

import json
import math
from collections import Counter, defaultdict
from typing import Any, Sequence

import numpy as np

from railrec.campaign.store import Frame, finite_mean
from railrec.campaign.thesis import CROSSING


def speed_tables(f: Frame, analyzer: str, snr: float) -> dict[str, Any]:
    """E_mv (mean over masses of the MC-mean |E_v|) and max E_Mv (with its mass) per layout × speed.

    Also the signed mean (for information) and the number of speed iterations used.
    """
    m = f.mask(analyzer=analyzer, snr_db=snr, phase="speed")
    out: dict[str, Any] = {"E_mv": {}, "E_Mv_max": {}, "E_mv_signed": {}, "n_iter": {},
                           "no_speed": {}, "E_Mv_max_signed": {}}
    if not m.any():
        return out
    lay, spd, mass = f["layout"][m], f["speed_mps"][m], f["mass_t"][m]
    err = f["speed_err_pct"][m].astype(float)
    cells: dict[tuple[str, float], dict[float, list[float]]] = defaultdict(lambda: defaultdict(list))
    for L_, v, M, e in zip(lay, spd, mass, err):
        cells[(L_, float(v))][float(M)].append(e)
    for key, per_mass in cells.items():
        means, signed, n_bad = {}, [], 0
        for M, es in per_mass.items():
            a = np.asarray(es, float)
            n_bad += int(np.sum(~np.isfinite(a)))
            # a passage without a speed estimate counts as 100 % error (it is not silently dropped)
            absd = np.where(np.isfinite(a), np.abs(a), 100.0)
            means[M] = float(absd.mean())
            signed.append(finite_mean(a))
        out["E_mv"][key] = float(np.mean(list(means.values())))
        Mmax = max(means, key=lambda k: means[k])
        out["E_Mv_max"][key] = (means[Mmax], Mmax)
        out["E_Mv_max_signed"][key] = signed[list(means).index(Mmax)]
        out["E_mv_signed"][key] = float(np.nanmean(signed)) if np.any(np.isfinite(signed)) else float("nan")
        out["n_iter"][key] = min(len(v) for v in per_mass.values())
        out["no_speed"][key] = n_bad
    return out


def thesis_time_error(per_axle: Sequence[Sequence[float]]) -> float:
    """Thesis eq. 3.2 + 3.6 for one mass: the Monte Carlo mean of each axle's error, then the
    maximum over the axles (NaN without iterations)."""
    if not per_axle:
        return float("nan")
    return float(np.max(np.mean(np.asarray(per_axle, float), axis=0)))


def time_tables(f: Frame, snr: float) -> dict[str, Any]:
    """Crossing times (of :data:`CROSSING`) per layout × speed, in %.

    ``E_mTimax`` / ``E_MTimax_max`` (with its mass): conservative, the per-passage maximum over
    axles and sensors, then Monte Carlo and mass means. ``E_mTimax_th`` / ``E_MTimax_th_max``:
    the thesis definition on the first sleeper (eq. 3.2 + 3.6, NaN for rows written before
    metrics version 3). Also the worst error in ms and the passages left out (wrong count).

    Signed means beside them (rows of metrics version 4; absent for older rows):
    ``E_mTimax_signed`` / ``E_MTimax_max_signed`` (the signed error of each passage's worst axle
    and sensor, Monte Carlo and mass means; at the mass of ``E_MTimax_max``),
    ``E_mTimax_th_signed`` / ``E_MTimax_th_max_signed`` (per mass the Monte Carlo mean of the
    signed error of the axle the thesis definition picks; mass mean; at the mass of
    ``E_MTimax_th_max``).
    """
    m = f.mask(analyzer=CROSSING, snr_db=snr, phase="speed")
    out: dict[str, Any] = {"E_mTimax": {}, "E_MTimax_max": {}, "ms_max": {}, "excluded": {},
                           "E_mTimax_th": {}, "E_MTimax_th_max": {}}
    cells: dict[tuple[str, float], dict[float, list[tuple[float, float, float]]]] = defaultdict(
        lambda: defaultdict(list))
    firsts: dict[tuple[str, float], dict[float, list[tuple[list[float], list[float] | None]]]] = \
        defaultdict(lambda: defaultdict(list))
    n_m = int(m.sum())
    col = f.cols.get("t_err_first_pct")
    first_vals = col[m] if col is not None else [None] * n_m
    # signed columns (metrics version 4); rows of older units have none (null or missing)
    has_signed = "t_err_max_signed_pct" in f.cols
    col = f.cols.get("t_err_max_signed_pct")
    signed_vals = col[m] if col is not None else [None] * n_m
    col = f.cols.get("t_err_first_signed_pct")
    first_signed = col[m] if col is not None else [None] * n_m
    for L_, v, M, e, ms, fe, sg, fs in zip(f["layout"][m], f["speed_mps"][m], f["mass_t"][m],
                                           f["t_err_max_pct"][m], f["t_err_max_ms"][m], first_vals,
                                           signed_vals, first_signed):
        cells[(L_, float(v))][float(M)].append((float(e), float(ms),
                                                float("nan") if sg is None else float(sg)))
        if fe:
            firsts[(L_, float(v))][float(M)].append((json.loads(fe), json.loads(fs) if fs else None))
    th_signed: dict[tuple[str, float], dict[float, float]] = {}
    for key, per_mass in firsts.items():
        th, ths = {}, {}
        for M, pairs in per_mass.items():
            n_ax = Counter(len(x) for x, _ in pairs).most_common(1)[0][0]
            sel = [(x, s) for x, s in pairs if len(x) == n_ax]
            th[M] = thesis_time_error([x for x, _ in sel])
            ths[M] = thesis_signed_error(sel)
        out["E_mTimax_th"][key] = finite_mean(np.array(list(th.values())))
        Mmax = max(th, key=lambda k: th[k])
        out["E_MTimax_th_max"][key] = (th[Mmax], Mmax)
        th_signed[key] = ths
        if any(math.isfinite(x) for x in ths.values()):
            out.setdefault("E_mTimax_th_signed", {})[key] = finite_mean(np.array(list(ths.values())))
            out.setdefault("E_MTimax_th_max_signed", {})[key] = ths[Mmax]
    for key, per_mass in cells.items():
        means, signed = {}, {}
        worst_ms = 0.0
        excluded = 0
        for M, es in per_mass.items():
            a = np.array([x for x, _, _ in es])
            excluded += int(np.sum(~np.isfinite(a)))
            means[M] = finite_mean(a)
            b = np.array([y for _, y, _ in es])
            worst_ms = max(worst_ms, float(np.nanmax(b)) if np.any(np.isfinite(b)) else float("nan"))
            sg = np.array([z for _, _, z in es])
            # the signed mean over the same passages as the absolute one (else NaN)
            signed[M] = finite_mean(sg) if np.array_equal(np.isfinite(sg), np.isfinite(a)) \
                else float("nan")
        out["E_mTimax"][key] = finite_mean(np.array(list(means.values())))
        fin = {k: v for k, v in means.items() if math.isfinite(v)}
        Mmax = max(fin, key=lambda k: fin[k]) if fin else next(iter(means))
        out["E_MTimax_max"][key] = (means[Mmax], Mmax)
        out["ms_max"][key] = worst_ms
        out["excluded"][key] = excluded
        if has_signed and any(math.isfinite(x) for x in signed.values()):
            out.setdefault("E_mTimax_signed", {})[key] = finite_mean(np.array(list(signed.values())))
            out.setdefault("E_MTimax_max_signed", {})[key] = signed[Mmax]
    return out


def thesis_signed_error(pairs: Sequence[tuple[Sequence[float], Sequence[float] | None]]) -> float:
    """The signed counterpart of :func:`thesis_time_error` for one mass: the Monte Carlo mean of
    the signed errors of the axle whose mean absolute error is the largest (the axle eq. 3.6
    picks). ``pairs``: (absolute, signed) per-axle errors of each passage; NaN when a passage
    has no signed errors (rows of metrics version < 4) or they do not match the absolute ones."""
    if not pairs or any(s is None or len(s) != len(x) for x, s in pairs):
        return float("nan")
    a = np.asarray([x for x, _ in pairs], float)
    s = np.asarray([s for _, s in pairs], float)
    if not np.allclose(np.abs(s), a, rtol=0, atol=1e-8):
        return float("nan")
    return float(np.mean(s[:, int(np.argmax(np.mean(a, axis=0)))]))


def count_tables(f: Frame, analyzer: str, snr: float) -> dict[str, Any]:
    """E_N per layout × speed: worst mass (%), wrong counts and passages in the cell."""
    m = f.mask(analyzer=analyzer, snr_db=snr)
    out: dict[str, Any] = {"E_N_max": {}, "wrong": {}, "n": {}, "per_mass": {}}
    cells: dict[tuple[str, float], dict[float, list[bool]]] = defaultdict(lambda: defaultdict(list))
    for L_, v, M, ok in zip(f["layout"][m], f["speed_mps"][m], f["mass_t"][m], f["count_ok"][m]):
        cells[(L_, float(v))][float(M)].append(bool(ok))
    for key, per_mass in cells.items():
        rates = {M: 100.0 * (1 - np.mean(oks)) for M, oks in per_mass.items()}
        out["E_N_max"][key] = max(rates.values())
        out["wrong"][key] = int(sum(len(o) - sum(o) for o in per_mass.values()))
        out["n"][key] = int(sum(len(o) for o in per_mass.values()))
        out["per_mass"][key] = rates
    return out


# ============================================== thesis method vs ours, same passages
def cell_stats(f: Frame, an: str, snr: float) -> dict[tuple[str, str, float], dict[str, float]]:
    """Per (group, layout, speed): MAE, signed mean, share exactly right, passages without a
    speed and wrong axle counts of one analyzer at one SNR."""
    m = f.mask(analyzer=an, snr_db=snr)
    acc: dict[tuple[str, str, float], list[tuple[float, bool]]] = defaultdict(list)
    for g, L_, v, e, ok in zip(f["group"][m], f["layout"][m], f["speed_mps"][m],
                               f["speed_err_pct"][m].astype(float), f["count_ok"][m]):
        acc[(str(g), str(L_), float(v))].append((float(e), bool(ok)))
    out = {}
    for k, xs in acc.items():
        e = np.array([x for x, _ in xs])
        fin = np.isfinite(e)
        out[k] = {"mae": float(np.mean(np.where(fin, np.abs(e), 100.0))),
                  "signed": float(np.mean(e[fin])) if fin.any() else float("nan"),
                  "exact": float(np.mean(np.abs(e[fin]) < 1e-9)) if fin.any() else float("nan"),
                  "no_speed": int(np.sum(~fin)), "wrong": int(sum(not ok for _, ok in xs)),
                  "n": len(xs)}
    return out
