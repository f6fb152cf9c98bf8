"""Validation campaigns: Monte Carlo grids of simulated passages, error tables and the thesis comparison.

A campaign is a grid (thesis ch. 3 and 6): measurement layouts × vehicle × speeds × car-body
masses × f_n (low-pass cut frequency of the measurement chain) × CoG offsets × SNRs, with a
number of noisy Monte Carlo iterations per cell. It is defined in a TOML file (see
``docs/campaign.md``) or taken from a built-in preset (:data:`PRESETS`: ``quick``,
``thesis-ch3``, ``thesis-ch6``).

Work plan (what makes the full presets affordable):

1. every noise-free passage is simulated **once** per (layout, vehicle, speed, mass, f_n, CoG)
   and cached in ``OUT/cache/sims/`` (shared by all SNRs and iterations);
2. each Monte Carlo iteration re-noises the cached passage (:func:`railrec.simulate.add_noise`,
   seeded from the cell key, so results are reproducible and independent of the grid order)
   and runs only the analyzers the metrics need: all requested analyzers for the first
   ``iterations`` (speed / crossing times / weighing), only the axle counters for the
   remaining ``count_iterations``;
3. analyzer objects are built once per worker process; units of work (one cell, one SNR, a
   chunk of iterations) run in parallel (``jobs``) and each finished unit is kept as one small
   Parquet file in ``OUT/cache/units/`` — a rerun skips finished units (resumable).

Outputs in ``OUT/``: ``results.parquet`` and ``results.csv`` (tidy: one row per cell, SNR,
iteration and analyzer), ``tables/*.csv`` (summary tables in the thesis' form), ``*.png``
plots and ``report.md`` (our numbers beside the thesis' numbers, cell by cell, with the error
definitions and the layout recommendation).

Error definitions (thesis eq. 3.1–3.7, 6.1; all in %):

- ``E_v = |V̂ − V| / V`` per passage; ``E_Mv`` = its Monte Carlo mean for one mass;
  ``E_mv`` = the mean of ``E_Mv`` over the masses (eq. 3.3/3.4); "max E_Mv" = the largest
  ``E_Mv`` over the masses, reported with that mass (Tab. 3.5, 3.9, 3.11).
- ``E_Ti = |t̂_i − t_i| / t_i`` (crossing time of axle i over a sleeper, t from the first sample).
  Thesis definition (eq. 3.2 + 3.6, scored against Tab. 3.7): on the first sleeper, the Monte
  Carlo mean of each axle's error, then the maximum over the axles (E_MTimax), then the mean
  over masses (E_mTimax). Conservative variant, also reported: per passage the maximum over
  axles *and* sensors, then the Monte Carlo mean — at least as large.
- ``E_N = N_wrong / N_iter`` — share of passages whose axle count differs from the truth (eq. 3.5).
- ``e_max = max_i max(|e_Ri|, |e_Li|)`` with ``e = (N̂ − N) / N`` against the static wheel
  loads (eq. 6.1); the vehicle-mass error and the CoG errors (m) come from the weigh-in-motion summary.
"""

from __future__ import annotations

from railrec.campaign.spec import (CH6_LAYOUT, DEFAULT_ANALYZERS, Campaign, CampaignError, Group,
                                   Layout, PITCH_M, Recommendation, SPEEDS_CH3, THESIS_LAYOUTS,
                                   file_part, campaign_from_dict, check_name, load_campaign,
                                   parse_layout)  # noqa: F401
from railrec.campaign.presets import PRESETS, get_campaign, preset_dict  # noqa: F401
from railrec.campaign.plan import (COUNT_METRICS_VERSION, METRICS_VERSION, Plan, SimTask, Unit,
                                   all_names, stable_seed, unit_size, plan_campaign)  # noqa: F401
from railrec.campaign.store import (Frame, Frame_view, ROW_COLUMNS, arrow_table, atomic_bytes,
                                    campaign_json, finite_mean, layout_sort_key,
                                    collect, read_bounds_csv, speed_tables_from_csv,
                                    time_tables_from_csv, write_bounds_csv)  # noqa: F401
from railrec.campaign.execute import (RunStats, WORKER, default_backend, init_worker,
                                      load_clean, progress_bar, run_sim, run_unit,
                                      analyze_iteration, count_columns, estimate, fault_label,
                                      make_pool, quality_columns, resolve_faults)  # noqa: F401
from railrec.campaign.robustness import (conditions, robustness_rows,
                                         robustness_section)  # noqa: F401
from railrec.campaign.tables import (cell_stats, count_tables, speed_tables, thesis_time_error,
                                     time_tables)  # noqa: F401
from railrec.campaign.thesis import (BOUND_FACTOR, COUNTERS, CROSSING, TIMING_REFS, WEIGHING,
                                     COUNTER_LABELS, CROSSING_LABEL, WEIGHING_LABEL,
                                     SPEED_REFS, TARGET_FLOOR_PCT, VERDICTS, beats,
                                     fmt, mark, markdown_table, speed_refs,
                                     thesis_tab, write_verdicts, load_reference,
                                     reference_dir, reference_sources, score_summary_md,
                                     speed_verdict_section, time_verdict_section, verdict)  # noqa: F401
from railrec.campaign.plots import save_png, plot_speed, plot_weighing  # noqa: F401
from railrec.campaign.timing import TASK_FUNCTIONS, machine_info, measure_timings  # noqa: F401
from railrec.campaign.report import (DEFINITIONS, method_comparison,
                                     refresh_report, write_outputs)  # noqa: F401
from railrec.campaign.run import run_campaign, supported_plan  # noqa: F401

#: the names these helpers had before the package split (tests, bench/, other branches)
_atomic_bytes = atomic_bytes
_layout_sort_key = layout_sort_key
_thesis_tab = thesis_tab
_speed_refs = speed_refs
_savefig = save_png
_md_table = markdown_table
_default_backend = default_backend
_write_verdicts = write_verdicts
_unit_size = unit_size
_stable_seed = stable_seed
_run_unit = run_unit
_run_sim = run_sim
_progress = progress_bar
_mark = mark
_machine = machine_info
_load_clean = load_clean
_init_worker = init_worker
_fmt = fmt
_finite_mean = finite_mean
_file_part = file_part
_cell_stats = cell_stats
_campaign_json = campaign_json
_beats = beats
_arrow_table = arrow_table
_all_names = all_names
_W = WORKER
