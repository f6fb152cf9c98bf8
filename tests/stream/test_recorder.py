"""``railrec record``: passages in the archive layout, the same bytes as write_passage, samples
identical to the source, crash recovery (SIGKILL), clean stop (SIGTERM), resume, idle files,
analysis in worker processes with the catalog."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from railrec.csvimport import write_csv
from railrec.mcapio import read_passage, write_passage
from railrec.report import info as report_info
from railrec.passage import Passage, Signal
from railrec.stream.recorder import PARTIAL_SUFFIX, passage_name, record
from tests.stream.streams import CH4_AXLES, CH4_LOADS, T0_NS, Train, kinematic_stream, station

FS = 2000.0
NAME_RE = re.compile(r"^site-t_\d{8}T\d{6}\.\d{3}Z\.mcap$")
START_ISO = "2026-01-01T00:00:00+00:00"


def write_stream(tmp: Path, st, data, name="day.csv") -> Path:
    p = Passage(station=st, signals=[Signal(sensor=s, fs=FS, t0_ns=T0_NS, samples=data[i])
                                     for i, s in enumerate(st.sensors)])
    write_csv(p, tmp / name)
    (tmp / "station.toml").write_text(st.to_toml())
    return tmp / name


def source_data(csv: Path, st):
    """What the file source yields (the parsed CSV), as the recorder sees it."""
    from railrec.stream.sources.file import read_continuous

    return read_continuous(csv, st, T0_NS)


@pytest.fixture(scope="module")
def day(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("day")
    st = station()
    trains = [Train(speed=20, arrive_s=15), Train(speed=70, arrive_s=40, direction=-1),
              Train(axles=CH4_AXLES, loads=CH4_LOADS, speed=8, arrive_s=60)]
    data, truth = kinematic_stream(st, trains, 100, fs=FS, noise=300, drift=300, seed=4)
    csv = write_stream(tmp, st, data)
    return tmp, st, csv, truth


def test_record_file_source(day, tmp_path):
    tmp, st, csv, truth = day
    arch = tmp_path / "arch"
    s = record(f"file:{csv}", st, arch, status="off",
               source_options={"start_time": START_ISO, "block_s": 0.37})
    assert len(s.passages) == 3 and s.incomplete == 0 and not s.recovered
    channels, fs, t0, src = source_data(csv, st)
    assert fs == FS and t0 == T0_NS
    total = 0
    prev_end = 0
    for f, t in zip(s.passages, truth):
        f = Path(f)
        assert NAME_RE.match(f.name) and f.parent.name == "2026-01-01"
        assert f.parent.parent == arch / "site-t"
        p = read_passage(f)
        info = report_info(f)
        stream = info["stream"]
        assert stream["source"] == f"file:{csv.resolve()}"
        assert stream["incomplete"] is False and stream["gaps"] == []
        i0, n = stream["first_index"], stream["n_samples"]
        assert i0 >= prev_end
        prev_end = i0 + n
        assert i0 <= t["std_start"] and i0 + n >= t["std_end"]
        assert p.start_time_ns == T0_NS + round(i0 * 1e9 / FS)
        assert passage_name("site-t", p.start_time_ns)[1] == f.name
        for sig in p.signals:
            r = channels.index(sig.sensor.id)
            assert np.array_equal(sig.samples, src[r, i0:i0 + n].astype(np.float32).astype(np.float64))
        total += n
        # the recorder's file is exactly what write_passage makes of the same Passage
        again = tmp_path / "again.mcap"
        write_passage(p, again)
        assert again.read_bytes() == f.read_bytes()
    assert s.passage_samples == total
    assert s.idle_samples + s.passage_samples == src.shape[1]
    assert not list(arch.rglob("*" + PARTIAL_SUFFIX))
    assert (arch / "record.log").read_text().count("passage ") >= 3
    # a second run of the same source resumes at its end: nothing is recorded twice
    s2 = record(f"file:{csv}", st, arch, status="off", source_options={"start_time": START_ISO})
    assert s2.passages == [] and s2.skipped_samples == src.shape[1]


def test_keep_idle_files_hold_the_idle_stream(day, tmp_path):
    tmp, st, csv, truth = day
    s = record(f"file:{csv}", st, tmp_path / "a", status="off", keep_idle=True,
               source_options={"start_time": START_ISO}, resume=False)
    n_idle = 0
    for f in s.idle_files:
        p = read_passage(f)
        assert p.info["recording"]["idle"] is True
        n_idle += p.info["stream"]["n_samples"]
    assert n_idle == s.idle_samples > 0
    assert all("/idle/" in f for f in s.idle_files)
    from railrec.batch import discover

    assert sorted(discover(tmp_path / "a" / "site-t" / "2026-01-01")) == sorted(s.passages)


def _cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "railrec.cli", *args], capture_output=True,
                          text=True, timeout=600, **kw)


def test_cli_record_and_info(day, tmp_path):
    tmp, st, csv, truth = day
    r = _cli("record", f"file:{csv}", "--station", str(tmp / "station.toml"), "-o",
             str(tmp_path / "arch"), "--source-option", f"start_time={START_ISO}", "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert len(d["passages"]) == 3
    r = _cli("info", "--json", d["passages"][0])
    assert json.loads(r.stdout)["stream"]["first_index"] > 0
    r = _cli("record", "file:/nonexistent.csv", "--station", str(tmp / "station.toml"), "-o",
             str(tmp_path / "x"))
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and "nonexistent.csv" in r.stderr


@pytest.fixture(scope="module")
def slow(tmp_path_factory):
    """A slow train (2 m/s) that takes ~40 s to cross: long passages to interrupt."""
    tmp = tmp_path_factory.mktemp("slow")
    st = station()
    data, truth = kinematic_stream(st, [Train(axles=CH4_AXLES, loads=CH4_LOADS, speed=2.0,
                                              arrive_s=3)], 60, fs=FS, noise=300, seed=6)
    return tmp, st, write_stream(tmp, st, data), truth


def _start_realtime(tmp, csv, arch):
    return subprocess.Popen(
        [sys.executable, "-m", "railrec.cli", "record", f"file:{csv}", "--station",
         str(tmp / "station.toml"), "-o", str(arch), "--realtime", "--status", "log",
         "--source-option", f"start_time={START_ISO}", "--source-option", "block_s=0.05"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_partial(arch, proc, min_bytes=200_000, timeout=60):
    t = time.monotonic()
    while time.monotonic() - t < timeout:
        parts = list(arch.rglob("*" + PARTIAL_SUFFIX))
        if parts and parts[0].stat().st_size >= min_bytes:
            return parts[0]
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    raise AssertionError("no partial passage appeared")


def _stream_start_wall(arch) -> float:
    """Wall time of the log line of the stream's first block."""
    from datetime import datetime

    for line in (arch / "record.log").read_text().splitlines():
        if "stream:" in line:
            return datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f").timestamp()
    raise AssertionError("no stream line in the log")


def test_sigkill_loses_at_most_a_second_and_restart_recovers(slow, tmp_path):
    tmp, st, csv, truth = slow
    arch = tmp_path / "arch"
    proc = _start_realtime(tmp, csv, arch)
    _wait_partial(arch, proc)
    time.sleep(1.3)
    proc.send_signal(signal.SIGKILL)
    t_kill = time.time()
    proc.wait()
    partial = list(arch.rglob("*" + PARTIAL_SUFFIX))
    assert len(partial) == 1
    received = (t_kill - _stream_start_wall(arch)) * FS  # upper bound of what it had received
    # restart: the partial passage becomes a valid passage flagged incomplete, recording goes on
    s = record(f"file:{csv}", st, arch, status="off", source_options={"start_time": START_ISO})
    assert len(s.recovered) == 1 and not list(arch.rglob("*" + PARTIAL_SUFFIX))
    rec = read_passage(s.recovered[0])
    stream = rec.info["stream"]
    assert stream["incomplete"] is True and rec.info["recording"]["end_reason"] == "recovered"
    end = stream["first_index"] + stream["n_samples"]
    lost_s = (received - end) / FS
    print(f"SIGKILL: {lost_s:.3f} s lost (upper bound)")
    assert lost_s <= 1.0 + 0.05 + 0.3  # chunk + segmenter step (1 s) + a block + log/wall slack
    channels, fs, t0, src = source_data(csv, st)
    i0 = stream["first_index"]
    for sig in rec.signals:
        r = channels.index(sig.sensor.id)
        assert np.array_equal(sig.samples, src[r, i0:end].astype(np.float32).astype(np.float64))
    # recording resumed right after the recovered part, to the end of the file
    assert s.skipped_samples == end
    assert s.passages and read_passage(s.passages[0], signals=False).info["stream"]["first_index"] == end
    # the passage cut by the kill goes on as its next part, linked to the recovered one
    nxt = read_passage(s.passages[0], signals=False).info["recording"]
    assert nxt["part"] == 2 and nxt["previous_part"] == Path(s.recovered[0]).name
    assert nxt["first_part"] == Path(s.recovered[0]).name


@pytest.fixture(scope="module")
def late(tmp_path_factory):
    """A 2 m/s train arriving after 20 s of quiet: the whole pre-margin is in the stream."""
    tmp = tmp_path_factory.mktemp("late")
    st = station()
    data, truth = kinematic_stream(st, [Train(axles=CH4_AXLES, loads=CH4_LOADS, speed=2.0,
                                              arrive_s=20)], 45, fs=FS, noise=300, seed=7)
    return tmp, st, write_stream(tmp, st, data), truth


def test_sigkill_before_the_passage_start_is_fixed_loses_at_most_a_chunk(late, tmp_path):
    """The partial file opens at the trigger (with the longest pre-margin) and is streamed
    before the segmenter fixes the start: a kill in that phase loses <= one chunk (0.5 s)."""
    tmp, st, csv, truth = late
    ref = record(f"file:{csv}", st, tmp_path / "ref", status="off",
                 source_options={"start_time": START_ISO})
    ref_first = read_passage(ref.passages[0], signals=False).info["stream"]["first_index"]
    arch = tmp_path / "arch"
    proc = _start_realtime(tmp, csv, arch)
    _wait_partial(arch, proc, min_bytes=1)
    time.sleep(0.8)  # the 3.6 m site takes 1.8 s at 2 m/s: the start is not fixed yet
    proc.send_signal(signal.SIGKILL)
    t_kill = time.time()
    proc.wait()
    received = (t_kill - _stream_start_wall(arch)) * FS  # upper bound of what it had received
    s = record(f"file:{csv}", st, arch, status="off", source_options={"start_time": START_ISO})
    assert len(s.recovered) == 1 and not list(arch.rglob("*" + PARTIAL_SUFFIX))
    rec = read_passage(s.recovered[0])
    stream = rec.info["stream"]
    # killed before the start was fixed: the recovered part holds the longest pre-margin
    assert stream["first_index"] < ref_first
    assert Path(s.recovered[0]).name == passage_name(st.name, rec.signals[0].t0_ns)[1]
    end = stream["first_index"] + stream["n_samples"]
    lost_s = (received - end) / FS
    print(f"SIGKILL before the start is fixed: {lost_s:.3f} s lost (upper bound)")
    assert lost_s <= 0.5 + 0.05 + 0.3  # chunk + a block + log/wall slack
    channels, fs, t0, src = source_data(csv, st)
    i0 = stream["first_index"]
    for sig in rec.signals:
        r = channels.index(sig.sensor.id)
        assert np.array_equal(sig.samples, src[r, i0:end].astype(np.float32).astype(np.float64))
    assert s.skipped_samples == end


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_sigterm_finishes_the_passage_and_exits_0(slow, tmp_path, sig):
    tmp, st, csv, truth = slow
    arch = tmp_path / "arch"
    proc = _start_realtime(tmp, csv, arch)
    _wait_partial(arch, proc, min_bytes=100_000)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert f"stopped by {sig.name}" in out
    assert not list(arch.rglob("*" + PARTIAL_SUFFIX))
    files = sorted((arch / "site-t").rglob("*.mcap"))
    assert len(files) == 1
    p = read_passage(files[0], signals=False)
    assert p.info["recording"]["end_reason"] == "stop"


def test_analyzers_in_workers_and_catalog(day, tmp_path):
    tmp, st, csv, truth = day
    cat = tmp_path / "cat.db"
    s = record(f"file:{csv}", st, tmp_path / "arch", status="off", analyzers=["tda"],
               catalog=cat, source_options={"start_time": START_ISO})
    assert s.analyzed == 3 and s.analysis_failed == 0
    from railrec.catalog import query

    for f, t in zip(s.passages, truth):
        p = read_passage(f, signals=False)
        assert p.estimates["tda"]["summary"]["direction"] == t["direction"]
    cols, rows = query(cat, "SELECT COUNT(*) FROM passages")
    assert rows[0][0] == 3
    cols, rows = query(cat, "SELECT COUNT(DISTINCT path) FROM estimates WHERE analyzer = 'tda'")
    assert rows[0][0] == 3


@pytest.fixture
def small_disk(tmp_path):
    """A real 1.5 MB filesystem (tmpfs; needs root, else the test is skipped)."""
    d = tmp_path / "disk"
    d.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1536k", "tmpfs", str(d)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs: {r.stderr.strip()}")
    try:
        yield d
    finally:
        subprocess.run(["umount", "-l", str(d)], capture_output=True)


def test_full_disk_is_a_one_line_error_and_finished_passages_stay(tmp_path, small_disk):
    st = station()
    trains = [Train(speed=10, arrive_s=10 + 25 * k, direction=(-1) ** k) for k in range(12)]
    data, truth = kinematic_stream(st, trains, 320, fs=FS, noise=300, seed=12)
    csv = write_stream(tmp_path, st, data)
    ref = record(f"file:{csv}", st, tmp_path / "ref", status="off",
                 source_options={"start_time": START_ISO})
    assert len(ref.passages) == 12
    r = _cli("-q", "record", f"file:{csv}", "--station", str(tmp_path / "station.toml"), "-o",
             str(small_disk / "arch"), "--source-option", f"start_time={START_ISO}")
    assert r.returncode == 1
    assert r.stderr.count("\n") == 1 and "disk is full" in r.stderr, r.stderr
    done = sorted((small_disk / "arch" / "site-t").rglob("*.mcap"))
    assert 0 < len(done) < 12
    by_name = {Path(p).name: Path(p) for p in ref.passages}
    for f in done:  # every finished passage is intact: the same bytes as without a full disk
        assert f.read_bytes() == by_name[f.name].read_bytes()


def test_long_passage_parts_are_linked(slow, tmp_path):
    tmp, st, csv, truth = slow
    s = record(f"file:{csv}", st, tmp_path / "arch", status="off", trigger={"max_duration_s": 10},
               source_options={"start_time": START_ISO})
    ps = [read_passage(f, signals=False) for f in s.passages]
    assert len(ps) >= 4
    names = [Path(f).name for f in s.passages]
    for k, p in enumerate(ps):
        rec = p.info["recording"]
        assert rec["part"] == k + 1
        if k:
            assert rec["first_part"] == names[0] and rec["previous_part"] == names[k - 1]
            prev = ps[k - 1].info["stream"]
            assert p.info["stream"]["first_index"] == prev["first_index"] + prev["n_samples"]
    assert [p.info["recording"]["end_reason"] for p in ps[:-1]] == ["max_duration"] * (len(ps) - 1)


def test_gap_inside_a_passage_is_nan_filled_and_recorded(tmp_path):
    from tests.stream.streams import ListSource, blocks

    st = station()
    data, truth = kinematic_stream(st, [Train(speed=10, arrive_s=5)], 20, fs=FS, noise=300, seed=3)
    g = truth[0]["std_start"] + 3000
    src = ListSource(st, blocks(data, st, FS, size=1000, gaps={g: 123}))
    s = record(src, st, tmp_path / "arch", status="off")
    assert s.gaps == [[g, 123]]
    assert len(s.passages) == 1
    p = read_passage(s.passages[0])
    stream = p.info["stream"]
    assert stream["gaps"] == [[g, 123]]
    i0 = stream["first_index"]
    x = p.signals[0].samples
    assert np.isnan(x[g - i0:g - i0 + 123]).all() and not np.isnan(x[:g - i0]).any()
    assert not np.isnan(x[g - i0 + 123:]).any()
    r = st.ids.index(p.signals[0].sensor.id)
    assert np.array_equal(x[g - i0 + 123:], data[r, g:g + len(x) - (g - i0 + 123)].astype(np.float32))


def test_idle_files_never_cross_a_full_hour(tmp_path):
    from tests.stream.streams import ListSource, blocks

    st = station()
    data, _ = kinematic_stream(st, [], 30, fs=FS, noise=300, seed=1)
    t0 = T0_NS + (3600 - 10) * 10**9  # 00:59:50
    s = record(ListSource(st, blocks(data, st, FS, size=1500, t0_ns=t0)), st, tmp_path / "a",
               status="off", keep_idle=True)
    assert s.passages == [] and len(s.idle_files) == 2
    a, b = (read_passage(f) for f in sorted(s.idle_files))
    assert a.info["stream"]["n_samples"] == 10 * FS and b.start_time_ns == T0_NS + 3600 * 10**9
    assert a.info["stream"]["source"] == "mem:test"
    assert np.array_equal(np.concatenate([a.signals[0].samples, b.signals[0].samples]),
                          data[0].astype(np.float32))


def test_stream_of_some_sensors_makes_readable_passages(tmp_path):
    from tests.stream.streams import ListSource, blocks

    st = station()
    data, truth = kinematic_stream(st, [Train(speed=15, arrive_s=3)], 15, fs=FS, noise=300, seed=5)
    sub = [0, 1, 4, 5]  # the first and last sleeper only, channel order reversed
    bl = [type(b)(tuple(b.channels[i] for i in sub[::-1]), b.fs, b.t0_ns, b.first_index,
                  b.data[sub[::-1]]) for b in blocks(data, st, FS)]
    s = record(ListSource(st, bl), st, tmp_path / "a", status="off")
    assert len(s.passages) == 1
    p = read_passage(s.passages[0])
    assert [x.sensor.id for x in p.signals] == [st.sensors[i].id for i in sub]
    i0 = p.info["stream"]["first_index"]
    n = p.info["stream"]["n_samples"]
    assert np.array_equal(p.signals[2].samples, data[4, i0:i0 + n].astype(np.float32))


@pytest.mark.slow
def test_repeated_sigkill_never_changes_finished_passages(tmp_path):
    import hashlib

    st = station()
    trains = [Train(speed=v, arrive_s=a, direction=d) for v, a, d in
              [(10, 3, 1), (4, 14, -1), (20, 30, 1), (2, 38, 1), (30, 60, -1)]]
    data, truth = kinematic_stream(st, trains, 75, fs=FS, noise=300, seed=21)
    csv = write_stream(tmp_path, st, data)
    arch = tmp_path / "arch"
    rng = np.random.default_rng(5)
    digests: dict[str, str] = {}
    for k in range(6):
        proc = _start_realtime(tmp_path, csv, arch)
        time.sleep(float(rng.uniform(4, 12)))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        for f in (arch / "site-t").rglob("*.mcap"):
            d = hashlib.sha256(f.read_bytes()).hexdigest()
            assert digests.setdefault(str(f), d) == d, f"{f} changed after it was written"
    s = record(f"file:{csv}", st, arch, status="off", source_options={"start_time": START_ISO})
    files = sorted((arch / "site-t").rglob("*.mcap"))
    for f in files:
        if str(f) in digests:
            assert hashlib.sha256(f.read_bytes()).hexdigest() == digests[str(f)]
    # passages never overlap, and each train's samples are in the archive
    spans = sorted((p.info["stream"]["first_index"], p.info["stream"]["first_index"]
                    + p.info["stream"]["n_samples"]) for p in (read_passage(f, signals=False)
                                                               for f in files))
    for (a0, a1), (b0, b1) in zip(spans, spans[1:]):
        assert a1 <= b0
    assert not list(arch.rglob("*" + PARTIAL_SUFFIX))


def test_view_streams_each_passage_to_a_rerun_server(tmp_path):
    """--view --connect: a real rerun server (127.0.0.1) saving what it receives to a file."""
    import socket
    import shutil as _sh

    from rerun.chunk import RrdReader

    from tests.stream.streams import ListSource, blocks

    rerun_bin = _sh.which("rerun") or str(Path(sys.executable).parent / "rerun")
    st = station()
    data, truth = kinematic_stream(st, [Train(speed=15, arrive_s=3),
                                        Train(speed=30, arrive_s=12, direction=-1)], 20,
                                   fs=FS, noise=300, seed=5)
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    out = tmp_path / "live.rrd"
    def ctrl_c_reaches_it():  # in the child: SIGINT as at a terminal, whatever this process
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})  # blocked or ignored
        signal.signal(signal.SIGINT, signal.SIG_DFL)

    # its own process group: `rerun` is a Python wrapper around the binary, and a Ctrl-C reaches
    # both (in the full suite the wrapper alone once never exited: the binary kept running)
    srv = subprocess.Popen([rerun_bin, "--save", str(out), "--bind", "127.0.0.1", "--port",
                            str(port)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           start_new_session=True, preexec_fn=ctrl_c_reaches_it)
    try:
        for _ in range(300):
            try:
                socket.create_connection(("127.0.0.1", port), 0.2).close()
                break
            except OSError:
                time.sleep(0.1)
        summ = record(ListSource(st, blocks(data, st, FS)), st, tmp_path / "a", status="off",
                      view=str(port))
        time.sleep(1.0)
    finally:
        os.killpg(srv.pid, signal.SIGINT)
        try:
            srv.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(srv.pid, signal.SIGKILL)
            srv.communicate()
            raise
    assert len(summ.passages) == 2
    ents = {c.entity_path for c in RrdReader(out).stream().to_chunks()}
    for f in summ.passages:
        name = Path(f).name[:-len(".mcap")]
        assert any(e.startswith(f"/{name}/") for e in ents), (name, sorted(ents)[:5])


def test_import_split_is_record_of_the_file(day, tmp_path):
    """`railrec import DAY.tdms --split -o ARCHIVE/` is the recorder's file: path: a TDMS day
    (written by npTDMS, waveform properties, several segments) gives the passages that
    `record file:` gives, with the samples of the file over each passage's index range."""
    from nptdms import ChannelObject, GroupObject, TdmsWriter

    from railrec.formats.export import tdms_timestamp

    tmp, st, csv, truth = day
    channels, fs, t0, src = source_data(csv, st)
    tdms = tmp_path / "day.tdms"
    kn = src / 1e3  # the station's unit
    with TdmsWriter(tdms) as w:
        for a, b in ((0, 70_000), (70_000, kn.shape[1])):
            objs = [GroupObject("site-t")] if a == 0 else []
            for j, sid in enumerate(channels):
                props = {"unit_string": "kN", "wf_start_time": tdms_timestamp(T0_NS),
                         "wf_increment": 1.0 / fs} if a == 0 else {}
                objs.append(ChannelObject("site-t", sid, kn[j, a:b], properties=props))
            w.write_segment(objs)
    arch = tmp_path / "arch"
    res = subprocess.run([sys.executable, "-m", "railrec.cli", "import", str(tdms), "--station",
                          str(tmp / "station.toml"), "--split", "-o", str(arch)],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    files = sorted(arch.rglob("*.mcap"))
    assert len(files) == len(truth) == 3 and "3 passages" in res.stdout
    ref = record(f"file:{csv}", st, tmp_path / "ref", status="off",
                 source_options={"start_time": START_ISO})
    assert [Path(f).name for f in ref.passages] == [f.name for f in files]
    for f, t in zip(files, truth):
        stream = report_info(f)["stream"]
        i0, n = stream["first_index"], stream["n_samples"]
        assert stream["source"] == f"file:{tdms.resolve()}" and not stream["incomplete"]
        assert i0 <= t["std_start"] and i0 + n >= t["std_end"]
        p = read_passage(f)
        for sig in p.signals:
            want = (kn[channels.index(sig.sensor.id), i0:i0 + n] * 1e3).astype(np.float32)
            assert np.array_equal(sig.samples, want.astype(np.float64))
    bad = subprocess.run([sys.executable, "-m", "railrec.cli", "import", str(tdms), "--station",
                          str(tmp / "station.toml"), "--split", "--resample", "-o", str(arch)],
                         capture_output=True, text=True, timeout=600)
    assert bad.returncode != 0 and "--resample does not go with --split" in bad.stderr


def test_status_log_lines_every_60_s_or_on_change(caplog):
    """Log mode (no terminal): a status line when trains/passages/state change, else every
    60 s (the recorder calls update() after every block: it used to log every 10 s)."""
    import logging

    from railrec.stream.recorder import _Status

    s = _Status("log")
    d = {"trains": 0, "passages": 0, "queue": 0, "lag_s": 0.0, "speed": 1.0, "in_passage": False}
    with caplog.at_level(logging.INFO, logger="railrec"):
        for k in range(200):
            s.update(dict(d, speed=float(k)))
        for k in range(200):
            s.update(dict(d, trains=1, in_passage=True, lag_s=k / 10))
        s.last -= 61.0  # a minute later, nothing changed: one line
        s.update(dict(d, trains=1, in_passage=True))
        s.update(dict(d, trains=1, in_passage=True))
    lines = [r.getMessage() for r in caplog.records if "status:" in r.getMessage()]
    assert len(lines) == 3, lines
    assert "IN PASSAGE" in lines[1] and "trains 1" in lines[2]
