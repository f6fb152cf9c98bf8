#!/usr/bin/env python3
"""Import speed and memory of the measured data formats (issue 14).

A 1-hour, 12-channel, 2 kHz recording (86.4 M samples) is written in each
format by its own library (TDMS float32 with waveform properties, MDF4 int16
with a linear conversion rule and a master channel, HDF5 float32 chunked
datasets with fs/t0 attributes, CSV text), then read three ways:

- ``raw``: the library's own plain read of the same channels (npTDMS
  ``read_data`` per channel, asammdf ``MDF.select`` of all channels, h5py
  ``ds[:]`` per channel, numpy ``loadtxt`` for CSV);
- ``read``: the import's reading (mapping, unit and time checks, NaN check, SI
  conversion) to the float32 rows the passage writer takes, in the import's
  read steps; ``blocks``: ``iter_blocks`` (float64 SI blocks of 65 536 samples,
  the recorder's file source);
- ``import``: ``railrec import`` in a subprocess (reading + writing the MCAP
  passage, zstd), with its CPU time and peak resident memory.

Times are wall and CPU (user + system) seconds: on the shared machine the load
inflates wall times, CPU times much less. MB/s is the source file size over
the time; the ratio is raw time / railrec time (target >= 70 % for the
reading). ``--compare-code DIR`` also imports each file with another source
tree (e.g. main's code, ``git archive main railrec analyzers simulate | tar -x
-C DIR``) and says whether the passages are byte-identical. ``--big`` also
writes a ~2 GB TDMS file and imports it, reporting the peak RSS (target <
500 MB).

    python bench/bench_formats.py                  # 60 min, all formats
    python bench/bench_formats.py --minutes 5 --formats tdms,h5
    python bench/bench_formats.py --big --formats none
    python bench/bench_formats.py --csv-minutes 10 --compare-code /tmp/main-code  # before/after
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

START = datetime(2026, 12, 14, 8, 0, 0, tzinfo=timezone.utc)
SEG_S = 60  # seconds per written segment / chunk


def station_toml(n_ch: int) -> str:
    lines = ['name = "bench"']
    for i in range(n_ch):
        lines += ["", "[[sensor]]", f'id = "s{i:02d}"', 'kind = "load_cell"',
                  f"position_m = {0.6 * (i // 2):.1f}", f'rail = "{("left", "right")[i % 2]}"',
                  'unit = "kN"']
    return "\n".join(lines) + "\n"


def segment(rng, n_ch: int, fs: float, k: int) -> np.ndarray:
    """One minute of realistic content: axle bumps every 2 s plus noise, kN, float32."""
    n = int(SEG_S * fs)
    t = (k * n + np.arange(n)) / fs
    bump = 60.0 * np.exp(-((t % 2.0) - 1.0) ** 2 / 0.001)
    return (bump[None, :] + rng.normal(0, 0.5, (n_ch, n))).astype(np.float32)


def write_tdms(path: Path, n_ch: int, fs: float, minutes: float, seed=0) -> None:
    from nptdms import ChannelObject, GroupObject, RootObject, TdmsWriter
    from nptdms.timestamp import TdmsTimestamp

    rng = np.random.default_rng(seed)
    ts = TdmsTimestamp(int(START.timestamp()) + 2_082_844_800, 0)
    with TdmsWriter(path) as w:
        for k in range(int(round(minutes * 60 / SEG_S))):
            x = segment(rng, n_ch, fs, k)
            objs = [RootObject({"name": "bench"}), GroupObject("daq")] if k == 0 else []
            for i in range(n_ch):
                props = {"unit_string": "kN", "wf_start_time": ts, "wf_increment": 1.0 / fs,
                         "wf_start_offset": 0.0} if k == 0 else {}
                objs.append(ChannelObject("daq", f"s{i:02d}", x[i], properties=props))
            w.write_segment(objs)


def write_mf4(path: Path, n_ch: int, fs: float, minutes: float, seed=0) -> None:
    from asammdf import MDF, Signal

    rng = np.random.default_rng(seed)
    mdf = MDF(version="4.10")
    mdf.header.start_time = START
    parts = [segment(rng, n_ch, fs, k) for k in range(int(round(minutes * 60 / SEG_S)))]
    x = np.concatenate(parts, axis=1)
    del parts
    t = np.arange(x.shape[1]) / fs
    sigs = [Signal(np.round(x[i] / 0.01).astype(np.int16), t, name=f"s{i:02d}", unit="kN",
                   conversion={"a": 0.01, "b": 0.0}) for i in range(n_ch)]
    del x
    mdf.append(sigs, comment="bench")
    mdf.save(path, overwrite=True)
    mdf.close()


def write_h5(path: Path, n_ch: int, fs: float, minutes: float, seed=0) -> None:
    import h5py

    rng = np.random.default_rng(seed)
    k_n = int(round(minutes * 60 / SEG_S))
    n = k_n * int(SEG_S * fs)
    with h5py.File(path, "w") as f:
        g = f.create_group("daq")
        g.attrs["fs"] = fs
        g.attrs["t0"] = START.isoformat()
        ds = [g.create_dataset(f"s{i:02d}", shape=(n,), dtype="f4", chunks=(65536,))
              for i in range(n_ch)]
        for d in ds:
            d.attrs["unit"] = "kN"
        m = int(SEG_S * fs)
        for k in range(k_n):
            x = segment(rng, n_ch, fs, k)
            for i in range(n_ch):
                ds[i][k * m:(k + 1) * m] = x[i]


def write_csv(path: Path, n_ch: int, fs: float, minutes: float, seed=0) -> None:
    import pyarrow as pa
    import pyarrow.csv as pacsv

    rng = np.random.default_rng(seed)
    m = int(SEG_S * fs)
    t0 = START.timestamp()
    with open(path, "wb") as f:
        for k in range(int(round(minutes * 60 / SEG_S))):
            x = segment(rng, n_ch, fs, k).round(3).astype(np.float64)
            cols = {"time_s": pa.array(np.round(t0 + (k * m + np.arange(m)) / fs, 4))}
            cols.update({f"s{i:02d}": pa.array(x[i]) for i in range(n_ch)})
            buf = pa.BufferOutputStream()
            pacsv.write_csv(pa.table(cols), buf,
                            pacsv.WriteOptions(include_header=(k == 0), quoting_style="none"))
            f.write(buf.getvalue().to_pybytes())


WRITERS = {"tdms": write_tdms, "mf4": write_mf4, "h5": write_h5, "csv": write_csv}


def raw_read(fmt: str, path: Path, n_ch: int) -> int:
    names = [f"s{i:02d}" for i in range(n_ch)]
    total = 0
    if fmt == "tdms":
        from nptdms import TdmsFile

        with TdmsFile.open(path) as f:
            for nm in names:
                total += f["daq"][nm].read_data().size
    elif fmt == "mf4":
        from asammdf import MDF

        mdf = MDF(path)
        for s in mdf.select(names):
            total += s.samples.size
        mdf.close()
    elif fmt == "h5":
        import h5py

        with h5py.File(path, "r") as f:
            for nm in names:
                total += f["daq"][nm][:].size
    else:  # CSV: numpy's parser over the same row chunks railrec reads
        import io
        import itertools

        with open(path) as fh:
            fh.readline()
            while True:
                lines = list(itertools.islice(fh, 65536))
                if not lines:
                    break
                total += np.loadtxt(io.StringIO("".join(lines)), delimiter=",").size
        total = total * n_ch // (n_ch + 1)
    return total


def railrec_read(path: Path, station) -> int:
    """The import's reading: plan, then float32 SI rows (what the passage stores) in the
    import's read steps into one reused buffer, with every check."""
    from railrec.formats import open_reader, plan
    from railrec.formats.importer import read_step

    with open_reader(path) as reader:
        pl = plan(reader, station)
        step = read_step(len(pl.maps))
        buf = np.empty((len(pl.maps), step), np.float32)
        return sum(pl.rows(a, min(pl.n, a + step), np.float32, out=buf).size
                   for a in range(0, pl.n, step))


def railrec_blocks(path: Path, station) -> int:
    """``iter_blocks`` (the recorder's file source): float64 SI blocks of 65 536 samples."""
    from railrec.formats import iter_blocks

    return sum(b.data.size for b in iter_blocks(path, station, block_samples=65536))


# The peak RSS of a child is measured by a small fresh interpreter between the bench and the
# command: Python spawns children with vfork + exec, and Linux then charges the *parent's* peak
# RSS (VmHWM) to the child's ru_maxrss (fs/exec.c records the old mm's high-water mark). The
# bench's own peak (asammdf holds the whole MDF4 file while writing it: ~1.7 GB for 60 min)
# was reported as the import's "first-run RSS" until this wrapper (floor: its own ~30 MB).
_RSS_PROBE = ("import os, subprocess, sys\n"
              "p = subprocess.Popen(sys.argv[1:])\n"
              "_, status, ru = os.wait4(p.pid, 0)\n"
              "print(f'\\nRSS_KB {ru.ru_maxrss} CPU_S {ru.ru_utime + ru.ru_stime}', flush=True)\n"
              "sys.exit(os.waitstatus_to_exitcode(status))\n")


def timed_subprocess(args: list[str], env: dict | None = None,
                     cwd: Path | None = None) -> tuple[float, float, str, float]:
    """(seconds, peak RSS in MB, stderr, CPU seconds) of a child process (measured by
    _RSS_PROBE)."""
    t = time.perf_counter()
    p = subprocess.run([sys.executable, "-c", _RSS_PROBE, *args], capture_output=True, text=True,
                       env=env, cwd=cwd)
    dt = time.perf_counter() - t
    if p.returncode:
        raise SystemExit(f"{' '.join(args)} failed: {p.stderr}")
    tail = p.stdout.rsplit("RSS_KB", 1)[1].split()
    return dt, int(tail[0]) / 1024, p.stderr, float(tail[2])


def railrec_cmd() -> list[str]:
    exe = shutil.which("railrec", path=str(Path(sys.executable).parent))
    return [exe] if exe else [sys.executable, "-m", "railrec.cli"]


def best(f, repeat):
    """(best wall s, best CPU s, result) of ``repeat`` runs: on this shared machine the CPU
    time (``time.process_time``: user + system of this process) is what the load does not
    inflate; the ratios are given for both."""
    ts, cs, out = [], [], None
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        out = f()
        ts.append(time.perf_counter() - t)
        cs.append(time.process_time() - c)
    return min(ts), min(cs), out


def compare_import(code: Path, src: Path, st_path: Path, out: Path, mb: float) -> str:
    """``railrec import`` of ``src`` with another source tree (PYTHONPATH=code, e.g. main's
    code from ``git archive``): its time, CPU, RSS, and whether the passage is the same."""
    import hashlib

    other = out.with_suffix(".other.mcap")
    env = {**os.environ, "PYTHONPATH": str(code), "RERUN_ANALYTICS": "0"}
    probe = "import railrec, sys; print('CODE', railrec.__file__, file=sys.stderr)"
    # run in ``code``: ``python -m`` puts the working directory first on sys.path
    _, _, err, _ = timed_subprocess([sys.executable, "-c", probe], env=env, cwd=code)
    if not err.split("CODE", 1)[1].strip().startswith(str(code.resolve())):
        raise SystemExit(f"--compare-code {code}: railrec comes from {err.split()[-1]}")
    t, rss, _, cpu = timed_subprocess([sys.executable, "-m", "railrec.cli", "import", str(src),
                                       "-s", str(st_path), "-o", str(other)], env=env, cwd=code)
    same = hashlib.sha256(other.read_bytes()).digest() == hashlib.sha256(out.read_bytes()).digest()
    other.unlink()
    return (f"  {code}: import {t:.2f} s ({mb / t:.1f} MB/s), CPU {cpu:.2f} s, RSS {rss:.0f} MB; "
            f"passage bytes {'identical' if same else 'DIFFERENT'}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--channels", type=int, default=12)
    ap.add_argument("--fs", type=float, default=2000.0)
    ap.add_argument("--formats", default="tdms,mf4,h5,csv")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--big", action="store_true", help="also import a ~2 GB TDMS file (RSS)")
    ap.add_argument("--big-gb", type=float, default=2.0)
    ap.add_argument("--dir", type=Path, default=None, help="work directory (default: a temp dir)")
    ap.add_argument("--csv-minutes", type=float, default=None,
                    help="minutes of the CSV file (default --minutes; 60 min of CSV is 1.8 GB)")
    ap.add_argument("--compare-code", type=Path, default=None,
                    help="also import with this source tree (PYTHONPATH), e.g. main's code")
    args = ap.parse_args()
    from railrec.station import Station

    import tomllib

    work = Path(tempfile.mkdtemp(prefix="bench-formats-", dir=args.dir)).resolve()
    st_path = work / "station.toml"
    st_path.write_text(station_toml(args.channels))
    station = Station.from_dict(tomllib.loads(st_path.read_text()))
    print(f"# {args.minutes:g} min x {args.channels} ch x {args.fs:g} Hz = "
          f"{args.minutes * 60 * args.fs * args.channels / 1e6:.1f} M samples; load average "
          f"{os.getloadavg()[0]:.2f} at start")
    print("# wall and CPU (user+system) seconds, best of --repeat; ratio = raw / railrec; "
          "read = the import's reading (float32 rows), blocks = iter_blocks (float64)")
    print(f"{'format':<6} {'file MB':>8} {'raw s':>6} {'raw cpu':>7} {'read s':>6} "
          f"{'read cpu':>8} {'ratio':>6} {'cpu rat':>7} {'blk cpu':>7} {'blk rat':>7} "
          f"{'import s':>8} {'imp cpu':>7} {'imp MB/s':>8} {'RSS MB':>7} {'mcap MB':>8}  load")
    try:
        for fmt in [f for f in args.formats.split(",") if f and f != "none"]:
            src = work / f"rec.{fmt}"
            minutes = args.csv_minutes if fmt == "csv" and args.csv_minutes else args.minutes
            WRITERS[fmt](src, args.channels, args.fs, minutes)
            mb = src.stat().st_size / 1e6
            t_raw, c_raw, n_raw = best(lambda: raw_read(fmt, src, args.channels), args.repeat)
            t_rd, c_rd, n_rd = best(lambda: railrec_read(src, station), args.repeat)
            _, c_bl, n_bl = best(lambda: railrec_blocks(src, station), args.repeat)
            assert n_rd == n_raw == n_bl, (fmt, n_rd, n_raw, n_bl)
            out = work / f"rec-{fmt}.mcap"
            t_imp, rss, _, c_imp = timed_subprocess(railrec_cmd() + [
                "import", str(src), "-s", str(st_path), "-o", str(out)])
            print(f"{fmt:<6} {mb:8.1f} {t_raw:6.2f} {c_raw:7.2f} {t_rd:6.2f} {c_rd:8.2f} "
                  f"{t_raw / t_rd:6.0%} {c_raw / c_rd:7.0%} {c_bl:7.2f} {c_raw / c_bl:7.0%} "
                  f"{t_imp:8.2f} {c_imp:7.2f} {mb / t_imp:8.1f} {rss:7.0f} "
                  f"{out.stat().st_size / 1e6:8.1f}  {os.getloadavg()[0]:.2f}"
                  + (f" ({minutes:g} min)" if minutes != args.minutes else ""), flush=True)
            if args.compare_code:
                print(compare_import(args.compare_code, src, st_path, out, mb), flush=True)
            src.unlink()
            out.unlink()
        if args.big:
            minutes = args.big_gb * 1e9 / (args.channels * 4 * args.fs * 60)
            src = work / "big.tdms"
            write_tdms(src, args.channels, args.fs, minutes, seed=1)
            mb = src.stat().st_size / 1e6
            out = work / "big.mcap"
            t_imp, rss, _, c_imp = timed_subprocess(railrec_cmd() + [
                "import", str(src), "-s", str(st_path), "-o", str(out)])
            print(f"big TDMS: {mb:.0f} MB ({minutes / 60:.2f} h x {args.channels} ch x "
                  f"{args.fs:g} Hz float32) -> passage {out.stat().st_size / 1e6:.0f} MB in "
                  f"{t_imp:.1f} s ({mb / t_imp:.1f} MB/s, CPU {c_imp:.1f} s), peak RSS "
                  f"{rss:.0f} MB; load average {os.getloadavg()[0]:.2f}", flush=True)
            if args.compare_code:
                print(compare_import(args.compare_code, src, st_path, out, mb), flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
