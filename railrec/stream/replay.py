"""Replay an archive: passages in time order, with their original timing or faster.

Two sinks:

- :func:`send_tcp` — the reference sender of stream protocol v1: one stream
  per station and rate, each passage's samples at its stream sample indices
  (recorded passages: their ``stream.first_index``; others: from their start
  time), the idle time between passages as index gaps (nothing is sent for
  it). A recorder on the other end gets the same samples back.
- :func:`to_rerun` — one rerun timeline of the day: every passage's signals
  (decimated for display) at their UTC time, the estimates of every train
  and a marker per train.

Pacing (:class:`Pacer`): ``rate`` = 1 (real time), 10, ... or ``inf`` (as
fast as possible); ``skip_idle`` leaves out the wall-clock wait between
passages (the stream indices keep the gaps).
"""

from __future__ import annotations

import collections
import math
import socket
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Sequence
import os
from urllib.parse import urlsplit

import numpy as np

from railrec.errors import RailrecError
from railrec.log import logger
from railrec.mcapio import TMP_PREFIX, read_passage
from railrec.passage import Passage
from railrec.stream.protocol import MAX_SAMPLES, encode_end, encode_frame, encode_header
from railrec.stream.source import StreamHeader
from railrec.mcapio import TMP_PREFIX as _TP


class ReplayError(RailrecError):
    """Bad replay input (no passages, bad time, unreachable receiver, mixed stations)."""


@dataclass(frozen=True)
class Item:
    """One passage of the replay, from its metadata only.

    path : Path — passage file
    start_ns : int — UTC ns of the first sample
    duration_s : float — duration in s
    station : str — station name
    first_index : int or None — stream sample index of the first sample (recorded passages)
    idle : bool — an idle file of ``railrec record --keep-idle`` (the stream between passages)
    """

    path: Path
    start_ns: int
    duration_s: float
    station: str
    first_index: int | None
    idle: bool = False

    @property
    def end_ns(self) -> int:
        return self.start_ns + int(round(self.duration_s * 1e9))


def parse_time(value: str, what: str = "time") -> int:
    """ISO 8601 (UTC unless it names a zone) or seconds since the Unix epoch -> UTC ns."""
    v = value.strip()
    try:
        return int(round(float(v) * 1e9))
    except ValueError:
        pass
    try:
        dt = datetime.fromisoformat(v.replace("Z", "+00:00"))
    except ValueError:
        raise ReplayError(f"{what} {value!r} is not an ISO 8601 time or epoch seconds") from None
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=timezone.utc)
    return int(dt.timestamp()) * 1_000_000_000 + dt.microsecond * 1000


def parse_rate(value: str | float) -> float:
    """``1``, ``10``, any factor > 0, or ``max`` (as fast as possible) -> factor (inf for max)."""
    if isinstance(value, str) and value.strip().lower() in ("max", "inf"):
        return math.inf
    try:
        r = float(value)
    except (TypeError, ValueError):
        raise ReplayError(f"--rate {value!r} must be a factor > 0 (1, 10, ...) or 'max'") from None
    if not (r > 0 and math.isfinite(r)):
        raise ReplayError(f"--rate {value!r} must be a factor > 0 (1, 10, ...) or 'max'")
    return r


def find_passages(paths: Sequence[str | Path]) -> list[Path]:
    """Passage files named, or found (recursively, ``*.mcap``) in the directories named."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            out.extend(sorted(f for f in p.rglob("*.mcap")
                              if f.is_file() and not f.name.startswith(TMP_PREFIX)))
        elif p.is_file():
            out.append(p)
        else:
            raise ReplayError("no such file or directory", p)
    return out


def plan(paths: Sequence[str | Path], since_ns: int | None = None,
         until_ns: int | None = None, idle: bool = True) -> list[Item]:
    """The passages to play, in time order, that overlap [since, until).

    Idle files (``railrec record --keep-idle``, under ``<station>/idle/``) are included when
    ``idle`` is true: with them a replay sends the complete recorded stream.
    """
    items = []
    for f in find_passages(paths):
        p = read_passage(f, signals=False, estimates=False)
        stream = p.info.get("stream") if isinstance(p.info.get("stream"), dict) else {}
        fi = stream.get("first_index")
        rec = p.info.get("recording") if isinstance(p.info.get("recording"), dict) else {}
        items.append(Item(f, p.start_time_ns, float(p.info.get("duration_s", 0.0)),
                          p.station.name, int(fi) if isinstance(fi, int) else None,
                          bool(rec.get("idle", False))))
    if not idle:
        items = [it for it in items if not it.idle]
    items.sort(key=lambda it: (it.start_ns, str(it.path)))
    if since_ns is not None:
        items = [it for it in items if it.end_ns > since_ns]
    if until_ns is not None:
        items = [it for it in items if it.start_ns < until_ns]
    if not items:
        raise ReplayError("no passages to replay" + (" in the time range" if paths else ""))
    return items


class Pacer:
    """Wall-clock pacing of a replay: ``wait(t_ns)`` sleeps until stream time ``t_ns`` is due.

    rate : float — playback speed factor (inf: never sleep)
    skip_idle : bool — idle time between passages is not waited for
    """

    def __init__(self, rate: float, skip_idle: bool,
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep):
        self.rate, self.skip_idle = rate, skip_idle
        self._clock, self._sleep = clock, sleep
        self._wall0: float | None = None
        self._t0 = 0
        self._skipped = 0  # stream ns of idle time not waited for

    def start_passage(self, start_ns: int, prev_end_ns: int | None) -> None:
        if self._wall0 is None:
            self._wall0, self._t0 = self._clock(), start_ns
        elif self.skip_idle and prev_end_ns is not None and start_ns > prev_end_ns:
            self._skipped += start_ns - prev_end_ns

    def wait(self, t_ns: int) -> None:
        if math.isinf(self.rate) or self._wall0 is None:
            return
        due = self._wall0 + (t_ns - self._t0 - self._skipped) / 1e9 / self.rate
        delay = due - self._clock()
        if delay > 0:
            self._sleep(delay)




#: ``resend_s="auto"``: what a railrec recorder may hold in memory only when it dies (the
#: pre-trigger ring of the longest pre-margin, 15 m / 1 m/s + 0.25 s, and one 0.5 s chunk of
#: the partial file), re-sent on top of what the two sockets' buffers can hold.
AUTO_RESEND_S = 16.0


def resend_samples(resend_s: float | str, fs: float, channels: int, sndbuf: int) -> int:
    """Samples per channel to keep for re-sending after a reconnect. ``"auto"``: the bytes
    of the send buffer, of a receive buffer as large (the receiver's, unknown: a railrec
    recorder asks for the same 64 KB) and of one more read the receiver may hold undecoded,
    at 4 bytes per value, plus ``AUTO_RESEND_S`` of samples; a number: that many seconds."""
    if resend_s == "auto":
        return int(math.ceil(3 * sndbuf / (4 * max(1, channels)) + AUTO_RESEND_S * fs))
    return int(math.ceil(max(0.0, float(resend_s)) * fs))


def parse_resend(value: str | float) -> float | str:
    """``--resend``: ``auto`` or seconds >= 0."""
    if isinstance(value, str) and value.strip().lower() == "auto":
        return "auto"
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ReplayError(f"--resend {value!r} must be 'auto' or seconds >= 0") from None
    if not (math.isfinite(v) and v >= 0):
        raise ReplayError(f"--resend {value!r} must be 'auto' or seconds >= 0")
    return v


@dataclass
class SendSummary:
    passages: int = 0
    samples: int = 0
    frames: int = 0
    connections: int = 0
    reconnects: int = 0
    seconds: float = 0.0
    #: per reconnect: {"failed_index" (first index of the frame that failed), "unacked_bytes"
    #: and "unacked_samples" (in the send buffer after the last frame that went through, not
    #: yet acknowledged by the receiver's kernel), "wait_s" (until connected again),
    #: "resent_from" (first index sent again)}
    resends: list = field(default_factory=list)


class _Link:
    """The sender's connection: (re)connects, sends the stream header first, and with
    ``reconnect_s`` > 0 survives a receiver that goes away (a restarted recorder): it
    reconnects, sends the header again and re-sends the frame that failed."""

    def __init__(self, host: str, port: int, connect_timeout_s: float, reconnect_s: float,
                 resend_n: int = 0):
        self.host, self.port = host, port
        self.connect_timeout_s, self.reconnect_s = connect_timeout_s, reconnect_s
        self.sock: socket.socket | None = None
        self.header: bytes | None = None
        self.connections = 0
        self.reconnects = 0
        self.resend_n = resend_n  # samples per channel kept for re-sending after a reconnect
        self._recent: collections.deque = collections.deque()  # (frame bytes, n, index)
        self._recent_n = 0
        self.channels = 1
        self.unacked = 0  # bytes in the send queue after the last frame that went through
        self.events: list[dict] = []

    def sndbuf(self) -> int:
        """The send buffer the kernel gave (bytes)."""
        return int(self.sock.getsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF)) if self.sock else 0

    def _outq(self) -> int:
        try:
            import fcntl  # lazy: POSIX only
            import struct  # lazy: with fcntl
            import termios  # lazy: POSIX only
            buf = fcntl.ioctl(self.sock.fileno(), termios.TIOCOUTQ, b"\0\0\0\0")
            return int(struct.unpack("i", buf)[0])
        except (ImportError, OSError, AttributeError):
            return 0

    def _keep(self, data: bytes, n: int, index: int) -> None:
        self.unacked = self._outq()
        if self.resend_n <= 0 or n <= 0:
            return
        self._recent.append((data, n, index))
        self._recent_n += n
        while self._recent and self._recent_n - self._recent[0][1] >= self.resend_n:
            self._recent_n -= self._recent.popleft()[1]

    def open(self, header: bytes) -> None:
        self.close(end=None)
        self._recent.clear()
        self._recent_n = 0
        self.header = header
        self.sock = _connect(self.host, self.port, self.connect_timeout_s)
        self.connections += 1
        self.sock.sendall(header)

    def send(self, data: bytes, n: int = 0, index: int = -1) -> None:
        """Send a frame of ``n`` samples per channel from stream ``index`` (kept for re-sending
        after a reconnect)."""
        try:
            self.sock.sendall(data)
            self._keep(data, n, index)
            return
        except (BrokenPipeError, ConnectionResetError, ConnectionAbortedError) as err:
            if self.reconnect_s <= 0:
                raise ReplayError(f"receiver tcp://{self.host}:{self.port} closed the connection "
                                  f"({err.strerror or err})") from None
            logger.warning("receiver tcp://%s:%d went away (%s); reconnecting for up to %g s",
                           self.host, self.port, err.strerror or err, self.reconnect_s)
        t_fail = time.monotonic()
        deadline = t_fail + self.reconnect_s
        unacked = self.unacked
        while True:  # a receiver restarted and killed again at once: reconnect again
            self.sock.close()
            self.sock = _connect(self.host, self.port, max(0.1, deadline - time.monotonic()))
            self.connections += 1
            self.reconnects += 1
            ev = {"failed_index": int(index), "unacked_bytes": int(unacked),
                  "unacked_samples": int(unacked // (4 * self.channels)),
                  "wait_s": round(time.monotonic() - t_fail, 3),
                  "resent_from": int(self._recent[0][2]) if self._recent else int(index)}
            self.events.append(ev)
            logger.warning("receiver tcp://%s:%d back after %.2f s: frame at index %d failed, "
                        "%d bytes (%d samples per channel) were unacknowledged in the send "
                        "buffer; sending again from index %d", self.host, self.port,
                        ev["wait_s"], index, unacked, ev["unacked_samples"], ev["resent_from"])
            try:
                # what the old receiver may not have kept: the receiver drops what it has
                self.sock.sendall(self.header + b"".join(f for f, _n, _i in self._recent) + data)
                self._keep(data, n, index)
                return
            except OSError as err:
                if time.monotonic() > deadline or not isinstance(
                        err, (BrokenPipeError, ConnectionResetError, ConnectionAbortedError)):
                    raise ReplayError(f"receiver tcp://{self.host}:{self.port} closed the "
                                      f"connection again ({err.strerror or err})") from None
                logger.warning("receiver tcp://%s:%d went away again (%s); reconnecting",
                               self.host, self.port, err.strerror or err)

    def close(self, end: bytes | None) -> None:
        if self.sock is None:
            return
        if end is not None:
            try:
                self.sock.sendall(end)
            except OSError:
                pass
        self.sock.close()
        self.sock = None


def send_tcp(items: Sequence[Item], host: str, port: int, *, rate: float = 1.0,
             skip_idle: bool = False, frame_s: float | None = None,
             on_passage: Callable[[Item], None] | None = None,
             connect_timeout_s: float | None = None, reconnect_s: float = 0.0,
             resend_s: float | str = "auto") -> SendSummary:
    """Play ``items`` into a receiver of stream protocol v1 at ``host:port``.

    One connection (and header) per stream: a passage of another rate or
    channel set closes the connection and opens a new one with its own header
    (a new stream for the receiver). Values are sent as float32 in SI units
    (header ``units``): passage files hold float32 SI samples, so a receiver
    gets them back bit for bit. The end-of-stream frame closes each connection.
    Frames hold ``frame_s`` of samples (default: 0.1 s when paced, 65536 samples at
    ``rate`` = inf).
    ``reconnect_s`` > 0: a receiver that goes away is waited for that long and
    the stream goes on where it was; ``resend_s`` > 0: the frames of the last
    ``resend_s`` seconds before the failed one are sent again first (a gateway's
    retransmit buffer: what was in flight or not yet stored by a receiver that died is
    not lost; a ``tcp://`` receiver drops the samples it already has); ``"auto"`` (the
    default): what the sockets' buffers and a railrec recorder's memory can hold
    (:func:`resend_samples`); 0: nothing.
    """
    if connect_timeout_s is None:
        connect_timeout_s = float(os.environ.get("RAILREC_CONNECT_TIMEOUT_S", "10"))
    stations = sorted({it.station for it in items})
    if len(stations) > 1:
        raise ReplayError(f"--to tcp:// sends one station's stream; the files hold stations "
                          f"{stations} (replay one station's directory)")
    pacer = Pacer(rate, skip_idle)
    summary = SendSummary()
    started = time.monotonic()
    link = _Link(host, port, connect_timeout_s, reconnect_s)
    resend_s = parse_resend(resend_s)
    key = None        # (channels, fs) of the open stream
    t0_ns = 0
    next_index = 0
    prev_end: int | None = None
    try:
        for it in items:
            p = read_passage(it.path, estimates=False)
            if not p.signals:
                continue
            fs = p.fs
            ids = tuple(sg.sensor.id for sg in p.signals)
            units = {sg.sensor.id: sg.sensor.si_unit for sg in p.signals}
            if key != (ids, fs):
                link.close(encode_end(next_index))
                fi = it.first_index if it.first_index is not None else 0
                t0_ns = p.start_time_ns - int(round(fi * 1e9 / fs))
                link.open(encode_header(StreamHeader(p.station.name, ids, fs, t0_ns, units)))
                link.channels = len(ids)
                link.resend_n = resend_samples(resend_s, fs, len(ids), link.sndbuf())
                key, next_index = (ids, fs), 0
            index = int(round((p.start_time_ns - t0_ns) * fs / 1e9))
            data = np.vstack([sg.samples for sg in p.signals])
            skip = max(0, next_index - index)
            if skip:
                logger.warning("%s overlaps the previous passage by %d samples: sent from "
                               "index %d", it.path, skip, next_index)
            if skip >= data.shape[1]:
                continue
            pacer.start_passage(p.start_time_ns, prev_end)
            if frame_s is None:
                n_frame = MAX_SAMPLES if math.isinf(rate) else max(1, int(round(0.1 * fs)))
            else:
                n_frame = max(1, min(MAX_SAMPLES, int(round(frame_s * fs))))
            for a in range(skip, data.shape[1], n_frame):
                b = min(a + n_frame, data.shape[1])
                pacer.wait(p.start_time_ns + int(round(b * 1e9 / fs)))
                link.send(encode_frame(index + a, data[:, a:b]), b - a, index + a)
                summary.frames += 1
            summary.samples += data.shape[1] - skip
            next_index = index + data.shape[1]
            prev_end = p.start_time_ns + int(round(data.shape[1] * 1e9 / fs))
            summary.passages += 1
            if on_passage is not None:
                on_passage(it)
        link.close(encode_end(next_index))
    finally:
        link.close(None)
    summary.connections = link.connections
    summary.reconnects = link.reconnects
    summary.resends = list(link.events)
    summary.seconds = time.monotonic() - started
    return summary


def _connect(host: str, port: int, timeout_s: float) -> socket.socket:
    """Connect, retrying while the receiver is not up yet (for ``timeout_s``)."""
    end = time.monotonic() + timeout_s
    while True:
        try:
            s = socket.create_connection((host, port), timeout=timeout_s)
            s.settimeout(None)
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            # a small send buffer: frames the kernel accepted for a receiver that then died
            # are lost (or, with resend_s, must fit in the retransmit buffer)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 64 * 1024)
            return s
        except ConnectionRefusedError:
            if time.monotonic() > end:
                raise ReplayError(f"nothing listens on tcp://{host}:{port} "
                                  f"(tried {timeout_s:g} s)") from None
            time.sleep(0.1)
        except OSError as err:
            raise ReplayError(f"cannot connect to tcp://{host}:{port}: "
                              f"{err.strerror or err}") from None


def parse_tcp_target(target: str) -> tuple[str, int]:
    parts = urlsplit(target)
    try:
        port = parts.port
    except ValueError:
        port = None
    if parts.scheme != "tcp" or port is None:
        raise ReplayError(f"--to {target!r} must be 'rerun' or tcp://HOST:PORT")
    return parts.hostname or "127.0.0.1", port


# ------------------------------------------------------------------- rerun
def _est_scalars(p: Passage) -> dict[str, float]:
    """Scalar results of each analyzer's summary (speed, axle count, mass, ...)."""
    out: dict[str, float] = {}
    for name, est in p.estimates.items():
        summ = est.get("summary") if isinstance(est, dict) else None
        if not isinstance(summ, dict):
            continue
        for k, v in summ.items():
            if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
                out[f"{name}/{k}"] = float(v)
    return out


def _marker_text(p: Passage, path: Path) -> str:
    # lazy: start-up (railrec.plugins, railrec.analysis)
    from railrec.plugins import headline

    parts = [path.stem]
    summaries = {n: e.get("summary") for n, e in p.estimates.items() if isinstance(e, dict)}
    best = headline({n: s for n, s in summaries.items() if isinstance(s, dict)})
    speed, name = best.get("speed_mps", (None, None))
    if name is not None:  # the catalog's best source of the speed, with its axles and direction
        summ = summaries[name]
        parts.append(f"{name}: {speed * 3.6:.1f} km/h, "
                     f"{summ.get('axle_count')} axles, direction {summ.get('direction')}")
    mass, name = best.get("total_mass_t", (None, None))
    if name is not None:
        parts.append(f"{name}: {mass:.1f} t")
    if p.truth and isinstance(p.truth.get("vehicles"), list):
        names = [str(v.get("name")) for v in p.truth["vehicles"] if isinstance(v, dict)]
        parts.append(f"truth: {p.truth.get('axle_count')} axles ({', '.join(names)})")
    return " | ".join(str(x) for x in parts)


def to_rerun(items: Sequence[Item], *, output: Path | None = None, spawn: bool = False,
             connect: str | None = None, rate: float = math.inf, skip_idle: bool = False,
             max_points: int = 2000, application_id: str = "railrec-replay") -> int:
    """Log the passages as one rerun timeline of the day; returns the number of passages.

    Entities: ``/day/signals/<sensor>`` (Scalars, min/max-decimated to about
    ``max_points`` per passage and channel), ``/day/estimates/<analyzer>/<value>``
    (one point per train at its first sample), ``/day/trains`` (TextLog marker per
    train). Timeline ``utc`` (timestamps). ``output``: a .rrd file (atomic);
    ``spawn``: start a viewer; ``connect``: a running viewer's gRPC URL on 127.0.0.1.
    """
    # lazy: start-up (rerun)
    import rerun as rr

    from railrec.viewer import DISPLAY_UNIT, minmax_indices

    rec = rr.RecordingStream(application_id, send_properties=True)
    tmp = None
    if output is not None:
        output = Path(output)
        if not output.parent.is_dir():
            raise ReplayError("output directory does not exist", output.parent)
        tmp = output.with_name(f"{_TP}{output.name}.{time.monotonic_ns()}")
        rec.save(tmp)
    elif connect is not None:
        rec.connect_grpc(connect)
    elif spawn:
        rec.spawn(connect=True)
    else:
        raise ReplayError("--to rerun needs -o DAY.rrd, --spawn or --connect URL")
    pacer = Pacer(rate, skip_idle)
    prev_end = None
    n = 0
    try:
        rec.send_recording_name(f"replay of {len(items)} passages")
        for it in items:
            p = read_passage(it.path)
            pacer.start_passage(p.start_time_ns, prev_end)
            pacer.wait(it.end_ns)
            for s in p.signals:
                unit, fac = DISPLAY_UNIT.get(s.sensor.kind, (s.unit, 1.0))
                x = s.samples * fac
                q = max(1, int(math.ceil(2 * len(x) / max_points)))  # min + max per bucket
                idx = minmax_indices(x, q) if q > 1 else np.arange(len(x))
                t_ns = s.t0_ns + np.round(idx * 1e9 / s.fs).astype(np.int64)
                rec.send_columns(f"day/signals/{s.sensor.id}_{unit}",
                                 indexes=[rr.TimeColumn("utc", timestamp=t_ns.astype("datetime64[ns]"))],
                                 columns=rr.Scalars.columns(scalars=x[idx]))
            if it.idle:
                prev_end = it.end_ns
                continue
            rec.set_time("utc", timestamp=np.datetime64(p.start_time_ns, "ns"))
            rec.log("day/trains", rr.TextLog(_marker_text(p, it.path), level="INFO"))
            for k, v in _est_scalars(p).items():
                rec.log(f"day/estimates/{k}", rr.Scalars(v))
            prev_end = it.end_ns
            n += 1
        rec.flush()
        if tmp is not None:
            rec.disconnect()
            os.replace(tmp, output)
            tmp = None
    finally:
        if tmp is not None:
            tmp.unlink(missing_ok=True)
    return n
