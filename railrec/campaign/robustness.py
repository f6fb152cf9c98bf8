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
  speed, mass, f_n, CoG, SNR); likewise WIM's e_max;
- the share of verdicts ``degraded``, ``uncertain``, ``failed``;
- how often the faulty sensor was named (its use is not ``used``).
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

#: the cell of a row: what a healthy reference passage must share with it
CELL_COLUMNS = ("layout", "speed_mps", "mass_t", "lowpass_hz", "xb_m", "yb_m", "snr_db")
VERDICT_SHARES = ("degraded", "uncertain", "failed")
HEADER = ["condition", "analyzer", "passages", "wrong_counts", "wrong_flagged",
          "speed_err_vs_healthy", "wim_err_vs_healthy", "degraded_pct", "uncertain_pct",
          "failed_pct", "sensor_named_pct", "healthy_flagged_pct"]


def is_robust(f: Any) -> bool:
    """True when the frame has robustness rows."""
    return "fault" in f.cols and any(isinstance(x, str) and x for x in f["fault"].tolist())


def _text(col: np.ndarray) -> list[str]:
    return ["" if x is None or (isinstance(x, float) and math.isnan(x)) else str(x)
            for x in col.tolist()]


def _num(col: np.ndarray) -> np.ndarray:
    return np.array([np.nan if x is None else float(x) for x in col.tolist()], dtype=float)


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
    wim = np.abs(_num(f["e_max_pct"]))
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
            rows.append([c, a, len(idx), len(wrong) if counted else float("nan"),
                         flagged if counted else float("nan"), ratio(speed), ratio(wim), *shares,
                         100.0 * float(np.mean(nm)) if nm else float("nan"),
                         h_flag if c == "healthy" else float("nan")])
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
             "are flagged (verdict not `ok`), mean |speed error| and WIM e_max relative to the "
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
            "WIM e_max ÷ healthy", "degraded %", "uncertain %", "failed %", "sensor named %",
            "healthy flagged %"]
    body = []
    for r in rows:
        wrong = "–" if not isinstance(r[3], int) else f"{r[3]} ({r[4]})"
        body.append([f"`{r[0]}`", r[1], str(r[2]), wrong, _cell(r[5]), _cell(r[6]),
                     _cell(r[7], 1), _cell(r[8], 1), _cell(r[9], 1), _cell(r[10], 1),
                     _cell(r[11], 2)])
    lines.append(md_table(head, body))
    return "\n".join(lines) + "\n"
