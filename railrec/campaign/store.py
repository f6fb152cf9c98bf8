"""Result store: the tidy result rows, their Arrow/Parquet form, the collected table and its
columns view.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from railrec.campaign.spec import Campaign
from railrec.campaign.plan import Plan


def atomic_bytes(path: Path, data: bytes) -> None:
    """Write a campaign output crash-safely (temp file, fsync, rename)."""
    # lazy: start-up (mcap.records)
    from railrec.mcapio import atomic_output

    with atomic_output(path) as f:
        f.write(data)


ROW_COLUMNS = ("campaign", "group", "layout", "n_sleepers", "spacing", "length_m", "vehicle",
               "speed_mps", "mass_t", "lowpass_hz", "xb_m", "yb_m", "snr_db", "it", "noise_seed",
               "phase", "analyzer", "status", "error", "time_ms", "speed_est_mps", "speed_err_pct",
               "axle_count", "true_axle_count", "count_ok", "t_err_max_pct", "t_err_max_ms",
               "e_max_pct", "mass_err_pct", "cog_x_err_m", "cog_y_err_m", "wheel_err_pct",
               "t_err_first_pct")


def extra_columns(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """Keys of ``rows`` beyond :data:`ROW_COLUMNS` (a plugin's own metrics), in first-seen
    order."""
    known = set(ROW_COLUMNS)
    extra: dict[str, None] = {}
    for r in rows:
        for k in r:
            if k not in known:
                extra.setdefault(k, None)
    return list(extra)


def column_type(values: Sequence[Any]):
    """The Arrow type of an extra column, from its values: bool, int64, float64 (any float, or
    ints mixed with floats), string (strings; lists and dicts as JSON)."""
    # lazy: start-up (pyarrow)
    import pyarrow as pa

    present = [v for v in values if v is not None]
    if not present:
        return pa.null()  # takes the type of the other units' values when they are collected
    if all(isinstance(v, (bool, np.bool_)) for v in present):
        return pa.bool_()
    if all(isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))
                       for v in present):
        return pa.int64()
    if all(isinstance(v, (int, float, np.integer, np.floating))
                       and not isinstance(v, (bool, np.bool_)) for v in present):
        return pa.float64()
    return pa.string()


def _cell_text(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, str):
        return v
    if isinstance(v, (dict, list, tuple)):
        return json.dumps(v, sort_keys=True, default=str)
    return str(v)


def arrow_table(rows: list[dict[str, Any]]):
    # lazy: start-up (pyarrow)
    import pyarrow as pa

    extra = extra_columns(rows)
    cols: dict[str, list[Any]] = {c: [] for c in (*ROW_COLUMNS, *extra)}
    for r in rows:
        for c in cols:
            cols[c].append(r.get(c))
    types = {"campaign": pa.string(), "group": pa.string(), "layout": pa.string(),
             "vehicle": pa.string(), "phase": pa.string(), "analyzer": pa.string(),
             "status": pa.string(), "error": pa.string(), "wheel_err_pct": pa.string(),
             "t_err_first_pct": pa.string(),
             "n_sleepers": pa.int32(), "spacing": pa.int32(), "it": pa.int32(),
             "noise_seed": pa.int64(), "axle_count": pa.int32(), "true_axle_count": pa.int32(),
             "count_ok": pa.bool_()}
    arrays = {}
    for c in ROW_COLUMNS:
        t = types.get(c, pa.float64())
        vals = cols[c]
        if t == pa.float64():
            vals = [float("nan") if v is None else float(v) for v in vals]
        elif t == pa.string():
            vals = ["" if v is None else str(v) for v in vals]
        arrays[c] = pa.array(vals, type=t)
    for c in extra:  # a plugin's own metrics: typed from their values
        t = column_type(cols[c])
        vals = cols[c]
        if t == pa.float64():
            vals = [float("nan") if v is None else float(v) for v in vals]
        elif t == pa.string():
            vals = [_cell_text(v) for v in vals]
        elif t == pa.int64():
            vals = [None if v is None else int(v) for v in vals]
        elif t == pa.bool_():
            vals = [None if v is None else bool(v) for v in vals]
        arrays[c] = pa.array(vals, type=t)
    return pa.table(arrays)


#: group axes written to campaign.json only for groups that use them (older files unchanged)
_ROBUST_AXES = ("faults", "accelerations_mps2", "profiles")


def campaign_json(c: Campaign) -> dict[str, Any]:
    return {"name": c.name, "description": c.description, "seed": c.seed, "chunk": c.chunk,
            "settings": c.settings, "source": c.source,
            "groups": [{**{k: v for k, v in dataclasses.asdict(g).items() if k != "layouts"
                           and (g.robust or k not in _ROBUST_AXES)},
                        "layouts": {lay.name: list(lay.sleepers) for lay in g.layouts}}
                       for g in c.groups]}


def collect(plan: Plan, out: Path):
    """Concatenate the finished units of this plan into ``results.parquet`` and ``results.csv``."""
    # lazy: start-up (pyarrow)
    import pyarrow as pa
    import pyarrow.csv as pcsv
    import pyarrow.parquet as pq

    tables = []
    for u in plan.units:
        p = out / "cache" / "units" / f"{u.key}.parquet"
        if p.exists():
            tables.append(pq.read_table(p))
    # units finished by an older metrics version lack newer columns: filled with nulls
    # a plugin metric typed int in one unit and float in another: unified to float
    try:
        table = (pa.concat_tables(tables, promote_options="default") if tables
                 else arrow_table([]))
    except (pa.ArrowInvalid, pa.ArrowTypeError):
        table = pa.concat_tables(tables, promote_options="permissive")
    buf = io.BytesIO()
    pq.write_table(table, buf, compression="zstd")
    atomic_bytes(out / "results.parquet", buf.getvalue())
    buf = io.BytesIO()
    pcsv.write_csv(table, buf)
    atomic_bytes(out / "results.csv", buf.getvalue())
    return table


# ================================================================ summaries
class Frame:
    """Minimal column store over the tidy results (numpy arrays by column)."""

    def __init__(self, table: Any):
        self.cols = {name: np.asarray(table.column(name).to_numpy(zero_copy_only=False))
                     for name in table.column_names}
        self.n = table.num_rows

    def __getitem__(self, k: str) -> np.ndarray:
        return self.cols[k]

    def mask(self, **eq: Any) -> np.ndarray:
        m = np.ones(self.n, bool)
        for k, v in eq.items():
            col = self.cols[k]
            if v is None:
                m &= np.isnan(col.astype(float))
            elif isinstance(v, (list, tuple, set)):
                m &= np.isin(col, list(v))
            else:
                m &= col == v
        return m

    def unique(self, k: str, m: np.ndarray | None = None) -> list[Any]:
        col = self.cols[k] if m is None else self.cols[k][m]
        vals = list(dict.fromkeys(col.tolist()))
        try:
            return sorted(vals, key=lambda x: (isinstance(x, float) and math.isnan(x), x))
        except TypeError:
            return vals


def layout_sort_key(name: str) -> tuple[int, str]:
    return (int(name[1:]), "") if name.startswith("L") and name[1:].isdigit() else (999, name)


def finite_mean(x: np.ndarray) -> float:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else float("nan")


def _cell_of(k: Any) -> tuple[str, float]:
    return str(k[0]), float(k[1])


def read_bounds_csv(path: Path) -> dict[tuple[str, float], dict[str, dict[str, float]]]:
    """Cell bounds written by ``bench/bench_bounds.py`` (``tables/bounds.csv``): columns
    ``layout, speed_mps`` and ``<metric>_mean`` / ``<metric>_max`` (metric e.g. ``speed_8``)."""
    out: dict[tuple[str, float], dict[str, dict[str, float]]] = {}
    with open(path, newline="", encoding="utf-8") as fh:
        for r in csv.DictReader(fh):
            d = out.setdefault((r["layout"], float(r["speed_mps"])), {"mean": {}, "max": {}})
            for k, val in r.items():
                for agg in ("mean", "max"):
                    if k.endswith("_" + agg) and val not in ("", None):
                        d[agg][k[: -len(agg) - 1]] = float(val)
    return out


def write_bounds_csv(path: Path, bounds: Mapping[tuple[str, float], Mapping[str, Mapping[str, float]]]
                     ) -> None:
    metrics = sorted({m for b in bounds.values() for m in b.get("mean", {})})
    fh = io.StringIO(newline="")
    w = csv.writer(fh)
    w.writerow(["layout", "speed_mps"] + [f"{m}_{agg}" for m in metrics for agg in ("mean", "max")])
    for cell in sorted(bounds, key=lambda c: (layout_sort_key(c[0]), c[1])):
        b = bounds[cell]
        w.writerow([cell[0], f"{cell[1]:g}"] + [
            "" if m not in b.get(agg, {}) else f"{b[agg][m]:.6g}"
            for m in metrics for agg in ("mean", "max")])
    atomic_bytes(Path(path), fh.getvalue().encode("utf-8"))


# ====================================================== reports from their tables
def _f(x: str) -> float:
    return float(x) if x not in ("", None) else float("nan")


def speed_tables_from_csv(path: Path) -> dict[str, Any]:
    """:func:`speed_tables`' dict read back from a ``tables/speed_<an>_snr<S>.csv`` file (the
    signed mean of the worst mass only from files that have its column, ``E_Mv_max_signed_pct``)."""
    out: dict[str, Any] = {"E_mv": {}, "E_Mv_max": {}, "E_mv_signed": {}, "n_iter": {},
                           "no_speed": {}, "E_Mv_max_signed": {}}
    with open(path, newline="", encoding="utf-8") as fh:
        for r in csv.DictReader(fh):
            k = (r["layout"], float(r["speed_mps"]))
            out["E_mv"][k] = _f(r["E_mv_pct"])
            out["E_Mv_max"][k] = (_f(r["E_Mv_max_pct"]), _f(r["E_Mv_max_mass_t"]))
            out["E_mv_signed"][k] = _f(r["E_mv_signed_pct"])
            out["n_iter"][k] = int(float(r["n_iter"]))
            out["no_speed"][k] = int(float(r["no_speed"]))
            if r.get("E_Mv_max_signed_pct"):
                out["E_Mv_max_signed"][k] = _f(r["E_Mv_max_signed_pct"])
    return out


#: the signed crossing-time means of :func:`railrec.campaign.tables.time_tables` (metrics
#: version 4) and their columns in ``tables/crossing_times_<analyzer>_snr<S>.csv`` (after the
#: older columns; absent in tables of older runs)
SIGNED_TIME_COLUMNS = {"E_mTimax_signed": "E_mTimax_signed_pct",
                       "E_MTimax_max_signed": "E_MTimax_max_signed_pct",
                       "E_mTimax_th_signed": "E_mTimax_thesis_signed_pct",
                       "E_MTimax_th_max_signed": "E_MTimax_thesis_max_signed_pct"}


def time_tables_from_csv(path: Path) -> dict[str, Any]:
    """:func:`time_tables`' dict read back from ``tables/crossing_times_<analyzer>_snr<S>.csv``."""
    out: dict[str, Any] = {"E_mTimax": {}, "E_MTimax_max": {}, "ms_max": {}, "excluded": {},
                           "E_mTimax_th": {}, "E_MTimax_th_max": {}}
    with open(path, newline="", encoding="utf-8") as fh:
        for r in csv.DictReader(fh):
            k = (r["layout"], float(r["speed_mps"]))
            out["E_mTimax"][k] = _f(r["E_mTimax_pct"])
            out["E_MTimax_max"][k] = (_f(r["E_MTimax_max_pct"]), _f(r["mass_t"]))
            out["ms_max"][k] = _f(r["max_abs_ms"])
            out["excluded"][k] = int(float(r["excluded_wrong_count"] or 0))
            if r.get("E_mTimax_thesis_pct"):
                out["E_mTimax_th"][k] = _f(r["E_mTimax_thesis_pct"])
                out["E_MTimax_th_max"][k] = (_f(r["E_MTimax_thesis_max_pct"]), _f(r["thesis_mass_t"]))
            for key, name in SIGNED_TIME_COLUMNS.items():
                if r.get(name):
                    out.setdefault(key, {})[k] = _f(r[name])
    return out


class Frame_view(Frame):
    """A row subset of a :class:`Frame`."""

    def __init__(self, f: Frame, m: np.ndarray):  # noqa: D107 - trivial
        self.cols = {k: v[m] for k, v in f.cols.items()}
        self.n = int(np.sum(m))
