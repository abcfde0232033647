"""Arrays derived from one aspect grid (padded boxes, distance fields, the part graph, grid
screens), computed once and kept on disk beside the grid's cache, then memory-mapped
read-only: a service maps them at start instead of computing them, and every replica on a
host shares their pages.

A derived set is found by a key made of the grid's own content (its cells, shape and
resolution), the set's name and whatever else it depends on, so a rebuilt grid or a new
format can never be served stale arrays. Where the cache folder cannot be written, the
arrays are computed and kept in memory, as before.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

FORMAT = 1


def grid_key(aspect) -> str:
    """The grid's identity: its cells, shape, origin and resolution (memoised on the grid)."""
    key = getattr(aspect, "_derived_key", None)
    if key is None:
        h = hashlib.blake2b(digest_size=16)
        h.update(np.ascontiguousarray(aspect.cells).tobytes())
        h.update(json.dumps([list(aspect.shape), float(aspect.resolution), np.asarray(aspect.lower).tolist()]).encode())
        key = h.hexdigest()
        aspect._derived_key = key
    return key


def folder_for(aspect, name: str, *depends: object) -> Path:
    from planner.aspect import cache_dir

    h = hashlib.blake2b(digest_size=8)
    h.update(json.dumps([FORMAT, grid_key(aspect), name, [_plain(d) for d in depends]]).encode())
    return cache_dir() / "derived" / f"{name}-{h.hexdigest()}"


def _plain(x: object) -> object:
    if isinstance(x, np.ndarray):
        return hashlib.blake2b(np.ascontiguousarray(x).tobytes(), digest_size=8).hexdigest()
    return x


def load_or_make(
    aspect, name: str, make: Callable[[], dict[str, np.ndarray]], *depends: object
) -> dict[str, np.ndarray]:
    """The named arrays for this grid: mapped from the cache when there, else made, saved
    (written whole to a temporary folder, then renamed into place) and mapped."""
    folder = folder_for(aspect, name, *depends)
    arrays = _load(folder)
    if arrays is not None:
        return arrays
    made = {k: np.ascontiguousarray(v) for k, v in make().items()}
    try:
        folder.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=folder.parent))
        for k, v in made.items():
            np.save(tmp / f"{k}.npy", v)
        (tmp / "arrays.json").write_text(json.dumps(sorted(made)))
        try:
            os.rename(tmp, folder)
        except OSError:  # another process saved it first: theirs is the same
            shutil.rmtree(tmp, ignore_errors=True)
    except OSError:
        return made  # a read-only cache: computed, kept in memory
    return _load(folder) or made


def _load(folder: Path) -> dict[str, np.ndarray] | None:
    try:
        names = json.loads((folder / "arrays.json").read_text())
        # Plain read-only ndarrays over the mapping (numba types a memmap subclass apart).
        return {k: np.load(folder / f"{k}.npy", mmap_mode="r").view(np.ndarray) for k in names}
    except (OSError, ValueError):
        return None
