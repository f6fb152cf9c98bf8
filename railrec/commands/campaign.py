"""``railrec campaign``: run a validation campaign (a grid of simulated passages) and its report."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def campaign(
    spec: Optional[str] = typer.Argument(
        None, help="Campaign TOML file or preset name (quick, thesis-ch3, thesis-ch6, "
        "robustness); `campaign run SPEC` is the same.", show_default=False),
    spec_after_run: Optional[str] = typer.Argument(None, hidden=True, show_default=False),
    output: Path = typer.Option(..., "--output", "-o", help="Output directory (resumable)."),
    preset: Optional[str] = typer.Option(None, "--preset", help="Preset name (instead of SPEC)."),
    jobs: int = typer.Option(1, "--jobs", "-j", help="Worker processes (>= 1)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Progress bar."),
    engine: str = typer.Option("local", "--engine", help="local (process pool) or dask."),
    scheduler: Optional[str] = typer.Option(
        None, "--scheduler", help="Dask scheduler address (default: a LocalCluster of --jobs)."),
    estimate_only: bool = typer.Option(False, "--estimate", help="Print the estimated wall time "
                                       "and exit (runs one pilot cell)."),
    size: Optional[str] = typer.Option(None, "--size", help="A preset's size variant, e.g. "
                                       "small (robustness)."),
) -> None:
    """Simulate a grid of passages, re-noise them per Monte Carlo iteration, run the analyzers
    and write tidy results, thesis-style tables, plots and report.md into OUTPUT.

    A rerun into the same OUTPUT skips finished work.
    """
    # lazy: start-up (numpy)
    from railrec.campaign import CampaignError, get_campaign, run_campaign
    from railrec.safety import check_jobs

    n_jobs = check_jobs(jobs)

    if spec_after_run is not None:
        if spec != "run":
            raise CampaignError(f"one campaign at a time: {spec!r} and {spec_after_run!r}")
        spec = spec_after_run
    if (spec is None) == (preset is None):
        raise CampaignError("give a campaign file or preset name, or --preset NAME (not both)")
    c = get_campaign(preset if preset is not None else spec, size)  # type: ignore[arg-type]
    if estimate_only:
        # lazy: CLI start-up (loaded when the command runs)
        from railrec.analysis import Pipeline
        from railrec.campaign import (all_names, estimate, init_worker, plan_campaign,
                                      supported_plan)

        names = all_names(c)
        plan = supported_plan(plan_campaign(c, Pipeline(names, c.settings).fingerprint()), None,
                              typer.echo)
        cache = output / "cache"
        (cache / "sims").mkdir(parents=True, exist_ok=True)
        (cache / "units").mkdir(parents=True, exist_ok=True)
        init_worker(names, c.settings)
        est, parts = estimate(plan, n_jobs, cache)
        typer.echo(f"{c.name}: {len(plan.sims)} simulations, {len(plan.units)} units; estimated "
                   f"wall time {est / 60:.1f} min on {n_jobs} job(s) (simulations "
                   f"{parts.get('simulation_s', 0) / 60 / n_jobs:.1f} min, analysis "
                   f"{parts.get('analysis_s', 0) / 60 / n_jobs:.1f} min; pilot simulation "
                   f"{parts.get('pilot_sim_s', 0):.2f} s, one iteration "
                   f"{1e3 * parts.get('pilot_iteration_s', 0):.1f} ms)")
        return
    stats = run_campaign(c, output, jobs=n_jobs, progress=progress, echo=typer.echo,
                         engine=engine, scheduler=scheduler)
    typer.echo(f"report: {output / 'report.md'} ({stats.rows} new rows; "
               f"{stats.wall_seconds / 60:.2f} min)")


def register(app: typer.Typer) -> None:
    """Add ``railrec campaign`` to the CLI."""
    app.command("campaign")(campaign)
