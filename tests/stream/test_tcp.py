"""tcp:// source: real sockets on 127.0.0.1, a real sender thread, no mocks."""

from __future__ import annotations

import logging
import socket
import threading
import time

import numpy as np
import pytest

from railrec.errors import SourceError
from railrec.station import Sensor, Station
from railrec.stream.protocol import encode_end, encode_frame, encode_header
from railrec.stream.source import StreamHeader, open_source
from railrec.stream.sources.tcp import TcpSource, parse_tcp_spec

STATION = Station("site-a", (
    Sensor("s64l", "load_cell", 37.8, "left", "kN"),
    Sensor("s64r", "load_cell", 37.8, "right", "kN"),
    Sensor("g1", "strain_gauge", 38.0, "left", "ustrain"),
))
IDS = ("s64l", "s64r", "g1")
T0 = 1_765_000_000_000_000_000


def header(channels=IDS, fs=2000.0, t0=T0, station="site-a", units=None) -> bytes:
    return encode_header(StreamHeader(station, tuple(channels), fs, t0, units or {}))


class Running:
    """A TcpSource iterated in a background thread, collecting its blocks."""

    def __init__(self, spec="tcp://127.0.0.1:0"):
        self.src = open_source(spec, STATION)
        self.blocks = []
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.error = None
        self.thread.start()
        self.addr = self.src.wait_listening(10)

    def _run(self):
        try:
            for b in self.src.blocks():
                self.blocks.append(b)
        except BaseException as err:  # surfaced by stop()
            self.error = err

    def send(self, *parts: bytes, close=True) -> socket.socket:
        s = socket.create_connection(self.addr, timeout=10)
        for p in parts:
            s.sendall(p)
        if close:
            s.close()
        return s

    def wait(self, cond, timeout=10.0):
        end = time.monotonic() + timeout
        while not cond():
            if time.monotonic() > end:
                raise AssertionError(f"timed out; stats {self.src.stats}, errors {self.src.errors}")
            time.sleep(0.01)

    def stop(self):
        self.src.close()
        self.thread.join(10)
        assert not self.thread.is_alive()
        if self.error:
            raise self.error
        return self.blocks


def frame(index, n, value=None, nch=3):
    v = np.arange(n * nch, dtype=np.float32).reshape(nch, n) + index if value is None else \
        np.full((nch, n), value, np.float32)
    return encode_frame(index, v), v


def test_spec_parsing_binds_loopback_unless_an_address_is_named():
    assert parse_tcp_spec("tcp://:9000") == ("127.0.0.1", 9000, {})
    assert parse_tcp_spec("tcp://localhost:9000?end=exit") == ("127.0.0.1", 9000, {"end": "exit"})
    assert parse_tcp_spec("tcp://0.0.0.0:9000")[0] == "0.0.0.0"
    for bad, match in [("tcp://127.0.0.1", "has no port"), ("tcp://h:x", "port must be"),
                       ("tcp://h:1/x", "unexpected path")]:
        with pytest.raises(SourceError, match=match):
            TcpSource(bad, STATION)
    with pytest.raises(SourceError, match=r"unknown option\(s\) \['foo'\]"):
        TcpSource("tcp://:1?foo=1", STATION)


def test_port_in_use_is_a_one_line_error():
    r = Running()
    try:
        other = TcpSource(f"tcp://127.0.0.1:{r.addr[1]}", STATION)
        with pytest.raises(SourceError, match="cannot listen: port in use"):
            next(other.blocks())
    finally:
        r.stop()


def test_frames_arrive_in_si_units_with_their_indices():
    r = Running()
    b1, v1 = frame(0, 50)
    b2, v2 = frame(50, 30)
    r.send(header(), b1, b2, encode_end(80))
    r.wait(lambda: r.src.stats["samples"] == 80)
    blocks = r.stop()
    assert [(b.first_index, b.n) for b in blocks] == [(0, 50), (50, 30)]
    b = blocks[0]
    assert b.channels == IDS and b.fs == 2000.0 and b.t0_ns == T0 and b.data.dtype == np.float64
    np.testing.assert_array_equal(b.data[:2], v1[:2].astype(np.float64) * 1e3)  # kN -> N
    np.testing.assert_array_equal(b.data[2], v1[2].astype(np.float64) * 1e-6)  # ustrain -> strain


def test_header_units_override_station_units():
    r = Running()
    b1, v1 = frame(0, 10)
    r.send(header(units={"s64l": "N", "g1": "strain"}), b1)
    r.wait(lambda: r.src.stats["samples"] == 10)
    (b,) = r.stop()
    np.testing.assert_array_equal(b.data[0], v1[0])
    np.testing.assert_array_equal(b.data[1], v1[1].astype(np.float64) * 1e3)
    np.testing.assert_array_equal(b.data[2], v1[2])


def test_reconnect_continues_indices_and_a_gap_stays_a_gap():
    r = Running()
    r.send(header(), frame(0, 100)[0], frame(100, 100)[0])          # disconnect without end
    r.wait(lambda: r.src.stats["connections"] == 1 and r.src._conn is None)
    r.send(header(), frame(200, 100)[0])                             # continues
    r.wait(lambda: r.src.stats["samples"] == 300)
    r.send(header(), frame(1000, 50)[0])                             # gap of 700 samples
    r.wait(lambda: r.src.stats["samples"] == 350)
    blocks = r.stop()
    assert [(b.first_index, b.end_index) for b in blocks] == [(0, 100), (100, 200), (200, 300),
                                                              (1000, 1050)]
    assert r.src.stats["connections"] == 3 and r.src.stats["errors"] == 0


def test_reconnect_that_resends_is_trimmed_and_going_back_in_a_connection_fails(caplog):
    caplog.set_level(logging.WARNING, logger="railrec")
    r = Running()
    r.send(header(), frame(0, 100)[0])
    r.wait(lambda: r.src.stats["samples"] == 100 and r.src._conn is None)
    b2, v2 = frame(50, 100)
    r.send(header(), b2)                                   # re-sends 50..99, then 100..149
    r.wait(lambda: r.src.stats["samples"] == 150)
    r.send(header(), frame(150, 10)[0], frame(140, 10)[0])  # back inside one connection
    r.wait(lambda: r.src.stats["errors"] == 1)
    r.send(header(), frame(160, 10)[0])                    # listener still there
    r.wait(lambda: r.src.stats["samples"] == 170)
    blocks = r.stop()
    assert [(b.first_index, b.n) for b in blocks] == [(0, 100), (100, 50), (150, 10), (160, 10)]
    np.testing.assert_array_equal(blocks[1].data[0], v2[0, 50:].astype(np.float64) * 1e3)
    assert r.src.stats["resent_dropped"] == 50
    assert "index 140 goes back (expected >= 160)" in r.src.errors[0]
    assert any("closed connection" in m and "goes back" in m for m in caplog.messages)


def test_reconnect_with_a_later_t0_rebases_indices():
    r = Running()
    r.send(header(), frame(0, 100)[0])
    r.wait(lambda: r.src.stats["samples"] == 100 and r.src._conn is None)
    # the gateway restarted and counts from 0 at t0 + 1 s (2000 samples later)
    r.send(header(t0=T0 + 1_000_000_000), frame(0, 10)[0])
    r.wait(lambda: r.src.stats["samples"] == 110)
    blocks = r.stop()
    assert [(b.first_index, b.t0_ns) for b in blocks] == [(0, T0), (2000, T0)]


def test_malformed_frame_closes_that_connection_only(caplog):
    caplog.set_level(logging.WARNING, logger="railrec")
    r = Running()
    import struct
    bad = struct.pack("<IQ", 70000, 10)                              # n > 65536
    r.send(header(), frame(0, 10)[0], bad, frame(10, 10)[0])
    r.wait(lambda: r.src.stats["errors"] == 1)
    r.send(header(), frame(10, 5)[0])
    r.wait(lambda: r.src.stats["samples"] == 15)
    blocks = r.stop()
    assert [(b.first_index, b.n) for b in blocks] == [(0, 10), (10, 5)]
    assert "n=70000 samples per channel, must be 1..65536" in r.src.errors[0]
    assert any("n=70000" in m for m in caplog.messages)


def test_garbage_header_and_truncated_frame_are_logged():
    r = Running()
    r.send(b"GET / HTTP/1.1\r\n\r\n")
    r.wait(lambda: r.src.stats["errors"] == 1)
    r.send(header(), frame(0, 10)[0][:-3])                          # disconnect mid-frame
    r.wait(lambda: r.src.stats["errors"] == 2)
    r.stop()
    assert "bad magic" in r.src.errors[0]
    assert "inside a frame" in r.src.errors[1]


def test_unknown_channel_and_station_mismatch_are_rejected():
    r = Running()
    r.send(header(channels=("s64l", "nope")), frame(0, 10, nch=2)[0])
    r.wait(lambda: r.src.stats["errors"] == 1)
    r.send(header(station="site-b"), frame(0, 10)[0])
    r.wait(lambda: r.src.stats["errors"] == 2)
    r.send(header(units={"g1": "kN"}), frame(0, 10)[0])
    r.wait(lambda: r.src.stats["errors"] == 3)
    r.send(header(channels=("g1", "s64l")), frame(0, 10, nch=2)[0])  # a subset, reordered: fine
    r.wait(lambda: r.src.stats["samples"] == 10)
    blocks = r.stop()
    assert len(blocks) == 1 and blocks[0].channels == ("g1", "s64l")
    assert "['nope'] are not sensors of station 'site-a'" in r.src.errors[0]
    assert "station 'site-b' is not this recorder's station 'site-a'" in r.src.errors[1]
    assert "unit 'kN' of 'g1' is not valid for a strain_gauge" in r.src.errors[2]


def test_rate_change_is_a_new_stream():
    r = Running()
    r.send(header(), frame(0, 100)[0], frame(100, 100)[0])
    r.wait(lambda: r.src.stats["samples"] == 200 and r.src._conn is None)
    r.send(header(fs=5000.0, t0=T0 + 10**9), frame(0, 100)[0])
    r.wait(lambda: r.src.stats["samples"] == 300)
    blocks = r.stop()
    assert [(b.fs, b.first_index, b.t0_ns) for b in blocks] == [
        (2000.0, 0, T0), (2000.0, 100, T0), (5000.0, 0, T0 + 10**9)]


def test_second_sender_is_refused_while_one_is_connected():
    r = Running()
    first = r.send(header(), frame(0, 10)[0], close=False)
    r.wait(lambda: r.src.stats["samples"] == 10)
    second = r.send(close=False)
    second.settimeout(5)
    assert second.recv(10) == b""                                    # closed by the listener
    second.close()
    first.sendall(frame(10, 10)[0])
    r.wait(lambda: r.src.stats["samples"] == 20)
    first.close()
    r.stop()
    assert r.src.stats["refused"] == 1


def test_end_exit_ends_the_iterator_and_close_drains_received_data():
    src = TcpSource("tcp://127.0.0.1:0?end=exit", STATION)
    got = []
    t = threading.Thread(target=lambda: got.extend(src.blocks()), daemon=True)
    t.start()
    addr = src.wait_listening()
    with socket.create_connection(addr) as s:
        s.sendall(header() + frame(0, 10)[0] + encode_end(10))
    t.join(10)
    assert not t.is_alive() and [b.n for b in got] == [10]

    # close(): data the kernel already holds is still delivered
    r = Running()
    s = r.send(header(), frame(0, 10)[0], close=False)
    r.wait(lambda: r.src.stats["samples"] == 10)
    r.src._closing.set()        # stop the loop first, as a signal handler would ...
    s.sendall(frame(10, 20)[0])  # ... while more data is in flight
    time.sleep(0.2)
    blocks = r.stop()
    s.close()
    assert sum(b.n for b in blocks) in (10, 30)  # the loop may have ended before the data came


def test_railrec_record_from_tcp_ends_cleanly_on_sigterm(tmp_path):
    """The real CLI listening on tcp://: a sender pushes noise; SIGTERM -> exit 0."""
    import signal
    import subprocess

    from tests.conftest import railrec_exe

    st_file = tmp_path / "st.toml"
    st_file.write_text(STATION.to_toml())
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rec = subprocess.Popen(railrec_exe() + ["record", f"tcp://127.0.0.1:{port}", "--station",
                                            str(st_file), "-o", str(tmp_path / "arch")],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                snd = socket.create_connection(("127.0.0.1", port), timeout=5)
                break
            except ConnectionRefusedError:
                assert time.monotonic() < deadline and rec.poll() is None, rec.stderr.read()
                time.sleep(0.1)
        rng = np.random.default_rng(0)
        snd.sendall(header())
        for k in range(20):
            snd.sendall(encode_frame(k * 200, rng.normal(0, 0.01, (3, 200)).astype(np.float32)))
        time.sleep(1.0)
        rec.send_signal(signal.SIGTERM)
        out, err = rec.communicate(timeout=60)
        snd.close()
    finally:
        if rec.poll() is None:
            rec.kill()
    assert rec.returncode == 0, err[-2000:]
    assert "sender 127.0.0.1" in err and "connected" in err
