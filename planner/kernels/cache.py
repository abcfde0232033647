"""numba's on-disk cache, kept consistent with the kernel sources."""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from pathlib import Path

HERE = Path(__file__).parent


def drop_stale_cache(here: Path = HERE, sources: Sequence[Path] | None = None) -> None:
    """numba's cache checks only the source file of each cached function, not the files of
    the functions it calls: after an edit to linalg.py, state.py's cached kernels would run
    the old code. So the cache of a folder's kernels is kept with a hash of every source they
    compile (`sources`; by default every .py file of the folder) and dropped whole when any
    of them changed."""
    files = sorted(here.glob("*.py")) if sources is None else list(sources)
    digest = hashlib.sha256(b"".join(f.read_bytes() for f in files)).hexdigest()
    cache = here / "__pycache__"
    stamp = cache / "kernels-sources.sha256"
    try:
        if stamp.is_file() and stamp.read_text() == digest:
            return
        for f in [*cache.glob("*.nbi"), *cache.glob("*.nbc")]:
            f.unlink(missing_ok=True)
        cache.mkdir(exist_ok=True)
        stamp.write_text(digest)
    except OSError:  # a read-only install: numba then caches elsewhere, per file as usual
        pass
