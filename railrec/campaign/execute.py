"""Execution: worker state, simulations into the cache, units of analysis work, the pools and the
wall-time estimate.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence
import warnings

from railrec.analysis import run_analyzer
from railrec.errors import PassageFormatError, RailrecError
from railrec.log import logger
from railrec.npzpassage import load_npz, save_npz
from railrec.campaign.spec import CampaignError
from railrec.campaign.plan import Plan, SimTask, Unit, stable_seed, unit_size
from railrec.campaign.store import arrow_table, atomic_bytes
from railrec.campaign.robustness import axle_speed_columns
from railrec.analysis import Pipeline
from railrec.simulate.faults import apply_faults
from railrec.simulate.faults import parse_fault


# ================================================================= execution
WORKER: dict[str, Any] = {}


def default_backend() -> tuple[Callable[..., Any], Callable[..., Any]]:
    # lazy: start-up (railrec.simulate loads these names' modules on first use)
    from railrec.simulate import add_noise, simulate

    return simulate, add_noise


def init_worker(names: Sequence[str], settings: Mapping[str, Mapping[str, Any]],
                 backend: tuple[Callable[..., Any], Callable[..., Any]] | None = None) -> None:
    """Build the analyzers once per worker process."""
    warnings.filterwarnings("ignore")

    pipe = Pipeline(list(names), settings) if names else None
    WORKER["pipe"] = pipe
    WORKER["backend"] = backend
    WORKER["clean"] = (None, None)


def _backend() -> tuple[Callable[..., Any], Callable[..., Any]]:
    b = WORKER.get("backend")
    return b if b is not None else default_backend()


def run_sim(sim: SimTask, cache: str) -> tuple[str, float, str | None]:
    """Simulate one noise-free passage into the cache; returns (key, seconds, error)."""
    path = Path(cache) / f"{sim.key}.npz"
    if path.exists():
        return sim.key, 0.0, None
    t0 = time.perf_counter()
    simulate, _ = _backend()
    try:
        p = simulate(**sim.kwargs())
    except RailrecError as err:
        return sim.key, time.perf_counter() - t0, str(err)
    except Exception as err:  # a simulator bug must not stop the campaign
        return sim.key, time.perf_counter() - t0, f"{type(err).__name__}: {err}"
    save_npz(p, path)
    return sim.key, time.perf_counter() - t0, None


def load_clean(sim: SimTask, cache: str) -> Any:
    """The cached noise-free passage of ``sim``. The cache is data (``.npz``, no pickle),
    validated on load; a damaged or tampered file is simulated again."""
    key, p = WORKER.get("clean", (None, None))
    if key == sim.key:
        return p
    path = Path(cache) / f"{sim.key}.npz"
    try:
        p = load_npz(path)
    except PassageFormatError as err:
        logger.warning("campaign cache: %s; simulating it again", err)
        with contextlib.suppress(OSError):
            path.unlink()
        _, _, error = run_sim(sim, cache)
        if error is not None:
            raise CampaignError(f"cannot re-simulate a damaged cache entry: {error}", path)
        p = load_npz(path)
    WORKER["clean"] = (sim.key, p)
    return p


def count_columns(analyzer: Any) -> tuple[str, ...]:
    """The metric columns ``analyzer`` keeps in count-only iterations (the contract's
    ``campaign_count_columns``; empty: it is not run there)."""
    return tuple(getattr(type(analyzer), "campaign_count_columns", ()) or ())


def analyze_iteration(analyzers: Mapping[str, Any], order: Sequence[str], noisy: Any,
                      truth: Mapping[str, Any], count_only: bool,
                      faulty: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """Run the analyzers on one noisy passage; one metrics dict per analyzer (no base columns).

    The metrics are each analyzer's ``campaign_metrics(summary, estimates, truth)`` (plugin
    contract); in count-only iterations only the analyzers with ``campaign_count_columns`` run
    and only those columns are kept. With ``faulty`` (the ids of the sensors with injected
    faults; ``[]``: a healthy passage of a robustness grid) every row also gets the
    :func:`quality_columns`."""
    results: dict[str, Any] = {}
    rows = []
    for name in order:
        a = analyzers[name]
        keep = count_columns(a)
        if count_only and not keep:
            continue
        row: dict[str, Any] = {"analyzer": name, "phase": "count" if count_only else "speed",
                               "status": "ok", "error": ""}
        missing = [r for r in a.requires if r not in results]
        if missing:
            row.update(status="failed", error=f"needs {', '.join(missing)} (failed)")
            if faulty is not None:
                row.update(quality_columns(None, faulty))
            rows.append(row)
            continue
        upstream = {r: results[r].stored() for r in a.requires}
        t0 = time.perf_counter()
        try:
            res = run_analyzer(a, noisy, upstream)
        except Exception as err:  # record, never stop the campaign
            row.update(status="failed", error=f"{type(err).__name__}: {err}"[:300],
                       time_ms=1e3 * (time.perf_counter() - t0))
            if faulty is not None:
                row.update(quality_columns(None, faulty))
            rows.append(row)
            continue
        row["time_ms"] = 1e3 * (time.perf_counter() - t0)
        results[name] = res
        stored = res.stored()
        try:
            metrics = type(a).campaign_metrics(res.summary, stored, truth)
        except Exception as err:  # a plugin's metric bug: recorded in its row
            row.update(status="failed", error=f"campaign_metrics: {type(err).__name__}: {err}"[:300])
            metrics = {}
        if count_only:
            metrics = {k: v for k, v in metrics.items() if k in keep}
        row.update(metrics)
        if faulty is not None:
            row.update(quality_columns(res.summary, faulty))
            if not count_only:  # per-axle speeds against the truth (robustness.py)
                row.update(axle_speed_columns(res.summary, truth))
        rows.append(row)
    return rows


def _unit_rows(unit: Unit, campaign: str, cache: str) -> list[dict[str, Any]]:
    pipe = WORKER["pipe"]
    order = [n for n in pipe.order]
    clean = load_clean(unit.sim, cache)
    truth = clean.truth or {}
    _, add_noise = _backend()
    lay = unit.sim.layout
    base = {"campaign": campaign, "group": unit.group, "layout": lay.name,
            "n_sleepers": lay.n_sleepers, "spacing": -1 if lay.spacing is None else lay.spacing,
            "length_m": lay.length_m, "vehicle": unit.sim.train or unit.sim.vehicle,
            "speed_mps": unit.sim.speed_mps,
            "mass_t": float("nan") if unit.sim.mass_t is None else unit.sim.mass_t,
            "lowpass_hz": float("nan") if unit.sim.lowpass_hz is None else unit.sim.lowpass_hz,
            "xb_m": unit.sim.xb, "yb_m": unit.sim.yb,
            "snr_db": float("nan") if unit.snr_db is None else unit.snr_db}
    wanted = set(unit.analyzers)
    analyzers = pipe.analyzers
    # requested analyzers plus their requirements, in dependency order
    need = set()
    for n in order:
        if n in wanted or any(n in analyzers[w].requires for w in wanted if w in analyzers):
            need.add(n)
    order = [n for n in order if n in need]
    faulty: list[str] | None = None
    faults: list[str] = []
    if unit.robust:
        base.update(fault=fault_label(unit.faults), acceleration_mps2=unit.sim.acceleration_mps2,
                    profile=unit.sim.profile or "")
        faults, faulty = resolve_faults(unit.faults, [s.sensor.id for s in clean.signals])
    rows = []
    for it in range(unit.it0, unit.it1):
        if unit.snr_db is None:
            seed = 0
            noisy = clean
        else:
            seed = stable_seed(unit.sim.key, unit.snr_db, it) % (2**31 - 1)
            noisy = add_noise(clean, unit.snr_db, seed)
        if faults:  # after the noise, as in the sensor chain (railrec.simulate.faults)

            noisy = apply_faults(noisy, faults, seed)
        count_only = it >= unit.speed_iterations
        for r in analyze_iteration(analyzers, order, noisy, truth, count_only, faulty):
            rows.append({**base, "it": it, "noise_seed": seed, **r})
    return rows


def fault_label(faults: Sequence[str]) -> str:
    """The ``fault`` column of a robust row: ``none`` or the specs joined by `` + ``."""
    return " + ".join(faults) if faults else "none"


def resolve_faults(faults: Sequence[str], sensor_ids: Sequence[str]) -> tuple[list[str], list[str]]:
    """Fault specs with ``S<n>`` (the n-th sensor of the layout, 1-based) replaced by the
    sensor's id, and the ids of the faulty sensors."""
    out, ids = [], []
    for spec in faults:
        kind, sensor, *rest = spec.split(":", 2)
        sensor = sensor.strip()
        if sensor not in sensor_ids and re.fullmatch(r"[Ss]\d+", sensor):
            n = int(sensor[1:])
            if not 1 <= n <= len(sensor_ids):
                raise CampaignError(f"fault {spec!r}: the layout has {len(sensor_ids)} sensors")
            sensor = sensor_ids[n - 1]
        resolved = ":".join([kind, sensor, *rest])
        out.append(resolved)
        ids.append(parse_fault(resolved).sensor)
    return out, ids


def quality_columns(summary: Mapping[str, Any] | None, faulty: Sequence[str]) -> dict[str, Any]:
    """The robustness columns of one analyzer's row from its ``summary["quality"]`` (SPEC.md
    "Signal quality"; a missing quality counts as ``ok``): ``verdict``, ``flagged`` (verdict is
    not ``ok``), ``reasons`` (JSON list) and, with faulty sensors, ``sensor_named`` (every
    faulty sensor's use is not ``used``)."""
    q = (summary or {}).get("quality") if summary is not None else None
    q = q if isinstance(q, Mapping) else {}
    verdict = str(q.get("verdict") or ("failed" if summary is None else "ok"))
    sensors = q.get("sensors") if isinstance(q.get("sensors"), Mapping) else {}
    named = None
    if faulty:
        named = all(isinstance(sensors.get(sid), Mapping)
                    and sensors[sid].get("use", "used") != "used" for sid in faulty)
    return {"verdict": verdict, "flagged": verdict != "ok",
            "reasons": json.dumps(list(q.get("reasons") or [])), "sensor_named": named}


def run_unit(unit: Unit, campaign: str, cache: str, out_dir: str) -> tuple[str, float, int]:
    # lazy: start-up (pyarrow.parquet)
    import pyarrow.parquet as pq

    t0 = time.perf_counter()
    rows = _unit_rows(unit, campaign, cache)
    table = arrow_table(rows)
    path = Path(out_dir) / f"{unit.key}.parquet"
    buf = io.BytesIO()
    pq.write_table(table, buf, compression="zstd")
    atomic_bytes(path, buf.getvalue())
    return unit.key, time.perf_counter() - t0, len(rows)


@dataclass
class RunStats:
    """What a campaign run did (wall times in s)."""

    sims_total: int = 0
    sims_run: int = 0
    sims_failed: dict[str, str] = field(default_factory=dict)
    units_total: int = 0
    units_run: int = 0
    rows: int = 0
    sim_seconds: float = 0.0
    analysis_seconds: float = 0.0
    wall_seconds: float = 0.0
    estimate_seconds: float | None = None
    jobs: int = 1


def _init_pool_worker(parent_pid: int, names: Sequence[str], settings: Mapping[str, Any],
                      backend: Any) -> None:
    """Initializer of a local pool's workers: exit when the campaign process is gone, then
    build the analyzers."""
    # lazy: start-up (railrec.executor)
    from railrec.executor import watch_parent

    watch_parent(parent_pid)
    init_worker(names, settings, backend)


def make_pool(engine: str, jobs: int, scheduler: str | None, names: Sequence[str],
              settings: Mapping[str, Any], backend: Any) -> Any:
    """The pool of a campaign run (:mod:`railrec.executor`): in this process for one job, a
    local process pool forked from this process (it has loaded and compiled the analyzers in
    the pilot runs, the workers inherit them), or a Dask cluster; the analyzers are built
    once in every worker."""
    # lazy: start-up (railrec.executor)
    from railrec import executor

    if engine == "dask":
        return executor.DaskPool(jobs, scheduler, initializer=init_worker,
                                 initargs=(tuple(names), dict(settings), backend))
    if jobs <= 1:
        return executor.InlinePool(init_worker, (names, settings, backend))
    return executor.ProcessPool(jobs, executor.pool_context(start="fork"),
                                initializer=_init_pool_worker,
                                initargs=(os.getpid(), tuple(names), dict(settings), backend))


def progress_bar(enabled: bool):
    # lazy: start-up (rich.progress)
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                               TimeElapsedColumn, TimeRemainingColumn)

    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn(),
                    disable=not enabled, transient=False)


def estimate(plan: Plan, jobs: int, cache: Path, backend: Any = None,
             pilot_iterations: int = 3) -> tuple[float, dict[str, float]]:
    """Estimate the wall time (s) of the remaining work from pilot runs in this process.

    Two pilots, the smallest and the largest unit (their simulations are kept in the cache,
    not wasted), time a few iterations of the analyzers each. The analysis time per iteration
    is fitted as ``k · size^α`` between them (α in [0, 1.2]: the analyzers decimate long, slow
    records, so the cost grows less than linearly with the record length); simulations scale
    linearly with their time steps. The sum is divided by ``jobs``.
    """
    units = [u for u in plan.units if u.snr_db is not None] or plan.units
    if not units:
        return 0.0, {}
    pending_sims = [s for s in plan.sims.values() if not (cache / "sims" / f"{s.key}.npz").exists()]
    by_size = sorted(units, key=unit_size)
    pilots: list[Unit] = []  # the smallest, the median and the largest unit (distinct sizes)
    for u in (by_size[0], by_size[len(by_size) // 2], by_size[-1]):
        if not pilots or unit_size(u) > 1.5 * unit_size(pilots[-1]):
            pilots.append(u)
    # warm-up (JIT compilation, imports) on the cheapest other pending simulation (cached)
    pilot_keys = {pu.sim.key for pu in pilots}
    others = sorted((s for s in pending_sims if s.key not in pilot_keys), key=lambda s: s.cost_proxy())
    run_sim(others[0] if others else pilots[0].sim, str(cache / "sims"))
    t_sim_rate: list[float] = []

    def timed(u: "Unit") -> float:  # mean wall time of one _unit_rows call, >= 0.3 s of runs
        runs, t0 = 0, time.perf_counter()
        while runs < 1 or (time.perf_counter() - t0 < 0.3 and runs < 30):
            _unit_rows(u, plan.campaign.name, str(cache / "sims"))
            runs += 1
        return (time.perf_counter() - t0) / runs

    # per pilot: P1 = a one-iteration unit (fixed per-unit cost: loading the simulation, the
    # table...) and C = the marginal cost of one weighted iteration (count-only iterations
    # are cheaper than speed iterations; both weighted as in Unit.cost_proxy)
    fits: list[tuple[float, float, float, float]] = []  # (size, P1, C, weight of P1)
    for pu in pilots:
        was_pending = pu.sim in pending_sims and not (cache / "sims" / f"{pu.sim.key}.npz").exists()
        _, t_sim, err = run_sim(pu.sim, str(cache / "sims"))
        if err:
            raise CampaignError(f"pilot simulation failed: {err}")
        if was_pending and t_sim > 0.0:
            t_sim_rate.append(t_sim / pu.sim.cost_proxy())
        one = dataclasses.replace(pu, it0=0, it1=1, speed_iterations=min(1, pu.speed_iterations))
        more = dataclasses.replace(one, it1=1 + pilot_iterations)
        _unit_rows(one, plan.campaign.name, str(cache / "sims"))  # warm-up
        p1, pk = timed(one), timed(more)
        size = unit_size(pu)
        w1, wk = one.cost_proxy() / size, more.cost_proxy() / size
        fits.append((size, p1, max(pk - p1, 1e-6) / max(wk - w1, 1e-9), w1))

    def interp(i: int, size: float) -> float:  # piecewise power law through the pilots
        xs = [math.log(f[0]) for f in fits]
        ys = [math.log(max(f[i], 1e-9)) for f in fits]
        x = math.log(size)
        if len(fits) == 1:
            return fits[0][i] * size / fits[0][0]
        j = 0 if x <= xs[1] else len(xs) - 2
        for k in range(len(xs) - 1):
            if xs[k] <= x <= xs[k + 1]:
                j = k
        slope = min(1.2, max(0.0, (ys[j + 1] - ys[j]) / (xs[j + 1] - xs[j])))
        return math.exp(ys[j] + slope * (x - xs[j]))

    w1 = fits[0][3]
    done = {p.stem for p in (cache / "units").glob("*.parquet")}
    analysis = 0.0
    for u in plan.units:
        if u.key in done:
            continue
        s = unit_size(u)
        analysis += interp(1, s) + max(u.cost_proxy() / s - w1, 0.0) * interp(2, s)
    t_iter = [fits[-1][2] * w1]
    pending_sims = [s for s in pending_sims if not (cache / "sims" / f"{s.key}.npz").exists()]
    rate = max(t_sim_rate) if t_sim_rate else 0.0
    sims = sum(s.cost_proxy() for s in pending_sims) * rate
    total = (analysis + sims) / max(1, jobs)
    return total, {"pilot_sim_s": rate * pilots[-1].sim.cost_proxy(),
                   "pilot_iteration_s": t_iter[-1],
                   "analysis_s": analysis, "simulation_s": sims}
