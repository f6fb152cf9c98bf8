"""Scoring a recorded archive against a stream's ground truth (shared by the stream benchmarks).

- :func:`archive_passages` — every passage of an archive with its stream index range
  (``info["stream"]``: ``first_index``, ``n_samples``, ``gaps``, ``incomplete``).
- :func:`score_segmentation` — trains of a sim truth file against the passages: missed, split,
  merged, false passages, standard record held.
- :func:`record_slack` — per train kind, how long after its standard record a passage ends.
- :func:`compare_samples` — the samples of every passage against the source's over its range.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from railrec.mcapio import TMP_PREFIX, read_passage


@dataclass
class PassageRange:
    path: Path
    first: int
    end: int
    incomplete: bool
    gaps: list

    @property
    def n(self) -> int:
        return self.end - self.first


def archive_passages(archive: Path, valid_only: bool = False) -> list[PassageRange]:
    """Passages of ``archive`` (recursively), sorted by first stream index."""
    out = []
    for f in sorted(Path(archive).rglob("*.mcap")):
        if f.name.startswith(TMP_PREFIX):
            continue
        try:
            p = read_passage(f, signals=False, estimates=False)
        except Exception:
            if valid_only:
                continue
            raise
        st = p.info.get("stream") or {}
        fi, n = int(st["first_index"]), int(st["n_samples"])
        out.append(PassageRange(f, fi, fi + n, bool(st.get("incomplete", False)),
                                list(st.get("gaps", []))))
    out.sort(key=lambda r: (r.first, str(r.path)))
    return out


def file_digests(archive: Path) -> dict[str, str]:
    """sha256 of every valid finished passage file (readable, not a temp file)."""
    out = {}
    for r in archive_passages(archive, valid_only=True):
        out[str(r.path)] = hashlib.sha256(r.path.read_bytes()).hexdigest()
    return out


@dataclass
class SegScore:
    trains: int = 0
    passages: int = 0
    missed: list = field(default_factory=list)
    split: list = field(default_factory=list)
    merged: list = field(default_factory=list)
    false: list = field(default_factory=list)
    record_short: list = field(default_factory=list)

    def line(self) -> str:
        return (f"{self.trains} trains, {self.passages} passages: {len(self.missed)} missed, "
                f"{len(self.split)} split, {len(self.merged)} merged, {len(self.false)} false, "
                f"{len(self.record_short)} without their full standard record")


def _overlap(a0: int, a1: int, b0: int, b1: int) -> bool:
    return a0 < b1 and b0 < a1


def score_segmentation(trains: list[dict], passages: list[PassageRange]) -> SegScore:
    """A passage belongs to a train when it overlaps the train's ``active_index`` range."""
    s = SegScore(trains=len(trains), passages=len(passages))
    hits: dict[int, list[PassageRange]] = {tr["train"]: [] for tr in trains}
    for p in passages:
        owners = [tr for tr in trains if _overlap(p.first, p.end, *tr["active_index"])]
        if not owners:
            s.false.append((str(p.path), p.first, p.end))
        if len(owners) > 1:
            s.merged.append((str(p.path), [tr["train"] for tr in owners]))
        for tr in owners:
            hits[tr["train"]].append(p)
    for tr in trains:
        ps = hits[tr["train"]]
        if not ps:
            s.missed.append((tr["train"], tr["kind"], tr["record_index"]))
        elif len(ps) > 1:
            s.split.append((tr["train"], tr["kind"], [(p.first, p.end) for p in ps]))
        else:
            r0, r1 = tr["record_index"]
            if not (ps[0].first <= r0 and ps[0].end >= r1):
                s.record_short.append((tr["train"], tr["kind"], (r0, r1),
                                       (ps[0].first, ps[0].end)))
    return s


def record_slack(trains: list[dict], passages: list[PassageRange], fs: float) -> dict:
    """Per train kind: how long after its standard record's end (s) each train's passage ends,
    for the trains in exactly one passage; and ``next_gap_s``, the shortest time from a
    passage's end to the next train's first activity (how close a merge came)."""
    kinds: dict[str, list[float]] = {}
    for tr in trains:
        a0, a1 = tr["active_index"]
        own = [p for p in passages if _overlap(p.first, p.end, a0, a1)]
        if len(own) == 1:
            kinds.setdefault(tr["kind"], []).append((own[0].end - tr["record_index"][1]) / fs)
    starts = sorted(tr["active_index"][0] for tr in trains)
    gaps = [(s - p.end) / fs for p in passages for s in starts[np.searchsorted(starts, p.end):][:1]]
    out = {k: {"n": len(v), "median_s": round(float(np.median(v)), 2),
               "max_s": round(float(np.max(v)), 2)} for k, v in sorted(kinds.items())}
    return {"after_record": out, "next_gap_s": round(min(gaps), 1) if gaps else None}


def compare_samples(passages: list[PassageRange], blocks: Iterable) -> dict:
    """Compare each passage's samples with the source ``blocks`` over its index range.

    Returns {"compared": samples per channel compared, "identical": passages equal bit for
    bit, "different": [paths], "not_seen": [paths whose range the source never reached]}.
    The source is consumed once; memory holds one passage at a time.
    """
    todo = sorted(passages, key=lambda r: r.first)
    res = {"compared": 0, "identical": 0, "different": [], "not_seen": []}
    k = 0
    cur = None          # (PassageRange, data (n_ch, n), filled mask)
    pending_blocks: list = []
    it: Iterator = iter(blocks)
    buf = []            # blocks overlapping passages still open
    for b in it:
        # open passages that start before this block's end
        while k < len(todo) and todo[k].first < b.end_index:
            r = todo[k]
            p = read_passage(r.path, estimates=False)
            buf.append([r, np.vstack([sg.samples for sg in p.signals]), True, 0])
            k += 1
        keep = []
        for entry in buf:
            r, data, same, seen = entry
            a0, a1 = max(r.first, b.first_index), min(r.end, b.end_index)
            if a0 < a1:
                src = b.data[:, a0 - b.first_index:a1 - b.first_index]
                mine = data[:, a0 - r.first:a1 - r.first]
                if mine.shape != src.shape or not np.array_equal(mine, src):
                    entry[2] = False
                entry[3] += a1 - a0
            if r.end <= b.end_index:
                _finish(entry, res)
            else:
                keep.append(entry)
        buf = keep
        if k >= len(todo) and not buf:
            break
    for entry in buf:
        _finish(entry, res)
    for r in todo[k:]:
        res["not_seen"].append(str(r.path))
    return res


def _finish(entry, res) -> None:
    r, data, same, seen = entry
    res["compared"] += seen
    gaps = sum(int(g[1]) for g in r.gaps) if r.gaps else 0
    if same and seen + gaps >= r.n:
        res["identical"] += 1
    else:
        res["different"].append(str(r.path))


def loadavg() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())
