"""The aspect A3: connected, cached by geometry hash, consistent with the exact checker."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from planner.aspect import build_aspect, cache_path, load_or_build, nonconvexity_share
from planner.geometry import default_geometry_path, parse_geometry
from planner.validity import ValidityChecker
from tests.conftest import Q_C_DEG, TABLE1_DEG


def test_table1_and_home_in_aspect(aspect):
    assert aspect.contains(np.radians(np.vstack([TABLE1_DEG, Q_C_DEG]))).all()


def test_aspect_is_one_face_connected_component(aspect):
    _, n = ndimage.label(aspect.mask)
    assert n == 1


def test_aspect_is_not_convex(aspect, geometry):
    pts = aspect.sample_boundary(300, np.random.default_rng(0))
    assert len(pts) == 300
    assert nonconvexity_share(aspect, pts, geometry.q_home) > 0.05


def test_boundary_samples_pass_the_exact_checker(aspect, checker):
    pts = aspect.sample_boundary(25, np.random.default_rng(1), checker=checker)
    assert len(pts) == 25
    for q in pts:
        seed, found = aspect.seeds(q[None])
        assert found[0]
        assert checker.check(q, seed=seed[0]).valid


def test_grid_cells_agree_with_exact_checker(aspect, checker):
    rng = np.random.default_rng(2)
    cells = rng.choice(aspect.cells, 30, replace=False)
    for lin in cells:
        q = aspect.centre(np.array(np.unravel_index(lin, aspect.shape)))
        seed, _ = aspect.seeds(q[None])
        rep = checker.check(q, seed=seed[0])
        assert rep.valid, rep.reasons
        # Without a seed, full FK picks the same assembly (the one nearest the home).
        assert checker.check(q).valid


def test_cache_is_keyed_by_geometry_hash(tmp_path, monkeypatch):
    monkeypatch.setenv("QSPM_CACHE_DIR", str(tmp_path))
    text = default_geometry_path().read_text().replace("resolution_deg = 1.0", "resolution_deg = 6.0")
    g1 = parse_geometry(text)
    g2 = parse_geometry(text.replace("margin_mm = 2.0", "margin_mm = 3.0"))
    assert cache_path(g1) != cache_path(g2)
    c1 = ValidityChecker(g1)
    a1, built = load_or_build(c1)
    assert built and cache_path(g1).exists()
    a1b, built_again = load_or_build(c1)
    assert not built_again
    assert np.array_equal(a1.cells, a1b.cells)
    a2, built2 = load_or_build(ValidityChecker(g2))
    assert built2
    assert len(a2.cells) <= len(a1.cells)  # a larger margin can only shrink A3


def test_corrupt_cache_is_rebuilt(tmp_path, monkeypatch):
    monkeypatch.setenv("QSPM_CACHE_DIR", str(tmp_path))
    g = parse_geometry(default_geometry_path().read_text().replace("resolution_deg = 1.0", "resolution_deg = 6.0"))
    path = cache_path(g)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"not a numpy file")
    a, built = load_or_build(ValidityChecker(g))
    assert built and len(a.cells) > 0


def test_coarse_and_fine_grids_have_similar_volume(aspect, checker):
    coarse = build_aspect(checker, resolution=np.radians(4.0))
    assert abs(coarse.volume_deg3 - aspect.volume_deg3) / aspect.volume_deg3 < 0.1


def test_cache_writers_at_once_do_not_collide(tmp_path):
    """Two builders of one cache file at once (the suite and a CLI it starts, once): each
    writes a temporary file of its own, the renames are atomic, and the file always loads.
    With one shared temporary name the second rename found the file already moved."""
    import threading

    from planner.aspect import save_npz_atomic

    path = tmp_path / "cache.npz"
    errors: list[BaseException] = []

    def writer(k: int) -> None:
        try:
            for _ in range(20):
                save_npz_atomic(path, k % 2 == 1, writer=k, data=np.full(100_000, k))
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=writer, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert errors == []
    with np.load(path) as z:
        assert np.all(z["data"] == int(z["writer"]))
    assert [p.name for p in tmp_path.iterdir()] == ["cache.npz"]  # no temporary left behind
