"""Arrays derived from the aspect grid are memory-mapped from the cache exactly as computed,
and a different grid never finds another grid's arrays."""

from __future__ import annotations

import numpy as np

from planner.derived import folder_for, load_or_make
from planner.planners.fields import PaddedBox, _padded_box
from planner.screen import GridScreen, _screen_words


def test_mapped_arrays_equal_the_computed_ones_and_are_read_only(aspect):
    box = PaddedBox(aspect)
    fresh = _padded_box(aspect)
    assert np.array_equal(box.inside, fresh["inside"]) and tuple(fresh["shape"]) == box.shape
    assert not box.inside.flags.writeable and type(box.inside) is np.ndarray
    screen = GridScreen(aspect, name="a3")
    words = _screen_words(aspect, aspect.cells)
    assert np.array_equal(screen.flat, words["words"]) and np.array_equal(screen.lo, words["lo"])
    assert np.array_equal(
        screen.inside(aspect.centre(np.stack(np.unravel_index(aspect.cells[:500], aspect.shape), 1))),
        np.ones(500, dtype=bool),
    )


def test_a_set_is_made_once_and_keyed_by_the_grid_and_its_inputs(aspect, tmp_path, monkeypatch):
    monkeypatch.setenv("QSPM_CACHE_DIR", str(tmp_path))
    calls = []

    def make():
        calls.append(1)
        return {"x": np.arange(5)}

    a = load_or_make(aspect, "probe", make, 1)
    b = load_or_make(aspect, "probe", make, 1)
    assert len(calls) == 1 and np.array_equal(a["x"], b["x"]) and not b["x"].flags.writeable
    load_or_make(aspect, "probe", make, 2)  # another input: another set
    assert len(calls) == 2
    from dataclasses import replace

    other = replace(aspect, cells=aspect.cells[:-1])  # another grid
    assert folder_for(other, "probe", 1) != folder_for(aspect, "probe", 1)


def test_an_unwritable_cache_still_gives_the_arrays(aspect, tmp_path, monkeypatch):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")  # no folder can be made under it, not even by root
    monkeypatch.setenv("QSPM_CACHE_DIR", str(blocker / "cache"))
    out = load_or_make(aspect, "probe", lambda: {"x": np.arange(3)})
    assert np.array_equal(out["x"], np.arange(3))
