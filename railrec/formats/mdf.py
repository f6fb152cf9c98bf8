"""ASAM MDF4 (and MDF3) files through asammdf, read in record ranges.

Channels are named by their MDF channel name (unique in the file, or the
station names which one). Time is the master channel of the channel's group
(seconds from the header's start time). Values are the physical values: the
channel's conversion rule (linear, rational, formula, ...) is applied by
asammdf; the unit is the channel's unit, else its conversion's unit.
"""

from __future__ import annotations

import contextlib
import io
import logging
import mmap
from datetime import datetime, timezone
from pathlib import Path
import gc
import sys

import numpy as np

from railrec.formats.base import ChannelInfo, FormatReader, library_message, split_pieces

_EPOCH = datetime(1970, 1, 1, tzinfo=timezone.utc)


class _Discard(io.TextIOBase):
    """A stdout sink for asammdf's stray prints."""

    def write(self, text: str) -> int:
        return len(text)


_NULL = _Discard()


def datetime_ns(dt: datetime) -> int:
    """UTC ns since the Unix epoch of a datetime (naive = UTC), exact to the microsecond."""
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=timezone.utc)
    d = dt - _EPOCH
    return (d.days * 86_400 + d.seconds) * 10**9 + d.microseconds * 1000


def _collect_quietly() -> None:
    hook = sys.unraisablehook
    sys.unraisablehook = lambda unraisable: None
    try:
        gc.collect()
    finally:
        sys.unraisablehook = hook


class MdfReader(FormatReader):
    format = "mdf"

    def __init__(self, path: str | Path):
        super().__init__(path)
        # lazy: start-up (asammdf)
        from asammdf import MDF

        log = logging.getLogger("asammdf")
        level = log.level
        log.setLevel(logging.CRITICAL)  # asammdf logs and re-raises; our message names the file
        message = None
        try:
            self._mdf = MDF(self.path)
        except Exception as err:
            message = library_message(err)
        finally:
            log.setLevel(level)
        if message is not None:
            _collect_quietly()  # the half-built MDF object's __del__ fails noisily otherwise
            raise self.error(f"not a readable MDF file ({message})")
        self._master_ids = {}
        for g, grp in enumerate(self._mdf.groups):
            for i, ch in enumerate(grp.channels):
                if ch.channel_type in (2, 3):  # master / virtual master
                    self._master_ids[g] = i
        self._ref_ns = datetime_ns(self._mdf.header.start_time)
        self._inner = getattr(self._mdf, "_mdf", self._mdf)  # the MDF4/MDF3 object
        self._wanted: dict[int, set[int]] = {}
        self._seq: dict[int, dict] = {}
        try:
            self._mdf.configure(read_fragment_size=2 << 20)  # ~2 MB record fragments
        except Exception:  # an older asammdf: its default fragments
            pass

    def names(self) -> list[str]:
        return [n for n, occ in self._mdf.channels_db.items()
                if any(self._master_ids.get(g) != i for g, i in occ)]

    def _locate(self, name: str) -> tuple[int, int]:
        occ = [(g, i) for g, i in self._mdf.channels_db.get(name, ())
               if self._master_ids.get(g) != i]
        if not occ:
            raise KeyError(name)
        if len(occ) > 1:
            raise self.error(f"channel {name!r} is in several channel groups "
                             f"({', '.join(str(g) for g, _ in occ)}); rename it in the file")
        return occ[0]

    def info(self, name: str) -> ChannelInfo:
        g, i = self._locate(name)
        grp = self._mdf.groups[g]
        ch = grp.channels[i]
        unit = (ch.unit or "").strip()
        if not unit and ch.conversion is not None:
            unit = (getattr(ch.conversion, "unit", "") or "").strip()
        if g not in self._master_ids:
            raise self.error(f"channel {name!r}: its channel group {g} has no master (time) channel")
        return ChannelInfo(name, int(grp.channel_group.cycles_nr), unit or None,
                           time_key=str(g), time_ref_ns=self._ref_ns)

    def read(self, name: str, start: int, stop: int) -> np.ndarray:
        g, i = self._locate(name)
        try:
            seq = self._take(g, i, start, stop)
            if seq is not None:
                return seq if not isinstance(seq, list) else np.concatenate(seq)
            out = np.asarray(self._mdf.get(group=g, index=i, record_offset=start,
                                           record_count=stop - start).samples)
            if out.dtype.kind not in "fiub":
                raise TypeError(f"values of dtype {out.dtype}")
        except (ValueError, TypeError) as err:
            raise self.error(f"channel {name!r} does not hold numbers "
                             f"({library_message(err)})") from None
        except Exception as err:
            raise self.error(f"cannot read channel {name!r} ({library_message(err)})") from None
        if out.shape != (stop - start,):
            raise self.error(f"channel {name!r}: asked for samples {start}..{stop}, the file gave "
                             f"{out.size} (truncated data block?)")
        return out

    def read_many(self, names: list[str], start: int, stop: int) -> list[np.ndarray]:
        """All channels of a channel group from one pass over its records (``MDF.select``)."""
        locs = [self._locate(n) for n in names]
        if len({g for g, _ in locs}) != 1 or len(names) == 1:
            return [self.read(n, start, stop) for n in names]
        seq = [self._take(g, i, start, stop) for g, i in locs]
        if all(x is not None for x in seq):
            return seq
        try:
            sigs = self._mdf.select([(None, g, i) for g, i in locs], record_offset=start,
                                    record_count=stop - start, copy_master=False)
            out = [np.asarray(s.samples) for s in sigs]
            if any(o.dtype.kind not in "fiub" for o in out):
                raise TypeError("not numbers")
        except (ValueError, TypeError):
            return [self.read(n, start, stop) for n in names]  # names the failing channel
        except Exception as err:
            raise self.error(f"cannot read channels {', '.join(names)} "
                             f"({library_message(err)})") from None
        for name, o in zip(names, out):
            if o.shape != (stop - start,):
                raise self.error(f"channel {name!r}: asked for samples {start}..{stop}, the file "
                                 f"gave {o.size} (truncated data block?)")
        self._release()
        return out

    def time_bounds(self, key: str, n: int) -> tuple[float, float]:
        try:  # by offset: leaves the sequential pass untouched
            first = self._mdf.get_master(int(key), record_offset=0, record_count=1)
            last = self._mdf.get_master(int(key), record_offset=n - 1, record_count=1)
            return float(first[0]), float(last[0])
        except Exception as err:
            raise self.error(f"cannot read the master channel of group {key} "
                             f"({library_message(err)})") from None

    def prepare(self, names: list[str]) -> None:
        """The channels that will be read: a sequential pass extracts them all from each
        fragment of their group's records."""
        for n in names:
            g, i = self._locate(n)
            self._wanted.setdefault(g, set()).add(i)

    def _take(self, g: int, key, start: int, stop: int):
        """Samples ``[start, stop)`` of channel index ``key`` (or ``"t"``, the master) of group
        ``g`` from one sequential pass over the group's record fragments (asammdf's own
        fragment reader: each fragment read once for all wanted channels). None when the
        request is not the next range of that channel (the caller then reads by offset)."""
        st = self._seq.get(g)
        if st is None:
            if start != 0 or g not in self._wanted or not hasattr(self._inner, "_load_data"):
                return None
            keys = ["t"] + sorted(self._wanted[g])
            st = self._seq[g] = {"it": self._inner._load_data(self._inner.groups[g]),
                                 "buf": {k: [] for k in keys}, "have": dict.fromkeys(keys, 0),
                                 "pos": dict.fromkeys(keys, 0)}
        if key not in st["buf"] or st["pos"][key] != start:
            return None
        need = stop - start
        try:
            while st["have"][key] < need:
                with contextlib.redirect_stdout(_NULL):  # asammdf 8.8 prints timing lines here
                    frag = next(st["it"], None)
                if frag is None:
                    break
                for k in st["buf"]:
                    if k == "t":
                        v = self._mdf.get_master(g, data=frag)
                    else:
                        v, _ = self._mdf.get(group=g, index=k, data=frag, samples_only=True)
                    v = np.asarray(v)
                    if v.dtype.kind not in "fiub":
                        raise TypeError(f"values of dtype {v.dtype}")
                    st["buf"][k].append(v)
                    st["have"][k] += len(v)
                self._release()
        except Exception as err:
            self._seq.pop(g, None)
            raise self.error(f"cannot read channel group {g} ({library_message(err)})") from None
        if st["have"][key] < need:
            raise self.error(f"channel group {g}: asked for samples {start}..{stop}, the file "
                             f"gave {start + st['have'][key]} (truncated data block?)")
        take, rest = split_pieces(st["buf"][key], need)
        st["buf"][key] = rest
        st["have"][key] -= need
        st["pos"][key] = stop
        return take[0] if len(take) == 1 else take

    def _release(self) -> None:
        """asammdf memory-maps the file: drop the pages read so far from our resident set
        (read-only file pages; the kernel keeps them cached), so RSS stays at one chunk."""
        mm = getattr(self._inner, "_file", None)
        if isinstance(mm, mmap.mmap) and hasattr(mm, "madvise"):
            try:
                mm.madvise(mmap.MADV_DONTNEED)
            except (OSError, ValueError):
                pass

    def read_times(self, key: str, start: int, stop: int) -> np.ndarray:
        seq = self._take(int(key), "t", start, stop)
        if seq is not None:
            return seq if not isinstance(seq, list) else np.concatenate(seq)
        try:
            t = self._mdf.get_master(int(key), record_offset=start, record_count=stop - start)
        except Exception as err:
            raise self.error(f"cannot read the master channel of group {key} "
                             f"({library_message(err)})") from None
        return np.asarray(t, dtype=np.float64)

    def close(self) -> None:
        self._mdf.close()
