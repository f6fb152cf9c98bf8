"""Running a campaign: plan, simulate, analyse (resumable), collect and report."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Callable

from railrec.errors import RailrecError
from railrec.log import logger
from railrec.campaign.spec import Campaign, CampaignError
from railrec.campaign.thesis import COUNTERS
from railrec.campaign.plan import Plan, all_names, plan_campaign
from railrec.campaign.store import atomic_bytes, campaign_json, collect
from railrec.campaign.execute import (RunStats, default_backend, init_worker, progress_bar, run_sim,
                                      run_unit, estimate, make_pool)
from railrec.campaign.timing import measure_timings
from railrec.campaign.report import write_outputs
from railrec.analysis import Pipeline
from railrec.daskcluster import check_scheduler
from railrec.safety import check_jobs


def run_campaign(campaign: Campaign, out: str | Path, jobs: int = 1, progress: bool = True,
                 report: bool = True, backend: tuple[Callable[..., Any], Callable[..., Any]] | None = None,
                 echo: Callable[[str], None] | None = None, engine: str = "local",
                 scheduler: str | None = None) -> RunStats:
    """Run (or resume) a campaign into ``out`` and write results, tables, plots and the report.

    Parameters
    ----------
    campaign : Campaign — the grid
    out : path — output directory (created); finished units in ``out/cache`` are reused
    jobs : int — worker processes (1: in this process)
    progress : bool — rich progress bar
    report : bool — write tables, plots and report.md after the run
    backend : (simulate, add_noise), optional — **internal test hook**: replaces
        :func:`railrec.simulate.simulate` / :func:`~railrec.simulate.add_noise` (e.g. by the
        synthetic passages of ``tests/synthetic.py``); must be picklable for ``jobs > 1``
    echo : callable, optional — where to print the estimate and stage messages (default: log)
    engine : str — "local" (process pool of ``jobs``) or "dask" (``scheduler`` address, or a
        LocalCluster of ``jobs`` workers)
    scheduler : str or None — Dask scheduler address, e.g. ``tcp://10.0.0.5:8786``

    Returns
    -------
    RunStats
    """

    say = echo or (lambda s: logger.info("%s", s))

    check_jobs(jobs, "jobs")
    if scheduler:
        check_scheduler(scheduler)
    out = Path(out)
    cache = out / "cache"
    (cache / "sims").mkdir(parents=True, exist_ok=True)
    (cache / "units").mkdir(parents=True, exist_ok=True)
    names = all_names(campaign)
    try:
        pipe = Pipeline(names, campaign.settings)
    except RailrecError as err:
        raise CampaignError(f"analyzers: {err}") from None
    fp = pipe.fingerprint()
    plan = plan_campaign(campaign, fp)
    full_sims = plan.sims
    plan = supported_plan(plan, backend, say)
    atomic_bytes(out / "campaign.json", json.dumps(campaign_json(campaign), indent=1).encode())
    stats = RunStats(sims_total=len(plan.sims), units_total=len(plan.units), jobs=jobs)
    for k in full_sims.keys() - plan.sims.keys():  # named in the report's failed simulations
        stats.sims_failed[k] = (f"skipped: the simulator has no speed profiles "
                                f"(profile={full_sims[k].profile!r})")
    t_start = time.perf_counter()
    init_worker(names, campaign.settings, backend)
    done = {p.stem for p in (cache / "units").glob("*.parquet")}
    todo_units = [u for u in plan.units if u.key not in done]
    missing_before = {k for k in plan.sims if not (cache / "sims" / f"{k}.npz").exists()}
    if todo_units:
        est, parts = estimate(plan, jobs, cache, backend)
        stats.estimate_seconds = est
        say(f"campaign {campaign.name}: {len(plan.sims)} simulations, {len(plan.units)} units "
            f"({len(todo_units)} to run) on {jobs} job(s); estimated wall time "
            f"{est / 60:.1f} min (simulations {parts.get('simulation_s', 0) / 60 / jobs:.1f} min, "
            f"analysis {parts.get('analysis_s', 0) / 60 / jobs:.1f} min; pilot: simulation "
            f"{parts.get('pilot_sim_s', 0):.2f} s, one iteration "
            f"{1e3 * parts.get('pilot_iteration_s', 0):.1f} ms)")
    else:
        say(f"campaign {campaign.name}: all {len(plan.units)} units done (cached); writing outputs")
    todo_sims = [s for s in plan.sims.values() if not (cache / "sims" / f"{s.key}.npz").exists()
                 and any(u.sim.key == s.key for u in todo_units)]
    if engine not in ("local", "dask"):
        raise CampaignError(f"engine={engine!r} must be 'local' or 'dask'")
    pool = make_pool(engine, jobs, scheduler, names, campaign.settings, backend)
    failed_sims: set[str] = set()
    with pool, progress_bar(progress) as prog:
        if todo_sims:
            task = prog.add_task("simulate", total=len(todo_sims))
            futs = [pool.submit(run_sim, s, str(cache / "sims"))
                    for s in sorted(todo_sims, key=lambda s: -s.cost_proxy())]
            for f in pool.as_completed(futs):
                key, dt, err = f.result()
                stats.sim_seconds += dt
                if err:
                    failed_sims.add(key)
                    stats.sims_failed[key] = err
                    logger.warning("simulation %s failed: %s", key, err)
                prog.advance(task)
        runnable = [u for u in todo_units if u.sim.key not in failed_sims]
        if runnable:
            total_cost = sum(u.cost_proxy() for u in runnable)
            task = prog.add_task("analyze", total=len(runnable))
            futs = [pool.submit(run_unit, u, campaign.name, str(cache / "sims"), str(cache / "units"))
                    for u in sorted(runnable, key=lambda u: (u.sim.key, u.it0))]
            for f in pool.as_completed(futs):
                _, dt, n = f.result()
                stats.units_run += 1
                stats.analysis_seconds += dt
                stats.rows += n
                prog.advance(task)
            del total_cost
    stats.wall_seconds = time.perf_counter() - t_start
    stats.sims_run = len({k for k in missing_before if (cache / "sims" / f"{k}.npz").exists()})
    say(f"campaign {campaign.name}: ran {stats.sims_run} simulations and {stats.units_run} units in "
        f"{stats.wall_seconds / 60:.2f} min wall time")
    table = collect(plan, out)
    timing = None
    if report:
        if campaign.timing and any(set(COUNTERS) & set(g.analyzers) for g in campaign.groups):
            try:
                timing = measure_timings(campaign, backend=backend)
            except RailrecError as err:
                logger.warning("timing comparison skipped: %s", err)
        write_outputs(plan, table, out, stats, timing)
    return stats


def supported_plan(plan: Plan, backend: Any, say: Callable[[str], None]) -> Plan:
    """The plan without the cells the simulator cannot run: speed profiles need a simulator
    with a ``profile`` parameter (``railrec simulate --profile``). Dropped cells are named."""
    # lazy: start-up (inspect)
    import inspect

    if not any(s.profile is not None for s in plan.sims.values()):
        return plan
    simulate = (backend or default_backend())[0]
    try:
        ok = "profile" in inspect.signature(simulate).parameters
    except (TypeError, ValueError):
        ok = True
    if ok:
        return plan
    drop = {k for k, s in plan.sims.items() if s.profile is not None}
    say(f"campaign {plan.campaign.name}: this simulator has no speed profiles; skipping "
        f"{len(drop)} simulations with a profile "
        f"({', '.join(sorted({str(plan.sims[k].profile) for k in drop}))})")
    return Plan(plan.campaign, {k: s for k, s in plan.sims.items() if k not in drop},
                [u for u in plan.units if u.sim.key not in drop], plan.fingerprint)
