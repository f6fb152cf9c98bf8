"""HDF5 files through h5py, read in slices.

Channels are 1-D numeric datasets named by their path (``/bridge/s64l`` or
``bridge/s64l``; a bare ``s64l`` when only one dataset has that name). Time: a ``time_s`` dataset in the same group (seconds since
the epoch, or since the group's/dataset's ``t0`` attribute), or the attributes
``fs`` (Hz) and ``t0`` (seconds since the epoch, or an ISO 8601 string) on the
dataset or, failing that, on its group. The unit is the ``unit`` (or
``units``) attribute.
"""

from __future__ import annotations

from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from railrec.formats.base import ChannelInfo, FormatReader, library_message, seconds_to_ns

TIME_DATASET = "time_s"


def _attr_str(v) -> str:
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    if isinstance(v, np.ndarray) and v.shape == ():
        return _attr_str(v[()])
    return str(v)


class Hdf5Reader(FormatReader):
    format = "hdf5"

    def __init__(self, path: str | Path):
        super().__init__(path)
        # lazy: start-up (h5py)
        import h5py

        try:
            self._f = h5py.File(self.path, "r")
            paths: list[str] = []
            self._f.visititems(lambda n, o: paths.append("/" + n)
                               if isinstance(o, h5py.Dataset) else None)
        except Exception as err:
            raise self.error(f"not a readable HDF5 file ({library_message(err)})") from None
        self._paths = paths
        self._cache: dict = {}  # name -> (path, Dataset): h5py lookups cost ~0.1 ms each
        self._spaces: dict = {}  # name -> the dataset's file dataspace (read_into)

    def names(self) -> list[str]:
        return list(self._paths)

    def _dataset(self, name: str):
        hit = self._cache.get(name)
        if hit is not None:
            return hit
        hit = self._cache[name] = self._lookup(name)
        return hit

    def _lookup(self, name: str):
        # lazy: start-up (h5py)
        import h5py

        key = name if name.startswith("/") else "/" + name
        if key not in self._paths and "/" not in name:  # a bare name unique in the file
            found = [q for q in self._paths if q.rsplit("/", 1)[-1] == name]
            if len(found) > 1:
                raise self.error(f"dataset name {name!r} is in several groups "
                                 f"({', '.join(found)}); give its path in the 'channel' key")
            key = found[0] if found else key
        obj = self._f.get(key) if key in self._paths else None
        if not isinstance(obj, h5py.Dataset):
            raise KeyError(name)
        if obj.chunks is not None and not obj.id.get_create_plist().get_nfilters():
            # unfiltered chunks: opened without a chunk cache, HDF5 then reads them straight
            # into the array (through the cache it copies each chunk once more: ~25 % of the
            # read). The cache belongs to the first open of a dataset: this one, once the
            # probe above is closed. Compressed chunks keep it (a chunk cut by a read step
            # would be decompressed twice).
            obj.id.close()
            dapl = h5py.h5p.create(h5py.h5p.DATASET_ACCESS)
            dapl.set_chunk_cache(0, 0, 1.0)
            obj = h5py.Dataset(h5py.h5d.open(self._f.id, key.encode(), dapl))
        return key, obj

    def _t0_ns(self, attrs, where: str) -> int | None:
        if "t0" not in attrs:
            return None
        v = attrs["t0"]
        if isinstance(v, (bytes, str)) or (isinstance(v, np.ndarray) and v.dtype.kind in "SUO"):
            text = _attr_str(v)
            try:
                dt = datetime.fromisoformat(text)
            except ValueError:
                raise self.error(f"{where}: attribute 't0' = {text!r} is not seconds since the "
                                 "epoch or an ISO 8601 time") from None
            if dt.tzinfo is None:
                dt = dt.replace(tzinfo=timezone.utc)
            # lazy: start-up (railrec.formats.mdf, mmap)
            from railrec.formats.mdf import datetime_ns

            return datetime_ns(dt)
        try:
            return seconds_to_ns(float(np.asarray(v).reshape(())))
        except (TypeError, ValueError):
            raise self.error(f"{where}: attribute 't0' = {v!r} is not a number of seconds") from None

    def info(self, name: str) -> ChannelInfo:
        key, ds = self._dataset(name)
        if ds.ndim != 1 or ds.dtype.kind not in "fiub":
            raise self.error(f"dataset {key!r} is not a 1-D numeric array (shape {ds.shape}, "
                             f"dtype {ds.dtype})")
        unit = None
        for a in ("unit", "units"):
            if a in ds.attrs:
                unit = _attr_str(ds.attrs[a]).strip() or None
                break
        group = ds.parent
        tkey = group.name.rstrip("/") + "/" + TIME_DATASET
        if TIME_DATASET in group and tkey != key:
            tds = group[TIME_DATASET]
            if tds.shape != ds.shape:
                raise self.error(f"dataset {key!r} has {ds.shape[0]} samples but {tkey!r} has "
                                 f"{tds.shape[0] if tds.ndim == 1 else tds.shape}")
            ref = self._t0_ns(tds.attrs, tkey)
            if ref is None:
                ref = self._t0_ns(group.attrs, group.name)
            return ChannelInfo(key, ds.shape[0], unit, time_key=tkey, time_ref_ns=ref or 0)
        for attrs, where in ((ds.attrs, key), (group.attrs, group.name)):
            if "fs" in attrs:
                try:
                    fs = float(np.asarray(attrs["fs"]).reshape(()))
                except (TypeError, ValueError):
                    raise self.error(f"{where}: attribute 'fs' = {attrs['fs']!r} is not a "
                                     "number") from None
                if not (np.isfinite(fs) and fs > 0):
                    raise self.error(f"{where}: attribute 'fs' = {fs!r} must be a positive rate "
                                     "in Hz")
                t0 = self._t0_ns(attrs, where)
                if t0 is None:
                    t0 = self._t0_ns(group.attrs, group.name) or 0
                return ChannelInfo(key, ds.shape[0], unit, fs=fs, t0_ns=t0)
        raise self.error(f"dataset {key!r} has no time: no {TIME_DATASET!r} dataset beside it and "
                         "no 'fs' attribute on it or its group")

    def read(self, name: str, start: int, stop: int) -> np.ndarray:
        _, ds = self._dataset(name)
        try:
            return ds[start:stop]
        except Exception as err:
            raise self.error(f"cannot read dataset {name!r} ({library_message(err)})") from None

    def read_into(self, name: str, start: int, stop: int, out: np.ndarray) -> bool:
        """One HDF5 read of the hyperslab into ``out`` (no fresh array, no copy: the import's
        float32 rows are then converted in place while in cache; see docs/formats.md)."""
        # lazy: start-up (h5py)
        import h5py

        _, ds = self._dataset(name)
        n = stop - start
        if (ds.dtype != out.dtype or not ds.dtype.isnative or out.ndim != 1 or out.size != n
                or not out.flags.c_contiguous or not 0 <= start < stop <= ds.shape[0]):
            return False
        space = self._spaces.get(name)
        try:
            if space is None:
                space = self._spaces[name] = ds.id.get_space()
            space.select_hyperslab((start,), (n,))
            ds.id.read(h5py.h5s.create_simple((n,)), space, out)
        except Exception as err:
            raise self.error(f"cannot read dataset {name!r} ({library_message(err)})") from None
        return True

    def read_times(self, key: str, start: int, stop: int) -> np.ndarray:
        try:
            return np.asarray(self._f[key][start:stop], dtype=np.float64)
        except Exception as err:
            raise self.error(f"cannot read {key!r} ({library_message(err)})") from None

    def close(self) -> None:
        self._f.close()
