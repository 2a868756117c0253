"""Voxel grid, look-up tables, incremental hull and surface against slow references."""

from __future__ import annotations

import itertools
import logging
import os
from pathlib import Path

import numpy as np
import pytest

from service.calibration import Camera, Rig, ring_rig
from workers.reconstruction import (
    Footprint,
    HullReconstructor,
    VoxelGrid,
    build_rig_lut,
    surface_mask,
)
from workers.reconstruction.hull import bits_dtype, projection_occupancy
from workers.reconstruction.lut import (
    DEFAULT_CACHE_LIMIT_MB,
    MAX_HALF_WIDTH,
    build_camera_lut,
    cache_limit_bytes,
    lut_key,
    prune_cache,
)
from workers.reconstruction.phantom import PhantomRenderer, sphere, walking_phantom

# -- fixtures -------------------------------------------------------------------------------


def small_rig(n: int = 4, size: tuple[int, int] = (80, 60), focal: float = 70.0,
              seed: int = 0) -> Rig:
    """A ring of small distorted cameras round a 2 m cube, so references stay fast."""
    return ring_rig(n, radius=3.5, height=1.6, target=(0.0, 0.0, 0.9), size=size, focal=focal,
                    rng=np.random.default_rng(seed))


def small_grid(res: int = 20) -> VoxelGrid:
    return VoxelGrid([-1.0, -1.0, 0.0], [1.0, 1.0, 2.0], res)


def random_masks(rig: Rig, rng: np.random.Generator, fill: float) -> dict[str, np.ndarray]:
    """Blobs plus speckle: many changed pixels between frames, with structure."""
    out = {}
    for cam in rig.cameras:
        w, h = cam.size
        yy, xx = np.mgrid[0:h, 0:w]
        m = np.zeros((h, w), dtype=bool)
        for _ in range(rng.integers(2, 5)):
            cx, cy = rng.uniform(0.2 * w, 0.8 * w), rng.uniform(0.2 * h, 0.8 * h)
            r = rng.uniform(3, 0.45 * h)
            m |= (xx - cx) ** 2 + (yy - cy) ** 2 < r * r
        m ^= rng.random((h, w)) < fill
        # Exercise every accepted mask representation.
        kind = rng.integers(3)
        out[cam.name] = m if kind == 0 else (m.astype(np.uint8) * (255 if kind == 1 else 1))
    return out


def reference_bits(rig: Rig, grid: VoxelGrid, masks: dict[str, np.ndarray], fp: Footprint,
                   fov: str = "carve", min_views: int = 2) -> np.ndarray:
    """Slow and obvious: project every voxel centre into every camera (Camera.project)
    and look at each footprint pixel; bit = some footprint pixel is foreground."""
    X = grid.centres()
    n = len(rig)
    bits = np.zeros(grid.n_voxels, dtype=np.uint64)
    seen = np.zeros(grid.n_voxels, dtype=np.int64)
    in_views = []
    for c, cam in enumerate(rig.cameras):
        w, h = cam.size
        mask = np.asarray(masks[cam.name]) != 0
        uv = cam.project(X)
        ok = cam.in_image(X)
        in_views.append(ok)
        seen += ok
        depth = cam.world_to_camera(X)[:, 2]
        fg = np.zeros(grid.n_voxels, dtype=bool)
        for v in np.flatnonzero(ok):
            u, vv = uv[v]
            if fp.kind == "scaled":
                focal = 0.5 * (cam.matrix[0, 0] + cam.matrix[1, 1])
                half = min(max(fp.scale * 0.5 * focal * grid.voxel_size / depth[v], 0.5),
                           MAX_HALF_WIDTH)
                pixels = [(x, y) for x in range(int(np.ceil(u - half)), int(np.floor(u + half)) + 1)
                          for y in range(int(np.ceil(vv - half)), int(np.floor(vv + half)) + 1)]
            else:
                px, py = int(np.floor(u + 0.5)), int(np.floor(vv + 0.5))
                pixels = [(px + dx, py + dy) for dx, dy in fp.offsets()]
            fg[v] = any(0 <= x < w and 0 <= y < h and mask[y, x] for x, y in pixels)
        bits[fg] |= np.uint64(1 << c)
    if fov == "ignore":
        for c in range(n):
            perm = (seen >= min_views) & ~in_views[c]
            bits[perm] |= np.uint64(1 << c)
    return bits


def occupancy_from_bits(bits: np.ndarray, n: int, k: int) -> np.ndarray:
    counts = np.array([bin(int(b)).count("1") for b in bits])
    return counts >= n - k


def slow_surface(occ: np.ndarray) -> np.ndarray:
    """Explicit 6-neighbour loops; outside the grid is empty."""
    nx, ny, nz = occ.shape
    out = np.zeros_like(occ)
    for i, j, k in itertools.product(range(nx), range(ny), range(nz)):
        if not occ[i, j, k]:
            continue
        for di, dj, dk in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)):
            a, b, c = i + di, j + dj, k + dk
            if not (0 <= a < nx and 0 <= b < ny and 0 <= c < nz) or not occ[a, b, c]:
                out[i, j, k] = True
                break
    return out


# -- grid -----------------------------------------------------------------------------------


def test_grid_cubic_voxels_cover_the_volume() -> None:
    g = VoxelGrid([-1.5, -1.5, 0.0], [1.5, 1.5, 2.2], 128)
    assert g.shape == (128, 128, 94)
    assert g.voxel_size == pytest.approx(3.0 / 128)
    assert np.all(g.origin <= g.volume_min + 1e-12)
    assert np.all(g.grid_max >= g.volume_max - 1e-12)
    assert np.all(g.grid_max - g.volume_max < g.voxel_size)
    cube = VoxelGrid([-1.5, -1.5, 0.0], [1.5, 1.5, 2.2], 128, cubic=True)
    assert cube.shape == (128, 128, 128) and cube.n_voxels == 128**3


def test_grid_index_position_round_trip() -> None:
    g = VoxelGrid([-0.3, 0.1, 0.0], [0.5, 0.4, 0.7], 16)
    flat = np.arange(g.n_voxels)
    ijk = g.flat_to_ijk(flat)
    assert np.array_equal(g.ijk_to_flat(ijk), flat)
    assert np.array_equal(ijk[5], np.unravel_index(5, g.shape))
    centres = g.centres()
    back, inside = g.world_to_flat(centres)
    assert inside.all() and np.array_equal(back, flat)
    # A voxel's corners map into it, the next voxel's start does not.
    lo = g.origin + ijk[7] * g.voxel_size
    assert g.world_to_flat(lo + 1e-9)[0][0] == 7
    _, inside = g.world_to_flat(np.array([[10.0, 0.0, 0.0]]))
    assert not inside[0]
    with pytest.raises(ValueError):
        g.ijk_to_flat(np.array([[g.shape[0], 0, 0]]))
    with pytest.raises(ValueError):
        VoxelGrid([0, 0, 0], [1, 0, 1], 8)
    with pytest.raises(ValueError):
        VoxelGrid([0, 0, 0], [1, 1, 1], 1)


# -- footprints and tables ------------------------------------------------------------------


def test_footprint_parse_and_spans() -> None:
    assert Footprint.parse("cross").offsets().shape == (5, 2)
    assert Footprint.parse("center").kind == "centre"
    assert Footprint.parse("square:2").max_pixels == 25
    assert Footprint.parse("scaled:1.5").spec == "scaled:1.5"
    spans = Footprint.parse("cross").spans()
    assert spans.tolist() == [[-1, 0, 0], [0, -1, 1], [1, 0, 0]]
    for bad in ("blob", "square:0", "square:x", "cross:2", "scaled:0"):
        with pytest.raises(ValueError):
            Footprint.parse(bad)
    with pytest.raises(ValueError):
        Footprint.parse("scaled").offsets()


@pytest.mark.parametrize("spec", ["centre", "cross", "square", "scaled:1.7"])
def test_lut_lists_exactly_the_voxels_whose_footprint_covers_each_pixel(spec: str) -> None:
    rig = small_rig(1)
    cam = rig.cameras[0]
    grid = small_grid(14)
    fp = Footprint.parse(spec)
    lut = build_camera_lut(cam, grid, fp, chunk=1000)  # several chunks
    X = grid.centres()
    assert np.array_equal(lut.in_view, cam.in_image(X))
    w, h = cam.size
    uv = cam.project(X)
    depth = cam.world_to_camera(X)[:, 2]
    expected: set[tuple[int, int]] = set()
    for v in np.flatnonzero(lut.in_view):
        u, vv = uv[v]
        if fp.kind == "scaled":
            focal = 0.5 * (cam.matrix[0, 0] + cam.matrix[1, 1])
            half = min(max(fp.scale * 0.5 * focal * grid.voxel_size / depth[v], 0.5),
                       MAX_HALF_WIDTH)
            pix = [(x, y) for x in range(int(np.ceil(u - half)), int(np.floor(u + half)) + 1)
                   for y in range(int(np.ceil(vv - half)), int(np.floor(vv + half)) + 1)]
        else:
            px, py = int(np.floor(u + 0.5)), int(np.floor(vv + 0.5))
            pix = [(px + dx, py + dy) for dx, dy in fp.offsets()]
        expected |= {(y * w + x, int(v)) for x, y in pix if 0 <= x < w and 0 <= y < h}
    got = set()
    for p in range(w * h):
        row = lut.indices[lut.indptr[p]:lut.indptr[p + 1]]
        assert np.all(np.diff(row) > 0)  # ascending, no repeats
        got |= {(p, int(v)) for v in row}
    assert got == expected
    assert lut.n_entries == len(expected) > 0
    x, y = 40, 30
    assert set(lut.voxels_of(x, y).tolist()) == {v for p, v in expected if p == y * w + x}


def test_lut_cache_round_trip_key_and_corrupt_file(tmp_path: Path,
                                                   caplog: pytest.LogCaptureFixture) -> None:
    rig = small_rig(2)
    grid = small_grid(10)
    first = build_rig_lut(rig, grid, "cross", cache_dir=tmp_path)
    assert not first.from_cache
    files = list(tmp_path.glob("*.npz"))
    assert [f.name for f in files] == [f"{first.key}.npz"]
    assert not list(tmp_path.glob("*.tmp"))  # the atomic write left nothing behind
    second = build_rig_lut(rig, grid, "cross", cache_dir=tmp_path)
    assert second.from_cache
    for a, b in zip(first.cameras, second.cameras, strict=True):
        assert np.array_equal(a.indptr, b.indptr)
        assert np.array_equal(a.indices, b.indices)
        assert np.array_equal(a.in_view, b.in_view)
        assert a.in_view.sum() > 0
    # The key follows rig, grid and footprint.
    assert lut_key(rig, grid, "square") != first.key
    assert lut_key(rig, small_grid(11), "cross") != first.key
    assert lut_key(small_rig(2, seed=1), grid, "cross") != first.key
    files[0].write_bytes(b"not a zip file at all")
    with caplog.at_level(logging.WARNING):
        third = build_rig_lut(rig, grid, "cross", cache_dir=tmp_path)
    assert not third.from_cache and "rebuilding" in caplog.text
    assert np.array_equal(third.cameras[1].indices, first.cameras[1].indices)
    assert build_rig_lut(rig, grid, "cross", cache_dir=tmp_path).from_cache


def test_lut_cache_is_bounded_least_recently_used_first(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        caplog: pytest.LogCaptureFixture) -> None:
    grid = small_grid(10)
    rigs = [small_rig(2, seed=s) for s in range(3)]
    first = build_rig_lut(rigs[0], grid, "cross", cache_dir=tmp_path)
    size = (tmp_path / f"{first.key}.npz").stat().st_size
    # Room for two files and a half: the third write must evict exactly one.
    monkeypatch.setenv("HULLTRACK_CACHE_MAX_MB", str(2.5 * size / 2**20))
    second = build_rig_lut(rigs[1], grid, "cross", cache_dir=tmp_path)
    for age, lut in ((200, first), (100, second)):  # the first is the older
        path = tmp_path / f"{lut.key}.npz"
        os.utime(path, (path.stat().st_atime - age,) * 2)
    # A hit refreshes the first, so the second is now the least recently used.
    assert build_rig_lut(rigs[0], grid, "cross", cache_dir=tmp_path).from_cache
    third = build_rig_lut(rigs[2], grid, "cross", cache_dir=tmp_path)
    names = {f.name for f in tmp_path.glob("*.npz")}
    assert names == {f"{first.key}.npz", f"{third.key}.npz"}
    # A bound below one file keeps only the file just written.
    monkeypatch.setenv("HULLTRACK_CACHE_MAX_MB", "0")
    again = build_rig_lut(rigs[1], grid, "cross", cache_dir=tmp_path)
    assert {f.name for f in tmp_path.glob("*.npz")} == {f"{again.key}.npz"}
    # A malformed bound warns and falls back to the default; nothing is removed.
    monkeypatch.setenv("HULLTRACK_CACHE_MAX_MB", "lots")
    with caplog.at_level(logging.WARNING):
        assert cache_limit_bytes() == DEFAULT_CACHE_LIMIT_MB * 2**20
        build_rig_lut(rigs[0], grid, "cross", cache_dir=tmp_path)
    assert "HULLTRACK_CACHE_MAX_MB" in caplog.text
    assert len(list(tmp_path.glob("*.npz"))) == 2


def test_prune_cache_skips_the_kept_file_and_other_names(tmp_path: Path) -> None:
    files = [tmp_path / f"{i}.npz" for i in range(3)]
    for i, f in enumerate(files):
        f.write_bytes(b"x" * 100)
        os.utime(f, (1000.0 + i, 1000.0 + i))
    (tmp_path / "notes.txt").write_bytes(b"y" * 1000)  # not a table: never counted or removed
    removed = prune_cache(tmp_path, 200, keep=files[0])
    assert removed == [files[1]]
    assert sorted(f.name for f in tmp_path.iterdir()) == ["0.npz", "2.npz", "notes.txt"]
    assert prune_cache(tmp_path, 1000) == []


def test_bits_dtype_by_camera_count() -> None:
    assert bits_dtype(1) == np.uint8 and bits_dtype(8) == np.uint8
    assert bits_dtype(9) == np.uint16 and bits_dtype(17) == np.uint32
    assert bits_dtype(64) == np.uint64
    with pytest.raises(ValueError):
        bits_dtype(65)


# -- the hull -------------------------------------------------------------------------------


def hull_state(rec: HullReconstructor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return rec.bits.copy(), rec.occupied.copy(), np.sort(rec.surface_indices())


@pytest.mark.parametrize(("strategy", "spec", "k", "fov"), [
    ("dilate", "cross", 0, "carve"),
    ("counts", "cross", 0, "carve"),
    ("dilate", "square", 1, "ignore"),
    ("counts", "scaled", 1, "carve"),
    ("dilate", "centre", 0, "ignore"),
])
def test_incremental_equals_from_scratch_and_naive_reference(strategy: str, spec: str, k: int,
                                                             fov: str) -> None:
    rig = small_rig(4)
    grid = small_grid(18)
    fp = Footprint.parse(spec)
    inc = HullReconstructor.for_rig(rig, grid, fp, k=k, fov=fov, strategy=strategy,
                                    use_cache=False)
    ref = HullReconstructor.for_rig(rig, grid, fp, k=k, fov=fov, strategy=strategy,
                                    use_cache=False)
    rng = np.random.default_rng(12)
    most = 0
    masks_prev: dict[str, np.ndarray] = {}
    for frame in range(8):
        masks = random_masks(rig, rng, fill=0.02 if frame % 3 else 0.2)
        if frame == 5:
            masks.pop(rig.names[1])  # a camera left out keeps its previous mask
            kept = masks_prev[rig.names[1]]
        stats = inc.update(masks)
        if frame == 5:
            masks[rig.names[1]] = kept
        ref.from_scratch(masks)
        for a, b in zip(hull_state(inc), hull_state(ref), strict=True):
            assert np.array_equal(a, b)
        if strategy == "counts":
            assert np.array_equal(inc.counts, ref.counts)
        assert stats.occupied == inc.occupied_count == int(inc.occupied.sum())
        assert stats.surface == inc.surface_count
        if frame in (0, 7):
            bits = reference_bits(rig, grid, masks, fp, fov=fov, min_views=inc.min_views)
            assert np.array_equal(inc.bits.astype(np.uint64), bits)
            occ = occupancy_from_bits(bits, len(rig), k)
            assert np.array_equal(inc.occupied.reshape(-1), occ)
        masks_prev = masks
        most = max(most, inc.occupied_count)
    assert most > 0


@pytest.mark.parametrize("strategy", ["dilate", "counts"])
def test_odd_image_sizes_take_the_padded_path(strategy: str) -> None:
    rig = small_rig(3, size=(83, 61), focal=72.0)  # 83 * 61 is not a whole number of words
    grid = small_grid(14)
    inc = HullReconstructor.for_rig(rig, grid, "cross", strategy=strategy, use_cache=False)
    ref = HullReconstructor.for_rig(rig, grid, "cross", strategy=strategy, use_cache=False)
    rng = np.random.default_rng(21)
    for _ in range(4):
        masks = random_masks(rig, rng, fill=0.05)
        # Non-contiguous masks are accepted too.
        masks = {n: np.asfortranarray(m) for n, m in masks.items()}
        inc.update(masks)
        ref.from_scratch(masks)
        for a, b in zip(hull_state(inc), hull_state(ref), strict=True):
            assert np.array_equal(a, b)
    assert np.array_equal(inc.bits.astype(np.uint64),
                          reference_bits(rig, grid, masks, Footprint("cross")))


@pytest.mark.parametrize("spec", ["centre", "cross", "square", "square:3"])
def test_footprint_counts_dilate_like_opencv(spec: str) -> None:
    import cv2

    from workers.reconstruction.hull import footprint_counts

    fp = Footprint.parse(spec)
    mask = np.random.default_rng(4).random((37, 53)) < 0.08
    counts = footprint_counts(mask, fp.offsets())
    # Slow: count the foreground pixels under the footprint of every pixel.
    expected = np.zeros(mask.shape, dtype=np.int64)
    for y, x in itertools.product(range(37), range(53)):
        for dx, dy in fp.offsets():
            if 0 <= y + dy < 37 and 0 <= x + dx < 53:
                expected[y, x] += mask[y + dy, x + dx]
    assert np.array_equal(counts, expected)
    r = int(np.abs(fp.offsets()).max())
    kernel = np.zeros((2 * r + 1, 2 * r + 1), dtype=np.uint8)
    kernel[fp.offsets()[:, 1] + r, fp.offsets()[:, 0] + r] = 1
    dilated = cv2.dilate(mask.astype(np.uint8), kernel, borderType=cv2.BORDER_CONSTANT,
                         borderValue=0)
    assert np.array_equal(counts > 0, dilated > 0)


def test_incremental_hull_of_a_moving_body_equals_the_other_strategy_and_baseline() -> None:
    rig = small_rig(3, size=(96, 72), focal=85.0)
    grid = small_grid(24)
    ren = PhantomRenderer(rig, np.random.default_rng(0))
    a = HullReconstructor.for_rig(rig, grid, "cross", strategy="dilate", use_cache=False)
    b = HullReconstructor.for_rig(rig, grid, "cross", strategy="counts", use_cache=False)
    for frame in range(0, 30, 6):
        masks = ren.masks(walking_phantom(frame / 30.0))
        a.update(masks)
        b.update(masks)
        for x, y in zip(hull_state(a), hull_state(b), strict=True):
            assert np.array_equal(x, y)
    naive = projection_occupancy(rig, grid, masks, "cross")
    assert np.array_equal(naive, a.occupied.reshape(-1))
    assert a.occupied_count > 50
    a.reset()
    assert a.occupied_count == 0 and a.surface_count == 0


def test_overflowing_touched_list_falls_back_to_a_full_surface_rebuild(
        monkeypatch: pytest.MonkeyPatch) -> None:
    import workers.reconstruction.hull as hull_module

    monkeypatch.setattr(hull_module, "TOUCHED_CAPACITY", 7)
    rig = small_rig(2)
    grid = small_grid(12)
    inc = HullReconstructor.for_rig(rig, grid, "cross", use_cache=False)
    ref = HullReconstructor.for_rig(rig, grid, "cross", use_cache=False)
    assert inc._touched.size == 7
    rng = np.random.default_rng(8)
    for _ in range(3):
        masks = random_masks(rig, rng, fill=0.05)
        stats = inc.update(masks)
        ref.from_scratch(masks)
        assert stats.toggled_voxels == 7  # the list filled up
        for a, b in zip(hull_state(inc), hull_state(ref), strict=True):
            assert np.array_equal(a, b)


def test_surface_against_explicit_neighbour_loops() -> None:
    rng = np.random.default_rng(3)
    occ = rng.random((9, 7, 8)) < 0.6
    occ[3:7, 2:6, 2:7] = True  # a solid core with a real interior
    expected = slow_surface(occ)
    assert np.array_equal(surface_mask(occ), expected)
    assert expected.sum() < occ.sum()


def test_incremental_surface_matches_slow_surface_of_the_occupancy() -> None:
    rig = small_rig(2)
    grid = small_grid(12)
    rec = HullReconstructor.for_rig(rig, grid, "square", use_cache=False)
    rng = np.random.default_rng(5)
    for _ in range(4):
        rec.update(random_masks(rig, rng, fill=0.05))
        surf = rec.surface(sort=True)
        expected = np.flatnonzero(slow_surface(rec.occupied))
        assert np.array_equal(surf.indices, expected)
        assert surf.positions.dtype == np.float32 and surf.positions.shape == (len(expected), 3)
        assert np.allclose(surf.positions, grid.centres(expected), atol=1e-6)
        assert np.array_equal(surf.ijk, grid.flat_to_ijk(expected))


def test_all_but_k_survives_one_bad_silhouette() -> None:
    rig = small_rig(4, size=(96, 72), focal=85.0)
    grid = small_grid(20)
    ren = PhantomRenderer(rig, np.random.default_rng(0))
    ball = sphere([0.1, 0.0, 1.0], 0.35)
    good = ren.masks(ball)
    bad = dict(good)
    bad[rig.names[2]] = np.zeros_like(good[rig.names[2]])  # one camera lost the subject
    strict = HullReconstructor.for_rig(rig, grid, "cross", k=0, use_cache=False)
    strict.update(bad)
    assert strict.occupied_count == 0
    robust = HullReconstructor.for_rig(rig, grid, "cross", k=1, use_cache=False)
    robust.update(bad)
    others = Rig([rig[n] for n in rig.names if n != rig.names[2]])
    three = HullReconstructor.for_rig(others, grid, "cross", k=0, use_cache=False)
    three.update({n: good[n] for n in others.names})
    assert robust.occupied_count > 0
    # With one camera blank, "all but one agree" is exactly the hull of the other three.
    assert np.array_equal(robust.occupied, three.occupied)
    bits = reference_bits(rig, grid, bad, Footprint("cross"))
    assert np.array_equal(robust.occupied.reshape(-1), occupancy_from_bits(bits, 4, 1))


def test_field_of_view_modes() -> None:
    # A narrow camera sees only part of the volume.
    rig = small_rig(3)
    cams = rig.cameras
    narrow = Camera.look_at("narrow", [0.0, -3.5, 1.0], [0.0, 0.0, 1.0], (80, 60), focal=300.0)
    rig = Rig([*cams, narrow])
    grid = small_grid(16)
    masks = {c.name: np.ones((c.height, c.width), dtype=bool) for c in rig.cameras}
    carve = HullReconstructor.for_rig(rig, grid, "cross", fov="carve", use_cache=False)
    carve.update(masks)
    ignore = HullReconstructor.for_rig(rig, grid, "cross", fov="ignore", use_cache=False)
    ignore.update(masks)
    X = grid.centres()
    seen = np.sum([c.in_image(X) for c in rig.cameras], axis=0)
    all_seen = np.all([c.in_image(X) for c in rig.cameras], axis=0)
    # All-foreground masks: carve keeps exactly what every camera sees, ignore what
    # at least min_views cameras see.
    assert np.array_equal(carve.occupied.reshape(-1), all_seen)
    assert np.array_equal(ignore.occupied.reshape(-1), seen >= ignore.min_views)
    assert ignore.occupied_count > carve.occupied_count > 0
    with pytest.raises(ValueError):
        HullReconstructor(carve.lut, fov="ignore", k=1, min_views=1)
    with pytest.raises(ValueError):
        HullReconstructor(carve.lut, k=4)
    with pytest.raises(ValueError):
        HullReconstructor(carve.lut, fov="sideways")


def test_sphere_silhouettes_reconstruct_to_a_hull_containing_the_sphere() -> None:
    rig = ring_rig(6, size=(160, 120), focal=140.0, rng=np.random.default_rng(1))
    grid = VoxelGrid([-0.6, -0.6, 0.4], [0.6, 0.6, 1.6], 40)
    centre, radius = np.array([0.05, -0.03, 1.0]), 0.3
    ren = PhantomRenderer(rig, np.random.default_rng(0))
    rec = HullReconstructor.for_rig(rig, grid, "square", use_cache=False)
    rec.update(ren.masks(sphere(centre, radius)))
    X = grid.centres()
    dist = np.linalg.norm(X - centre, axis=1)
    occ = rec.occupied.reshape(-1)
    # Every voxel well inside the sphere is occupied ...
    inner = dist < radius - 0.5 * np.sqrt(3) * grid.voxel_size
    assert occ[inner].all()
    # ... points sampled in the sphere fall in occupied voxels ...
    rng = np.random.default_rng(2)
    d = rng.normal(size=(20000, 3))
    unit = d / np.linalg.norm(d, axis=1, keepdims=True)
    pts = centre + radius * unit * rng.random((20000, 1)) ** (1 / 3)
    flat, inside = grid.world_to_flat(pts)
    assert inside.all() and occ[flat].all()
    # ... and the hull is not much larger than the sphere.
    assert dist[occ].max() < radius + 4 * grid.voxel_size
    assert occ.sum() * grid.voxel_size**3 < 2.0 * (4 / 3) * np.pi * radius**3


def test_command_default_footprint_is_the_library_default() -> None:
    import service.commands.hull as command
    import workers.reconstruction.hull as library

    assert command.DEFAULT_FOOTPRINT == library.DEFAULT_FOOTPRINT


def test_bad_masks_are_refused() -> None:
    rig = small_rig(2)
    rec = HullReconstructor.for_rig(rig, small_grid(8), "cross", use_cache=False)
    with pytest.raises(ValueError, match="shape"):
        rec.update({rig.names[0]: np.zeros((10, 10), dtype=bool)})
    with pytest.raises(ValueError, match="dtype"):
        rec.update({rig.names[0]: np.zeros((60, 80), dtype=np.float32)})  # type: ignore[dict-item]
    with pytest.raises(ValueError, match="unknown"):
        rec.update({"nope": np.zeros((60, 80), dtype=bool)})
    with pytest.raises(ValueError, match="every camera"):
        rec.from_scratch({rig.names[0]: np.zeros((60, 80), dtype=bool)})
    with pytest.raises(AttributeError):
        _ = rec.counts  # the dilate strategy keeps no counts


# -- command line ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_take(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small synthetic take with true silhouettes and bodies (hulltrack synth)."""
    from service import cli

    path = tmp_path_factory.mktemp("take") / "tiny"
    assert cli.main(["synth", str(path), "--cameras", "3", "--frames", "4", "--size",
                     "160x120", "--png", "--truth-masks", "--truth-surface"]) == 0
    return path


def test_hull_command_writes_one_npz_per_frame_and_an_rrd(tiny_take: Path, tmp_path: Path) -> None:
    import cv2

    from service import cli
    from service.rerun_adapter import read_rrd
    from service.take import Take

    out, rrd = tmp_path / "hull", tmp_path / "hull.rrd"
    assert cli.main(["hull", str(tiny_take), "--out", str(out), "--grid", "32", "--masks",
                     "truth", "--frames", "1:4", "--rrd", str(rrd), "--cache",
                     str(tmp_path / "cache")]) == 0
    assert sorted(p.name for p in out.iterdir()) == [f"hull_{i:06d}.npz" for i in (1, 2, 3)]
    take = Take.open(tiny_take)
    grid = VoxelGrid(take.volume.min, take.volume.max, 32)
    hull = HullReconstructor.for_rig(take.rig, grid, "square", use_cache=False)
    from service.commands.hull import read_truth_mask

    for i in (1, 2, 3):
        masks = {c: read_truth_mask(tiny_take, c, i, take.rig[c].size) for c in take.rig.names}
        assert all(m.dtype == bool and cv2.countNonZero(m.view(np.uint8)) for m in
                   masks.values())
        hull.update(masks)
        with np.load(out / f"hull_{i:06d}.npz") as data:
            assert data["surface"].dtype == np.float32 and data["colors"].dtype == np.uint8
            assert data["surface"].shape == data["colors"].shape == (len(data["indices"]), 3)
            assert float(data["voxel_size"]) == pytest.approx(grid.voxel_size)
            assert int(data["occupied"]) == hull.occupied_count > 0
            # The command's hull is the reconstructor's on the take's true silhouettes.
            assert np.array_equal(data["indices"], hull.surface_indices(sort=True))
            assert np.allclose(data["surface"], grid.centres(data["indices"]), atol=1e-6)
    rows = read_rrd(rrd)
    hull_frames = sorted(r.frame or -1 for r in rows if r.entity == "world/hull")
    assert hull_frames == [1, 2, 3]
    assert any(r.entity == f"world/cameras/{take.rig.names[0]}/mask" for r in rows)


def test_hull_command_segments_by_default(tiny_take: Path, tmp_path: Path) -> None:
    from service import cli

    out = tmp_path / "seg"
    assert cli.main(["hull", str(tiny_take), "--out", str(out), "--grid", "24", "--frames",
                     "0:1", "--cache", str(tmp_path / "cache")]) == 0
    with np.load(out / "hull_000000.npz") as data:
        assert int(data["occupied"]) > 0 and len(data["surface"]) > 0


@pytest.mark.parametrize(("extra", "source"), [
    (["--frames", "x"], "--frames"), (["--frames", "9:12"], "--frames"),
    (["--footprint", "blob"], "--footprint"), (["--k", "3"], "--k"),
    (["--grid", "1"], "--grid")])
def test_hull_command_bad_options_end_with_one_line(tiny_take: Path, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str],
                                                    extra: list[str], source: str) -> None:
    from service import cli

    status = cli.main(["hull", str(tiny_take), "--out", str(tmp_path / "o"), "--masks",
                       "truth", *extra])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1 and err[0].startswith(f"hulltrack: {source}: ")


def test_hull_command_missing_truth_mask_names_the_file(tiny_take: Path, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]
                                                        ) -> None:
    import shutil

    from service import cli

    take = tmp_path / "take"
    shutil.copytree(tiny_take, take)
    missing = take / "truth" / "masks" / "cam1" / "000002.png"
    missing.unlink()
    out = tmp_path / "o"
    status = cli.main(["hull", str(take), "--out", str(out), "--grid", "16", "--masks", "truth",
                       "--cache", str(tmp_path / "cache")])
    err = capsys.readouterr().err.strip()
    assert status == 2 and err == f"hulltrack: {missing}: missing (write true silhouettes " \
        "with synth --truth-masks, or use --masks segment)"
    # What was written before the bad frame is kept.
    assert sorted(p.name for p in out.iterdir()) == ["hull_000000.npz", "hull_000001.npz"]


def test_bench_reconstruction_prints_json_lines(tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from service import cli

    assert cli.main(["bench", "reconstruction", "--views", "2", "--frames", "3", "--skip", "0",
                     "--grid", "16", "--naive-frames", "1", "--scratch-frames", "1",
                     "--quality-views", "2", "--no-segmentation", "--work", str(tmp_path),
                     "--json"]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.strip().splitlines()]
    timing, quality = lines
    for key in ("views", "grid", "reconstruct_ms", "texture_ms", "total_ms", "naive_ms",
                "surface_voxels", "scratch_ms", "lut_build_s", "build_maxrss_mb"):
        assert key in timing
    assert timing["views"] == 2 and timing["grid"] == 16 and timing["naive_agrees"] is True
    assert timing["total_ms"] >= timing["reconstruct_ms"] > 0
    assert quality["bench"] == "hull_quality" and 0.0 < quality["inside_fraction"] <= 1.0


def test_hull_min_views_defaults_to_four_views_or_every_camera() -> None:
    from workers.reconstruction import hull_min_views

    assert [hull_min_views(0, n) for n in (2, 4, 8, 16)] == [2, 4, 4, 4]
    assert hull_min_views(6, 8) == 6
    with pytest.raises(ValueError, match="min_views"):
        hull_min_views(-1, 8)
