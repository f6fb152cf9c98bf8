"""``tcp://HOST:PORT``: listen for a data-acquisition gateway speaking stream protocol v1.

Spec: ``tcp://127.0.0.1:9000`` (``tcp://:9000`` and ``tcp://localhost:9000``
bind 127.0.0.1; another address is bound only when named). Options after
``?``: ``end=exit`` ends the source when a sender sends the end-of-stream
frame (n = 0); the default ``end=listen`` keeps listening for the next
sender until :meth:`TcpSource.close` (SIGINT/SIGTERM in ``railrec record``).

Behaviour
---------
- One sender at a time: a second connection while one is active is refused
  (closed at once, logged).
- A sender that reconnects sends a new header and continues its indices; a
  larger index is a gap (delivered as such, never stitched). Samples it
  re-sends below the end of what was already received (a retransmit buffer,
  like ``send_tcp(resend_s=...)``) are dropped, counted in
  ``stats["resent_dropped"]``; within one connection an index that goes back is
  a protocol error.
- A header with the same channels and rate but another ``t0_ns`` continues
  the stream with its indices shifted by ``(t0_new - t0_old)·fs``; one with
  another rate or channel list starts a new stream (indices from 0 again).
- A malformed header or frame, an unknown channel (not a sensor of the
  station), a station-name mismatch or a unit that is not valid for the
  sensor: the reason is logged (warning), that connection is closed and the
  source goes on listening. Frames received before the error are delivered.
- float32 values are converted from the header's units (default: the
  station's; any unit of the station file for that sensor kind, or the SI
  unit N / strain / m) to SI float64.
"""

from __future__ import annotations

import errno
import select
import socket
import threading
from typing import Any, Iterator
from urllib.parse import parse_qs, urlsplit

import numpy as np

from railrec.errors import SourceError
from railrec.log import logger
from railrec.station import SI_UNIT, UNIT_FACTORS, Station
from railrec.stream.protocol import Decoder, End, Frame, ProtocolError
from railrec.stream.source import Block, Source, StreamHeader

_RECV = 1 << 20
RCVBUF = 64 * 1024  # bytes asked for (Linux doubles it)
_LOCAL_NAMES = {"", "localhost", "127.0.0.1"}


def parse_tcp_spec(spec: str) -> tuple[str, int, dict[str, str]]:
    """``tcp://HOST:PORT?opts`` -> (host, port, options); host defaults to 127.0.0.1."""
    parts = urlsplit(spec)
    if parts.scheme.lower() != "tcp" or not parts.netloc:
        raise SourceError(f"source {spec!r} must look like tcp://127.0.0.1:PORT")
    try:
        port = parts.port
    except ValueError:
        raise SourceError(f"source {spec!r}: port must be an integer 0..65535") from None
    if port is None:
        raise SourceError(f"source {spec!r} has no port (tcp://127.0.0.1:PORT)")
    host = parts.hostname or ""
    host = "127.0.0.1" if host in _LOCAL_NAMES else host
    if parts.path not in ("", "/"):
        raise SourceError(f"source {spec!r}: unexpected path {parts.path!r}")
    opts: dict[str, str] = {}
    for k, v in parse_qs(parts.query, keep_blank_values=True, strict_parsing=False).items():
        opts[k] = v[-1]
    return host, port, opts


class _Rejected(Exception):
    """A header that is valid protocol but does not fit the station."""


class TcpSource(Source):
    """Listen on 127.0.0.1:PORT (or the named address) for one stream sender at a time."""

    scheme = "tcp"
    description = "listen for a sender of railrec stream protocol v1 (tcp://127.0.0.1:PORT)"

    def __init__(self, spec: str, station: Station, **options: Any):
        super().__init__(spec, station, **options)
        self.host, self.port, opts = parse_tcp_spec(spec)
        unknown = sorted(set(opts) - {"end"})
        if unknown:
            raise SourceError(f"source {spec!r}: unknown option(s) {unknown}; known: ['end']")
        end = opts.get("end", options.get("end", "listen"))
        if end not in ("listen", "exit"):
            raise SourceError(f"source {spec!r}: end={end!r} must be 'listen' or 'exit'")
        self.exit_on_end = end == "exit"
        self._closing = threading.Event()
        self._listening = threading.Event()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self.address: tuple[str, int] | None = None
        #: what happened, for tests and the recorder's log: connections, refused, errors
        self.stats = {"connections": 0, "refused": 0, "errors": 0, "frames": 0, "samples": 0,
                      "resent_dropped": 0}
        self.errors: list[str] = []

    # ------------------------------------------------------------ control
    def close(self) -> None:
        self._closing.set()
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass

    def wait_listening(self, timeout: float = 10.0) -> tuple[str, int]:
        """Block until the socket is bound (from another thread); return (host, port)."""
        if not self._listening.wait(timeout) or self.address is None:
            raise SourceError(f"{self.spec}: not listening after {timeout:g} s")
        return self.address

    def describe(self) -> str:
        """``tcp://HOST:PORT`` as configured (stable across restarts: the recorder's resume key)."""
        return f"tcp://{self.host}:{self.port}"

    # ------------------------------------------------------------ stream
    def _bind(self) -> socket.socket:
        try:
            infos = socket.getaddrinfo(self.host, self.port, type=socket.SOCK_STREAM,
                                       flags=socket.AI_PASSIVE)
        except socket.gaierror as err:
            raise SourceError(f"{self.spec}: cannot resolve {self.host!r}: {err.strerror}") from None
        family, _, _, _, addr = infos[0]
        srv = socket.socket(family, socket.SOCK_STREAM)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        # a small receive buffer (inherited by the accepted connection): what the kernel has
        # taken from the sender but the recorder has not read is lost when the recorder dies
        # (loopback autotuning grows it to MBs: ~1 min of 12 channels at 2 kHz in a kill test)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF)
        try:
            srv.bind(addr)
        except OSError as err:
            srv.close()
            why = "port in use" if err.errno == errno.EADDRINUSE else err.strerror
            raise SourceError(f"{self.spec}: cannot listen: {why}") from None
        srv.listen(4)
        srv.setblocking(False)
        self.address = srv.getsockname()[:2]
        logger.info("%s: listening on %s:%d", self.spec, *self.address)
        self._listening.set()
        return srv

    def _check_header(self, h: StreamHeader) -> np.ndarray:
        """Station checks; returns the per-channel factor to SI."""
        if h.station != self.station.name:
            raise _Rejected(f"header station {h.station!r} is not this recorder's station "
                            f"{self.station.name!r}")
        ids = set(self.station.ids)
        unknown = [c for c in h.channels if c not in ids]
        if unknown:
            raise _Rejected(f"header channels {unknown} are not sensors of station "
                            f"{self.station.name!r}")
        factors = []
        for c in h.channels:
            s = self.station.sensor(c)
            unit = h.units.get(c, s.unit)
            table = {**UNIT_FACTORS[s.kind], SI_UNIT[s.kind]: 1.0}
            if unit not in table:
                raise _Rejected(f"header unit {unit!r} of {c!r} is not valid for a {s.kind} "
                                f"(one of {sorted(table)})")
            factors.append(table[unit])
        return np.asarray(factors, dtype=np.float64)[:, None]

    def blocks(self) -> Iterator[Block]:
        if self._wake_r.fileno() == -1:  # a second run of this source
            self._wake_r, self._wake_w = socket.socketpair()
            self._wake_r.setblocking(False)
            self._wake_w.setblocking(False)
        srv = self._bind()
        self._conn: socket.socket | None = None
        self._stream: tuple | None = None  # (channels, fs, t0_ns) of the Blocks
        self._stream_end = 0  # stream index one past the last sample delivered
        try:
            while not self._closing.is_set():
                rlist = [srv, self._wake_r] + ([self._conn] if self._conn is not None else [])
                try:
                    ready, _, _ = select.select(rlist, [], [], 1.0)
                except InterruptedError:
                    continue
                if self._wake_r in ready:
                    try:
                        self._wake_r.recv(64)
                    except OSError:
                        pass
                # the connection first: a sender that ended its stream (end frame, close) and
                # reconnected at once must find the slot free, not be refused as a second sender
                if self._conn is not None and self._conn in ready:
                    yield from self._pump(drain=False)
                if srv in ready:
                    self._accept(srv)
            if self._conn is not None:  # closing: deliver what the kernel already holds
                yield from self._pump(drain=True)
        finally:
            if self._conn is not None:
                self._conn.close()
                self._conn = None
            srv.close()
            self._listening.clear()
            self._wake_r.close()
            self._wake_w.close()

    def _accept(self, srv: socket.socket) -> None:
        try:
            new, addr = srv.accept()
        except (BlockingIOError, InterruptedError):
            return
        if self._conn is not None:
            self.stats["refused"] += 1
            logger.warning("%s: refused sender %s:%d (sender %s is connected)",
                           self.spec, addr[0], addr[1], self._peer)
            new.close()
            return
        new.setblocking(False)
        self._conn, self._peer = new, f"{addr[0]}:{addr[1]}"
        self._dec = Decoder(0, on_header=self._on_header)
        self._factors = None
        self._shift = 0
        self._resent_below = 0
        self.stats["connections"] += 1
        logger.info("%s: sender %s connected", self.spec, self._peer)

    def _on_header(self, h: StreamHeader) -> int:
        """Check a connection's header; return the smallest index its first frame may have."""
        self._factors = self._check_header(h)
        if self._stream is not None and self._stream[:2] == (h.channels, h.fs):
            # a reconnect: same stream, indices continue (re-based if t0 moved)
            self._shift = round((h.t0_ns - self._stream[2]) * h.fs / 1e9)
            # a sender may re-send what it sent just before the connection broke (its
            # retransmit buffer): samples below what was already delivered are dropped
            self._resent_below = self._stream_end
            return 0
        if self._stream is not None:
            logger.info("%s: new stream from %s (%d channels at %g Hz)", self.spec,
                        self._peer, len(h.channels), h.fs)
        self._stream = (h.channels, h.fs, h.t0_ns)
        self._stream_end, self._shift, self._resent_below = 0, 0, 0
        return 0

    def _pump(self, drain: bool) -> Iterator[Block]:
        """Read from the connection (once, or until empty with ``drain``); yield its blocks."""
        conn, dec = self._conn, self._dec
        ended = False
        reason = None
        try:
            while True:
                try:
                    data = conn.recv(_RECV)
                except (BlockingIOError, InterruptedError):
                    break
                if not data:
                    ended = True
                    break
                for ev in dec.feed(data):
                    if isinstance(ev, Frame):
                        ch, fs, t0 = self._stream
                        first = ev.index + self._shift
                        vals = ev.values
                        if first < self._resent_below:  # re-sent after a reconnect
                            k = min(ev.n, self._resent_below - first)
                            self.stats["resent_dropped"] += k
                            if k == ev.n:
                                continue
                            vals, first = vals[:, k:], first + k
                        self._stream_end = first + vals.shape[1]
                        self.stats["frames"] += 1
                        self.stats["samples"] += vals.shape[1]
                        yield Block(ch, fs, t0, first, vals.astype(np.float64) * self._factors)
                    elif isinstance(ev, End):
                        ended = True
                        logger.info("%s: sender %s ended the stream at index %d", self.spec,
                                    self._peer, self._stream_end)
                        if self.exit_on_end:
                            self._closing.set()
                        break
                if dec.failed is not None:
                    dec.feed(b"")  # raises the error that followed the events above
                if ended or (not drain and len(data) < _RECV):
                    break
        except (ProtocolError, _Rejected) as err:
            reason = str(err)
        except OSError as err:
            reason = f"connection error: {err.strerror or err}"
        if reason is None and ended and dec.pending:
            reason = (f"sender disconnected inside a {'header' if dec.header is None else 'frame'}"
                      f" ({dec.pending} byte(s) dropped)")
        if reason is not None:
            self.stats["errors"] += 1
            self.errors.append(reason)
            logger.warning("%s: closed connection from %s: %s", self.spec, self._peer, reason)
            ended = True
        elif ended:
            logger.info("%s: sender %s disconnected", self.spec, self._peer)
        if ended or drain:
            conn.close()
            self._conn = None
