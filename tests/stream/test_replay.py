"""railrec replay: time order, pacing, and --to tcp:// as the reference sender (real socket,
real CLI subprocess) received by the tcp:// source gives back every sample of every passage."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from railrec.mcapio import read_passage, write_passage
from railrec.passage import Passage, Signal
from railrec.station import Sensor, Station
from railrec.stream import replay as rp
from railrec.stream.sources.tcp import TcpSource
from tests.conftest import run_cli

STATION = Station("site-a", (
    Sensor("s64l", "load_cell", 37.8, "left", "kN"),
    Sensor("s64r", "load_cell", 37.8, "right", "kN"),
    Sensor("g1", "strain_gauge", 38.0, "left", "ustrain"),
))
T0 = 1_765_000_000_000_000_000
FS = 2000.0


def _passage(first_index: int, n: int, seed: int, fs=FS, t0=T0, stream=True) -> Passage:
    """Samples as a recorder makes them: float32 in station units times the SI factor."""
    rng = np.random.default_rng(seed)
    sigs = []
    start = t0 + int(round(first_index * 1e9 / fs))
    for s in STATION.sensors:
        raw = rng.normal(50, 20, n).astype(np.float32)
        sigs.append(Signal(s, fs, start, raw.astype(np.float64) * s.to_si))
    info = {"start_time_ns": start}
    if stream:
        info["stream"] = {"source": "test", "first_index": first_index, "n_samples": n,
                          "gaps": [], "incomplete": False}
    return Passage(STATION, sigs, info=info)


def _archive(tmp_path, specs):
    day = tmp_path / "archive" / "site-a" / "2025-12-06"
    day.mkdir(parents=True)
    out = []
    for k, (fi, n) in enumerate(specs):
        p = _passage(fi, n, seed=k)
        # names out of time order on purpose: replay sorts by start time
        f = day / f"p{len(specs) - k}.mcap"
        write_passage(p, f)
        out.append(p)
    return tmp_path / "archive", out


class Receiver:
    def __init__(self, end_exit: bool = True):
        self.src = TcpSource("tcp://127.0.0.1:0" + ("?end=exit" if end_exit else ""), STATION)
        self.blocks = []
        self.t = threading.Thread(target=lambda: self.blocks.extend(self.src.blocks()), daemon=True)
        self.t.start()
        self.port = self.src.wait_listening()[1]

    def join(self):
        self.t.join(60)
        assert not self.t.is_alive()
        return self.blocks


def test_parse_time_rate_and_target():
    assert rp.parse_time("2025-12-06T10:00:00Z") == rp.parse_time("2025-12-06T10:00:00") \
        == rp.parse_time("1765015200")
    assert rp.parse_time("2025-12-06T11:00:00+01:00") == 1765015200 * 10**9
    with pytest.raises(rp.ReplayError, match="not an ISO 8601"):
        rp.parse_time("yesterday", "--since")
    assert rp.parse_rate("max") == math.inf and rp.parse_rate("10") == 10
    for bad in ("0", "-1", "fast"):
        with pytest.raises(rp.ReplayError, match="must be a factor"):
            rp.parse_rate(bad)
    assert rp.parse_tcp_target("tcp://127.0.0.1:9000") == ("127.0.0.1", 9000)
    with pytest.raises(rp.ReplayError, match="must be 'rerun' or tcp://"):
        rp.parse_tcp_target("udp://x:1")


def test_pacer_follows_the_stream_clock_and_skips_idle():
    now = [0.0]
    slept = []

    def sleep(d):
        slept.append(round(d, 6))
        now[0] += d

    p = rp.Pacer(10.0, skip_idle=False, clock=lambda: now[0], sleep=sleep)
    p.start_passage(0, None)
    p.wait(2 * 10**9)                    # 2 s of stream at 10x: 0.2 s
    p.start_passage(62 * 10**9, 2 * 10**9)
    p.wait(63 * 10**9)                   # idle minute is waited for: due at 6.3 s
    assert slept == [0.2, 6.1]
    now[0], slept[:] = 0.0, []
    q = rp.Pacer(10.0, skip_idle=True, clock=lambda: now[0], sleep=sleep)
    q.start_passage(0, None)
    q.wait(2 * 10**9)
    q.start_passage(62 * 10**9, 2 * 10**9)
    q.wait(63 * 10**9)                   # idle skipped: due at 0.3 s
    assert slept == [0.2, 0.1]


def test_plan_sorts_by_time_and_filters(tmp_path):
    arch, ps = _archive(tmp_path, [(0, 4000), (200_000, 3000), (100_000, 2000)])
    items = rp.plan([arch])
    assert [it.first_index for it in items] == [0, 100_000, 200_000]
    since = T0 + 40 * 10**9       # after the first passage's end (2 s long)
    until = T0 + 60 * 10**9       # before the third passage's start (100 s)
    assert [it.first_index for it in rp.plan([arch], since, until)] == [100_000]
    with pytest.raises(rp.ReplayError, match="no passages"):
        rp.plan([arch], T0 + 10**12)
    with pytest.raises(rp.ReplayError, match="no such file"):
        rp.plan([tmp_path / "nope"])


def test_replay_to_tcp_gives_back_every_sample_at_its_index(tmp_path):
    specs = [(1000, 4000), (90_000, 70_000), (400_000, 3000)]   # one passage > 65536 samples
    arch, ps = _archive(tmp_path, specs)
    rx = Receiver()
    res = run_cli("replay", arch, "--rate", "max", "--to", f"tcp://127.0.0.1:{rx.port}",
                  timeout=120)
    assert res.returncode == 0, res.stderr
    assert "3 passage(s)" in res.stdout
    blocks = rx.join()
    assert {(b.t0_ns, b.fs, b.channels) for b in blocks} == {(T0, FS, tuple(STATION.ids))}
    # contiguous runs of blocks == the passages; gaps between them are index gaps
    runs = []
    for b in blocks:
        if runs and runs[-1][1] == b.first_index:
            runs[-1][1] = b.end_index
            runs[-1][2].append(b.data)
        else:
            runs.append([b.first_index, b.end_index, [b.data]])
    assert [(a, e - a) for a, e, _ in runs] == specs
    files = sorted(arch.rglob("*.mcap"), key=lambda f: read_passage(f).start_time_ns)
    for (_, _, parts), f in zip(runs, files):
        got = np.concatenate(parts, axis=1)
        want = np.vstack([s.samples for s in read_passage(f).signals])
        np.testing.assert_array_equal(got, want)     # bit for bit, through float32 on the wire


def test_replay_of_unstreamed_passages_uses_their_start_times(tmp_path):
    d = tmp_path / "a"
    d.mkdir()
    write_passage(_passage(0, 100, 1, stream=False, t0=T0), d / "x.mcap")
    write_passage(_passage(0, 100, 2, stream=False, t0=T0 + 10**9), d / "y.mcap")
    rx = Receiver()
    s = rp.send_tcp(rp.plan([d]), "127.0.0.1", rx.port, rate=math.inf)
    assert (s.passages, s.samples, s.connections) == (2, 200, 1)
    assert [(b.first_index, b.n) for b in rx.join()] == [(0, 100), (2000, 100)]


def test_rate_change_in_the_archive_opens_a_new_stream(tmp_path):
    d = tmp_path / "a"
    d.mkdir()
    write_passage(_passage(0, 100, 1), d / "x.mcap")
    write_passage(_passage(500, 100, 2, fs=5000.0, t0=T0 + 10**9), d / "y.mcap")
    rx = Receiver(end_exit=False)  # keeps listening: the second connection is not a race
    s = rp.send_tcp(rp.plan([d]), "127.0.0.1", rx.port, rate=math.inf)
    assert s.connections == 2
    deadline = time.monotonic() + 30
    while sum(b.n for b in rx.blocks) < 200 and time.monotonic() < deadline:
        time.sleep(0.05)  # the second connection's frames may still be in the socket
    rx.src.close()
    blocks = rx.join()
    assert [b.fs for b in blocks] == [FS, 5000.0]  # a new stream at the new rate
    assert [b.n for b in blocks] == [100, 100]


def test_real_time_replay_takes_the_stream_time(tmp_path):
    d = tmp_path / "a"
    d.mkdir()
    write_passage(_passage(0, 1000, 1), d / "x.mcap")          # 0.5 s
    write_passage(_passage(3000, 1000, 2), d / "y.mcap")       # 1 s later, 0.5 s long
    rx = Receiver()
    s = rp.send_tcp(rp.plan([d]), "127.0.0.1", rx.port, rate=1.0)
    rx.join()
    fast = rp.send_tcp(rp.plan([d]), "127.0.0.1", Receiver().port, rate=math.inf)
    skip = rp.send_tcp(rp.plan([d]), "127.0.0.1", Receiver().port, rate=1.0, skip_idle=True)
    # paced: 2 s of stream (first frame due after 0.1 s); skip-idle leaves out the 1 s idle
    assert s.seconds > skip.seconds > fast.seconds
    assert s.seconds - skip.seconds > 0.5


def test_cli_errors_are_one_line(tmp_path):
    res = run_cli("replay", tmp_path / "missing", "--to", "tcp://127.0.0.1:9")
    assert res.returncode == 1 and "no such file or directory" in res.stderr
    d = tmp_path / "a"
    d.mkdir()
    write_passage(_passage(0, 100, 1), d / "x.mcap")
    import socket
    with socket.socket() as s:          # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    res = run_cli("replay", d, "--rate", "max", "--to", f"tcp://127.0.0.1:{port}",
                  env={"RAILREC_CONNECT_TIMEOUT_S": "1"}, timeout=60)
    assert res.returncode == 1 and "nothing listens on" in res.stderr, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


def test_replay_to_rerun_file(tmp_path):
    arch, ps = _archive(tmp_path, [(0, 4000), (200_000, 3000)])
    out = tmp_path / "day.rrd"
    res = run_cli("replay", arch, "--rate", "max", "--to", "rerun", "-o", out, timeout=120)
    assert res.returncode == 0, res.stderr
    assert out.stat().st_size > 1000
    assert not list(tmp_path.glob(".railrec-tmp-*"))
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    exe = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")
    if exe:
        dump = subprocess.run([exe, "rrd", "print", "-v", str(out)], capture_output=True,
                              text=True, timeout=120).stdout
        assert "/day/trains" in dump and "/day/signals/s64l_kN" in dump


@pytest.mark.parametrize("resend_s", [0.0, 20.0, "auto"])
def test_sender_reconnects_to_a_restarted_receiver_and_goes_on(tmp_path, resend_s):
    """The receiver dies mid-stream; a new one on the same port gets the rest (with a
    retransmit buffer longer than the stream: everything from index 0; ``auto``, the default,
    keeps the socket buffers plus 16 s, more than this 10 s stream)."""
    import socket
    import time

    d = tmp_path / "a"
    d.mkdir()
    write_passage(_passage(0, 20_000, 1), d / "x.mcap")            # 10 s at 2 kHz
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    port = srv.getsockname()[1]
    result = {}
    th = threading.Thread(target=lambda: result.update(s=rp.send_tcp(
        rp.plan([d]), "127.0.0.1", port, rate=20.0, reconnect_s=20, resend_s=resend_s)),
        daemon=True)
    th.start()
    conn, _ = srv.accept()
    got_bytes = 0
    while got_bytes < 20_000:                        # header and some frames
        got_bytes += len(conn.recv(65536))
    conn.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
    conn.close()                                     # RST: the receiver is gone
    srv.close()
    time.sleep(0.3)
    rx = TcpSource(f"tcp://127.0.0.1:{port}?end=exit", STATION)
    got = []
    t2 = threading.Thread(target=lambda: got.extend(rx.blocks()), daemon=True)
    t2.start()
    th.join(30)
    t2.join(30)
    s = result["s"]
    assert s.reconnects == 1 and s.connections == 2
    assert got and got[-1].end_index == 20_000       # the stream went on to its end
    idx = [b.first_index for b in got]
    assert all(x.end_index == y.first_index for x, y in zip(got, got[1:]))   # contiguous
    ev = s.resends[0]
    assert ev["failed_index"] > 0 and ev["unacked_bytes"] >= 0 and ev["wait_s"] >= 0
    if resend_s:
        assert got[0].first_index == 0 and ev["resent_from"] == 0
    else:
        assert got[0].first_index > 0 and ev["resent_from"] == ev["failed_index"]


def test_resend_default_and_bad_values():
    """``auto`` keeps the two socket buffers and one more read at 4 bytes a value, plus 16 s;
    a bad --resend is a one-line error of the CLI."""
    import subprocess

    from tests.conftest import railrec_exe

    assert rp.resend_samples("auto", 2000.0, 12, 131072) == 8192 + 32000
    assert rp.resend_samples(2.5, 2000.0, 12, 131072) == 5000
    assert rp.parse_resend("auto") == "auto" and rp.parse_resend("3") == 3.0
    for bad in ("-1", "soon", "nan"):
        with pytest.raises(rp.ReplayError, match="--resend"):
            rp.parse_resend(bad)
    r = subprocess.run(railrec_exe() + ["replay", ".", "--to", "tcp://127.0.0.1:9", "--resend",
                        "soon"], capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "--resend 'soon' must be 'auto' or seconds >= 0" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def _passages(archive):
    from railrec.mcapio import TMP_PREFIX

    out = {}
    for f in sorted(archive.rglob("*.mcap")):
        if f.name.startswith(TMP_PREFIX) or "idle" in f.parts:
            continue
        p = read_passage(f)
        out[p.info["stream"]["first_index"]] = (f, p)
    return out


def test_replay_into_a_recorder_gives_back_the_same_passages(tmp_path):
    """sim: -> recorder A (with tda); replay A --to tcp:// -> recorder B (with tda):
    B holds the same passages (same first index, same samples bit for bit, equal estimates).

    A keeps its idle stream (--keep-idle), so the replay sends the complete stream: the
    recorder's detector sees what it saw the first time. (Without the idle files the passages
    come back with the same samples where they overlap, but a detector restarting after each
    index gap can place a passage start a few windows differently.)"""
    import socket
    import subprocess

    from railrec.simulate.layouts import layout_station
    from tests.conftest import railrec_exe

    st = layout_station("L7")
    st_file = tmp_path / "st.toml"
    st_file.write_text(st.to_toml())
    a, b = tmp_path / "A", tmp_path / "B"
    res = run_cli("record", "sim:?seed=11&rate=max&duration=400&headway=15&gap=10&snr=12-20"
                  "&mix=wagon:2,chapter4:1,braking:1&start=2025-12-06T00:00:00Z",
                  "--station", st_file, "-o", a, "--with", "tda", "--keep-idle", timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    pa = _passages(a)
    assert len(pa) >= 4
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rec = subprocess.Popen(railrec_exe() + ["record", f"tcp://127.0.0.1:{port}?end=exit",
                                            "--station", str(st_file), "-o", str(b),
                                            "--with", "tda"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        res = run_cli("replay", a, "--rate", "max", "--to", f"tcp://127.0.0.1:{port}",
                      timeout=600)
        assert res.returncode == 0, res.stderr[-2000:]
        out, err = rec.communicate(timeout=600)
    finally:
        if rec.poll() is None:
            rec.kill()
    assert rec.returncode == 0, err[-2000:]
    pb = _passages(b)
    assert sorted(pb) == sorted(pa)
    for k, (fa, p) in pa.items():
        fb, q = pb[k]
        assert fb.name == fa.name                       # same UTC start -> same file name
        assert q.info["stream"]["n_samples"] == p.info["stream"]["n_samples"]
        for sa, sb in zip(p.signals, q.signals):
            np.testing.assert_array_equal(sa.samples, sb.samples)
        assert q.estimates["tda"]["summary"] == p.estimates["tda"]["summary"]
