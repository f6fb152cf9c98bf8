"""The robustness section of a campaign report (issue #15): faulty sensors and vehicle profiles.

Rows of robust groups (a ``faults``, ``accelerations_mps2`` or ``profiles`` axis) carry the
columns ``fault`` (``none`` or the fault specs), ``acceleration_mps2``, ``profile`` and, from
each analyzer's ``summary["quality"]`` (SPEC.md "Signal quality"; missing = ``ok``),
``verdict``, ``flagged`` (verdict is not ``ok``), ``reasons`` and ``sensor_named`` (the health
stage did not use the faulty sensor as it was). Per condition (a fault spec, an acceleration,
a profile) and analyzer this module tabulates:

- wrong axle counts and how many of them are flagged (an unflagged wrong count is the failure
  that matters);
- the speed error relative to healthy: mean |speed error| of the condition's passages over the
  mean of the healthy passages (fault ``none``, constant speed) of the same cells (layout,
  speed, mass, f_n, CoG, SNR); likewise the weighing analyzer's e_max;
- the share of verdicts ``degraded``, ``uncertain``, ``failed``;
- how often the faulty sensor was named (its use is not ``used``);
- per-axle speeds (an analyzer whose summary has ``axle_speeds_mps``): the share of
  passages whose every axle's estimated speed is within 2 % of the true speed of that axle over
  the middle of the layout (:func:`true_axle_speeds`), and the p95 and maximum over passages of
  the worst axle's error (:func:`axle_speed_columns` makes the per-passage columns).
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import numpy as np

from railrec.campaign.thesis import WEIGHING, WEIGHING_LABEL

#: the cell of a row: what a healthy reference passage must share with it
CELL_COLUMNS = ("layout", "speed_mps", "mass_t", "lowpass_hz", "xb_m", "yb_m", "snr_db")
VERDICT_SHARES = ("degraded", "uncertain", "failed")
HEADER = ["condition", "analyzer", "passages", "wrong_counts", "wrong_flagged",
          "speed_err_vs_healthy", f"{WEIGHING}_err_vs_healthy", "degraded_pct", "uncertain_pct",
          "failed_pct", "sensor_named_pct", "healthy_flagged_pct",
          "axle_speed_passages", "axle_speed_within_2pct_pct", "axle_speed_err_p95_pct",
          "axle_speed_err_max_pct", "axle_speeds_stood"]
#: the per-axle speed target of issue #15: every axle within this of its true speed (%)
AXLE_SPEED_TOL_PCT = 2.0
#: the per-passage columns of :func:`axle_speed_columns`
AXLE_SPEED_COLUMNS = ("axle_speed_err_max_pct", "axle_speed_within_2pct", "axle_speeds_compared",
                      "axle_speeds_missing", "axle_speeds_stood")


def is_robust(f: Any) -> bool:
    """True when the frame has robustness rows."""
    return "fault" in f.cols and any(isinstance(x, str) and x for x in f["fault"].tolist())


def _text(col: np.ndarray) -> list[str]:
    return ["" if x is None or (isinstance(x, float) and math.isnan(x)) else str(x)
            for x in col.tolist()]


def _num(col: np.ndarray) -> np.ndarray:
    return np.array([np.nan if x is None else float(x) for x in col.tolist()], dtype=float)


def true_axle_speeds(truth: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray] | None:
    """The true speed (m/s) of every axle when it is over the middle of the layout (the point
    halfway between the outermost sensors: the quantity per-axle speed estimates estimate) and
    which axles stood between the outermost sensors; None when the truth does not tell.

    Passages with a speed profile carry both (``axle_speeds_mps``,
    ``axle_stopped_on_layout``). Otherwise the speed is ``v(t) = speed_mps +
    acceleration_mps2 · t`` (s from the record start, the simulator's kinematics): from an axle's
    first and last sensor crossing ``t_in``, ``t_out`` (``axle_times_s``), its speed at the
    middle of the layout is ``sqrt((v(t_in)² + v(t_out)²) / 2)`` (``v² = v0² + 2 a s``), exactly
    ``speed_mps`` at constant speed; no axle stands."""
    n = truth.get("axle_count")
    if "axle_speeds_mps" in truth:
        v = np.array([np.nan if x is None else float(x) for x in truth["axle_speeds_mps"]])
        st = truth.get("axle_stopped_on_layout") or [False] * len(v)
        return v, np.asarray(st, dtype=bool)
    v0, a = truth.get("speed_mps"), float(truth.get("acceleration_mps2") or 0.0)
    if v0 is None or n is None:
        return None
    v0, n = float(v0), int(n)
    stood = np.zeros(n, dtype=bool)
    if a == 0.0:
        return np.full(n, v0), stood
    times = truth.get("axle_times_s") or {}
    tt = np.array([[np.nan if x is None else float(x) for x in col] for col in times.values()
                   if len(col) == n], dtype=float).reshape(-1, n)
    if not tt.size:
        return None
    with np.errstate(invalid="ignore"):
        t_in, t_out = np.nanmin(tt, axis=0), np.nanmax(tt, axis=0)
    v_in, v_out = v0 + a * t_in, v0 + a * t_out
    return np.sqrt(0.5 * (v_in ** 2 + v_out ** 2)), stood


def axle_speed_columns(summary: Mapping[str, Any] | None,
                       truth: Mapping[str, Any]) -> dict[str, Any]:
    """Per-axle speed columns of one analyzer's robust row (:data:`AXLE_SPEED_COLUMNS`); {}
    when the summary has no ``axle_speeds_mps`` (the analyzer does not estimate them).

    ``axle_speed_err_max_pct``: max over the compared axles of |v̂ − v|/v in % (NaN when none
    is compared: another axle count, or no truth); ``axle_speed_within_2pct``: every axle that
    did not stand on the layout has an estimate within :data:`AXLE_SPEED_TOL_PCT` (None when
    the counts differ: the wrong count is the failure, counted elsewhere); axles standing
    between the outermost sensors (stop-and-go) are left out and counted in
    ``axle_speeds_stood``; axles without an estimate in ``axle_speeds_missing`` (they fail the
    2 % test)."""
    est = (summary or {}).get("axle_speeds_mps") if summary is not None else None
    if not isinstance(est, (list, tuple)):
        return {}
    out: dict[str, Any] = {"axle_speed_err_max_pct": float("nan"),
                           "axle_speed_within_2pct": None, "axle_speeds_compared": 0,
                           "axle_speeds_missing": 0, "axle_speeds_stood": 0}
    true = true_axle_speeds(truth)
    if true is None or len(est) != len(true[0]):
        return out
    v, stood = true
    e = np.array([np.nan if x is None else float(x) for x in est], dtype=float)
    use = ~stood & np.isfinite(v) & (v > 0)
    have = use & np.isfinite(e)
    err = 100.0 * np.abs(e[have] - v[have]) / v[have]
    missing = int(np.sum(use & ~np.isfinite(e)))
    out.update(axle_speeds_compared=int(have.sum()), axle_speeds_missing=missing,
               axle_speeds_stood=int(stood.sum()))
    if err.size:
        out["axle_speed_err_max_pct"] = float(err.max())
    if use.any():
        out["axle_speed_within_2pct"] = bool(missing == 0
                                             and np.all(err <= AXLE_SPEED_TOL_PCT))
    return out


def conditions(f: Any) -> list[str]:
    """The condition label of every row: the fault spec, ``accel ±a m/s²``, ``profile P``, or
    ``healthy`` (fault none at constant speed); "" for rows of non-robust groups."""
    fault = _text(f["fault"])
    acc = _num(f["acceleration_mps2"]) if "acceleration_mps2" in f.cols else np.zeros(f.n)
    prof = _text(f["profile"]) if "profile" in f.cols else [""] * f.n
    out = []
    for fl, a, p in zip(fault, acc, prof):
        if not fl:
            out.append("")
            continue
        parts = [] if fl == "none" else [fl]
        if np.isfinite(a) and a != 0:
            parts.append(f"accel {a:+g} m/s²")
        if p:
            parts.append(f"profile {p}")
        out.append(" + ".join(parts) if parts else "healthy")
    return out


def _cells(f: Any, idx: np.ndarray) -> list[tuple[Any, ...]]:
    cols = [f[c] for c in CELL_COLUMNS]
    return [tuple(str(c[i]) for c in cols) for i in idx]


def robustness_rows(f: Any) -> list[list[Any]]:
    """One row per condition and analyzer (:data:`HEADER`), healthy first, then in the order
    of the grid."""
    cond = np.array(conditions(f), dtype=object)
    an = np.array(_text(f["analyzer"]), dtype=object)
    verdict = np.array(_text(f["verdict"]) if "verdict" in f.cols else ["ok"] * f.n, dtype=object)
    verdict[verdict == ""] = "ok"
    count_ok = f["count_ok"].tolist()
    named = f["sensor_named"].tolist() if "sensor_named" in f.cols else [None] * f.n
    speed = np.abs(_num(f["speed_err_pct"]))
    weighing = np.abs(_num(f["e_max_pct"]))
    ax_in = f["axle_speed_within_2pct"].tolist() if "axle_speed_within_2pct" in f.cols \
        else [None] * f.n
    ax_err = _num(f["axle_speed_err_max_pct"]) if "axle_speed_err_max_pct" in f.cols \
        else np.full(f.n, np.nan)
    ax_stood = _num(f["axle_speeds_stood"]) if "axle_speeds_stood" in f.cols \
        else np.full(f.n, np.nan)
    order = list(dict.fromkeys(c for c in cond.tolist() if c))
    if "healthy" in order:
        order.remove("healthy")
        order.insert(0, "healthy")
    rows = []
    for a in dict.fromkeys(an.tolist()):
        healthy = np.flatnonzero((cond == "healthy") & (an == a))
        h_cells: dict[tuple[Any, ...], list[int]] = {}
        for i, c in zip(healthy, _cells(f, healthy)):
            h_cells.setdefault(c, []).append(int(i))
        h_flag = float(np.mean(verdict[healthy] != "ok")) * 100 if len(healthy) else float("nan")
        for c in order:
            idx = np.flatnonzero((cond == c) & (an == a))
            if not len(idx):
                continue
            counted = [i for i in idx if count_ok[i] is not None]
            wrong = [i for i in counted if not count_ok[i]]
            flagged = sum(1 for i in wrong if verdict[i] != "ok")
            ref = sorted({j for cell in _cells(f, idx) for j in h_cells.get(cell, [])})

            def ratio(x: np.ndarray) -> float:
                own = x[idx][np.isfinite(x[idx])]
                base = x[ref][np.isfinite(x[ref])] if ref else np.array([])
                if not len(own) or not len(base) or float(np.mean(base)) == 0:
                    return float("nan")
                return float(np.mean(own) / np.mean(base))

            shares = [100.0 * float(np.mean(verdict[idx] == v)) for v in VERDICT_SHARES]
            nm = [named[i] for i in idx if named[i] is not None]
            within = [bool(ax_in[i]) for i in idx if isinstance(ax_in[i], (bool, np.bool_))]
            errs = ax_err[idx][np.isfinite(ax_err[idx])]
            stood = ax_stood[idx][np.isfinite(ax_stood[idx])]
            rows.append([c, a, len(idx), len(wrong) if counted else float("nan"),
                         flagged if counted else float("nan"), ratio(speed), ratio(weighing), *shares,
                         100.0 * float(np.mean(nm)) if nm else float("nan"),
                         h_flag if c == "healthy" else float("nan"),
                         len(within), 100.0 * float(np.mean(within)) if within else float("nan"),
                         float(np.percentile(errs, 95)) if errs.size else float("nan"),
                         float(errs.max()) if errs.size else float("nan"),
                         int(stood.sum()) if stood.size else float("nan")])
    return rows


def _cell(x: Any, nd: int = 2) -> str:
    if isinstance(x, float):
        return "–" if not math.isfinite(x) else f"{x:.{nd}f}"
    return str(x)


def robustness_section(rows: Sequence[Sequence[Any]], md_table: Any) -> str:
    """The Markdown section of :func:`robustness_rows`."""
    lines = ["## Robustness: faulty sensors and vehicle profiles (issue #15)", "",
             "Per condition (an injected sensor fault, `railrec.simulate.faults`, after the "
             "noise; or a vehicle profile) and analyzer: wrong axle counts and how many of them "
             f"are flagged (verdict not `ok`), mean |speed error| and {WEIGHING_LABEL} e_max relative to the "
             "healthy passages of the same cells (1.00 = as good as healthy), the share of "
             "verdicts, and how often the health stage named the faulty sensor (its use is "
             "not `used`). `healthy`: fault none at constant speed; its last column is the "
             "share of healthy passages marked worse than `ok` (false alarms). A missing "
             "quality section counts as `ok`.", ""]
    unflagged = sum(int(r[3]) - int(r[4]) for r in rows
                    if isinstance(r[3], int) and isinstance(r[4], int))
    lines.append(f"Unflagged wrong axle counts over the grid: **{unflagged}**.")
    lines.append("")
    head = ["condition", "analyzer", "passages", "wrong counts (flagged)", "speed err ÷ healthy",
            f"{WEIGHING_LABEL} e_max ÷ healthy", "degraded %", "uncertain %", "failed %", "sensor named %",
            "healthy flagged %"]
    body = []
    for r in rows:
        wrong = "–" if not isinstance(r[3], int) else f"{r[3]} ({r[4]})"
        body.append([f"`{r[0]}`", r[1], str(r[2]), wrong, _cell(r[5]), _cell(r[6]),
                     _cell(r[7], 1), _cell(r[8], 1), _cell(r[9], 1), _cell(r[10], 1),
                     _cell(r[11], 2)])
    lines.append(md_table(head, body))
    ax = [r for r in rows if len(r) > 12 and isinstance(r[12], int) and r[12] > 0]
    if ax:
        lines += ["", "### Per-axle speeds", "",
                  "Analyzers that estimate each axle's speed (`axle_speeds_mps`): per condition, "
                  "the passages with the true axle count, the share of them in which every axle's "
                  f"speed is within {AXLE_SPEED_TOL_PCT:g} % of the true speed of that axle over "
                  "the middle of the layout (an axle without an estimate fails), and the p95 "
                  "and maximum over these passages of the worst axle's error. Axles that stood "
                  "between the outermost sensors (stop-and-go) are left out and counted.", ""]
        head2 = ["condition", "analyzer", "passages (right count)",
                 f"every axle ≤ {AXLE_SPEED_TOL_PCT:g} % (%)", "worst axle err p95 %",
                 "worst axle err max %", "axles stood (left out)"]
        lines.append(md_table(head2, [[f"`{r[0]}`", r[1], str(r[12]), _cell(r[13], 1),
                                       _cell(r[14], 2), _cell(r[15], 2), _cell(r[16], 0)]
                                      for r in ax]))
    return "\n".join(lines) + "\n"
