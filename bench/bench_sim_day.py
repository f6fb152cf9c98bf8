"""A simulated day recorded as fast as possible, scored against the simulator's truth.

``railrec record "sim:?seed=S&rate=max&duration=D&..." --station S.toml -o ARCHIVE/`` (the real
CLI in a subprocess, analyzers off) on a 12-channel station (load cells on both rails of six
sleepers, 2 kHz), trains of the full mix (single wagons, chapter-4 train, 80-axle freight,
braking, stop-and-go), SNR 8-20 dB, offset drift. Scored from the truth file the source wrote
beside the archive:

- every train in exactly one passage: missed / split / merged / false passages;
- each passage holds its train's standard record (first axle 10 m before the first sensor to
  the last axle 10 m past the last);
- how long after its standard record each passage ends, per train kind (median, max), and the
  shortest time from a passage's end to the next train;
- the samples of every passage identical to the source's over its index range (the source is
  run a second time with the same seed and compared block by block).

Usage::

    python bench/bench_sim_day.py [--hours 24] [--trains-per-day 300] [--seed 1] [--workdir DIR]

``--hours`` shortens the day (the headway keeps the rate of ``--trains-per-day``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from stream_score import (archive_passages, compare_samples, loadavg,  # noqa: E402
                          record_slack, score_segmentation)

SLEEPERS = [60, 62, 64, 66, 68, 70]
START = "2025-12-06T00:00:00Z"
# mean train occupancy of the default mix on this station (12.6 s, measured over 4 simulated
# hours) plus the minimum gap of 30 s: the idle headway is chosen so that the day holds
# --trains-per-day trains on average
MEAN_ACTIVE_S = 12.6
GAP_S = 30.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--hours", type=float, default=24.0)
    ap.add_argument("--trains-per-day", type=float, default=300.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--keep", action="store_true", help="keep the archive")
    ap.add_argument("--mix", default=None,
                    help="the sim: source's train mix, e.g. wagon:1,braking:3,stop:3 (default: its own)")
    a = ap.parse_args()

    from railrec.simulate.layouts import layout_station
    from railrec.stream.source import open_source
    from railrec.stream.sources.sim import read_truth

    work = a.workdir or Path(tempfile.mkdtemp(prefix="bench_sim_day_"))
    work.mkdir(parents=True, exist_ok=True)
    station = layout_station(SLEEPERS)
    st_file = work / "station.toml"
    st_file.write_text(station.to_toml())
    archive = work / "archive"
    if archive.exists():
        shutil.rmtree(archive)
    duration = a.hours * 3600.0
    headway = max(5.0, 86400.0 / a.trains_per_day - MEAN_ACTIVE_S - GAP_S)
    spec = (f"sim:?seed={a.seed}&rate=max&duration={duration:g}&snr=8-20&drift=0.2"
            f"&headway={headway:.1f}&gap=30&start={START}" + (f"&mix={a.mix}" if a.mix else ""))
    print(f"station: {len(station.sensors)} channels at 2 kHz; {a.hours:g} h of stream; {spec}")
    print(f"load average before: {loadavg()}")
    exe = shutil.which("railrec", path=str(Path(sys.executable).parent)) or "railrec"
    import resource

    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    res = subprocess.run([exe, "record", spec, "--station", str(st_file), "-o", str(archive)],
                         capture_output=True, text=True)
    wall = time.perf_counter() - t
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (ru1.ru_utime + ru1.ru_stime) - (ru0.ru_utime + ru0.ru_stime)
    la = loadavg()
    if res.returncode != 0:
        print(res.stdout[-3000:], res.stderr[-3000:])
        raise SystemExit(f"railrec record failed ({res.returncode})")
    print(f"recorded {duration / 3600:g} h in {wall:.1f} s = {duration / wall:.0f}x real time "
          f"wall clock; CPU {cpu:.1f} s = {duration / cpu:.0f}x real time per CPU second "
          f"(source simulation included; load average after: {la}; max RSS "
          f"{ru1.ru_maxrss / 1024:.0f} MB)")
    truths = sorted(archive.rglob("sim-truth_*.jsonl"))
    if len(truths) != 1:
        raise SystemExit(f"expected one truth file, found {truths}")
    params, trains = read_truth(truths[0])
    passages = archive_passages(archive)
    seg = score_segmentation(trains, passages)
    kinds = {}
    for tr in trains:
        kinds[tr["kind"]] = kinds.get(tr["kind"], 0) + 1
    print(f"trains by kind: {kinds}")
    print("segmentation: " + seg.line())
    for name in ("missed", "split", "merged", "false", "record_short"):
        for item in getattr(seg, name)[:5]:
            print(f"  {name}: {item}")
    slack = record_slack(trains, passages, float((params.get("sim") or {}).get("fs", 2000.0)))
    for kind, v in slack["after_record"].items():
        print(f"  {kind}: {v['n']} passages end {v['median_s']:.2f} s (median), at most "
              f"{v['max_s']:.2f} s after their standard record")
    print(f"  closest next train after a passage's end: {slack['next_gap_s']} s")
    t = time.perf_counter()
    src = open_source(spec, station)
    cmp = compare_samples(passages, src.blocks())
    print(f"samples: {cmp['identical']} of {len(passages)} passages identical to the source "
          f"({cmp['compared']} samples per channel compared, {len(cmp['different'])} different, "
          f"{len(cmp['not_seen'])} outside the stream) [{time.perf_counter() - t:.1f} s]")
    summary = {"hours": a.hours, "channels": len(station.sensors), "wall_s": round(wall, 2),
               "realtime_factor": round(duration / wall, 1), "cpu_s": round(cpu, 1),
               "realtime_factor_cpu": round(duration / cpu, 1), "loadavg": la,
               "trains": len(trains), "kinds": kinds, "passages": len(passages),
               "missed": len(seg.missed), "split": len(seg.split), "merged": len(seg.merged),
               "false": len(seg.false), "record_short": len(seg.record_short),
               "identical": cmp["identical"], "different": len(cmp["different"]),
               "slack_after_record": slack["after_record"], "next_gap_s": slack["next_gap_s"]}
    print(json.dumps(summary))
    if not a.keep and a.workdir is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    os.environ.setdefault("RERUN_ANALYTICS", "0")
    main()
