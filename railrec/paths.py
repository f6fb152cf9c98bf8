"""Passage paths given on the command line: files as they are, directories expanded.

A directory stands for every passage file (``*.mcap``) under it, found as ``railrec batch``
finds them (:func:`railrec.batch.iter_passage_files`: recursive, sorted, hidden entries
skipped).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable

from railrec.errors import PassageFormatError


def expand_passage_paths(paths: Iterable[str | Path]) -> list[Path]:
    """Files as given; each directory replaced by the passage files under it (sorted).

    Raises
    ------
    PassageFormatError — a path that does not exist, or a directory without passage files
    """
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            # lazy: start-up (concurrent.futures)
            from railrec.batch import iter_passage_files

            root = os.path.abspath(p)
            found = [p / os.path.relpath(f, root) for f in iter_passage_files(p)]
            if not found:
                raise PassageFormatError("directory holds no passage files (*.mcap)", p)
            out.extend(found)
        elif not os.path.lexists(p):  # a broken link or a loop: the reader names what it is
            raise PassageFormatError("passage file not found", p)
        else:
            out.append(p)
    return out
