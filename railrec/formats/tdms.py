"""TDMS (National Instruments) files through npTDMS, read in streaming mode.

Channels are named ``group/channel``; a bare ``channel`` is accepted when only
one group has it. Time comes from the waveform properties of the channel
(``wf_increment`` in s, ``wf_start_time`` and ``wf_start_offset``) or, when a
channel has no ``wf_increment``, from a time channel of its group
(:data:`TIME_CHANNELS`: float seconds, or TDMS timestamps). The unit is the
``unit_string`` property. npTDMS applies DAQmx/NI scaling itself.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from railrec.formats.base import ChannelInfo, FormatReader, library_message, split_pieces

#: names of a group's time channel, in order of preference
TIME_CHANNELS = ("time_s", "time", "Time")
_TDMS_EPOCH_S = 2_082_844_800  # 1904-01-01 -> 1970-01-01


def timestamp_ns(ts) -> int:
    """UTC ns since the Unix epoch of a TDMS timestamp property (exact for npTDMS raw
    timestamps, whose fraction has 2^-64 s resolution) or a numpy datetime64."""
    if hasattr(ts, "second_fractions"):
        frac_ns = (int(ts.second_fractions) * 10**9 + (1 << 63)) >> 64
        return (int(ts.seconds) - _TDMS_EPOCH_S) * 10**9 + frac_ns
    return int(np.datetime64(ts, "ns").astype(np.int64))


#: largest raw data chunk (bytes, all channels) read whole by the sequential pass; files
#: written as one huge chunk are sliced instead, so memory stays bounded
SEQUENTIAL_MAX_CHUNK = 64 << 20


def _largest_chunk_bytes(tdms_file) -> float:
    """Size of the largest raw data chunk of the file (npTDMS's segment index; inf when it
    cannot be told, which selects slicing)."""
    try:
        return max(((seg.next_segment_pos - seg.data_position) / max(seg.num_chunks, 1)
                    for seg in tdms_file._reader._segments), default=0.0)
    except (AttributeError, TypeError):
        return float("inf")


class _Capture(logging.Handler):
    """Collects npTDMS's warnings (a truncated file is reported as a log warning)."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


class TdmsReader(FormatReader):
    format = "tdms"

    def __init__(self, path: str | Path):
        super().__init__(path)
        # lazy: start-up (nptdms)
        from nptdms import TdmsFile

        log = logging.getLogger("nptdms")
        cap = _Capture()
        # lazy: start-up (nptdms.log)
        from nptdms.log import log_manager

        log.addHandler(cap)
        console = log_manager.console_handler
        console_level = console.level
        console.setLevel(logging.CRITICAL + 1)  # npTDMS prints its warnings; we report them
        try:
            self._file = TdmsFile.open(self.path, raw_timestamps=True)
        except Exception as err:  # npTDMS raises many types for corrupt files
            raise self.error(f"not a readable TDMS file ({library_message(err)})") from None
        finally:
            log.removeHandler(cap)
            console.setLevel(console_level)
        if cap.messages:
            self._file.close()
            raise self.error(f"truncated or corrupt TDMS file (npTDMS: {cap.messages[0]})")
        self._channels = {}
        self._bare: dict[str, list[str]] = {}
        for g in self._file.groups():
            for c in g.channels():
                full = f"{g.name}/{c.name}"
                self._channels[full] = (g, c)
                self._bare.setdefault(c.name, []).append(full)
        self._infos: dict[str, ChannelInfo] = {}
        self._seq: dict | None = None  # state of the sequential data_chunks pass
        self._sequential = _largest_chunk_bytes(self._file) <= SEQUENTIAL_MAX_CHUNK

    def names(self) -> list[str]:
        return list(self._channels)

    def _resolve(self, name: str):
        if name in self._channels:
            return name
        full = self._bare.get(name, [])
        if len(full) == 1:
            return full[0]
        if len(full) > 1:
            raise self.error(f"channel {name!r} is in several groups ({', '.join(full)}); name "
                             "it as group/channel in the station's 'channel' key")
        raise KeyError(name)

    def info(self, name: str) -> ChannelInfo:
        full = self._resolve(name)
        if full in self._infos:
            return self._infos[full]
        g, c = self._channels[full]
        props = c.properties
        unit = str(props.get("unit_string", "")).strip() or None
        inc = props.get("wf_increment")
        if inc is not None and float(inc) > 0:
            start = props.get("wf_start_time")
            t0 = timestamp_ns(start) if start is not None else 0
            t0 += int(round(float(props.get("wf_start_offset", 0.0)) * 1e9))
            info = ChannelInfo(full, len(c), unit, fs=1.0 / float(inc), t0_ns=t0)
        else:
            tname = next((t for t in TIME_CHANNELS if t in [x.name for x in g.channels()]
                          and t != c.name), None)
            if tname is None:
                raise self.error(f"channel {full!r} has no time: no 'wf_increment' property and "
                                 f"no time channel ({', '.join(TIME_CHANNELS)}) in group "
                                 f"{g.name!r}")
            tc = g[tname]
            if len(tc) != len(c):
                raise self.error(f"channel {full!r} has {len(c)} samples but its time channel "
                                 f"{g.name}/{tname} has {len(tc)}")
            ref = 0
            if tc.data_type is not None and "Timestamp" in tc.data_type.__name__:
                ref = timestamp_ns(tc[0:1][0])
            elif tc.properties.get("wf_start_time") is not None:
                ref = timestamp_ns(tc.properties["wf_start_time"])
            info = ChannelInfo(full, len(c), unit, time_key=f"{g.name}/{tname}", time_ref_ns=ref)
        self._infos[full] = info
        return info

    def read(self, name: str, start: int, stop: int) -> np.ndarray:
        _, c = self._channels[self._resolve(name)]
        try:
            return np.asarray(c[start:stop])
        except Exception as err:
            raise self.error(f"cannot read channel {name!r} ({library_message(err)})") from None

    def read_many(self, names: list[str], start: int, stop: int) -> list[np.ndarray]:
        """Sequential reads come from one pass over the file's segments (npTDMS
        ``data_chunks``: every segment read once for all channels); others are slices."""
        fulls = [self._resolve(n) for n in names]
        seq = self._seq
        if seq is None or seq["names"] != fulls or seq["pos"] != start:
            if start != 0 or not self._sequential:
                return super().read_many(names, start, stop)
            seq = self._seq = {"names": fulls, "pos": 0, "it": self._file.data_chunks(),
                               "buf": [[] for _ in fulls], "have": [0] * len(fulls)}
        need = stop - start
        try:
            while min(seq["have"]) < need:
                chunk = next(seq["it"], None)
                if chunk is None:
                    break
                for j, full in enumerate(fulls):
                    g, c = self._channels[full]
                    try:
                        data = chunk[g.name][c.name][:]
                    except KeyError:  # channel not in this segment
                        continue
                    if len(data):
                        seq["buf"][j].append(np.asarray(data))
                        seq["have"][j] += len(data)
        except Exception as err:
            self._seq = None
            raise self.error(f"cannot read channels {', '.join(names)} "
                             f"({library_message(err)})") from None
        if min(seq["have"]) < need:  # uneven segments: fall back to slicing
            self._seq = None
            return super().read_many(names, start, stop)
        out: list = []
        for j in range(len(fulls)):
            take, rest = split_pieces(seq["buf"][j], need)
            out.append(take[0] if len(take) == 1 else take)
            seq["buf"][j] = rest
            seq["have"][j] -= need
        seq["pos"] = stop
        return out

    def read_times(self, key: str, start: int, stop: int) -> np.ndarray:
        _, c = self._channels[key]
        info = next(i for i in self._infos.values() if i.time_key == key)
        try:
            raw = c[start:stop]
            if hasattr(raw, "seconds"):  # TimestampArray of raw TDMS timestamps
                s = raw.seconds.astype(np.int64) - _TDMS_EPOCH_S
                frac = (raw.second_fractions >> np.uint64(32)).astype(np.float64) * (1e9 / 2**32)
                return ((s * 10**9 - info.time_ref_ns).astype(np.float64) + frac) / 1e9
            t = np.asarray(raw, dtype=np.float64)
        except Exception as err:
            raise self.error(f"cannot read time channel {key!r} ({library_message(err)})") from None
        return t

    def close(self) -> None:
        self._file.close()
