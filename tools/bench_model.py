"""Benchmark of the tracker's body model, joint limits and closest-voxel search.

Prints median wall times on one thread (NUMBA_NUM_THREADS=1) of: model
construction, forward kinematics, skinning (all vertices and a 200-vertex
subset), skinning with the analytic Jacobian for 200 vertices, the joint-limit
projection, and the grid-hash closest-voxel search (build + 200 queries
against ~8k surface voxels of the posed model), with and without the lattice
table the tracker's objective builds (``VoxelGrid(..., lattice=edge)``), next to
scipy's cKDTree on the same data.

Usage: ``python tools/bench_model.py [--repeats N] [--seed S]``
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import argparse
import math
import time
from collections.abc import Callable
from functools import partial

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from service import skeleton as sk
from workers.tracker.limits import constrain
from workers.tracker.model import BodyModel
from workers.tracker.nearest import VoxelGrid
from workers.tracker.objective import Objective


def median_time(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time of ``fn()`` in seconds over ``repeats`` calls (after one warm-up)."""
    fn()
    times = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        fn()
        times[i] = time.perf_counter() - t0
    return float(np.median(times))


def surface_voxels(model: BodyModel, params: NDArray[np.float64], target: int,
                   rng: np.random.Generator) -> tuple[NDArray[np.float32], float]:
    """Centres (M, 3) float32 of the voxels the posed surface passes through, M near ``target``."""
    verts = model.skin(params)
    tri = verts[model.faces]
    # Dense surface samples: random barycentric points on every triangle.
    u = rng.random((len(tri), 6, 2))
    flip = u.sum(axis=2) > 1.0
    u[flip] = 1.0 - u[flip]
    samples = (tri[:, None, 0] + u[..., :1] * (tri[:, None, 1] - tri[:, None, 0])
               + u[..., 1:] * (tri[:, None, 2] - tri[:, None, 0])).reshape(-1, 3)
    samples = np.concatenate([samples, verts])
    edge = 0.015
    for _ in range(30):
        keys = np.unique(np.floor(samples / edge).astype(np.int64), axis=0)
        if abs(len(keys) - target) < 0.03 * target:
            break
        edge *= math.sqrt(len(keys) / target)
    return ((keys + 0.5) * edge).astype(np.float32), edge


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=7)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    n = args.repeats

    t0 = time.perf_counter()
    model = BodyModel()
    first = time.perf_counter() - t0
    build = median_time(lambda: BodyModel(), 5)
    print(f"NUMBA_NUM_THREADS={os.environ['NUMBA_NUM_THREADS']}")
    print(f"model: {model.n_vertices} vertices, {len(model.faces)} triangles; "
          f"first construction {first * 1e3:.0f} ms (includes numba cache load), "
          f"then {build * 1e3:.0f} ms")

    params = sk.spread_arms_params(dims=model.dims)
    params[6:] += rng.normal(0.0, 0.2, 18)
    ids = rng.choice(np.flatnonzero(model.surface_mask), 200, replace=False)
    rows = [
        ("segment_transforms", median_time(lambda: model.segment_transforms(params), n)),
        ("joints (dict of 20)", median_time(lambda: model.joints(params), n)),
        (f"skin all {model.n_vertices}", median_time(lambda: model.skin(params), n // 4)),
        ("skin 200", median_time(lambda: model.skin(params, ids), n)),
        ("skin_with_jacobian 200", median_time(lambda: model.skin_with_jacobian(params, ids), n)),
        ("jacobian 200 (N, 3, 24)", median_time(lambda: model.jacobian(params, ids), n)),
        ("constrain (feasible)", median_time(lambda: constrain(params), n)),
    ]
    wild = rng.normal(0.0, 1.5, 24)
    rows.append(("constrain (4 limbs projected)", median_time(lambda: constrain(wild), n)))
    for name, t in rows:
        print(f"  {name:40s} {t * 1e6:8.1f} us")

    voxels, edge = surface_voxels(model, sk.spread_arms_params(dims=model.dims), 8000, rng)
    cell = 2.0 * edge
    tree = cKDTree(voxels)
    grid = VoxelGrid(voxels, cell)
    lattice = VoxelGrid(voxels, cell, lattice=edge)
    assert lattice.has_lattice
    print(f"closest voxel: {len(voxels)} surface voxels of {edge * 100:.2f} cm (spread-arms "
          f"pose), {len(ids)} queries, cell {cell * 100:.1f} cm = 2 voxels, grid {grid.shape}")
    t_build = median_time(lambda: VoxelGrid(voxels, cell), n // 4)
    t_kd_build = median_time(lambda: cKDTree(voxels), n // 4)
    t_lattice_build = median_time(lambda: VoxelGrid(voxels, cell, lattice=edge),
                                  n // 4)
    print(f"  {'grid build':40s} {t_build * 1e6:8.1f} us")
    print(f"  {'grid build with the lattice table':40s} {t_lattice_build * 1e6:8.1f} us")
    print(f"  {'cKDTree build':40s} {t_kd_build * 1e6:8.1f} us")
    for label, translation, rotation in (("near the optimum (6 mm, 1 deg)", 0.006, 1.0),
                                         ("perturbed (3 cm, 5 deg)", 0.03, 5.0)):
        pose = sk.spread_arms_params(dims=model.dims)
        pose[:3] += rng.normal(0.0, translation, 3)
        pose[3:] += rng.normal(0.0, math.radians(rotation), 21)
        queries = model.skin(pose, ids)
        classes = rng.integers(0, 4, len(queries))
        compatible = rng.random((len(voxels), 4)) < 0.5

        def grid_run(q: NDArray[np.float64] = queries) -> None:
            VoxelGrid(voxels, cell).nearest(q)

        def kdtree_run(q: NDArray[np.float64] = queries) -> None:
            cKDTree(voxels).query(q, workers=1)

        def query_run(q: NDArray[np.float64] = queries) -> None:
            grid.nearest(q)

        def class_run(q: NDArray[np.float64] = queries, c: NDArray[np.int64] = classes,
                      m: NDArray[np.bool_] = compatible) -> None:
            grid.nearest(q, classes=c, compatible=m)

        def kdtree_query_run(q: NDArray[np.float64] = queries) -> None:
            tree.query(q, workers=1)

        def lattice_run(q: NDArray[np.float64] = queries) -> None:
            lattice.nearest(q, max_distance=0.15)

        def lattice_class_run(q: NDArray[np.float64] = queries, c: NDArray[np.int64] = classes,
                              m: NDArray[np.bool_] = compatible) -> None:
            lattice.nearest(q, classes=c, compatible=m, max_distance=0.15)

        def shells_run(q: NDArray[np.float64] = queries) -> None:
            grid.nearest(q, max_distance=0.15)

        t_grid = median_time(grid_run, n // 4)
        t_query = median_time(query_run, n // 4)
        t_class = median_time(class_run, n // 4)
        t_kd = median_time(kdtree_run, n // 4)
        t_kd_query = median_time(kdtree_query_run, n // 4)
        t_lattice = median_time(lattice_run, n // 4)
        t_lattice_class = median_time(lattice_class_run, n // 4)
        t_shells = median_time(shells_run, n // 4)
        median_nn = float(np.median(tree.query(queries)[0]))
        print(f" queries {label}, median distance {median_nn * 100:.1f} cm:")
        print(f"  {'grid build + 200 queries':40s} {t_grid * 1e6:8.1f} us")
        print(f"  {'  200 queries':40s} {t_query * 1e6:8.1f} us")
        print(f"  {'  200 queries, 4 colour classes (50%)':40s} {t_class * 1e6:8.1f} us")
        print(f"  {'cKDTree build + 200 queries':40s} {t_kd * 1e6:8.1f} us")
        print(f"  {'  cKDTree 200 queries':40s} {t_kd_query * 1e6:8.1f} us")
        print(f"  grid / cKDTree, build + query: {t_grid / t_kd:.2f}; query only: "
              f"{t_query / t_kd_query:.2f}")
        print(f"  {'  200 queries within 15 cm, shells':40s} {t_shells * 1e6:8.1f} us")
        print(f"  {'  the same, lattice table':40s} {t_lattice * 1e6:8.1f} us "
              f"({t_shells / t_lattice:.1f} times faster)")
        print(f"  {'  lattice, 4 colour classes (50%)':40s} {t_lattice_class * 1e6:8.1f} us")
        # The objective as the tracker evaluates it: 200 samples skinned with their
        # Jacobian, matched and turned into gradient rows, in one kernel call.
        with_table = Objective(model, voxels, edge, 0.15)
        without = Objective(model, voxels, edge, 0.15, grid=VoxelGrid(voxels, cell))

        def evaluate(objective: Objective, p: NDArray[np.float64] = pose) -> None:
            objective.evaluate(p, ids)

        t_shells = median_time(partial(evaluate, without), n // 4)
        t_table = median_time(partial(evaluate, with_table), n // 4)
        print(f"  {'objective, 200 samples, shells':40s} {t_shells * 1e6:8.1f} us")
        print(f"  {'  the same, lattice table':40s} {t_table * 1e6:8.1f} us "
              f"({t_shells / t_table:.1f} times faster)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
